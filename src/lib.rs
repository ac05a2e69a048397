//! policy-advice: reinforcement learning with advice from multiple teachers, after Zhan,
//! Bou Ammar & Taylor (IJCAI 2016), built as a networked service.
//!
//! The crate is organised the way the system is:
//! * [`mdp`]: finite tabular MDPs (sparse CSR transitions), their fingerprint and JSON format;
//! * [`domains`]: the combination lock, the four-rooms grid world and Block Dude;
//! * [`solver`]: the exact average-reward solver (relative value iteration, policy gains);
//! * [`policies`]: teacher policies (optimal, worst, random, epsilon, from a file);
//! * [`plot`]: SVG and PNG figures.

pub mod domains;
pub mod mdp;
pub mod plot;
pub mod policies;
pub mod solver;

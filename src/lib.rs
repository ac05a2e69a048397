//! policy-advice: reinforcement learning with advice from multiple teachers, after Zhan,
//! Bou Ammar & Taylor (IJCAI 2016), built as a networked service.
//!
//! The crate is organised the way the system is:
//! * [`mdp`]: finite tabular MDPs (sparse CSR transitions), their fingerprint and JSON format;
//! * [`domains`]: the combination lock, the four-rooms grid world and Block Dude;
//! * [`solver`]: the exact average-reward solver (relative value iteration, policy gains);
//! * [`policies`]: teacher policies (optimal, worst, random, epsilon, from a file);
//! * [`proto`]: the generated gRPC code of the `advice.v1` teacher protocol;
//! * [`ledger`]: the teacher's durable, group-committed per-student budget ledger;
//! * [`service`]: the teacher gRPC server, its configuration, metrics and client helpers;
//! * [`plot`]: SVG and PNG figures.

pub mod domains;
pub mod ledger;
pub mod mdp;
pub mod plot;
pub mod policies;
pub mod proto;
pub mod service;
pub mod solver;

//! The task world (docs/design.md §2–§3): finite MDPs, the three domains, the exact
//! average-reward solver, the teachers' policies and the seeds every random choice takes.
//! Uses nothing else in the crate; every other layer builds on it.

pub mod domains;
pub mod mdp;
pub mod policies;
pub mod seeding;
pub mod solver;

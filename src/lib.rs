//! policy-advice: reinforcement learning with advice from multiple teachers, after Zhan,
//! Bou Ammar & Taylor (IJCAI 2016), built as a networked service.
//!
//! The crate is organised the way the system is:
//! * [`mdp`]: finite tabular MDPs (sparse CSR transitions), their fingerprint and JSON format;
//! * [`domains`]: the combination lock, the four-rooms grid world and Block Dude;
//! * [`solver`]: the exact average-reward solver (relative value iteration, policy gains);
//! * [`policies`]: teacher policies (optimal, worst, random, epsilon, from a file);
//! * [`advisor`]: the seam to the teachers ([`advisor::Advisor`]) and in-process teachers;
//! * [`grand_teacher`]: the majority vote of the teachers, built online or offline;
//! * [`regal`]: the student's own learner, REGAL.C as span-constrained extended value iteration;
//! * [`mixing`]: the paper's mixing loop (Algorithm 3), steppable and checkpointable;
//! * [`baselines`]: the optimal policy, REGAL.C alone, RLPA, policy reuse, budgeted advising;
//! * [`measures`]: rewards, regret, the regret ratio with its empirical-Bernstein interval;
//! * [`experiment`]: the library side of `experiment run` (method dispatch, tables, CSV);
//! * [`evaluation`]: the paper's evaluation: Figure 1 (in-process or gRPC), rho, negative transfer, sweeps;
//! * [`student`]: the student daemon: live teachers over gRPC, checkpoints, status, outputs;
//! * [`demo`]: the networked demo of `cargo run --release`;
//! * [`load`]: load and fault tools over real processes: fan-out latency, memory, the soak;
//! * [`seeding`]: reproducible seeds for every random choice;
//! * [`proto`]: the generated gRPC code of the `advice.v1` teacher protocol;
//! * [`ledger`]: the teacher's durable, group-committed per-student budget ledger;
//! * [`service`]: the teacher gRPC server, its configuration, metrics and client helpers;
//! * [`plot`]: SVG and PNG figures;
//! * [`http`]: the small HTTP endpoints (metrics, status);
//! * [`cli_config`]: TOML config files for the command-line tools;
//! * [`stdout`]: command results on standard output, ending quietly when the reader goes away.

pub mod advisor;
pub mod baselines;
pub mod cli_config;
pub mod conservative;
pub mod demo;
pub mod domains;
pub mod evaluation;
pub mod experiment;
pub mod grand_teacher;
pub mod http;
pub mod ledger;
pub mod load;
pub mod mdp;
pub mod measures;
pub mod mixing;
pub mod plot;
pub mod policies;
pub mod proto;
pub mod regal;
pub mod seeding;
pub mod service;
pub mod solver;
pub mod stdout;
pub mod student;
pub mod text;

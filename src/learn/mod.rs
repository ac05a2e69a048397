//! Learning (docs/design.md §5–§8): the seam to the teachers, the grand teacher's vote, the
//! student's own learner (REGAL.C and its variants), the mixing loop (Algorithm 3), the
//! baselines and the measures of a run. Uses [`crate::task`] only; knows nothing of the network.

pub mod advisor;
pub mod baselines;
pub mod conservative;
pub mod grand_teacher;
pub mod measures;
pub mod mixing;
pub mod regal;

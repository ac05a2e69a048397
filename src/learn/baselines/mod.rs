//! The baselines the paper compares against (docs/design.md §7), each a run that produces the same
//! per-iteration [`IterationRecord`]s as the mixing loop:
//!
//! * [`optimal::OptimalRun`]: the optimal policy, no learning (its average reward is lambda*);
//! * [`regal::RegalRun`]: REGAL.C alone, with UCRL2's episode-doubling rule;
//! * [`rlpa::RlpaRun`]: Azar, Lazaric & Brunskill's policy selection over the teachers' policies;
//! * `reuse:<psi>`: probabilistic policy reuse (Fernández & Veloso 2006), which is the mixing loop
//!   with the constant schedule `const:<psi>` ([`reuse_config`]);
//! * [`advising::AdvisingRun`]: single-teacher budgeted advising (Torrey & Taylor 2013): early,
//!   importance and mistake-correcting advising.
//!
//! Every run is steppable through the [`Run`] trait so the experiment driver treats them alike.

pub mod advising;
pub mod optimal;
pub mod regal;
pub mod rlpa;

use crate::learn::measures::IterationRecord;
use crate::learn::mixing::{BetaSchedule, MixingConfig};
use crate::task::mdp::Mdp;
use rand_pcg::Pcg64;

/// A run that produces its learning curve one iteration at a time.
pub trait Run {
    /// Run the next iteration; `None` once every iteration has been run.
    fn next_iteration(&mut self) -> Option<IterationRecord>;
    /// Whether every iteration has been run.
    fn is_done(&self) -> bool;
}

/// Iterations and steps of a baseline run (the same grid as the mixing loop's curve).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Horizon {
    /// Number of iterations.
    pub iterations: usize,
    /// Steps per iteration.
    pub steps: u64,
    /// Keep every step's reward in the records.
    pub record_step_rewards: bool,
}

impl Default for Horizon {
    fn default() -> Self {
        Horizon { iterations: 10, steps: 200, record_step_rewards: false }
    }
}

/// The mixing-loop settings of probabilistic policy reuse with probability `psi`.
pub fn reuse_config(psi: f64, base: MixingConfig) -> MixingConfig {
    MixingConfig { beta: BetaSchedule::Const(psi), ..base }
}

/// The agent's position in the task and its running totals, shared by the baselines.
#[derive(Clone, Debug)]
pub(crate) struct Walker {
    pub rng: Pcg64,
    pub state: usize,
    pub steps: u64,
    pub reward: f64,
    pub completed: usize,
}

impl Walker {
    pub fn new(mdp: &Mdp, seed: u64) -> Self {
        Walker {
            rng: crate::task::seeding::rng(seed, crate::task::seeding::streams::RUN),
            state: mdp.start(),
            steps: 0,
            reward: 0.0,
            completed: 0,
        }
    }

    /// Take pair `p`: sample the transition, move, return (next, reward).
    #[inline]
    pub fn take(&mut self, mdp: &Mdp, p: usize) -> (usize, f64) {
        let (next, r) = mdp.sample(p, &mut self.rng);
        self.state = next;
        (next, r)
    }

    /// Close an iteration: update the totals and return the record.
    pub fn close(&mut self, tally: crate::learn::measures::Tally) -> IterationRecord {
        let rec = tally.finish(self.steps, self.reward);
        self.steps = rec.cumulative_steps;
        self.reward = rec.cumulative_reward;
        self.completed += 1;
        rec
    }
}

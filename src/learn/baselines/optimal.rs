//! The optimal policy, no learning: the reference whose average reward is lambda*.

use super::{Horizon, Run, Walker};
use crate::learn::measures::{IterationRecord, Tally};
use crate::task::mdp::Mdp;
use crate::task::solver::Solution;
use std::sync::Arc;

/// Follows the optimal policy of the task (greedy in Q*, ties to the lowest action id).
pub struct OptimalRun {
    mdp: Arc<Mdp>,
    pairs: Vec<usize>,
    horizon: Horizon,
    walker: Walker,
}

impl OptimalRun {
    /// A run of the optimal policy of `solution` on `mdp`.
    pub fn new(mdp: Arc<Mdp>, solution: &Solution, horizon: Horizon, seed: u64) -> Self {
        let pairs = (0..mdp.n_states())
            .map(|s| mdp.pair_of(s, solution.policy[s]).expect("the solver's policy uses available actions"))
            .collect();
        let walker = Walker::new(&mdp, seed);
        OptimalRun { mdp, pairs, horizon, walker }
    }
}

impl Run for OptimalRun {
    fn next_iteration(&mut self) -> Option<IterationRecord> {
        if self.is_done() {
            return None;
        }
        let mut tally = Tally::new(self.walker.completed + 1, 0.0, self.horizon.record_step_rewards);
        for _ in 0..self.horizon.steps {
            let p = self.pairs[self.walker.state];
            let (_, r) = self.walker.take(&self.mdp, p);
            tally.step(r, false);
        }
        Some(self.walker.close(tally))
    }

    fn is_done(&self) -> bool {
        self.walker.completed >= self.horizon.iterations
    }
}

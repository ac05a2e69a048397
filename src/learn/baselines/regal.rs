//! REGAL.C alone, without advice: a new plan whenever UCRL2's episode rule fires (some pair's
//! count within the episode reaches its count at the episode's start), the first plan at step 0
//! on no data (fully optimistic).

use super::{Horizon, Run, Walker};
use crate::learn::measures::{IterationRecord, Tally};
use crate::learn::regal::{EpisodeRule, RegalConfig, RegalError, RegalLearner};
use crate::task::mdp::Mdp;
use std::sync::Arc;

/// REGAL.C with the episode-doubling rule.
pub struct RegalRun {
    mdp: Arc<Mdp>,
    horizon: Horizon,
    learner: RegalLearner,
    rule: EpisodeRule,
    replan: bool,
    walker: Walker,
}

impl RegalRun {
    /// A run of REGAL.C with `config` on `mdp`.
    pub fn new(mdp: Arc<Mdp>, config: RegalConfig, horizon: Horizon, seed: u64) -> Result<Self, RegalError> {
        let learner = RegalLearner::seeded(&mdp, config, seed)?;
        let rule = learner.episode_rule();
        let walker = Walker::new(&mdp, seed);
        Ok(RegalRun { mdp, horizon, learner, rule, replan: true, walker })
    }

    /// The learner (data, policy, last plan).
    pub fn learner(&self) -> &RegalLearner {
        &self.learner
    }

    /// Episodes started so far.
    pub fn episodes(&self) -> u64 {
        self.learner.plans()
    }
}

impl Run for RegalRun {
    fn next_iteration(&mut self) -> Option<IterationRecord> {
        if self.is_done() {
            return None;
        }
        let mdp = &*self.mdp;
        let plans_before = self.learner.plans();
        let mut tally = Tally::new(self.walker.completed + 1, 0.0, self.horizon.record_step_rewards);
        for _ in 0..self.horizon.steps {
            if self.replan {
                self.learner.replan(mdp);
                self.rule.begin(self.learner.counts());
                self.replan = false;
            }
            let s = self.walker.state;
            let p = self.learner.act(mdp, s, &mut self.walker.rng);
            let (next, r) = self.walker.take(mdp, p);
            self.learner.observe(p, next, r);
            tally.step(r, false);
            if self.rule.should_end(self.learner.counts(), p) {
                self.replan = true;
            }
        }
        let mut rec = self.walker.close(tally);
        rec.plans = self.learner.plans() - plans_before;
        rec.plan = self.learner.last_plan().cloned();
        Some(rec)
    }

    fn is_done(&self) -> bool {
        self.walker.completed >= self.horizon.iterations
    }
}

//! Measures of a learning run (docs/design.md §8): per-step rewards, per-iteration average reward,
//! cumulative regret against the optimal gain, and the regret ratio rho with its
//! empirical-Bernstein confidence interval (Audibert, Munos & Szepesvári 2007).
//!
//! * Regret after T steps: `lambda* T - R(T)`, where R(T) is the total reward collected.
//! * Regret ratio: `rho(pi_1, pi_2, T) = (lambda* T - R1(T)) / (lambda* T - R2(T))`, estimated from
//!   n rollouts of each; each mean regret gets the empirical-Bernstein radius
//!   `eps = sigma sqrt(2 log(3/delta) / n) + 6 R_max log(3/delta) / n` (sigma: the empirical
//!   standard deviation with the 1/n normalisation, R_max: a bound on |regret| of one rollout,
//!   so the range is 2 R_max and the theorem's 3 (range) becomes 6 R_max), and the ratio interval
//!   is the range of ratios of the two mean intervals (probability at least 1 - 2 delta).

use crate::learn::regal::PlanStats;
use crate::task::mdp::Mdp;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// What happened in one iteration of a run (one row of the learning curve).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// Iteration index, from 1.
    pub iteration: usize,
    /// Steps taken in this iteration.
    pub steps: u64,
    /// Total reward of this iteration.
    pub total_reward: f64,
    /// Average reward per step of this iteration.
    pub average_reward: f64,
    /// Steps since the start of the run.
    pub cumulative_steps: u64,
    /// Reward since the start of the run.
    pub cumulative_reward: f64,
    /// Probability of following the teacher in this iteration (0 when there is none).
    pub beta: f64,
    /// Steps whose action came from a teacher.
    pub advised_steps: u64,
    /// Individual teacher queries sent in this iteration.
    pub advice_queries: u64,
    /// Query rounds (one round asks every teacher) in this iteration.
    pub query_rounds: u64,
    /// Budget units spent per teacher since the start of the run.
    pub budget_spent: Vec<u64>,
    /// Votes cast per teacher since the start of the run.
    pub votes: Vec<u64>,
    /// States for which the grand teacher has advice at the end of the iteration.
    pub advised_states: usize,
    /// Planning calls made during this iteration (including the one at its start).
    pub plans: u64,
    /// The last plan used in this iteration (`None` while acting uniformly at random).
    pub plan: Option<PlanStats>,
    /// Reward of every step (only when the run records them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub step_rewards: Vec<f64>,
    /// Conservative advice ([`crate::learn::conservative`]): the baseline gain used in this iteration
    /// (task units; `None` when no teacher declared one) and the steps on which the rule made
    /// the student follow the teacher. Absent when the run is not conservative.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conservative: Option<ConservativeRecord>,
}

/// What the conservative rule did in one iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConservativeRecord {
    /// The baseline's gain g_b in the task's units (`None`: no teacher declared one).
    pub baseline_gain: Option<f64>,
    /// Steps on which the rule forced the grand teacher's action.
    pub forced_steps: u64,
}

impl IterationRecord {
    /// Cumulative regret at the end of the iteration: `lambda* t - R(t)`.
    pub fn regret(&self, lambda_star: f64) -> f64 {
        regret(lambda_star, self.cumulative_steps, self.cumulative_reward)
    }
}

/// Accumulates the steps of one iteration into an [`IterationRecord`].
#[derive(Clone, Debug)]
pub struct Tally {
    iteration: usize,
    beta: f64,
    steps: u64,
    reward: f64,
    advised: u64,
    step_rewards: Option<Vec<f64>>,
}

impl Tally {
    /// Start iteration `iteration` (from 1) with teacher probability `beta`.
    pub fn new(iteration: usize, beta: f64, record_steps: bool) -> Self {
        Tally { iteration, beta, steps: 0, reward: 0.0, advised: 0, step_rewards: record_steps.then(Vec::new) }
    }

    /// Count one step.
    #[inline]
    pub fn step(&mut self, reward: f64, advised: bool) {
        self.steps += 1;
        self.reward += reward;
        self.advised += advised as u64;
        if let Some(v) = &mut self.step_rewards {
            v.push(reward);
        }
    }

    /// The record, given the totals of the run before this iteration.
    pub fn finish(self, steps_before: u64, reward_before: f64) -> IterationRecord {
        IterationRecord {
            iteration: self.iteration,
            steps: self.steps,
            total_reward: self.reward,
            average_reward: if self.steps > 0 { self.reward / self.steps as f64 } else { 0.0 },
            cumulative_steps: steps_before + self.steps,
            cumulative_reward: reward_before + self.reward,
            beta: self.beta,
            advised_steps: self.advised,
            advice_queries: 0,
            query_rounds: 0,
            budget_spent: Vec::new(),
            votes: Vec::new(),
            advised_states: 0,
            plans: 0,
            plan: None,
            step_rewards: self.step_rewards.unwrap_or_default(),
            conservative: None,
        }
    }
}

/// Regret after `steps` steps with total reward `reward`: `lambda* steps - reward`.
pub fn regret(lambda_star: f64, steps: u64, reward: f64) -> f64 {
    lambda_star * steps as f64 - reward
}

/// Mean and standard error (sample standard deviation / sqrt(n); 0 for n < 2).
pub fn mean_and_se(xs: &[f64]) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, (var / n as f64).sqrt())
}

/// Empirical standard deviation with the 1/n normalisation (the one of Audibert et al.).
pub fn empirical_sd(xs: &[f64]) -> f64 {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return 0.0;
    }
    let mean = xs.iter().sum::<f64>() / n;
    (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// Empirical-Bernstein radius of a mean of `n` samples with empirical deviation `sigma`, values in
/// `[-r_max, r_max]`: `sigma sqrt(2 log(3/delta)/n) + 6 r_max log(3/delta)/n`.
pub fn bernstein_radius(sigma: f64, n: usize, delta: f64, r_max: f64) -> f64 {
    if n == 0 {
        return f64::INFINITY;
    }
    let l = (3.0 / delta).ln();
    let n = n as f64;
    sigma * (2.0 * l / n).sqrt() + 6.0 * r_max * l / n
}

/// An estimate of the regret ratio rho with its confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RatioEstimate {
    /// mean regret 1 / mean regret 2.
    pub rho: f64,
    /// Lower end of the interval.
    pub lower: f64,
    /// Upper end (infinite when the second mean's interval reaches 0).
    pub upper: f64,
    /// Mean regret of the first policy and its radius.
    pub mean_1: f64,
    /// Radius of the first mean.
    pub eps_1: f64,
    /// Mean regret of the second policy.
    pub mean_2: f64,
    /// Radius of the second mean.
    pub eps_2: f64,
}

/// The regret ratio of two samples of per-rollout regrets, with the empirical-Bernstein interval
/// (each mean with confidence 1 - delta; `r_max` bounds |regret| of one rollout). Requires a
/// positive second mean for a finite ratio.
pub fn regret_ratio(regrets_1: &[f64], regrets_2: &[f64], delta: f64, r_max: f64) -> RatioEstimate {
    let m1 = regrets_1.iter().sum::<f64>() / regrets_1.len().max(1) as f64;
    let m2 = regrets_2.iter().sum::<f64>() / regrets_2.len().max(1) as f64;
    let e1 = bernstein_radius(empirical_sd(regrets_1), regrets_1.len(), delta, r_max);
    let e2 = bernstein_radius(empirical_sd(regrets_2), regrets_2.len(), delta, r_max);
    let (lo1, hi1) = (m1 - e1, m1 + e1);
    let (lo2, hi2) = (m2 - e2, m2 + e2);
    let (lower, upper) = if lo2 > 0.0 {
        let cands = [lo1 / lo2, lo1 / hi2, hi1 / lo2, hi1 / hi2];
        (cands.iter().copied().fold(f64::INFINITY, f64::min), cands.iter().copied().fold(f64::NEG_INFINITY, f64::max))
    } else {
        (f64::NEG_INFINITY, f64::INFINITY)
    };
    RatioEstimate { rho: m1 / m2, lower, upper, mean_1: m1, eps_1: e1, mean_2: m2, eps_2: e2 }
}

/// Total reward of a `steps`-step rollout of a stationary policy (probability per pair) from the
/// task's start state.
pub fn rollout_reward<R: Rng + ?Sized>(mdp: &Mdp, pair_weights: &[f64], steps: u64, rng: &mut R) -> f64 {
    let mut s = mdp.start();
    let mut total = 0.0;
    for _ in 0..steps {
        let pairs = mdp.pairs(s);
        let mut u: f64 = rng.random();
        let mut p = pairs.end - 1;
        for q in pairs {
            u -= pair_weights[q];
            if u < 0.0 {
                p = q;
                break;
            }
        }
        let (next, r) = mdp.sample(p, rng);
        total += r;
        s = next;
    }
    total
}

/// Per-rollout regrets of `n` rollouts of `steps` steps of a stationary policy.
pub fn rollout_regrets<R: Rng + ?Sized>(
    mdp: &Mdp,
    pair_weights: &[f64],
    lambda_star: f64,
    steps: u64,
    n: usize,
    rng: &mut R,
) -> Vec<f64> {
    (0..n).map(|_| regret(lambda_star, steps, rollout_reward(mdp, pair_weights, steps, rng))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::domains::combination_lock;
    use crate::task::solver::deterministic_weights;
    use rand::SeedableRng;

    #[test]
    fn tally_and_regret() {
        let mut t = Tally::new(2, 0.25, true);
        t.step(-1.0, true);
        t.step(1.0, false);
        t.step(1.0, false);
        let r = t.finish(10, -4.0);
        assert_eq!((r.steps, r.cumulative_steps, r.advised_steps), (3, 13, 1));
        assert!((r.average_reward - 1.0 / 3.0).abs() < 1e-15);
        assert_eq!(r.cumulative_reward, -3.0);
        assert_eq!(r.step_rewards, vec![-1.0, 1.0, 1.0]);
        assert_eq!(r.regret(0.5), 0.5 * 13.0 + 3.0);
    }

    #[test]
    fn mean_se_and_bernstein() {
        let (m, se) = mean_and_se(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m, 2.5);
        assert!((se - (5.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12);
        assert!((empirical_sd(&[1.0, 3.0]) - 1.0).abs() < 1e-12);
        let l = (3.0f64 / 0.1).ln();
        let want = 2.0 * (2.0 * l / 100.0).sqrt() + 6.0 * 5.0 * l / 100.0;
        assert!((bernstein_radius(2.0, 100, 0.1, 5.0) - want).abs() < 1e-12);
    }

    #[test]
    fn ratio_interval_contains_the_estimate_and_covers_the_truth() {
        let a: Vec<f64> = (0..400).map(|i| 10.0 + (i % 5) as f64).collect();
        let b: Vec<f64> = (0..400).map(|i| 20.0 + (i % 3) as f64).collect();
        let est = regret_ratio(&a, &b, 0.05, 30.0);
        let mb = b.iter().sum::<f64>() / 400.0;
        assert!((est.rho - 12.0 / mb).abs() < 1e-12);
        assert!(est.lower < est.rho && est.rho < est.upper);
        let none = regret_ratio(&a, &[0.0, 0.0], 0.05, 30.0);
        assert!(none.upper.is_infinite());
    }

    #[test]
    fn worst_policy_regret_on_the_lock_is_linear() {
        // `b` everywhere pays -1 forever; lambda* = 0 for n = 10: regret = steps.
        let m = combination_lock::build(10);
        let mut pol = vec![1; 11];
        pol[10] = 0;
        let w = deterministic_weights(&m, &pol).unwrap();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let r = rollout_regrets(&m, &w, 0.0, 500, 4, &mut rng);
        assert_eq!(r, vec![500.0; 4]);
    }
}

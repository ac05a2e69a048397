//! Unit tests of the planner: hand-worked truncation, the augmented MDP's gain, and the reduction
//! to value iteration when the model is exact.

use super::inner::{extreme_distribution, Direction};
use super::*;
use crate::task::domains::combination_lock;
use crate::task::mdp::MdpBuilder;
use crate::task::solver::{evaluate, solve, SolveOptions};

fn exact_config(span_bound: f64) -> RegalConfig {
    RegalConfig {
        span_bound,
        confidence_scale: 0.0,
        epsilon: Some(1e-12),
        max_sweeps: 10_000_000,
        ..RegalConfig::default()
    }
}

/// Record `k` times the probability of every transition (exact when the probabilities are
/// multiples of 1/k).
fn exact_counts(m: &Mdp, k: f64) -> Counts {
    let mut c = Counts::new(m);
    for p in 0..m.n_pairs() {
        for t in m.transitions(p) {
            for _ in 0..(t.prob * k).round() as usize {
                c.record(p, t.next, t.reward);
            }
        }
    }
    c
}

/// 0 -> 1 -> 2, and 2 loops on itself paying 1; every other reward is 0. Unconstrained: gain 1,
/// bias (-2, -1, 0), span 2.
fn chain(extra_reset: bool) -> Mdp {
    let mut b = MdpBuilder::new("chain", 3, 2);
    b.transition(0, 0, 1, 1.0, None).unwrap();
    b.transition(1, 0, 2, 1.0, None).unwrap();
    b.transition(2, 0, 2, 1.0, None).unwrap();
    b.reward(2, 0, 1.0).unwrap();
    if extra_reset {
        b.transition(2, 1, 0, 1.0, None).unwrap();
    }
    b.build().unwrap()
}

#[test]
fn truncation_binds_and_the_mixed_value_equals_the_threshold() {
    // With H = 1 the best policy of the augmented MDP pays 1 in state 2 with probability q and
    // 0 otherwise: gain q, bias span 2q <= 1, so the constrained optimum is q = gain = 1/2.
    let m = chain(false);
    let counts = exact_counts(&m, 10.0);
    let mut planner = Planner::new();
    let plan = planner.plan(&m, &counts, &exact_config(1.0));
    assert!(plan.stats.converged);
    assert!((plan.stats.optimistic_gain - 0.5).abs() < 1e-9, "gain {}", plan.stats.optimistic_gain);
    assert_eq!(plan.stats.binding_states, 1);
    assert_eq!(plan.stats.infeasible_states, 0);
    let mix = &plan.mixed[0];
    assert_eq!(mix.state, 2);
    assert!(mix.optimistic_value > mix.threshold, "the truncation binds");
    let value = mix.weight * mix.optimistic_value + (1.0 - mix.weight) * mix.pessimistic_value;
    assert!((value - mix.threshold).abs() < 1e-12, "mixture {value} vs threshold {}", mix.threshold);
    assert!((mix.weight - 0.5).abs() < 1e-9, "weight {}", mix.weight);
    assert!((plan.stats.span - 1.0).abs() < 1e-9, "the values' span is H: {}", plan.stats.span);
    // Without the constraint (H = 1000) the planner finds the unconstrained optimum.
    let mut free = Planner::new();
    let plan = free.plan(&m, &counts, &exact_config(1000.0));
    assert!((plan.stats.optimistic_gain - 1.0).abs() < 1e-9);
    assert_eq!(plan.stats.binding_states, 0);
    assert!((plan.stats.span - 2.0).abs() < 1e-9, "span {}", plan.stats.span);
}

/// The gain of the planner's stochastic policy in the augmented MDP (optimistic pair: its
/// optimistic reward and transition; pessimistic pair: reward 0 and the pessimistic transition)
/// equals the planner's optimistic gain, as SCAL's analysis says.
#[test]
fn the_mixed_policy_earns_the_optimistic_gain_in_the_augmented_mdp() {
    let m = chain(true);
    let mut counts = Counts::new(&m);
    // Noisy data: state 1 sometimes slips back to 0 in the data (not in the task).
    for (p, next, k) in [(0, 1, 7), (0, 0, 1), (1, 2, 5), (1, 0, 2), (2, 2, 9), (2, 0, 1), (3, 0, 4)] {
        for _ in 0..k {
            counts.record(p, next, 0.0);
        }
    }
    for h in [0.5, 0.8, 1.5, 100.0] {
        let config = RegalConfig { confidence_scale: 0.05, ..exact_config(h) };
        let mut planner = Planner::new();
        let plan = planner.plan(&m, &counts, &config);
        assert!(plan.stats.converged);
        for mix in &plan.mixed {
            let v = mix.weight * mix.optimistic_value + (1.0 - mix.weight) * mix.pessimistic_value;
            assert!((v - mix.threshold).abs() < 1e-9);
        }
        if h < 1.0 {
            assert!(plan.stats.binding_states > 0, "H = {h} binds");
        }
        let u = planner.values().to_vec();
        let mut b = MdpBuilder::new("augmented", 3, 2);
        let mut weights = Vec::new();
        for (s, c) in plan.policy.choices.iter().enumerate() {
            for (action, pair, dir, reward) in [
                (0, c.optimistic, Direction::Optimistic, planner.optimistic_reward(c.optimistic)),
                (1, c.pessimistic, Direction::Pessimistic, 0.0),
            ] {
                let (support, radius) = planner.confidence_set(&counts, pair);
                for (s2, q) in extreme_distribution(&support, radius, &u, dir) {
                    b.transition(s, action, s2, q, None).unwrap();
                }
                b.reward(s, action, reward).unwrap();
            }
            weights.extend([c.weight, 1.0 - c.weight]);
        }
        let aug = b.build().unwrap();
        let gain = evaluate(&aug, &weights).unwrap();
        for g in &gain.per_state {
            assert!((g - plan.stats.optimistic_gain).abs() < 1e-7, "H = {h}: {g} vs {}", plan.stats.optimistic_gain);
        }
    }
}

#[test]
fn with_an_exact_model_and_a_loose_bound_it_is_value_iteration() {
    for n in [3, 10, 15] {
        let m = combination_lock::build(n);
        let counts = exact_counts(&m, 10.0);
        let plan = Planner::new().plan(&m, &counts, &exact_config(1000.0));
        let exact = solve(&m, &SolveOptions::default()).unwrap();
        assert!((plan.stats.optimistic_gain - exact.gain).abs() < 1e-8, "n = {n}");
        assert_eq!(plan.policy.greedy_actions(&m), exact.policy);
        assert_eq!(plan.policy.mixed_states(), 0);
        assert!((plan.stats.span - exact.span).abs() < 1e-6, "{} vs {}", plan.stats.span, exact.span);
    }
}

#[test]
fn optimism_without_data_and_ties_to_the_least_tried_pair() {
    let m = combination_lock::build(4);
    let mut counts = Counts::new(&m);
    counts.record(m.pair_of(0, 0).unwrap(), 1, -1.0);
    let config = RegalConfig { epsilon: Some(1e-10), ..RegalConfig::default() };
    let plan = Planner::new().plan(&m, &counts, &config);
    // Every pair is fully uncertain (radius >= 2): all transitions may reach the rewarding state,
    // so the optimistic gain is the largest reward.
    assert!((plan.stats.optimistic_gain - 1.0).abs() < 1e-6, "{}", plan.stats.optimistic_gain);
    // In state 0 both actions tie; `b` was never tried.
    assert_eq!(plan.policy.greedy_actions(&m)[0], 1);
    assert_eq!(plan.policy.greedy_actions(&m)[1], 0, "ties otherwise go to the lowest id");
}

#[test]
fn warm_start_needs_no_more_sweeps() {
    let m = crate::task::domains::load("grid-world").unwrap();
    let counts = exact_counts(&m, 300.0);
    let config = RegalConfig { confidence_scale: 0.1, epsilon: Some(1e-8), ..RegalConfig::default() };
    let mut planner = Planner::new();
    let cold = planner.plan(&m, &counts, &config).stats;
    let warm = planner.plan(&m, &counts, &config).stats;
    assert!(cold.converged && warm.converged);
    assert!(warm.sweeps < cold.sweeps, "warm {} vs cold {}", warm.sweeps, cold.sweeps);
    assert!((warm.optimistic_gain - cold.optimistic_gain).abs() < 1e-7);
    // A checkpointed planner resumes with the same warm start.
    let json = serde_json::to_string(&planner).unwrap();
    let mut back: Planner = serde_json::from_str(&json).unwrap();
    assert_eq!(back.plan(&m, &counts, &config), planner.plan(&m, &counts, &config));
}

#[test]
fn estimated_rewards_are_optimistic_and_shrink_to_the_mean() {
    let m = combination_lock::build(2);
    let mut counts = Counts::new(&m);
    let config = RegalConfig { rewards: RewardModel::Estimated, confidence_scale: 0.01, ..exact_config(1000.0) };
    let mut planner = Planner::new();
    planner.plan(&m, &counts, &config);
    assert_eq!(planner.optimistic_reward(0), 1.0, "untried pairs get the largest reward");
    for _ in 0..10_000 {
        counts.record(0, 1, -1.0);
    }
    planner.plan(&m, &counts, &config);
    let r = planner.optimistic_reward(0);
    assert!(r > 0.0 && r < 0.01, "rescaled mean 0 plus a small bonus: {r}");
}

#[test]
fn radii_follow_the_paper() {
    // sqrt(12 * 11 * ln(2 * 2 * 100 / 0.8) / 4)
    let want = (12.0 * 11.0 * (400.0f64 / 0.8).ln() / 4.0).sqrt();
    assert!((l1_radius(11, 2, 100, 0.8, 4, 1.0) - want).abs() < 1e-12);
    assert!((l1_radius(11, 2, 100, 0.8, 0, 0.1) - 0.1 * 4.0 * l1_radius(11, 2, 100, 0.8, 4, 0.5)).abs() < 1e-12);
}

#[test]
fn episode_rule_doubles() {
    let m = combination_lock::build(2);
    let mut c = Counts::new(&m);
    let mut rule = EpisodeRule::new(&c);
    c.record(0, 1, -1.0);
    assert!(rule.should_end(&c, 0), "a first visit ends the episode");
    rule.begin(&c);
    c.record(0, 1, -1.0);
    assert!(rule.should_end(&c, 0), "1 -> 2 doubles");
    rule.begin(&c);
    c.record(0, 1, -1.0);
    assert!(!rule.should_end(&c, 0), "2 -> 3 does not");
    c.record(0, 0, -1.0);
    assert!(rule.should_end(&c, 0), "2 -> 4 does");
    assert_eq!(rule.episodes(), 3);
    assert_eq!(c.successors(0), &[(0, 1), (1, 3)]);
    assert_eq!(c.nnz(), 2);
}

#[test]
fn bad_settings_name_the_field() {
    let e = RegalConfig { delta: 1.5, ..RegalConfig::default() }.validate().unwrap_err();
    assert!(e.to_string().starts_with("delta:"), "{e}");
    let e = RegalConfig { span_bound: 0.0, ..RegalConfig::default() }.validate().unwrap_err();
    assert!(e.to_string().starts_with("span-bound:"), "{e}");
    assert!("guess".parse::<RewardModel>().unwrap_err().to_string().contains("rewards"));
}

/// Two states, three actions, every pair untried (radius >= 2): the optimistic values differ only
/// by reward. State 0: actions 0 and 1 pay 0, action 2 pays 0.5 (strictly best). State 1: actions
/// 0 and 1 pay 0 (tied best), action 2 pays -1 (strictly worse).
fn tie_task() -> Mdp {
    let mut b = MdpBuilder::new("ties", 2, 3);
    for s in 0..2 {
        for a in 0..3 {
            let r = match (s, a) {
                (0, 2) => 0.5,
                (1, 2) => -1.0,
                _ => 0.0,
            };
            b.transition(s, a, 1 - s, 1.0, None).unwrap();
            b.reward(s, a, r).unwrap();
        }
    }
    b.build().unwrap()
}

#[test]
fn advice_breaks_ties_but_never_beats_a_strictly_better_action() {
    let m = tie_task();
    let pair = |s, a| m.pair_of(s, a).unwrap();
    let config = RegalConfig { epsilon: Some(1e-10), ..RegalConfig::default() };
    let plan = Planner::new().plan(&m, &Counts::new(&m), &config);
    let pi = &plan.policy;
    // State 0: action 2 is strictly better; no tie set, advice cannot override it.
    assert!(pi.ties.of(0).is_empty());
    for a in 0..3 {
        assert_eq!(pi.choice(0, Some(pair(0, a))).optimistic, pair(0, 2), "advice {a}");
    }
    // State 1: actions 0 and 1 tie; without advice least-tried then lowest id; the advised action
    // when it is one of them; never the strictly worse action 2.
    assert_eq!(pi.ties.of(1), &[pair(1, 0) as u32, pair(1, 1) as u32]);
    assert_eq!(pi.choice(1, None), Choice::pure(pair(1, 0)));
    assert_eq!(pi.choice(1, Some(pair(1, 1))), Choice::pure(pair(1, 1)));
    assert_eq!(pi.choice(1, Some(pair(1, 2))), Choice::pure(pair(1, 0)));
    let mut rng = crate::task::seeding::rng(0, 0);
    assert_eq!(pi.sample_advised(1, Some(pair(1, 1)), &mut rng), pair(1, 1));
    // With data on action 0 of state 1 the least-tried rule prefers action 1; advice for action 0
    // still wins the tie (the values are equal while every radius is >= 2).
    let mut counts = Counts::new(&m);
    counts.record(pair(1, 0), 0, 0.0);
    let pi = Planner::new().plan(&m, &counts, &config).policy;
    assert_eq!(pi.choice(1, None).optimistic, pair(1, 1));
    assert_eq!(pi.choice(1, Some(pair(1, 0))).optimistic, pair(1, 0));
}

#[test]
fn advice_replaces_only_the_optimistic_side_of_a_mixture() {
    let mut pi = StochasticPolicy::with_ties(vec![Choice { optimistic: 0, pessimistic: 2, weight: 0.25 }], {
        let mut t = Ties::with_states(1);
        t.push_state(&[0, 1]);
        t
    });
    assert_eq!(pi.choice(0, Some(1)), Choice { optimistic: 1, pessimistic: 2, weight: 0.25 });
    assert!(pi.ties.fits(1, 3) && !pi.ties.fits(2, 3) && !pi.ties.fits(1, 1));
    pi.ties = Ties::default();
    assert_eq!(pi.choice(0, Some(1)).optimistic, 0);
}

#[test]
fn tie_rule_names_agree_between_the_command_line_and_serde() {
    for (rule, name) in [(TieBreak::Advice, "advice"), (TieBreak::LeastTried, "least-tried")] {
        assert_eq!(rule.to_string(), name);
        assert_eq!(serde_json::to_string(&rule).unwrap(), format!("\"{name}\""));
        assert_eq!(<TieBreak as clap::ValueEnum>::from_str(name, false).unwrap(), rule);
    }
}

#[test]
fn rmax_learner_names_parse_and_refuse_clearly() {
    assert_eq!("regal".parse::<Optimism>().unwrap(), Optimism::Regal);
    assert_eq!("rmax:16".parse::<Optimism>().unwrap(), Optimism::Rmax { m: 16 });
    assert_eq!(Optimism::Rmax { m: 16 }.to_string(), "rmax:16");
    for (bad, needle) in
        [("rmax", "needs its known-ness threshold"), ("rmax:0", ">= 1"), ("rmax:x", ">= 1"), ("ucrl", "expected")]
    {
        let e = bad.parse::<Optimism>().unwrap_err().to_string();
        assert!(e.starts_with("learner: ") && e.contains(needle), "{bad}: {e}");
    }
}

/// R-max with threshold m: a pair tried fewer than m times pays the largest reward and may go
/// anywhere (radius 2); a known pair is its empirical model exactly (radius 0, its own reward).
#[test]
fn rmax_known_pairs_are_exact_and_unknown_ones_fully_optimistic() {
    let m = chain(false);
    let config = RegalConfig { optimism: Optimism::Rmax { m: 2 }, epsilon: Some(1e-10), ..RegalConfig::default() };
    let (stay, step) = (m.pair_of(2, 0).unwrap(), m.pair_of(0, 0).unwrap());
    let mut counts = Counts::new(&m);
    counts.record(step, 1, 0.0);
    counts.record(step, 1, 0.0); // twice: known
    counts.record(stay, 2, 1.0); // once: still unknown
    let mut planner = Planner::new();
    planner.plan(&m, &counts, &config);
    assert_eq!(planner.confidence_set(&counts, step), (vec![(1, 1.0)], 0.0));
    assert_eq!(planner.optimistic_reward(step), 0.0, "a known pair pays its own reward");
    assert_eq!(planner.confidence_set(&counts, stay).1, 2.0);
    let untried = m.pair_of(1, 0).unwrap();
    for p in [stay, untried] {
        assert_eq!(planner.optimistic_reward(p), 1.0, "an unknown pair pays the largest reward");
    }

    // Every pair known and exact: R-max plans the true MDP, so it is the exact solver's policy.
    for n in [3, 10] {
        let lock = combination_lock::build(n);
        let counts = exact_counts(&lock, 10.0);
        let config = RegalConfig { optimism: Optimism::Rmax { m: 1 }, ..exact_config(1000.0) };
        let plan = Planner::new().plan(&lock, &counts, &config);
        let exact = solve(&lock, &SolveOptions::default()).unwrap();
        assert!((plan.stats.optimistic_gain - exact.gain).abs() < 1e-8, "n = {n}");
        assert_eq!(plan.policy.greedy_actions(&lock), exact.policy);
    }

    // One pair unknown on an otherwise exact lock: the optimistic gain is the largest reward, and
    // the plan heads for the unknown pair (reset `b` in state 3 of 10, never tried).
    let lock = combination_lock::build(10);
    let mut counts = exact_counts(&lock, 10.0);
    let unknown = lock.pair_of(3, 1).unwrap();
    let mut pruned = Counts::new(&lock);
    for p in 0..lock.n_pairs() {
        if p != unknown {
            for &(s2, c) in counts.successors(p) {
                for _ in 0..c {
                    pruned.record(p, s2 as usize, lock.pair_reward(p));
                }
            }
        }
    }
    counts = pruned;
    let config = RegalConfig { optimism: Optimism::Rmax { m: 1 }, ..exact_config(1000.0) };
    let plan = Planner::new().plan(&lock, &counts, &config);
    assert!((plan.stats.optimistic_gain - 1.0).abs() < 1e-6, "{}", plan.stats.optimistic_gain);
    assert_eq!(plan.policy.greedy_actions(&lock)[3], 1, "the unknown pair");
}

/// TSDE's episode rule by hand: without doubling an episode is one step longer than the one
/// before (T_0 = 0); a pair whose count exceeds twice its count at the start ends it sooner.
#[test]
fn tsde_episodes_grow_by_one_step_or_end_on_doubling() {
    let m = chain(false);
    let (a, b) = (m.pair_of(0, 0).unwrap(), m.pair_of(2, 0).unwrap());
    let mut c = Counts::new(&m);
    // Ten visits of `b` first, so that visiting it again never doubles within these episodes.
    for _ in 0..10 {
        c.record(b, 2, 1.0);
    }
    let mut rule = EpisodeRule::tsde(&c);
    assert_eq!("tsde".parse::<Optimism>().unwrap(), Optimism::Tsde);
    assert_eq!(Optimism::Tsde.to_string(), "tsde");
    // Episode 1 (T_0 = 0): ends after its first step.
    c.record(b, 2, 1.0);
    assert!(rule.should_end(&c, b));
    rule.begin(&c);
    // Episode 2: T_1 = 1, so it ends after 2 steps.
    c.record(b, 2, 1.0);
    assert!(!rule.should_end(&c, b));
    c.record(b, 2, 1.0);
    assert!(rule.should_end(&c, b));
    rule.begin(&c);
    // Episode 3 (T_2 = 2): a pair never seen at the start (a: 0 -> 1 > 0) ends it at once.
    c.record(a, 1, 0.0);
    assert!(rule.should_end(&c, a));
    rule.begin(&c);
    // Episode 4 (T_3 = 1, N(a) = 1 at the start): a second visit of `a` (2, not > 2 x 1) does
    // not end it; the next step does, by length (2 > T_3 = 1).
    c.record(a, 1, 0.0);
    assert!(!rule.should_end(&c, a));
    c.record(b, 2, 1.0);
    assert!(rule.should_end(&c, b));
    assert_eq!(rule.episodes(), 4);
    assert!(rule.check(&c).is_ok());
}

/// A TSDE draw: a distribution for every pair, on the seen successors (plus the unseen states'
/// prior share), concentrating on P_hat as the counts grow; reproducible by seed.
#[test]
fn tsde_draws_are_posterior_samples() {
    let lock = combination_lock::build(10); // 11 states: every unseen state gets its own draw
    let config = RegalConfig { optimism: Optimism::Tsde, epsilon: Some(1e-10), ..RegalConfig::default() };
    let draw = |counts: &Counts, seed: u64| {
        let mut planner = Planner::new();
        let mut rng = crate::task::seeding::rng(seed, crate::task::seeding::streams::POSTERIOR);
        planner.prepare_with(&lock, counts, &config, Some(&mut rng));
        (0..lock.n_pairs()).map(|p| planner.confidence_set(counts, p)).collect::<Vec<_>>()
    };
    let none = Counts::new(&lock);
    let d = draw(&none, 1);
    for (support, radius) in &d {
        assert_eq!(*radius, 0.0, "a sampled model is solved exactly");
        let mass: f64 = support.iter().map(|e| e.1).sum();
        assert!((mass - 1.0).abs() < 1e-12 && support.iter().all(|e| e.1 >= 0.0));
        assert_eq!(support.len(), 11, "no data: every state may follow");
    }
    assert_eq!(draw(&none, 1), d, "the same seed gives the same draw");
    assert_ne!(draw(&none, 2), d);
    // 10,000 visits of every transition's share: the draw is within 0.02 of P_hat.
    let many = exact_counts(&lock, 10_000.0);
    for (p, (support, _)) in draw(&many, 3).iter().enumerate() {
        for t in lock.transitions(p) {
            let q: f64 = support.iter().filter(|e| e.0 == t.next).map(|e| e.1).sum();
            assert!((q - t.prob).abs() < 0.02, "pair {p}: {q} vs {}", t.prob);
        }
    }
    // A large task (stick-breaking for the unseen states): still a distribution.
    let big = crate::task::domains::load("grid-world").unwrap();
    assert!(big.n_states() > learners::EXACT_UNSEEN);
    let mut planner = Planner::new();
    let mut rng = crate::task::seeding::rng(4, crate::task::seeding::streams::POSTERIOR);
    let none = Counts::new(&big);
    planner.prepare_with(&big, &none, &config, Some(&mut rng));
    for p in 0..big.n_pairs() {
        let (support, _) = planner.confidence_set(&none, p);
        let mass: f64 = support.iter().map(|e| e.1).sum();
        assert!((mass - 1.0).abs() < 1e-9 && support.len() <= 1 + learners::EXACT_UNSEEN, "pair {p}");
    }
}

/// With every pair known almost exactly, TSDE's sampled model is the true one up to noise and
/// it plans the optimal policy of the lock.
#[test]
fn tsde_on_a_well_known_lock_plans_the_optimal_policy() {
    let lock = combination_lock::build(10);
    let counts = exact_counts(&lock, 10_000.0);
    let config = RegalConfig { optimism: Optimism::Tsde, ..exact_config(1000.0) };
    let mut learner = RegalLearner::seeded(&lock, config, 9).unwrap();
    for (p, next, r) in (0..lock.n_pairs())
        .flat_map(|p| counts.successors(p).iter().map(move |&(s, c)| (p, s as usize, c)))
        .flat_map(|(p, s, c)| std::iter::repeat_n((p, s, lock.pair_reward(p)), c as usize))
    {
        learner.observe(p, next, r);
    }
    learner.replan(&lock);
    let exact = solve(&lock, &SolveOptions::default()).unwrap();
    assert_eq!(learner.policy().unwrap().greedy_actions(&lock), exact.policy);
    // The sampled return probability of state 10 is 0.1 with s.d. 0.003, so the sampled gain
    // (1/p - 10) / (1/p + 10) has s.d. about 0.015: within 0.05 (over 3 s.d.).
    let gain = learner.last_plan().unwrap().optimistic_gain;
    assert!((gain - exact.gain).abs() < 0.05, "sampled gain {gain} vs {}", exact.gain);
    assert!(learner.check(&lock).is_ok());
}

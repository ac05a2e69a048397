//! Property tests of the solver on random MDPs, against an independent dense computation:
//! the Cesaro limit P* of a policy's chain, obtained by repeated squaring of the lazy chain
//! (P + I) / 2 (aperiodic, same limit), gives every state's gain g = P* r for any policy,
//! multichain included.

use policy_advice::task::mdp::{json, Mdp, MdpBuilder};
use policy_advice::task::solver::{deterministic_weights, evaluate, solve, SolveOptions};
use proptest::prelude::*;

/// A random MDP; with `communicating`, every action also moves to s+1 (mod S) with positive
/// probability, so every policy's chain is irreducible.
fn random_mdp(seed: u64, s_count: usize, a_count: usize, communicating: bool) -> Mdp {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut b = MdpBuilder::new(format!("random-{seed}"), s_count, a_count);
    for s in 0..s_count {
        let k = rng.random_range(1..=a_count);
        for a in 0..k {
            let m = rng.random_range(1..=3usize);
            let mut targets: Vec<(usize, f64)> =
                (0..m).map(|_| (rng.random_range(0..s_count), rng.random_range(0.05..1.0))).collect();
            if communicating {
                targets.push(((s + 1) % s_count, 0.2));
            }
            let total: f64 = targets.iter().map(|t| t.1).sum();
            let mut used = 0.0;
            for (i, &(t, w)) in targets.iter().enumerate() {
                let p = if i + 1 == targets.len() { 1.0 - used } else { w / total };
                used += p;
                b.transition(s, a, t, p, None).unwrap();
            }
            b.reward(s, a, rng.random_range(-1.0..1.0)).unwrap();
        }
    }
    b.build().unwrap()
}

/// Gain per state of a stochastic policy by dense repeated squaring.
#[allow(clippy::needless_range_loop)]
fn dense_gain(m: &Mdp, weights: &[f64]) -> Vec<f64> {
    let n = m.n_states();
    let mut p = vec![vec![0.0; n]; n];
    let mut r = vec![0.0; n];
    for s in 0..n {
        p[s][s] += 0.5;
        for q in m.pairs(s) {
            r[s] += weights[q] * m.pair_reward(q);
            for t in m.transitions(q) {
                p[s][t.next] += 0.5 * weights[q] * t.prob;
            }
        }
    }
    // 2^40 steps; rows are renormalised so rounding cannot make the power grow or decay.
    for _ in 0..40 {
        let mut sq = vec![vec![0.0; n]; n];
        for i in 0..n {
            for k in 0..n {
                if p[i][k] != 0.0 {
                    for j in 0..n {
                        sq[i][j] += p[i][k] * p[k][j];
                    }
                }
            }
        }
        for row in sq.iter_mut() {
            let total: f64 = row.iter().sum();
            row.iter_mut().for_each(|x| *x /= total);
        }
        p = sq;
    }
    (0..n).map(|i| (0..n).map(|j| p[i][j] * r[j]).sum()).collect()
}

/// A random deterministic MDP (one successor per pair), communicating through action 0's cycle
/// s -> s+1 (mod S): the case where the solver evaluates greedy policies exactly.
fn deterministic_mdp(seed: u64, s_count: usize, a_count: usize) -> Mdp {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut b = MdpBuilder::new(format!("deterministic-{seed}"), s_count, a_count);
    for s in 0..s_count {
        for a in 0..rng.random_range(1..=a_count) {
            let t = if a == 0 { (s + 1) % s_count } else { rng.random_range(0..s_count) };
            b.transition(s, a, t, 1.0, None).unwrap();
            // Few distinct rewards, so that ties and equal-gain cycles are common.
            b.reward(s, a, f64::from(rng.random_range(-2i32..=2))).unwrap();
        }
    }
    b.build().unwrap()
}

/// A random MDP where some pairs have one successor and others two or three (a few branching
/// states per greedy policy, or many), communicating through action 0's deterministic cycle
/// s -> s+1 (mod S): the case where the solver's exact evaluation reduces the chain to its
/// branching states. Its greedy policies can be multichain (a singular reduced system).
fn mixed_mdp(seed: u64, s_count: usize, a_count: usize) -> Mdp {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut b = MdpBuilder::new(format!("mixed-{seed}"), s_count, a_count);
    for s in 0..s_count {
        for a in 0..rng.random_range(1..=a_count) {
            if a == 0 || rng.random_bool(0.5) {
                let t = if a == 0 { (s + 1) % s_count } else { rng.random_range(0..s_count) };
                b.transition(s, a, t, 1.0, None).unwrap();
            } else {
                let mut targets: Vec<usize> =
                    (0..rng.random_range(2..=3)).map(|_| rng.random_range(0..s_count)).collect();
                targets.sort_unstable();
                targets.dedup();
                let weights: Vec<f64> = targets.iter().map(|_| rng.random_range(0.1..1.0)).collect();
                let total: f64 = weights.iter().sum();
                let mut used = 0.0;
                for (i, (&t, &w)) in targets.iter().zip(&weights).enumerate() {
                    let p = if i + 1 == targets.len() { 1.0 - used } else { w / total };
                    used += p;
                    b.transition(s, a, t, p, None).unwrap();
                }
            }
            b.reward(s, a, f64::from(rng.random_range(-2i32..=2))).unwrap();
        }
    }
    b.build().unwrap()
}

fn opts() -> SolveOptions {
    SolveOptions { epsilon: 1e-11, ..SolveOptions::default() }
}

/// The accelerated solve (exact evaluations, partial evaluations a few or up to convergence) has
/// plain RVI's gain, its policy has that gain from every state, and both biases solve the
/// optimality equation max_a Q(s, a) = h(s) (several solutions exist when optimal cycles are
/// separate, so the two need not be equal).
fn accelerations_change_nothing(m: &Mdp) -> Result<(), TestCaseError> {
    let fast = solve(m, &opts()).unwrap();
    let plain_rvi = SolveOptions { exact_evaluations: 0, evaluation_steps: 0, stable_evaluation_steps: 0, ..opts() };
    let plain = solve(m, &plain_rvi).unwrap();
    prop_assert!((fast.gain - plain.gain).abs() < 1e-9, "{} vs {}", fast.gain, plain.gain);
    let exact = evaluate(m, &deterministic_weights(m, &fast.policy).unwrap()).unwrap();
    prop_assert!(
        exact.per_state.iter().all(|&g| (g - fast.gain).abs() < 1e-9),
        "{:?} vs {}",
        exact.per_state,
        fast.gain
    );
    for sol in [&fast, &plain] {
        for st in 0..m.n_states() {
            let best = m.pairs(st).map(|p| sol.q[p]).fold(f64::NEG_INFINITY, f64::max);
            prop_assert!(
                (best - sol.bias[st]).abs() < 1e-7 * (1.0 + sol.span),
                "state {st}: {best} vs {}",
                sol.bias[st]
            );
        }
    }
    Ok(())
}

proptest! {
    // A fixed seed: the same 256 cases on every run (the suite must be deterministic).
    #![proptest_config(ProptestConfig {
        cases: 256,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_0001),
        ..ProptestConfig::default()
    })]

    #[test]
    fn exact_evaluation_changes_nothing_but_the_bias_normalisation(seed in any::<u64>(), s in 1usize..40, a in 1usize..4) {
        accelerations_change_nothing(&deterministic_mdp(seed, s, a))?;
    }

    #[test]
    fn exact_evaluation_of_branching_chains_changes_nothing(seed in any::<u64>(), s in 1usize..40, a in 1usize..4) {
        accelerations_change_nothing(&mixed_mdp(seed, s, a))?;
    }

    #[test]
    fn solver_gain_matches_its_greedy_policy(seed in any::<u64>(), s in 2usize..25, a in 1usize..4) {
        let m = random_mdp(seed, s, a, true);
        for st in 0..m.n_states() {
            for p in m.pairs(st) {
                let total: f64 = m.probs(p).iter().sum();
                prop_assert!((total - 1.0).abs() < 1e-9);
            }
        }
        let sol = solve(&m, &opts()).unwrap();
        let w = deterministic_weights(&m, &sol.policy).unwrap();
        let exact = evaluate(&m, &w).unwrap();
        prop_assert!((exact.start - sol.gain).abs() < 1e-9, "{} vs {}", exact.start, sol.gain);
        let dense = dense_gain(&m, &w);
        prop_assert!((dense[0] - sol.gain).abs() < 1e-6, "dense {} vs {}", dense[0], sol.gain);
        // No other deterministic policy does better.
        for k in 0..5usize {
            let pol: Vec<usize> = (0..m.n_states())
                .map(|st| m.actions(st).nth((st * 7 + k * 3) % m.n_actions_in(st)).unwrap())
                .collect();
            let g = evaluate(&m, &deterministic_weights(&m, &pol).unwrap()).unwrap();
            prop_assert!(g.per_state.iter().all(|&x| x <= sol.gain + 1e-9));
        }
    }

    #[test]
    fn policy_gain_matches_dense_limit_even_multichain(seed in any::<u64>(), s in 1usize..25, a in 1usize..4) {
        let m = random_mdp(seed, s, a, false);
        // A stochastic policy: uniform over available actions.
        let mut w = vec![0.0; m.n_pairs()];
        for st in 0..m.n_states() {
            let k = m.n_actions_in(st) as f64;
            for p in m.pairs(st) { w[p] = 1.0 / k; }
        }
        let fast = evaluate(&m, &w).unwrap();
        let dense = dense_gain(&m, &w);
        for (x, y) in fast.per_state.iter().zip(&dense) {
            prop_assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        // A deterministic policy (first action everywhere): often several closed classes.
        let first: Vec<usize> = (0..m.n_states()).map(|st| m.actions(st).next().unwrap()).collect();
        let wd = deterministic_weights(&m, &first).unwrap();
        let fast = evaluate(&m, &wd).unwrap();
        for (x, y) in fast.per_state.iter().zip(&dense_gain(&m, &wd)) {
            prop_assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }

    #[test]
    fn json_round_trip(seed in any::<u64>(), s in 1usize..15, a in 1usize..4) {
        let m = random_mdp(seed, s, a, false);
        let back = json::from_json_str(&json::to_json_string(&m), "x").unwrap();
        prop_assert_eq!(back.fingerprint(), m.fingerprint());
    }
}

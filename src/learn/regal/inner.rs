//! The inner maximisation of extended value iteration: the best distribution in an L1 ball.
//!
//! Given the empirical distribution `P_hat(.|s,a)` (sparse: its support only), an L1 radius
//! `beta` and values `u`, UCRL2's procedure (Jaksch, Ortner & Auer 2010, Figure 2) finds
//! `max { p . u : ||p - P_hat||_1 <= beta }`: put up to `beta/2` extra mass on the best state
//! overall, and take the same mass from the worst states first. Only the support's entries lose
//! mass, so with the best and worst states found once per sweep the cost per pair is O(support)
//! plus ordering the support, never O(|S|). The pessimistic counterpart (used where the span truncation binds)
//! moves mass to the worst state and takes it from the best states first.
//!
//! Conventions: a pair never tried (empty support) may have any distribution, so all mass goes to
//! the target state; so it does when `beta >= 2` (the ball then holds the whole simplex).
//!
//! [`extreme_value`] (the hot path, one fused pass over the support plus a selection of the
//! next-worst entries while mass remains to move) and [`extreme_distribution`] (a separate,
//! sorting implementation that returns the distribution) are checked against each other.
//!
//! States are ordered by increasing `u`, ties by state id ([`order_key`]); the hot path compares
//! the keys of the support's states directly, so nothing ranks all the states: a sweep needs only
//! the best and the worst state ([`extreme_states`], O(|S|)). The hot-path functions take a
//! scratch buffer and allocate nothing.

/// Supports up to this size use repeated selection in the hot path; larger ones are sorted.
const SELECTION_LIMIT: usize = 32;

/// Which way the mass moves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Maximise `p . u` (mass to the best state, taken from the worst).
    Optimistic,
    /// Minimise `p . u` (mass to the worst state, taken from the best).
    Pessimistic,
}

/// Position key of state `s`: keys order the states by increasing `u` (IEEE total order), ties by
/// state id; distinct states have distinct keys.
#[inline(always)]
pub fn order_key(u: &[f64], s: u32) -> u128 {
    let bits = u[s as usize].to_bits();
    // The total order of f64 as an unsigned integer: flip all bits of negatives, the sign of the rest.
    let ordered = if bits >> 63 == 1 { !bits } else { bits | (1 << 63) };
    ((ordered as u128) << 32) | s as u128
}

/// Removal key of a state: the state with the smallest key loses mass first.
#[inline(always)]
fn key(u: &[f64], s: u32, dir: Direction) -> u128 {
    match dir {
        Direction::Optimistic => order_key(u, s),
        Direction::Pessimistic => !order_key(u, s),
    }
}

/// Shift mass onto `target`, calling `take(entry, amount)` for each support entry that loses mass.
/// Returns the mass added to `target`. `next`/`prob` is the support, `scratch` a reusable buffer.
#[inline]
#[allow(clippy::too_many_arguments)]
fn shift<F: FnMut(usize, f64)>(
    next: &[u32],
    prob: &[f64],
    radius: f64,
    target: usize,
    u: &[f64],
    dir: Direction,
    scratch: &mut Vec<u32>,
    mut take: F,
) -> f64 {
    let p_target: f64 = next.iter().zip(prob).filter(|(&s, _)| s as usize == target).map(|(_, &q)| q).sum();
    let room = (1.0 - p_target).max(0.0);
    if radius >= 2.0 {
        for (i, &s) in next.iter().enumerate() {
            if s as usize != target && prob[i] > 0.0 {
                take(i, prob[i]);
            }
        }
        return room;
    }
    let add = (0.5 * radius).min(room);
    if add <= 0.0 {
        return 0.0;
    }
    // Fast path: the single worst entry usually covers the whole excess.
    let mut first = usize::MAX;
    for (i, &s) in next.iter().enumerate() {
        if s as usize != target && (first == usize::MAX || key(u, s, dir) < key(u, next[first], dir)) {
            first = i;
        }
    }
    if first == usize::MAX {
        return 0.0;
    }
    if prob[first] >= add {
        take(first, add);
        return add;
    }
    scratch.clear();
    scratch.extend((0..next.len() as u32).filter(|&i| next[i as usize] as usize != target));
    scratch.sort_unstable_by_key(|&i| key(u, next[i as usize], dir));
    let mut excess = add;
    for &i in scratch.iter() {
        let i = i as usize;
        let t = prob[i].min(excess);
        if t > 0.0 {
            take(i, t);
            excess -= t;
        }
        if excess <= 0.0 {
            break;
        }
    }
    add - excess.max(0.0)
}

/// `max` (or `min`, by `dir`) of `p . u` over the L1 ball of `radius` around the sparse
/// distribution (`next`, `prob`). `target` is the best state overall (the worst for
/// [`Direction::Pessimistic`], see [`extreme_states`]). Allocation-free.
#[inline(always)]
pub fn extreme_value(
    next: &[u32],
    prob: &[f64],
    radius: f64,
    u: &[f64],
    target: usize,
    dir: Direction,
    scratch: &mut Vec<u32>,
) -> f64 {
    // Inlined at every call: the whole simplex (or an untried pair) needs no look at the support.
    if next.is_empty() || radius >= 2.0 {
        return u[target];
    }
    ball_value(next, prob, radius, u, target, dir, scratch)
}

/// [`extreme_value`] when the ball is smaller than the simplex and the support is not empty.
#[inline(never)]
fn ball_value(
    next: &[u32],
    prob: &[f64],
    radius: f64,
    u: &[f64],
    target: usize,
    dir: Direction,
    scratch: &mut Vec<u32>,
) -> f64 {
    if next.len() > SELECTION_LIMIT {
        let mut value: f64 = next.iter().zip(prob).map(|(&s, &q)| q * u[s as usize]).sum();
        let add = shift(next, prob, radius, target, u, dir, scratch, |i, t| value -= t * u[next[i] as usize]);
        return value + add * u[target];
    }
    // One fused pass: the expectation under P_hat, the target's mass and the first entry to lose mass.
    let (mut dot, mut p_target) = (0.0, 0.0);
    let (mut first, mut first_key) = (usize::MAX, u128::MAX);
    for (i, (&s, &q)) in next.iter().zip(prob).enumerate() {
        dot += q * u[s as usize];
        if s as usize == target {
            p_target += q;
            continue;
        }
        let k = key(u, s, dir);
        if k < first_key {
            first_key = k;
            first = i;
        }
    }
    let add = (0.5 * radius).min((1.0 - p_target).max(0.0));
    if add <= 0.0 || first == usize::MAX {
        return dot;
    }
    let mut value = dot + add * u[target];
    if prob[first] >= add {
        return value - add * u[next[first] as usize];
    }
    // The first entry is emptied; continue with the next ones in key order (keys are distinct:
    // they include the state id, and the support's states are distinct).
    value -= prob[first] * u[next[first] as usize];
    let mut excess = add - prob[first];
    let mut last = first_key;
    while excess > 0.0 {
        let (mut best, mut best_key) = (usize::MAX, u128::MAX);
        for (i, &s) in next.iter().enumerate() {
            let k = key(u, s, dir);
            if s as usize != target && k > last && k < best_key {
                best_key = k;
                best = i;
            }
        }
        if best == usize::MAX {
            break;
        }
        let t = prob[best].min(excess);
        value -= t * u[next[best] as usize];
        excess -= t;
        last = best_key;
    }
    value
}

/// The states with the smallest (worst) and largest (best) [`order_key`]: the lowest `u` (ties:
/// lowest id) and the highest `u` (ties: highest id). O(|S|); `u` must not be empty.
pub fn extreme_states(u: &[f64]) -> (usize, usize) {
    assert!(!u.is_empty(), "a task has at least one state");
    let (mut worst, mut best) = (0usize, 0usize);
    let (mut worst_u, mut best_u) = (u[0], u[0]);
    for (s, &x) in u.iter().enumerate().skip(1) {
        // Strict for the worst (the lowest id wins ties), non-strict for the best (the highest).
        if x.total_cmp(&worst_u).is_lt() {
            worst = s;
            worst_u = x;
        }
        if x.total_cmp(&best_u).is_ge() {
            best = s;
            best_u = x;
        }
    }
    (worst, best)
}

/// The optimising distribution itself, as sparse `(state, probability)` pairs sorted by state
/// (for checks and reports; allocates). `support` is `P_hat`'s support.
pub fn extreme_distribution(support: &[(usize, f64)], radius: f64, u: &[f64], dir: Direction) -> Vec<(usize, f64)> {
    let (worst, best) = extreme_states(u);
    let target = match dir {
        Direction::Optimistic => best,
        Direction::Pessimistic => worst,
    };
    let next: Vec<u32> = support.iter().map(|&(s, _)| s as u32).collect();
    let mut prob: Vec<f64> = support.iter().map(|&(_, q)| q).collect();
    let mut out: Vec<(usize, f64)> = if next.is_empty() {
        vec![(target, 1.0)]
    } else {
        let mut taken = vec![0.0; next.len()];
        let mut scratch = Vec::new();
        let add = shift(&next, &prob, radius, target, u, dir, &mut scratch, |i, t| taken[i] += t);
        for (q, t) in prob.iter_mut().zip(&taken) {
            *q -= t;
        }
        let mut v: Vec<(usize, f64)> = next.iter().map(|&s| s as usize).zip(prob).collect();
        v.push((target, add));
        v
    };
    out.sort_by_key(|e| e.0);
    out.dedup_by(|b, a| {
        if a.0 == b.0 {
            a.1 += b.1;
            true
        } else {
            false
        }
    });
    // Rounding can leave crumbs of the order of 1e-17 on emptied states.
    out.retain(|e| e.1 > 1e-14);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: &[(usize, f64)], b: &[(usize, f64)]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.0 == y.0 && (x.1 - y.1).abs() < 1e-12)
    }

    const U: [f64; 5] = [3.0, 0.0, 5.0, 1.0, 2.0]; // best state 2, worst 1, then 3, 4, 0

    #[test]
    fn zero_radius_gives_p_hat() {
        let p = [(0, 0.5), (3, 0.25), (4, 0.25)];
        let d = extreme_distribution(&p, 0.0, &U, Direction::Optimistic);
        assert!(close(&d, &p), "{d:?}");
        let d = extreme_distribution(&p, 0.0, &U, Direction::Pessimistic);
        assert!(close(&d, &p), "{d:?}");
    }

    #[test]
    fn radius_two_or_more_puts_all_mass_on_the_best_state() {
        let p = [(0, 0.5), (3, 0.25), (4, 0.25)];
        for beta in [2.0, 2.5, 100.0] {
            assert!(close(&extreme_distribution(&p, beta, &U, Direction::Optimistic), &[(2, 1.0)]));
            assert!(close(&extreme_distribution(&p, beta, &U, Direction::Pessimistic), &[(1, 1.0)]));
        }
        // A pair never tried may have any distribution.
        assert!(close(&extreme_distribution(&[], 0.1, &U, Direction::Optimistic), &[(2, 1.0)]));
    }

    #[test]
    fn mass_is_removed_from_the_worst_states_first() {
        // Support {0: 0.5, 3: 0.25, 4: 0.25}; u ranks them 3 (u=1) < 4 (u=2) < 0 (u=3).
        let p = [(0, 0.5), (3, 0.25), (4, 0.25)];
        // beta = 0.4: add 0.2 to state 2, all taken from state 3.
        let d = extreme_distribution(&p, 0.4, &U, Direction::Optimistic);
        assert!(close(&d, &[(0, 0.5), (2, 0.2), (3, 0.05), (4, 0.25)]), "{d:?}");
        // beta = 0.8: add 0.4; state 3 gives its 0.25, state 4 gives 0.15.
        let d = extreme_distribution(&p, 0.8, &U, Direction::Optimistic);
        assert!(close(&d, &[(0, 0.5), (2, 0.4), (4, 0.1)]), "{d:?}");
        // beta = 1.4: add 0.7; states 3 and 4 emptied, state 0 gives 0.2.
        let d = extreme_distribution(&p, 1.4, &U, Direction::Optimistic);
        assert!(close(&d, &[(0, 0.3), (2, 0.7)]), "{d:?}");
        // Pessimistic, beta = 0.8: add 0.4 to state 1 (worst), taken from 0 (the best of the support).
        let d = extreme_distribution(&p, 0.8, &U, Direction::Pessimistic);
        assert!(close(&d, &[(0, 0.1), (1, 0.4), (3, 0.25), (4, 0.25)]), "{d:?}");
    }

    #[test]
    fn the_best_state_inside_the_support_is_topped_up() {
        // P_hat already has 0.9 on the best state: at most 0.1 can be added.
        let p = [(2, 0.9), (1, 0.1)];
        let d = extreme_distribution(&p, 1.0, &U, Direction::Optimistic);
        assert!(close(&d, &[(2, 1.0)]), "{d:?}");
        let d = extreme_distribution(&p, 0.1, &U, Direction::Optimistic);
        assert!(close(&d, &[(1, 0.05), (2, 0.95)]), "{d:?}");
    }

    fn value_of(d: &[(usize, f64)], u: &[f64]) -> f64 {
        d.iter().map(|&(s, q)| q * u[s]).sum()
    }

    fn check(u: &[f64], raw: &[(usize, f64)], radius: f64, mix: f64) -> Result<(), TestCaseError> {
        let n = u.len();
        let total: f64 = raw.iter().map(|e| e.1).sum();
        let mut support: Vec<(usize, f64)> = raw.iter().map(|&(s, q)| (s % n, q / total)).collect();
        support.sort_by_key(|e| e.0);
        support.dedup_by(|b, a| {
            if a.0 == b.0 {
                a.1 += b.1;
                true
            } else {
                false
            }
        });
        let next: Vec<u32> = support.iter().map(|e| e.0 as u32).collect();
        let prob: Vec<f64> = support.iter().map(|e| e.1).collect();
        let mut scratch = Vec::new();
        let (worst, best) = extreme_states(u);
        for (dir, target, sign) in [(Direction::Optimistic, best, 1.0), (Direction::Pessimistic, worst, -1.0)] {
            let d = extreme_distribution(&support, radius, u, dir);
            let v = extreme_value(&next, &prob, radius, u, target, dir, &mut scratch);
            prop_assert!((v - value_of(&d, u)).abs() < 1e-9, "{v} vs {}", value_of(&d, u));
            let mass: f64 = d.iter().map(|e| e.1).sum();
            prop_assert!((mass - 1.0).abs() < 1e-9);
            let mut dense_d = vec![0.0; n];
            let mut dense_p = vec![0.0; n];
            for &(s, q) in &d {
                dense_d[s] += q;
            }
            for &(s, q) in &support {
                dense_p[s] += q;
            }
            let l1: f64 = dense_d.iter().zip(&dense_p).map(|(a, b)| (a - b).abs()).sum();
            prop_assert!(l1 <= radius.min(2.0) + 1e-9);
            // A competitor inside the ball: move mass `mix * radius / 2` from the support's first
            // state to another state.
            let (s0, q0) = support[0];
            let m = (mix * radius / 2.0).min(q0);
            let mut other = dense_p.clone();
            other[s0] -= m;
            other[(s0 + 1) % n] += m;
            let vo: f64 = other.iter().zip(u).map(|(a, b)| a * b).sum();
            prop_assert!(sign * v >= sign * vo - 1e-9);
        }
        Ok(())
    }

    proptest! {
        // A fixed seed: the same cases on every run (the suite must be deterministic).
        #![proptest_config(ProptestConfig {
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_0002),
            ..ProptestConfig::default()
        })]

        /// The allocation-free value agrees with the (separately implemented) distribution, the
        /// distribution is in the ball and the simplex, and it beats (or, pessimistically,
        /// undercuts) other members of the ball. Small supports use the selection path.
        #[test]
        fn value_matches_distribution_and_is_extreme(
            u in prop::collection::vec(-10.0f64..10.0, 6),
            raw in prop::collection::vec((0usize..6, 0.01f64..1.0), 1..5),
            radius in 0.0f64..2.5,
            mix in 0.0f64..1.0,
        ) {
            check(&u, &raw, radius, mix)?;
        }

        /// Keys order states as sorting by `u` (IEEE total order) then id does, and the extreme
        /// states are that order's ends; ties and signed zeros included.
        #[test]
        fn keys_follow_values_then_ids(u in prop::collection::vec(prop::sample::select(vec![-2.5f64, -0.0, 0.0, 1.0, 3.5, -1e300, 7e-310]), 1..40)) {
            let mut by_value: Vec<u32> = (0..u.len() as u32).collect();
            by_value.sort_by(|&a, &b| u[a as usize].total_cmp(&u[b as usize]).then(a.cmp(&b)));
            let mut by_key: Vec<u32> = (0..u.len() as u32).collect();
            by_key.sort_by_key(|&s| order_key(&u, s));
            prop_assert_eq!(&by_key, &by_value);
            prop_assert_eq!(extreme_states(&u), (by_value[0] as usize, by_value[u.len() - 1] as usize));
        }

        /// The same with supports larger than the selection limit (the sorting path).
        #[test]
        fn large_supports_agree_too(
            u in prop::collection::vec(-10.0f64..10.0, 80),
            raw in prop::collection::vec((0usize..80, 0.01f64..1.0), 33..70),
            radius in 0.0f64..2.5,
            mix in 0.0f64..1.0,
        ) {
            check(&u, &raw, radius, mix)?;
        }
    }
}

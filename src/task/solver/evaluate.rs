//! Exact gain of a fixed policy, multichain included.

use super::SolverError;
use crate::task::mdp::{Mdp, PROB_TOLERANCE};

/// The gain of a fixed policy.
#[derive(Clone, Debug)]
pub struct PolicyGain {
    /// Gain from each state.
    pub per_state: Vec<f64>,
    /// Gain from the start state.
    pub start: f64,
    /// Number of closed (recurrent) classes of the policy's chain.
    pub recurrent_classes: usize,
}

/// The Markov chain of a policy: CSR rows of (next, prob) and the expected reward per state.
struct Chain {
    offsets: Vec<usize>,
    next: Vec<usize>,
    prob: Vec<f64>,
    reward: Vec<f64>,
}

impl Chain {
    fn row(&self, s: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let r = self.offsets[s]..self.offsets[s + 1];
        self.next[r.clone()].iter().copied().zip(self.prob[r].iter().copied())
    }

    fn build(m: &Mdp, weights: &[f64]) -> Chain {
        let n = m.n_states();
        let mut offsets = vec![0];
        let (mut next, mut prob, mut reward) = (Vec::new(), Vec::new(), Vec::with_capacity(n));
        let mut row: Vec<(usize, f64)> = Vec::new();
        for s in 0..n {
            row.clear();
            let mut r = 0.0;
            for p in m.pairs(s) {
                let w = weights[p];
                if w == 0.0 {
                    continue;
                }
                r += w * m.pair_reward(p);
                for t in m.transitions(p) {
                    row.push((t.next, w * t.prob));
                }
            }
            row.sort_by_key(|x| x.0);
            for &(s2, q) in row.iter() {
                if next.len() > *offsets.last().unwrap() && *next.last().unwrap() == s2 {
                    *prob.last_mut().unwrap() += q;
                } else {
                    next.push(s2);
                    prob.push(q);
                }
            }
            offsets.push(next.len());
            reward.push(r);
        }
        Chain { offsets, next, prob, reward }
    }

    /// Strongly connected components in reverse topological order (Tarjan, iterative).
    fn components(&self) -> Vec<Vec<usize>> {
        let n = self.reward.len();
        const NONE: usize = usize::MAX;
        let (mut index, mut low) = (vec![NONE; n], vec![0; n]);
        let mut on_stack = vec![false; n];
        let (mut stack, mut call, mut out) = (Vec::new(), Vec::<(usize, usize)>::new(), Vec::new());
        let mut counter = 0;
        for root in 0..n {
            if index[root] != NONE {
                continue;
            }
            index[root] = counter;
            low[root] = counter;
            counter += 1;
            stack.push(root);
            on_stack[root] = true;
            call.push((root, self.offsets[root]));
            while let Some(&mut (v, ref mut e)) = call.last_mut() {
                if *e < self.offsets[v + 1] {
                    let w = self.next[*e];
                    *e += 1;
                    if index[w] == NONE {
                        index[w] = counter;
                        low[w] = counter;
                        counter += 1;
                        stack.push(w);
                        on_stack[w] = true;
                        call.push((w, self.offsets[w]));
                    } else if on_stack[w] {
                        low[v] = low[v].min(index[w]);
                    }
                } else {
                    call.pop();
                    if let Some(&(u, _)) = call.last() {
                        low[u] = low[u].min(low[v]);
                    }
                    if low[v] == index[v] {
                        let mut comp = Vec::new();
                        loop {
                            let w = stack.pop().unwrap();
                            on_stack[w] = false;
                            comp.push(w);
                            if w == v {
                                break;
                            }
                        }
                        out.push(comp);
                    }
                }
            }
        }
        out
    }
}

/// Maximum sweeps per class or transient component before giving up.
const MAX_SWEEPS: usize = 50_000_000;
/// Tolerance of the per-class iterations, relative to the largest |reward|.
const TOLERANCE: f64 = 1e-13;

/// Gain of a closed class by relative value iteration with the aperiodicity transform.
fn class_gain(chain: &Chain, comp: &[usize], local: &mut [usize], scale: f64) -> Result<f64, SolverError> {
    for (i, &s) in comp.iter().enumerate() {
        local[s] = i;
    }
    if comp.len() == 1 {
        return Ok(chain.reward[comp[0]]);
    }
    let tau = 0.5;
    let mut u = vec![0.0; comp.len()];
    let mut next = vec![0.0; comp.len()];
    for sweeps in 1..=MAX_SWEEPS {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, &s) in comp.iter().enumerate() {
            let e: f64 = chain.row(s).map(|(s2, q)| q * u[local[s2]]).sum();
            let v = chain.reward[s] + tau * e + (1.0 - tau) * u[i];
            let d = v - u[i];
            lo = lo.min(d);
            hi = hi.max(d);
            next[i] = v;
        }
        let shift = next[0];
        for (a, b) in u.iter_mut().zip(&next) {
            *a = b - shift;
        }
        if hi - lo < TOLERANCE * scale {
            return Ok(0.5 * (lo + hi));
        }
        if sweeps == MAX_SWEEPS {
            return Err(SolverError::NotConverged { sweeps, span: hi - lo });
        }
    }
    unreachable!()
}

/// Exact gain of a stochastic policy given as a probability per pair.
pub fn evaluate(m: &Mdp, weights: &[f64]) -> Result<PolicyGain, SolverError> {
    if weights.len() != m.n_pairs() {
        return Err(SolverError::Invalid(format!(
            "policy has {} pair weights, the task has {} pairs",
            weights.len(),
            m.n_pairs()
        )));
    }
    for s in 0..m.n_states() {
        let w = &weights[m.pairs(s)];
        if w.iter().any(|&x| x.is_nan() || x < 0.0) {
            return Err(SolverError::Invalid(format!("state {s}: negative or NaN action probability")));
        }
        let total: f64 = w.iter().sum();
        if (total - 1.0).abs() > PROB_TOLERANCE {
            return Err(SolverError::Invalid(format!("state {s}: action probabilities sum to {total}, not 1")));
        }
    }
    let chain = Chain::build(m, weights);
    let n = m.n_states();
    let scale = chain.reward.iter().fold(1.0f64, |a, r| a.max(r.abs()));
    let comps = chain.components();
    let mut comp_of = vec![0usize; n];
    for (c, comp) in comps.iter().enumerate() {
        for &s in comp {
            comp_of[s] = c;
        }
    }
    let mut gain = vec![0.0; n];
    let mut local = vec![0usize; n];
    let mut recurrent_classes = 0;
    // Reverse topological order: every component reachable from `comp` is already solved.
    for (c, comp) in comps.iter().enumerate() {
        let closed = comp.iter().all(|&s| chain.row(s).all(|(s2, _)| comp_of[s2] == c));
        if closed {
            recurrent_classes += 1;
            let g = class_gain(&chain, comp, &mut local, scale)?;
            for &s in comp {
                gain[s] = g;
            }
            continue;
        }
        // Transient component: g(s) = sum_{s' in comp} P g(s') + sum_{s' outside} P g(s').
        let mut converged = false;
        for _ in 0..MAX_SWEEPS {
            let mut change: f64 = 0.0;
            for &s in comp {
                let (mut inside, mut outside, mut self_p) = (0.0, 0.0, 0.0);
                for (s2, q) in chain.row(s) {
                    if s2 == s {
                        self_p += q;
                    } else if comp_of[s2] == c {
                        inside += q * gain[s2];
                    } else {
                        outside += q * gain[s2];
                    }
                }
                let v = (inside + outside) / (1.0 - self_p);
                change = change.max((v - gain[s]).abs());
                gain[s] = v;
            }
            if comp.len() == 1 || change < 0.1 * TOLERANCE * scale {
                converged = true;
                break;
            }
        }
        if !converged {
            return Err(SolverError::NotConverged { sweeps: MAX_SWEEPS, span: f64::NAN });
        }
    }
    Ok(PolicyGain { start: gain[m.start()], per_state: gain, recurrent_classes })
}

/// Pair weights of a deterministic policy (action id per state), checked against the task.
pub fn deterministic_weights(m: &Mdp, policy: &[usize]) -> Result<Vec<f64>, SolverError> {
    if policy.len() != m.n_states() {
        return Err(SolverError::Invalid(format!(
            "policy has {} entries, the task has {} states",
            policy.len(),
            m.n_states()
        )));
    }
    let mut w = vec![0.0; m.n_pairs()];
    for (s, &a) in policy.iter().enumerate() {
        let p =
            m.pair_of(s, a).ok_or_else(|| SolverError::Invalid(format!("state {s}: action {a} is not available")))?;
        w[p] = 1.0;
    }
    Ok(w)
}

/// Exact gain of a deterministic policy (action id per state).
pub fn evaluate_deterministic(m: &Mdp, policy: &[usize]) -> Result<PolicyGain, SolverError> {
    evaluate(m, &deterministic_weights(m, policy)?)
}

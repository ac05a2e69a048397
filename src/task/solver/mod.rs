//! The exact average-reward solver.
//!
//! * [`solve`]: relative value iteration with the aperiodicity transform
//!   P' = tau P + (1 - tau) I (accelerated by partial evaluations of the greedy policy between
//!   full sweeps, i.e. modified policy iteration, and by exact evaluation of a stable greedy
//!   policy whose chain branches in few states, i.e. policy iteration; the stopping rule is always
//!   checked on a full sweep, so the result is what plain RVI gives), giving the optimal gain lambda*, the bias h*, its span sp(h*),
//!   Q*(s,a) = r(s,a) + sum P(s'|s,a) h*(s') - lambda*, and the greedy policy. One sweep costs
//!   O(nnz), on two threads for large tasks. The transform leaves the gain unchanged and scales
//!   the bias by 1/tau.
//! * [`evaluate`]: the exact gain of a fixed (deterministic or stochastic) policy, per state,
//!   even when the policy is multichain: the chain's strongly connected components are found
//!   (Tarjan), each closed class is solved by relative value iteration restricted to it, and
//!   the transient states' gains are the absorption-weighted class gains, solved component by
//!   component in reverse topological order.

mod evaluate;

pub use evaluate::{deterministic_weights, evaluate, evaluate_deterministic, PolicyGain};

use crate::task::mdp::Mdp;

/// Ties between Q values within this tolerance go to the lowest action id.
pub const TIE_TOLERANCE: f64 = 1e-9;

/// Options of [`solve`].
#[derive(Clone, Copy, Debug)]
pub struct SolveOptions {
    /// Aperiodicity transform weight tau in (0, 1].
    pub tau: f64,
    /// Stop when sp(u_{n+1} - u_n) < epsilon (the gain is then known to within epsilon / 2).
    pub epsilon: f64,
    /// Give up after this many full sweeps.
    pub max_sweeps: usize,
    /// Partial evaluation sweeps of the greedy policy after a full sweep that changed it
    /// (modified policy iteration; 0 is plain relative value iteration). Each costs about 1/|A|
    /// of a full sweep.
    pub evaluation_steps: usize,
    /// At most this many partial evaluation sweeps after a full sweep whose greedy policy is the
    /// previous one's: they stop early once the evaluation has converged (sp of a step's change
    /// below `epsilon`) or stops contracting. 0 treats a stable policy like a changed one.
    pub stable_evaluation_steps: usize,
    /// Exact evaluations of a stable greedy policy whose chain branches in at most
    /// 128 states (policy iteration's evaluation step, O(|S| + K^3) each for K
    /// branching states) allowed per solve; 0 turns them off. Either way convergence is
    /// declared only on a full sweep.
    pub exact_evaluations: usize,
}

impl Default for SolveOptions {
    fn default() -> Self {
        SolveOptions {
            tau: 0.9,
            epsilon: 1e-10,
            max_sweeps: 1_000_000,
            evaluation_steps: 2,
            stable_evaluation_steps: 64,
            exact_evaluations: 64,
        }
    }
}

/// Errors of the solver.
#[derive(Debug, thiserror::Error)]
pub enum SolverError {
    /// Value iteration did not reach the tolerance (the task may be multichain under every
    /// optimal policy, or the tolerance too tight).
    #[error("relative value iteration did not converge in {sweeps} sweeps (sp(u_n+1 - u_n) = {span:e}); is the task weakly communicating?")]
    NotConverged {
        /// Sweeps done.
        sweeps: usize,
        /// Last span of the value difference.
        span: f64,
    },
    /// Bad options or policy.
    #[error("{0}")]
    Invalid(String),
}

/// The optimal solution of an average-reward MDP.
#[derive(Clone, Debug)]
pub struct Solution {
    /// Optimal gain lambda*.
    pub gain: f64,
    /// Optimal bias h* (normalised so that its minimum is 0).
    pub bias: Vec<f64>,
    /// sp(h*).
    pub span: f64,
    /// Q*(s,a) per pair.
    pub q: Vec<f64>,
    /// Greedy action id per state (ties within [`TIE_TOLERANCE`] go to the lowest id).
    pub policy: Vec<usize>,
    /// Full sweeps done.
    pub sweeps: usize,
    /// Partial evaluation sweeps of a greedy policy done (each about 1/|A| of a full sweep).
    pub evaluation_sweeps: usize,
}

impl Solution {
    /// The work of the solve in full sweeps: full sweeps plus the partial evaluation sweeps
    /// weighted by their share of the transitions (nnz of a deterministic policy / nnz).
    pub fn sweep_equivalents(&self, m: &Mdp) -> f64 {
        let per_state: f64 = m.n_pairs() as f64 / m.n_states() as f64;
        self.sweeps as f64 + self.evaluation_sweeps as f64 / per_state
    }
}

/// Transitions from which a sweep runs on two threads: below it the data stays in the caches
/// and a thread's start-up (tens of µs) costs more than half a sweep.
const PARALLEL_NNZ: usize = 1 << 20;

/// Run `f(first, out, choice)` over the states, on two threads (each half of the states with
/// its own slices of `out` and `choice`, which is empty or has one entry per state) when the
/// task has at least [`PARALLEL_NNZ`] transitions, and return the (min, max) of u' - u over
/// all states that `f` returns for its own. Every state's result is computed alone, so the
/// answer is the same either way.
fn split_states<T: Send>(
    m: &Mdp,
    out: &mut [f64],
    choice: &mut [T],
    f: impl Fn(usize, &mut [f64], &mut [T]) -> (f64, f64) + Sync,
) -> (f64, f64) {
    if m.n_transitions() < PARALLEL_NNZ {
        return f(0, out, choice);
    }
    let mid = out.len() / 2;
    let (out_a, out_b) = out.split_at_mut(mid);
    let (choice_a, choice_b) = choice.split_at_mut(mid.min(choice.len()));
    let ((lo_a, hi_a), (lo_b, hi_b)) = std::thread::scope(|scope| {
        let f = &f;
        let b = scope.spawn(move || f(mid, out_b, choice_b));
        let a = f(0, out_a, choice_a);
        (a, b.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
    });
    (lo_a.min(lo_b), hi_a.max(hi_b))
}

/// One sweep of u' = max_a [ r + tau P u ] + (1 - tau) u. Returns (min, max) of u' - u, which
/// bound the optimal gain; `choice` receives the maximising pair of each state.
///
/// The hot loop of the solver: one linear pass over the CSR arrays, O(nnz), on two threads
/// from 2^20 transitions.
pub fn sweep(m: &Mdp, tau: f64, u: &[f64], out: &mut [f64], choice: &mut [usize]) -> (f64, f64) {
    let n = m.n_states();
    assert!(u.len() == n && out.len() == n && choice.len() == n, "vectors must have one entry per state");
    split_states(m, out, choice, |first, out, choice| sweep_states(m, tau, u, first, out, choice))
}

/// [`sweep`] over the states `first..first + out.len()`; `u` is indexed by state.
#[inline]
fn sweep_states(m: &Mdp, tau: f64, u: &[f64], first: usize, out: &mut [f64], choice: &mut [usize]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let (next, prob) = (&m.next[..], &m.prob[..]);
    let mut p = m.state_pairs[first];
    let mut t = m.pair_trans[p];
    for (i, (out, choice)) in out.iter_mut().zip(choice.iter_mut()).enumerate() {
        let s = first + i;
        let mut best = f64::NEG_INFINITY;
        let mut best_pair = p;
        let pair_end = m.state_pairs[s + 1];
        while p < pair_end {
            let t_end = m.pair_trans[p + 1];
            let mut acc = 0.0;
            while t < t_end {
                // SAFETY: the builder checks every successor id against the state count, and
                // `sweep` asserted `u.len() == n`.
                acc += prob[t] * unsafe { *u.get_unchecked(next[t] as usize) };
                t += 1;
            }
            let v = m.pair_reward[p] + tau * acc;
            // Branch-free selection: which action wins is unpredictable early on.
            let better = v > best;
            best = if better { v } else { best };
            best_pair = if better { p } else { best_pair };
            p += 1;
        }
        *choice = best_pair;
        let new = best + (1.0 - tau) * u[s];
        let d = new - u[s];
        lo = lo.min(d);
        hi = hi.max(d);
        *out = new;
    }
    (lo, hi)
}

/// Transitions from which the partial evaluations read a compact copy of the greedy policy's
/// chain ([`PolicyChain`]) instead of every |A|-th pair of the task's arrays: once those leave
/// the caches the strided reads defeat the prefetcher; below this the copy costs more than it
/// saves (Block Dude: 13% slower).
const GATHER_NNZ: usize = 1 << 17;

/// One sweep of u' = r_pi + tau P_pi u + (1 - tau) u for a fixed policy whose state `s` has the
/// reward and transitions `pair(s)`; split as [`sweep`] is. Returns (min, max) of u' - u.
fn evaluation_sweep<'a>(
    m: &Mdp,
    tau: f64,
    u: &[f64],
    out: &mut [f64],
    pair: impl Fn(usize) -> (f64, &'a [u32], &'a [f64]) + Sync,
) -> (f64, f64) {
    // No per-state output besides `out`: an empty second slice.
    split_states(m, out, &mut [(); 0], |first, out, _| {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, out) in out.iter_mut().enumerate() {
            let s = first + i;
            let (reward, next, prob) = pair(s);
            let acc: f64 = next.iter().zip(prob).map(|(&y, &q)| q * u[y as usize]).sum();
            *out = reward + tau * acc + (1.0 - tau) * u[s];
            let d = *out - u[s];
            lo = lo.min(d);
            hi = hi.max(d);
        }
        (lo, hi)
    })
}

/// The chain of one policy, its pairs' transitions gathered contiguously (CSR by state).
#[derive(Default)]
struct PolicyChain {
    start: Vec<usize>,
    next: Vec<u32>,
    prob: Vec<f64>,
    reward: Vec<f64>,
}

impl PolicyChain {
    /// Refill with the pairs `choice` (one per state): O(nnz / A).
    fn gather(&mut self, m: &Mdp, choice: &[usize]) {
        self.start.clear();
        self.next.clear();
        self.prob.clear();
        self.reward.clear();
        self.start.push(0);
        for &p in choice {
            self.next.extend_from_slice(m.successors(p));
            self.prob.extend_from_slice(m.probs(p));
            self.reward.push(m.pair_reward[p]);
            self.start.push(self.next.len());
        }
    }

    /// State `s`'s reward and transitions.
    fn pair(&self, s: usize) -> (f64, &[u32], &[f64]) {
        let r = self.start[s]..self.start[s + 1];
        (self.reward[s], &self.next[r.clone()], &self.prob[r])
    }
}

/// Most states whose greedy pair has more than one successor that [`policy_bias`] takes on: its
/// dense system costs O(K^3), about 1.4 million operations at this bound (the grid world, 103
/// states, all branching: about 50 µs).
const EXACT_BRANCHING: usize = 128;

/// Where each state's path of single-successor pairs under a policy ends.
struct Paths {
    /// The branching state (a pair with several successors) or cycle anchor the path reaches.
    end: Vec<usize>,
    /// Steps from the state to `end`, and the rewards collected on them.
    steps: Vec<f64>,
    reward: Vec<f64>,
    /// Gain of the cycles of single-successor pairs (all equal, else the walk gives up).
    cycle_gain: Option<f64>,
}

/// Follow every state's single successors (O(|S|)) to its first branching state (`None` in
/// `succ`) or around a cycle, whose first state met is its anchor (h = 0 there) and whose mean
/// reward is its gain. `None` when two cycles' gains differ (the policy's gain is not the same
/// in every state).
fn walk(succ: &[Option<usize>], reward: impl Fn(usize) -> f64, tolerance: f64) -> Option<Paths> {
    const NEW: u8 = 0;
    const ON_PATH: u8 = 1;
    const DONE: u8 = 2;
    let n = succ.len();
    let mut paths = Paths { end: vec![0; n], steps: vec![0.0; n], reward: vec![0.0; n], cycle_gain: None };
    let mut state = vec![NEW; n];
    let mut path = Vec::new();
    for root in 0..n {
        if state[root] != NEW {
            continue;
        }
        path.clear();
        let mut s = root;
        while state[s] == NEW {
            state[s] = ON_PATH;
            path.push(s);
            match succ[s] {
                Some(next) => s = next,
                None => break,
            }
        }
        let mut tail = path.len();
        if succ[s].is_none() && state[s] == ON_PATH {
            // The path stopped at a new branching state: its own end.
            paths.end[s] = s;
            tail -= 1;
        } else if state[s] == ON_PATH {
            // A new cycle, from s around to the end of the path; s is its anchor.
            let start = path.iter().rposition(|&x| x == s).expect("s is on the path");
            let cycle = &path[start..];
            let g = cycle.iter().map(|&c| reward(c)).sum::<f64>() / cycle.len() as f64;
            match paths.cycle_gain {
                None => paths.cycle_gain = Some(g),
                Some(g0) if (g - g0).abs() > tolerance => return None,
                Some(_) => {}
            }
            paths.end[s] = s;
            for &c in cycle[1..].iter().rev() {
                let next = succ[c].expect("a cycle's states have one successor");
                paths.end[c] = s;
                paths.steps[c] = paths.steps[next] + 1.0;
                paths.reward[c] = paths.reward[next] + reward(c);
            }
            tail = start;
        }
        for &x in path[..tail].iter().rev() {
            let next = succ[x].expect("only a path's last state can branch");
            paths.end[x] = paths.end[next];
            paths.steps[x] = paths.steps[next] + 1.0;
            paths.reward[x] = paths.reward[next] + reward(x);
        }
        for &x in &path {
            state[x] = DONE;
        }
    }
    Some(paths)
}

/// Solve `a x = b` in place (row-major, `k` x `k`) by Gaussian elimination with partial
/// pivoting; `None` when a pivot is below `1e-12` of the largest entry (singular).
fn solve_dense(a: &mut [f64], b: &mut [f64], k: usize) -> Option<()> {
    let scale = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    for col in 0..k {
        let pivot = (col..k).max_by(|&i, &j| a[i * k + col].abs().total_cmp(&a[j * k + col].abs()))?;
        if a[pivot * k + col].abs() <= 1e-12 * scale {
            return None;
        }
        if pivot != col {
            for j in 0..k {
                a.swap(pivot * k + j, col * k + j);
            }
            b.swap(pivot, col);
        }
        let (top, rest) = a.split_at_mut((col + 1) * k);
        let row = &top[col * k..];
        for (i, below) in rest.chunks_exact_mut(k).enumerate() {
            let f = below[col] / row[col];
            if f != 0.0 {
                for (x, &y) in below[col..].iter_mut().zip(&row[col..]) {
                    *x -= f * y;
                }
                b[col + 1 + i] -= f * b[col];
            }
        }
    }
    for col in (0..k).rev() {
        let tail: f64 = (col + 1..k).map(|j| a[col * k + j] * b[j]).sum();
        b[col] = (b[col] - tail) / a[col * k + col];
    }
    Some(())
}

/// The exact bias of the policy `choice` (a pair per state) when at most [`EXACT_BRANCHING`] of
/// its pairs have more than one successor and its gain is the same in every state; `None`
/// otherwise. This is the evaluation step of policy iteration, exact where value iteration is
/// slowest: a long chain of single-successor pairs (Block Dude, the combination lock, whose
/// last state alone branches) contracts by only ~cos(pi / length) per transformed sweep.
///
/// A state on a path of single successors has h(s) = R(s) - g L(s) + h(e(s)), where the path
/// meets e(s) (its first branching state, or the anchor of the cycle it runs into, h = 0 there)
/// after L(s) steps collecting reward R(s). What remains is a dense system in the branching
/// states' biases and the gain, h(b) - sum_y P(b, y) h(e(y)) + g (1 + sum_y P(b, y) L(y)) =
/// r(b) + sum_y P(b, y) R(y), with h = 0 at the first branching state unless a cycle fixes the
/// gain: O(|S| + K^3) for K branching states. A singular system (a closed class of its own
/// among the branching states beside a cycle, or several classes) gives `None`.
fn policy_bias(m: &Mdp, choice: &[usize]) -> Option<Vec<f64>> {
    let mut succ = Vec::with_capacity(choice.len());
    let mut branching = Vec::new();
    for (s, &p) in choice.iter().enumerate() {
        match m.successors(p) {
            &[next] => succ.push(Some(next as usize)),
            _ => {
                if branching.len() == EXACT_BRANCHING {
                    return None;
                }
                branching.push(s);
                succ.push(None);
            }
        }
    }
    let reward = |s: usize| m.pair_reward[choice[s]];
    let (lo, hi) = m.reward_range();
    let paths = walk(&succ, reward, 1e-12 * (1.0 + lo.abs().max(hi.abs())))?;
    let mut h = vec![0.0; m.n_states()];
    let gain = match paths.cycle_gain {
        Some(g) if branching.is_empty() => g,
        // A path without a branching state ends in a cycle: only an empty task gets here.
        None if branching.is_empty() => return None,
        known => {
            // Unknowns: the gain (unless a cycle fixed it) in place of the first branching
            // state's bias, then the other branching states' biases.
            let k = branching.len();
            let mut column = vec![usize::MAX; m.n_states()];
            for (i, &b) in branching.iter().enumerate() {
                column[b] = i;
            }
            let (mut a, mut rhs) = (vec![0.0; k * k], vec![0.0; k]);
            for (i, &b) in branching.iter().enumerate() {
                let row = &mut a[i * k..(i + 1) * k];
                let (mut g_coef, mut r) = (1.0, reward(b));
                let p = choice[b];
                for (&y, &q) in m.successors(p).iter().zip(m.probs(p)) {
                    let y = y as usize;
                    g_coef += q * paths.steps[y];
                    r += q * paths.reward[y];
                    let c = column[paths.end[y]];
                    if c != usize::MAX && (c != 0 || known.is_some()) {
                        row[c] -= q;
                    }
                }
                if i != 0 || known.is_some() {
                    row[i] += 1.0;
                }
                match known {
                    Some(g) => r -= g * g_coef,
                    None => row[0] += g_coef,
                }
                rhs[i] = r;
            }
            solve_dense(&mut a, &mut rhs, k)?;
            for (i, &b) in branching.iter().enumerate() {
                h[b] = rhs[i];
            }
            match known {
                Some(g) => g,
                None => {
                    h[branching[0]] = 0.0;
                    rhs[0]
                }
            }
        }
    };
    for s in 0..m.n_states() {
        h[s] = paths.reward[s] - gain * paths.steps[s] + h[paths.end[s]];
    }
    h.iter().all(|x| x.is_finite()).then_some(h)
}

/// Full sweeps without progress after which the solver stops partial evaluations.
const STALL_LIMIT: usize = 32;

/// Subtract `u[reference]` from `next` into `u`.
fn normalise(u: &mut [f64], next: &[f64], reference: usize) {
    let shift = next[reference];
    for (a, b) in u.iter_mut().zip(next) {
        *a = b - shift;
    }
}

/// Solve for the optimal gain, bias and greedy policy.
pub fn solve(m: &Mdp, opts: &SolveOptions) -> Result<Solution, SolverError> {
    if !(opts.tau > 0.0 && opts.tau <= 1.0) {
        return Err(SolverError::Invalid(format!("tau = {} is not in (0, 1]", opts.tau)));
    }
    let n = m.n_states();
    let mut u = vec![0.0; n];
    let mut next = vec![0.0; n];
    let reference = m.start();
    let mut choice = vec![0usize; n];
    let (mut sweeps, mut evaluation_sweeps) = (0, 0);
    let (mut evaluation_steps, mut stable_steps) = (opts.evaluation_steps, opts.stable_evaluation_steps);
    let (mut best_span, mut stalled) = (f64::INFINITY, 0);
    // Policy-iteration shortcut: once the greedy policy holds for two sweeps, evaluate it exactly
    // if its chain branches in few states and take its bias as the next iterate. If the policy is
    // optimal the next full sweep meets the stopping rule; if not, that sweep improves on it.
    let (mut previous, mut evaluated, mut evaluations) = (Vec::new(), Vec::new(), 0);
    let mut chain = PolicyChain::default();
    let gain = loop {
        let (lo, hi) = sweep(m, opts.tau, &u, &mut next, &mut choice);
        sweeps += 1;
        normalise(&mut u, &next, reference);
        if hi - lo < opts.epsilon {
            break 0.5 * (lo + hi);
        }
        if sweeps >= opts.max_sweeps {
            return Err(SolverError::NotConverged { sweeps, span: hi - lo });
        }
        let stable = choice == previous;
        if evaluations < opts.exact_evaluations && stable && choice != evaluated {
            evaluated.clone_from(&choice);
            evaluations += 1;
            if let Some(h) = policy_bias(m, &choice) {
                // In the transformed problem the bias is h / tau.
                for (a, b) in u.iter_mut().zip(&h) {
                    *a = (b - h[reference]) / opts.tau;
                }
                continue;
            }
        }
        previous.clone_from(&choice);
        // Modified policy iteration: cheap partial evaluations of the current greedy policy, a
        // few while it still changes, up to convergence once it holds (a changing policy's
        // evaluation is mostly wasted; a stable one is likely optimal, and then the next full
        // sweep meets the stopping rule). Only the full sweeps above decide convergence, so the
        // answer is as exact as plain RVI. Plain RVI never increases sp(Lu - u); if the
        // accelerated scheme stops decreasing it for STALL_LIMIT full sweeps (possible when a
        // greedy policy is multichain), fall back to plain RVI for good.
        if hi - lo < best_span * (1.0 - 1e-9) {
            best_span = hi - lo;
            stalled = 0;
        } else {
            stalled += 1;
            if stalled >= STALL_LIMIT {
                evaluation_steps = 0;
                stable_steps = 0;
            }
        }
        let steps = if stable && stable_steps > 0 { stable_steps } else { evaluation_steps };
        let gather = steps > 0 && m.n_transitions() >= GATHER_NNZ;
        if gather {
            chain.gather(m, &choice);
        }
        let mut last = f64::INFINITY;
        for _ in 0..steps {
            let (lo, hi) = if gather {
                evaluation_sweep(m, opts.tau, &u, &mut next, |s| chain.pair(s))
            } else {
                evaluation_sweep(m, opts.tau, &u, &mut next, |s| {
                    let p = choice[s];
                    (m.pair_reward[p], m.successors(p), m.probs(p))
                })
            };
            evaluation_sweeps += 1;
            normalise(&mut u, &next, reference);
            // Converged, or no longer contracting (a multichain policy's span does not vanish).
            if stable && (hi - lo < opts.epsilon || hi - lo > last * (1.0 - 1e-3)) {
                break;
            }
            last = hi - lo;
        }
    };
    let min = u.iter().copied().fold(f64::INFINITY, f64::min);
    let bias: Vec<f64> = u.iter().map(|x| opts.tau * (x - min)).collect();
    let span = bias.iter().copied().fold(0.0, f64::max);
    let q: Vec<f64> = (0..m.n_pairs()).map(|p| m.pair_reward(p) + m.expect(p, &bias) - gain).collect();
    if !gain.is_finite() || !span.is_finite() || q.iter().any(|x| !x.is_finite()) {
        return Err(SolverError::Invalid(format!(
            "the values are not finite (gain {gain}, span {span}): the task's rewards are too large to solve"
        )));
    }
    let policy = greedy(m, &q);
    Ok(Solution { gain, bias, span, q, policy, sweeps, evaluation_sweeps })
}

/// The action with the highest value in each state (ties within [`TIE_TOLERANCE`]: lowest id).
pub fn greedy(m: &Mdp, q: &[f64]) -> Vec<usize> {
    pick(m, q, 1.0)
}

/// The action with the lowest value in each state (ties within [`TIE_TOLERANCE`]: lowest id).
pub fn anti_greedy(m: &Mdp, q: &[f64]) -> Vec<usize> {
    pick(m, q, -1.0)
}

fn pick(m: &Mdp, q: &[f64], sign: f64) -> Vec<usize> {
    (0..m.n_states())
        .map(|s| {
            let best = m.pairs(s).map(|p| sign * q[p]).fold(f64::NEG_INFINITY, f64::max);
            // Every state has a pair (the builder checks); with non-finite values none compares,
            // and the first is taken (the solver refuses such values before they get here).
            let p = m.pairs(s).find(|&p| sign * q[p] >= best - TIE_TOLERANCE).unwrap_or(m.state_pairs[s]);
            m.pair_action(p)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::{
        evaluate, evaluation_sweep, policy_bias, sweep, sweep_states, PolicyChain, EXACT_BRANCHING, GATHER_NNZ,
        PARALLEL_NNZ,
    };
    use crate::task::domains::{combination_lock, random_mdp};
    use crate::task::mdp::{Mdp, MdpBuilder};
    use rand::{Rng, SeedableRng};

    /// The gain that `h` gives in each state, r(s) + sum_s' P(s'|s) h(s') - h(s) (Poisson's
    /// equation holds when it is the same everywhere).
    fn implied_gains(m: &Mdp, choice: &[usize], h: &[f64]) -> Vec<f64> {
        choice.iter().enumerate().map(|(s, &p)| m.pair_reward(p) + m.expect(p, h) - h[s]).collect()
    }

    #[test]
    fn a_long_lock_reduces_to_its_last_state() {
        let n = 500;
        let m = combination_lock::build(n);
        let choice: Vec<usize> = (0..m.n_states()).map(|s| m.state_pairs[s]).collect();
        let h = policy_bias(&m, &choice).expect("one branching state");
        let exact = (10.0 - n as f64) / (n as f64 + 10.0);
        for g in implied_gains(&m, &choice, &h) {
            assert!((g - exact).abs() < 1e-9, "{g} vs {exact}");
        }
    }

    #[test]
    fn random_policies_are_evaluated_exactly_or_refused() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let (mut solved, mut refused) = (0, 0);
        for case in 0..400 {
            let states = rng.random_range(1..30);
            let mut b = MdpBuilder::new(format!("mixed-{case}"), states, 2);
            for s in 0..states {
                for a in 0..2 {
                    let branching = rng.random_bool(0.3);
                    let k = if branching { rng.random_range(2..=3) } else { 1 };
                    let mut targets: Vec<usize> = (0..k).map(|_| rng.random_range(0..states)).collect();
                    targets.sort_unstable();
                    targets.dedup();
                    let w = 1.0 / targets.len() as f64;
                    for &t in &targets {
                        b.transition(s, a, t, w, None).unwrap();
                    }
                    b.reward(s, a, f64::from(rng.random_range(-3i32..=3))).unwrap();
                }
            }
            let m = b.build().unwrap();
            let choice: Vec<usize> = (0..states).map(|s| m.state_pairs[s] + rng.random_range(0..2)).collect();
            let mut weights = vec![0.0; m.n_pairs()];
            choice.iter().for_each(|&p| weights[p] = 1.0);
            let truth = evaluate(&m, &weights).unwrap();
            let constant = truth.per_state.iter().all(|g| (g - truth.start).abs() < 1e-9);
            match policy_bias(&m, &choice) {
                Some(h) => {
                    assert!(constant, "case {case}: a bias for a policy whose gain varies: {:?}", truth.per_state);
                    for (s, g) in implied_gains(&m, &choice, &h).into_iter().enumerate() {
                        assert!((g - truth.start).abs() < 1e-9, "case {case}, state {s}: gain {g} vs {}", truth.start);
                    }
                    solved += 1;
                }
                None => {
                    // Refused only where no single gain exists or a class has no cycle anchor.
                    assert!(
                        !constant || truth.recurrent_classes > 1,
                        "case {case}: a unichain policy refused ({} classes)",
                        truth.recurrent_classes
                    );
                    refused += 1;
                }
            }
        }
        assert!(solved > 200 && refused > 20, "solved {solved}, refused {refused}");
    }

    #[test]
    fn too_many_branching_states_are_left_to_the_sweeps() {
        let states = EXACT_BRANCHING + 1;
        let mut b = MdpBuilder::new("branching", states, 1);
        for s in 0..states {
            b.transition(s, 0, (s + 1) % states, 0.5, None).unwrap();
            b.transition(s, 0, s, 0.5, None).unwrap();
            b.reward(s, 0, 1.0).unwrap();
        }
        let m = b.build().unwrap();
        assert!(policy_bias(&m, &(0..states).collect::<Vec<_>>()).is_none());
    }

    #[test]
    fn two_threads_and_the_gathered_chain_give_the_same_sweeps_bit_for_bit() {
        // 60,000 states x 4 actions x 5 successors: 1.2 million transitions, above both bounds.
        let m = random_mdp::build(60_000, 4, 5, 3);
        assert!(m.n_transitions() >= PARALLEL_NNZ && PARALLEL_NNZ >= GATHER_NNZ);
        let n = m.n_states();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let u: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
        let (mut split, mut alone) = (vec![0.0; n], vec![0.0; n]);
        let (mut split_choice, mut alone_choice) = (vec![0; n], vec![0; n]);
        let split_span = sweep(&m, 0.9, &u, &mut split, &mut split_choice);
        let alone_span = sweep_states(&m, 0.9, &u, 0, &mut alone, &mut alone_choice);
        assert_eq!(split_span, alone_span);
        assert!(split == alone && split_choice == alone_choice);
        let mut chain = PolicyChain::default();
        chain.gather(&m, &split_choice);
        evaluation_sweep(&m, 0.9, &u, &mut split, |s| chain.pair(s));
        for (s, &p) in split_choice.iter().enumerate() {
            alone[s] = m.pair_reward(p) + 0.9 * m.expect(p, &u) + (1.0 - 0.9) * u[s];
        }
        assert!(split == alone);
    }
}

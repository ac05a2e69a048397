//! Finite tabular MDPs: the one data structure every other part of the crate works on.
//!
//! An [`Mdp`] has states `0..S`, a per-state set of available actions (global action ids in
//! `0..A`, sizes may differ between states), and for each available (state, action) *pair* a
//! sparse list of successors stored compactly (CSR). Each pair has an expected reward `r(s,a)`;
//! each transition may carry a reward of its own (the grid world pays 0 only on entering the
//! goal), which is what a simulation pays, while planners use `r(s,a)`.
//!
//! Pairs are numbered `0..n_pairs()` in state order, so per-pair arrays (Q values, counts,
//! stochastic policies) are plain `Vec`s indexed by pair id.

mod builder;
mod fingerprint;
pub mod json;

pub use builder::MdpBuilder;

use rand::Rng;

/// Tolerance on the sum of the outgoing probabilities of each (s, a).
pub const PROB_TOLERANCE: f64 = 1e-9;

/// Most states of a task (checked before anything is allocated for them).
pub const MAX_STATES: usize = 1 << 24;

/// Most action ids of a task.
pub const MAX_ACTIONS: usize = 1 << 16;

/// Most transitions of a task.
pub const MAX_TRANSITIONS: usize = 1 << 25;

/// Largest reward magnitude: the solvers' tolerances (1e-10 on values) are absolute, and values
/// sum rewards over many steps, so much larger rewards can neither converge nor stay finite.
pub const MAX_ABS_REWARD: f64 = 1e6;

/// Errors raised when an MDP (or a file describing one) is not valid.
#[derive(Debug, thiserror::Error)]
pub enum MdpError {
    /// A specific entry of the input is at fault; `entry` names it (for example `transitions[17]`).
    #[error("{entry}: {message}")]
    Entry {
        /// Where the fault is, for example `transitions[17]` or `state 4 action 1`.
        entry: String,
        /// What is wrong with it.
        message: String,
    },
    /// The input is not syntactically valid JSON.
    #[error("JSON syntax error at line {line}, column {column}: {message}")]
    Syntax {
        /// 1-based line of the error.
        line: usize,
        /// 1-based column of the error.
        column: usize,
        /// The parser's message.
        message: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An error inside a named file.
    #[error("{path}: {source}")]
    InFile {
        /// The file.
        path: String,
        /// The error found in it.
        source: Box<MdpError>,
    },
}

impl MdpError {
    /// An error about one named entry.
    pub fn entry(entry: impl Into<String>, message: impl Into<String>) -> Self {
        MdpError::Entry { entry: entry.into(), message: message.into() }
    }

    /// Attach the file the error was found in.
    pub fn in_file(self, path: impl Into<String>) -> Self {
        MdpError::InFile { path: path.into(), source: Box::new(self) }
    }
}

/// One outgoing transition of a (state, action) pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Successor state.
    pub next: usize,
    /// Probability of this successor.
    pub prob: f64,
    /// Reward paid on this transition.
    pub reward: f64,
}

/// A finite MDP with sparse transitions. Build one with [`MdpBuilder`], a domain from
/// [`crate::task::domains`], or [`json::from_json_str`].
#[derive(Clone, Debug)]
pub struct Mdp {
    pub(crate) name: String,
    pub(crate) n_actions: usize,
    pub(crate) start: usize,
    /// `state_pairs[s]..state_pairs[s+1]` are the pair ids of state s.
    pub(crate) state_pairs: Vec<usize>,
    /// Global action id of each pair.
    pub(crate) pair_action: Vec<u32>,
    /// Expected reward r(s, a) of each pair.
    pub(crate) pair_reward: Vec<f64>,
    /// `pair_trans[p]..pair_trans[p+1]` index `next`, `prob`, `trans_reward`.
    pub(crate) pair_trans: Vec<usize>,
    pub(crate) next: Vec<u32>,
    pub(crate) prob: Vec<f64>,
    /// Reward of each transition (equal to the pair's expected reward when the task has none).
    pub(crate) trans_reward: Vec<f64>,
    /// Whether any transition carries a reward that differs from its pair's expected reward.
    pub(crate) has_transition_rewards: bool,
    /// Smallest and largest reward over pairs and transitions (see [`Mdp::reward_bounds`]),
    /// computed once by the builder.
    pub(crate) reward_bounds: (f64, f64),
    pub(crate) labels: Vec<String>,
    pub(crate) action_names: Vec<String>,
    pub(crate) fingerprint: String,
}

impl Mdp {
    /// The task's name: the canonical domain spec (for example `combination-lock:n=10`).
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Number of states |S|.
    pub fn n_states(&self) -> usize {
        self.state_pairs.len() - 1
    }
    /// Number of distinct action ids |A| (the largest action set, ids `0..A`).
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }
    /// Number of available (state, action) pairs.
    pub fn n_pairs(&self) -> usize {
        self.pair_action.len()
    }
    /// Number of stored transitions (non-zeros of the transition matrix).
    pub fn n_transitions(&self) -> usize {
        self.next.len()
    }
    /// The start state.
    pub fn start(&self) -> usize {
        self.start
    }
    /// The task fingerprint: a stable hash of name, states, labels, actions, transitions, rewards.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }
    /// Human-readable label of state `s`.
    pub fn label(&self, s: usize) -> &str {
        &self.labels[s]
    }
    /// All state labels.
    pub fn labels(&self) -> &[String] {
        &self.labels
    }
    /// Name of action id `a` (`"0"`, `"1"`, ... when the task gives none).
    pub fn action_name(&self, a: usize) -> &str {
        &self.action_names[a]
    }
    /// All action names, indexed by action id.
    pub fn action_names(&self) -> &[String] {
        &self.action_names
    }
    /// Whether some transition pays a reward different from its pair's expected reward.
    pub fn has_transition_rewards(&self) -> bool {
        self.has_transition_rewards
    }
    /// Pair ids of state `s`.
    #[inline]
    pub fn pairs(&self, s: usize) -> std::ops::Range<usize> {
        self.state_pairs[s]..self.state_pairs[s + 1]
    }
    /// Action id of pair `p`.
    #[inline]
    pub fn pair_action(&self, p: usize) -> usize {
        self.pair_action[p] as usize
    }
    /// State a pair belongs to (binary search over the state offsets).
    pub fn pair_state(&self, p: usize) -> usize {
        self.state_pairs.partition_point(|&o| o <= p) - 1
    }
    /// Expected reward r(s, a) of pair `p`.
    #[inline]
    pub fn pair_reward(&self, p: usize) -> f64 {
        self.pair_reward[p]
    }
    /// Expected rewards of all pairs.
    pub fn pair_rewards(&self) -> &[f64] {
        &self.pair_reward
    }
    /// Actions available in state `s`, as global action ids in increasing order.
    pub fn actions(&self, s: usize) -> impl Iterator<Item = usize> + '_ {
        self.pair_action[self.pairs(s)].iter().map(|&a| a as usize)
    }
    /// Number of actions available in state `s`.
    pub fn n_actions_in(&self, s: usize) -> usize {
        self.state_pairs[s + 1] - self.state_pairs[s]
    }
    /// The pair id of (s, a), if action `a` is available in `s`.
    pub fn pair_of(&self, s: usize, a: usize) -> Option<usize> {
        if s >= self.n_states() {
            return None;
        }
        let range = self.pairs(s);
        self.pair_action[range.clone()].binary_search(&(a as u32)).ok().map(|i| range.start + i)
    }
    /// Range of transition indices of pair `p`.
    #[inline]
    pub fn transition_range(&self, p: usize) -> std::ops::Range<usize> {
        self.pair_trans[p]..self.pair_trans[p + 1]
    }
    /// Successor states of pair `p` (parallel to [`Mdp::probs`]).
    #[inline]
    pub fn successors(&self, p: usize) -> &[u32] {
        &self.next[self.transition_range(p)]
    }
    /// Successor probabilities of pair `p` (parallel to [`Mdp::successors`]).
    #[inline]
    pub fn probs(&self, p: usize) -> &[f64] {
        &self.prob[self.transition_range(p)]
    }
    /// The transitions of pair `p`.
    pub fn transitions(&self, p: usize) -> impl Iterator<Item = Transition> + '_ {
        self.transition_range(p).map(move |i| Transition {
            next: self.next[i] as usize,
            prob: self.prob[i],
            reward: self.trans_reward[i],
        })
    }
    /// Expected value of `v` at the successor of pair `p`: sum_s' P(s'|p) v(s').
    #[inline]
    pub fn expect(&self, p: usize, v: &[f64]) -> f64 {
        let r = self.transition_range(p);
        self.next[r.clone()].iter().zip(&self.prob[r]).map(|(&s2, &q)| q * v[s2 as usize]).sum()
    }
    /// Smallest and largest expected reward over all pairs.
    pub fn reward_range(&self) -> (f64, f64) {
        let lo = self.pair_reward.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = self.pair_reward.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    }
    /// Smallest and largest reward over expected and per-transition rewards (O(1): the builder
    /// computes it once per task).
    pub fn reward_bounds(&self) -> (f64, f64) {
        self.reward_bounds
    }
    /// The scan behind [`Mdp::reward_bounds`], O(nnz).
    pub(crate) fn scan_reward_bounds(&self) -> (f64, f64) {
        let (mut lo, mut hi) = self.reward_range();
        for &r in &self.trans_reward {
            lo = lo.min(r);
            hi = hi.max(r);
        }
        (lo, hi)
    }
    /// Sample one step of pair `p`: the next state and the reward paid on the transition.
    pub fn sample<R: Rng + ?Sized>(&self, p: usize, rng: &mut R) -> (usize, f64) {
        let range = self.transition_range(p);
        let mut u: f64 = rng.random();
        let last = range.end - 1;
        for i in range {
            u -= self.prob[i];
            if u < 0.0 || i == last {
                return (self.next[i] as usize, self.trans_reward[i]);
            }
        }
        unreachable!("a pair always has at least one transition")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn two_state() -> Mdp {
        let mut b = MdpBuilder::new("test", 2, 2);
        b.transition(0, 0, 1, 0.25, None).unwrap();
        b.transition(0, 0, 0, 0.75, None).unwrap();
        b.transition(0, 1, 0, 1.0, None).unwrap();
        b.transition(1, 1, 0, 1.0, Some(2.0)).unwrap();
        b.reward(0, 0, -1.0).unwrap();
        b.build().unwrap()
    }

    #[test]
    fn pairs_and_actions() {
        let m = two_state();
        assert_eq!(m.n_states(), 2);
        assert_eq!(m.n_pairs(), 3);
        assert_eq!(m.actions(1).collect::<Vec<_>>(), vec![1]);
        assert_eq!(m.pair_of(1, 0), None);
        assert_eq!(m.pair_of(1, 1), Some(2));
        assert_eq!(m.pair_state(2), 1);
        assert_eq!(m.pair_state(1), 0);
        // successors are sorted by state
        assert_eq!(m.successors(0), &[0, 1]);
        assert_eq!(m.pair_reward(2), 2.0);
        assert!(!m.has_transition_rewards());
    }

    #[test]
    fn sampling_matches_probabilities() {
        let m = two_state();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let n = 100_000;
        let ones = (0..n).filter(|_| m.sample(0, &mut rng).0 == 1).count();
        let freq = ones as f64 / n as f64;
        assert!((freq - 0.25).abs() < 0.01, "freq {freq}");
    }
}

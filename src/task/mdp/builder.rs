//! Incremental construction and validation of an [`Mdp`].
//!
//! Transitions and rewards are added in any order; [`MdpBuilder::build`] groups them into the
//! CSR layout, merges outcomes that reach the same successor with the same reward, checks that
//! every row sums to 1 and computes the fingerprint. Errors name the offending entry as
//! `transitions[i]` / `rewards[j]` (the i-th call of [`MdpBuilder::transition`] /
//! [`MdpBuilder::reward`]), which is exactly the index in a JSON file.

use super::{fingerprint, Mdp, MdpError, MAX_ABS_REWARD, MAX_ACTIONS, MAX_STATES, MAX_TRANSITIONS, PROB_TOLERANCE};
use std::collections::BTreeMap;

struct RawTransition {
    index: usize,
    next: usize,
    prob: f64,
    reward: Option<f64>,
}

/// Collects the pieces of an MDP and validates them into an [`Mdp`].
pub struct MdpBuilder {
    name: String,
    n_states: usize,
    n_actions: usize,
    start: usize,
    transitions: BTreeMap<(usize, usize), Vec<RawTransition>>,
    rewards: BTreeMap<(usize, usize), (usize, f64)>,
    n_transitions_added: usize,
    n_rewards_added: usize,
    labels: Option<Vec<String>>,
    action_names: Option<Vec<String>>,
}

impl MdpBuilder {
    /// A builder for a task called `name` with `n_states` states and action ids `0..n_actions`.
    pub fn new(name: impl Into<String>, n_states: usize, n_actions: usize) -> Self {
        MdpBuilder {
            name: name.into(),
            n_states,
            n_actions,
            start: 0,
            transitions: BTreeMap::new(),
            rewards: BTreeMap::new(),
            n_transitions_added: 0,
            n_rewards_added: 0,
            labels: None,
            action_names: None,
        }
    }

    /// Set the start state (checked in [`MdpBuilder::build`]).
    pub fn start(&mut self, s: usize) -> &mut Self {
        self.start = s;
        self
    }

    /// Set the state labels (one per state).
    pub fn labels(&mut self, labels: Vec<String>) -> &mut Self {
        self.labels = Some(labels);
        self
    }

    /// Set the action names (one per action id).
    pub fn action_names(&mut self, names: Vec<String>) -> &mut Self {
        self.action_names = Some(names);
        self
    }

    fn check_state_action(&self, entry: &str, s: usize, a: usize) -> Result<(), MdpError> {
        if s >= self.n_states {
            return Err(MdpError::entry(
                entry,
                format!("state {s} is out of range (the task has {} states)", self.n_states),
            ));
        }
        if a >= self.n_actions {
            return Err(MdpError::entry(
                entry,
                format!("action {a} is out of range (the task has {} actions)", self.n_actions),
            ));
        }
        Ok(())
    }

    /// Add the transition s --a--> s2 with probability `p`, optionally paying its own reward.
    pub fn transition(
        &mut self,
        s: usize,
        a: usize,
        s2: usize,
        p: f64,
        reward: Option<f64>,
    ) -> Result<&mut Self, MdpError> {
        let index = self.n_transitions_added;
        self.n_transitions_added += 1;
        let entry = format!("transitions[{index}]");
        if index >= MAX_TRANSITIONS {
            return Err(MdpError::entry(entry, format!("more than {MAX_TRANSITIONS} transitions")));
        }
        self.check_state_action(&entry, s, a)?;
        if s2 >= self.n_states {
            return Err(MdpError::entry(
                entry,
                format!("next state {s2} is out of range (the task has {} states)", self.n_states),
            ));
        }
        if !p.is_finite() {
            return Err(MdpError::entry(entry, format!("probability {p} is not a finite number")));
        }
        if p < 0.0 {
            return Err(MdpError::entry(entry, format!("probability {p} is negative")));
        }
        if p > 1.0 + PROB_TOLERANCE {
            return Err(MdpError::entry(entry, format!("probability {p} is greater than 1")));
        }
        if let Some(r) = reward {
            check_reward(&entry, r)?;
        }
        self.transitions.entry((s, a)).or_default().push(RawTransition { index, next: s2, prob: p, reward });
        Ok(self)
    }

    /// Set the expected reward r(s, a).
    pub fn reward(&mut self, s: usize, a: usize, r: f64) -> Result<&mut Self, MdpError> {
        let index = self.n_rewards_added;
        self.n_rewards_added += 1;
        let entry = format!("rewards[{index}]");
        self.check_state_action(&entry, s, a)?;
        check_reward(&entry, r)?;
        if let Some((first, _)) = self.rewards.insert((s, a), (index, r)) {
            return Err(MdpError::entry(
                entry,
                format!("reward of state {s} action {a} is already given by rewards[{first}]"),
            ));
        }
        Ok(self)
    }

    /// Validate everything and produce the [`Mdp`].
    pub fn build(self) -> Result<Mdp, MdpError> {
        let s_count = self.n_states;
        if s_count == 0 {
            return Err(MdpError::entry("states", "a task needs at least one state"));
        }
        if s_count > MAX_STATES {
            return Err(MdpError::entry("states", format!("{s_count} states, at most {MAX_STATES} are supported")));
        }
        if self.n_actions > MAX_ACTIONS {
            return Err(MdpError::entry(
                "actions",
                format!("{} actions, at most {MAX_ACTIONS} are supported", self.n_actions),
            ));
        }
        if self.start >= s_count {
            return Err(MdpError::entry(
                "start",
                format!("start state {} is out of range (the task has {s_count} states)", self.start),
            ));
        }
        for (&(s, a), &(index, _)) in &self.rewards {
            if !self.transitions.contains_key(&(s, a)) {
                return Err(MdpError::entry(
                    format!("rewards[{index}]"),
                    format!("state {s} action {a} has a reward but no transition"),
                ));
            }
        }
        let labels = match self.labels {
            Some(l) if l.len() != s_count => {
                return Err(MdpError::entry("labels", format!("{} labels given for {s_count} states", l.len())))
            }
            Some(l) => l,
            None => (0..s_count).map(|s| s.to_string()).collect(),
        };
        let action_names = match self.action_names {
            Some(n) if n.len() != self.n_actions => {
                return Err(MdpError::entry(
                    "action_names",
                    format!("{} names given for {} actions", n.len(), self.n_actions),
                ))
            }
            Some(n) => n,
            None => (0..self.n_actions).map(|a| a.to_string()).collect(),
        };

        let mut state_pairs = vec![0usize; s_count + 1];
        let mut pair_action = Vec::new();
        let mut pair_reward = Vec::new();
        let mut pair_trans = vec![0usize];
        let mut next = Vec::new();
        let mut prob = Vec::new();
        let mut trans_reward = Vec::new();
        let mut has_transition_rewards = false;

        for ((s, a), mut raw) in self.transitions {
            state_pairs[s + 1] += 1;
            let with_reward = raw.iter().filter(|t| t.reward.is_some()).count();
            if with_reward != 0 && with_reward != raw.len() {
                let some = raw.iter().find(|t| t.reward.is_some()).unwrap().index;
                let none = raw.iter().find(|t| t.reward.is_none()).unwrap().index;
                return Err(MdpError::entry(
                    format!("transitions[{none}]"),
                    format!(
                        "state {s} action {a}: transitions[{some}] carries a reward but this one \
                         does not; give every transition of a pair a reward, or none"
                    ),
                ));
            }
            let total: f64 = raw.iter().map(|t| t.prob).sum();
            if (total - 1.0).abs() > PROB_TOLERANCE {
                let list = crate::text::capped_list(raw.iter().map(|t| format!("transitions[{}]", t.index)));
                return Err(MdpError::entry(
                    format!("state {s} action {a}"),
                    format!("probabilities sum to {total}, not 1 (from {list})"),
                ));
            }
            let listed = self.rewards.get(&(s, a)).copied();
            let expected = if with_reward == 0 {
                listed.map_or(0.0, |(_, r)| r)
            } else {
                let e: f64 = raw.iter().map(|t| t.prob * t.reward.unwrap()).sum();
                if let Some((index, r)) = listed {
                    if (r - e).abs() > 1e-9 * (1.0 + e.abs()) {
                        return Err(MdpError::entry(
                            format!("rewards[{index}]"),
                            format!("r({s},{a}) = {r} but its transitions' rewards have expected value {e}"),
                        ));
                    }
                    r
                } else {
                    e
                }
            };
            raw.retain(|t| t.prob > 0.0);
            raw.sort_by(|x, y| {
                (x.next, x.reward.unwrap_or(expected)).partial_cmp(&(y.next, y.reward.unwrap_or(expected))).unwrap()
            });
            let start_len = next.len();
            for t in raw {
                let r = normalize_zero(t.reward.unwrap_or(expected));
                let merge = next.len() > start_len
                    && *next.last().unwrap() as usize == t.next
                    && *trans_reward.last().unwrap() == r;
                if merge {
                    *prob.last_mut().unwrap() += t.prob;
                } else {
                    next.push(t.next as u32);
                    prob.push(t.prob);
                    trans_reward.push(r);
                    if r != expected {
                        has_transition_rewards = true;
                    }
                }
            }
            pair_action.push(a as u32);
            pair_reward.push(normalize_zero(expected));
            pair_trans.push(next.len());
        }
        for s in 0..s_count {
            if state_pairs[s + 1] == 0 {
                return Err(MdpError::entry(
                    format!("state {s}"),
                    "has no available action (every state needs at least one transition)",
                ));
            }
            state_pairs[s + 1] += state_pairs[s];
        }
        let mut mdp = Mdp {
            name: self.name,
            n_actions: self.n_actions,
            start: self.start,
            state_pairs,
            pair_action,
            pair_reward,
            pair_trans,
            next,
            prob,
            trans_reward,
            has_transition_rewards,
            reward_bounds: (0.0, 0.0),
            labels,
            action_names,
            fingerprint: String::new(),
        };
        mdp.fingerprint = fingerprint::compute(&mdp);
        mdp.reward_bounds = mdp.scan_reward_bounds();
        Ok(mdp)
    }
}

/// A reward must be a finite number within [-MAX_ABS_REWARD, MAX_ABS_REWARD].
fn check_reward(entry: &str, r: f64) -> Result<(), MdpError> {
    if !r.is_finite() {
        return Err(MdpError::entry(entry, format!("reward {r} is not a finite number")));
    }
    if r.abs() > MAX_ABS_REWARD {
        return Err(MdpError::entry(
            entry,
            format!("reward {r:e} is outside [-{MAX_ABS_REWARD:e}, {MAX_ABS_REWARD:e}] (rescale the task's rewards)"),
        ));
    }
    Ok(())
}

/// Map -0.0 to 0.0 so that equal tasks hash equally.
fn normalize_zero(x: f64) -> f64 {
    if x == 0.0 {
        0.0
    } else {
        x
    }
}

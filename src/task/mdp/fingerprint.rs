//! The task fingerprint: a stable hash of everything that defines a task.
//!
//! Teachers and students exchange it so that they never silently disagree about what state 7
//! means. It covers the name, the state count and labels, the action names, the start state and
//! every pair's action, expected reward and transitions (successor, probability bits, reward
//! bits), in the canonical order the builder stores them in. The result is the first 128 bits of
//! a SHA-256 digest as 32 hex digits.

use super::Mdp;
use sha2::{Digest, Sha256};

/// Version tag mixed into every fingerprint; bump it if the hashed content ever changes.
const TAG: &[u8] = b"policy-advice/mdp/v1";

pub(super) fn compute(m: &Mdp) -> String {
    let mut h = Sha256::new();
    h.update(TAG);
    let text = |h: &mut Sha256, s: &str| {
        h.update((s.len() as u64).to_le_bytes());
        h.update(s.as_bytes());
    };
    let num = |h: &mut Sha256, x: u64| h.update(x.to_le_bytes());
    text(&mut h, &m.name);
    num(&mut h, m.n_states() as u64);
    num(&mut h, m.n_actions as u64);
    num(&mut h, m.start as u64);
    for l in &m.labels {
        text(&mut h, l);
    }
    for a in &m.action_names {
        text(&mut h, a);
    }
    for s in 0..m.n_states() {
        for p in m.pairs(s) {
            num(&mut h, s as u64);
            num(&mut h, m.pair_action[p] as u64);
            num(&mut h, m.pair_reward[p].to_bits());
            let r = m.transition_range(p);
            num(&mut h, r.len() as u64);
            for i in r {
                num(&mut h, m.next[i] as u64);
                num(&mut h, m.prob[i].to_bits());
                num(&mut h, m.trans_reward[i].to_bits());
            }
        }
    }
    let digest = h.finalize();
    digest[..16].iter().map(|b| format!("{b:02x}")).collect()
}

//! Random sparse MDPs for benchmarks and scaling studies (`random-mdp:states=2000,actions=4,
//! successors=5,seed=1`).
//!
//! Every (s, a) has `successors` distinct next states: s+1 (mod S), which makes every policy's
//! chain irreducible (so the task is communicating and value iteration converges), plus
//! uniformly drawn others, with probabilities proportional to uniform weights in [0.1, 1).
//! Rewards r(s, a) are uniform in [-1, 0). Everything is drawn from the seed.

use crate::task::mdp::{Mdp, MdpBuilder};
use rand::{Rng, SeedableRng};

/// Build a random sparse MDP; `successors` is clamped to `1..=states`.
pub fn build(states: usize, actions: usize, successors: usize, seed: u64) -> Mdp {
    assert!(states >= 1 && actions >= 1, "a random MDP needs at least one state and one action");
    let k = successors.clamp(1, states);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let name = format!("random-mdp:states={states},actions={actions},successors={k},seed={seed}");
    let mut b = MdpBuilder::new(name, states, actions);
    let mut targets = Vec::with_capacity(k);
    let ok = "random MDP transitions are valid";
    for s in 0..states {
        for a in 0..actions {
            targets.clear();
            targets.push((s + 1) % states);
            while targets.len() < k {
                let t = rng.random_range(0..states);
                if !targets.contains(&t) {
                    targets.push(t);
                }
            }
            let weights: Vec<f64> = (0..k).map(|_| rng.random_range(0.1..1.0)).collect();
            let total: f64 = weights.iter().sum();
            for (&t, w) in targets.iter().zip(&weights) {
                b.transition(s, a, t, w / total, None).expect(ok);
            }
            b.reward(s, a, rng.random_range(-1.0..0.0)).expect(ok);
        }
    }
    b.build().expect(ok)
}

//! The combination lock of the paper's Figure 2 (after Whitehead 1991).
//!
//! States `0..=n`. In states `0..n` action `a` (id 0) moves s -> s+1 and action `b` (id 1)
//! resets to 0, both with reward -1. State n has only `a`: reward +1, it stays in n with
//! probability 0.9 and returns to 0 with probability 0.1. The optimal policy is `a` everywhere,
//! with gain (10 - n) / (n + 10).

use crate::task::mdp::{Mdp, MdpBuilder};

/// Default lock length.
pub const DEFAULT_N: usize = 10;

/// Build the combination lock with `n` + 1 states (`n >= 1`).
pub fn build(n: usize) -> Mdp {
    assert!(n >= 1, "the combination lock needs n >= 1");
    let mut b = MdpBuilder::new(format!("combination-lock:n={n}"), n + 1, 2);
    b.labels((0..=n).map(|s| format!("s{s}")).collect());
    b.action_names(vec!["a".into(), "b".into()]);
    let ok = "combination lock transitions are valid";
    for s in 0..n {
        b.transition(s, 0, s + 1, 1.0, None).expect(ok);
        b.reward(s, 0, -1.0).expect(ok);
        b.transition(s, 1, 0, 1.0, None).expect(ok);
        b.reward(s, 1, -1.0).expect(ok);
    }
    b.transition(n, 0, n, 0.9, None).expect(ok);
    b.transition(n, 0, 0, 0.1, None).expect(ok);
    b.reward(n, 0, 1.0).expect(ok);
    b.build().expect(ok)
}

/// The hand-computed optimal gain (10 - n) / (n + 10).
pub fn optimal_gain(n: usize) -> f64 {
    (10.0 - n as f64) / (n as f64 + 10.0)
}

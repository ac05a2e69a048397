//! The RL core checked against exact answers: hand-computed gains, known state counts,
//! shortest paths found by BFS over the built MDPs, JSON round trips and teacher orderings.

use policy_advice::task::domains::{self, combination_lock};
use policy_advice::task::mdp::json;
use policy_advice::task::policies::{Policy, PolicyKind};
use policy_advice::task::solver::{evaluate_deterministic, solve, SolveOptions};
use std::collections::VecDeque;

#[test]
fn long_locks_are_solved_by_exact_evaluation() {
    // Only the lock's last state branches (it stays with probability 0.9): the solver reduces the
    // optimal policy's chain to that state and solves it in a few sweeps, where relative value
    // iteration alone needs 11,813 sweeps at n = 200 and 691,803 at n = 1000.
    for n in [200, 1000] {
        let m = combination_lock::build(n);
        let sol = solve(&m, &opts()).unwrap();
        let exact = (10.0 - n as f64) / (n as f64 + 10.0);
        assert!((sol.gain - exact).abs() < 1e-9, "n = {n}: gain {} vs {exact}", sol.gain);
        assert!(sol.sweeps <= 5, "n = {n}: {} sweeps", sol.sweeps);
        assert!(sol.policy[..n].iter().all(|&a| a == 0), "n = {n}: action a everywhere");
        for s in 0..m.n_states() {
            let best = m.pairs(s).map(|p| sol.q[p]).fold(f64::NEG_INFINITY, f64::max);
            assert!((best - sol.bias[s]).abs() < 1e-7, "n = {n}, state {s}: {best} vs {}", sol.bias[s]);
        }
    }
    let m = combination_lock::build(200);
    let plain = solve(&m, &SolveOptions { exact_evaluations: 0, ..opts() }).unwrap();
    let fast = solve(&m, &opts()).unwrap();
    let worst = fast.q.iter().zip(&plain.q).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-6, "Q differs from plain relative value iteration's by {worst}");
    assert_eq!(fast.policy, plain.policy);
}

fn opts() -> SolveOptions {
    SolveOptions { epsilon: 1e-11, ..SolveOptions::default() }
}

#[test]
fn combination_lock_gain_is_hand_computed() {
    for n in [1, 3, 5, 10, 15, 20, 40] {
        let m = combination_lock::build(n);
        assert_eq!(m.n_states(), n + 1);
        assert_eq!(m.n_actions_in(n), 1, "the last state has only action a");
        let sol = solve(&m, &opts()).unwrap();
        let exact = combination_lock::optimal_gain(n);
        assert!((sol.gain - exact).abs() < 1e-9, "n={n}: {} vs {exact}", sol.gain);
        assert!(sol.policy.iter().all(|&a| a == 0), "optimal policy is `a` everywhere");
        let eval = evaluate_deterministic(&m, &sol.policy).unwrap();
        assert!((eval.start - exact).abs() < 1e-9);
    }
}

#[test]
fn grid_world_counts_and_gain() {
    let m = domains::load("grid-world").unwrap();
    assert_eq!(m.n_states(), 103);
    assert_eq!(m.n_actions(), 4);
    assert_eq!(m.label(m.start()), "(0,0)");
    let sol = solve(&m, &opts()).unwrap();
    assert!(sol.gain > -1.0 && sol.gain < 0.0, "gain {}", sol.gain);
    let eval = evaluate_deterministic(&m, &sol.policy).unwrap();
    assert!((eval.start - sol.gain).abs() < 1e-9, "{} vs {}", eval.start, sol.gain);
    assert!(eval.per_state.iter().all(|g| (g - sol.gain).abs() < 1e-9));
    // Expected reward: a step into the goal pays 0, so r(s,a) > -1 next to the goal only.
    let near_goal = (0..m.n_states()).filter(|&s| m.pairs(s).any(|p| m.pair_reward(p) > -1.0)).count();
    assert_eq!(near_goal, 2, "only (9,10) and (10,9) touch the goal");
    assert!(m.has_transition_rewards());
}

/// Shortest number of steps from the start to a transition paying +1, by BFS over the MDP.
fn shortest_to_reward(m: &policy_advice::task::mdp::Mdp) -> Option<usize> {
    let mut dist = vec![usize::MAX; m.n_states()];
    dist[m.start()] = 0;
    let mut q = VecDeque::from([m.start()]);
    while let Some(s) = q.pop_front() {
        for p in m.pairs(s) {
            for t in m.transitions(p) {
                if t.reward > 0.0 {
                    return Some(dist[s] + 1);
                }
                if dist[t.next] == usize::MAX {
                    dist[t.next] = dist[s] + 1;
                    q.push_back(t.next);
                }
            }
        }
    }
    None
}

#[test]
fn block_dude_level_1_counts() {
    let (m, a) = domains::block_dude_level("block-dude").unwrap();
    assert_eq!(a.configurations, 788);
    assert_eq!(a.dead_ends, 8);
    assert_eq!(a.states, 781);
    assert_eq!(a.dead_end_states, 2);
    assert_eq!(a.shortest_solution, Some(19));
    assert_eq!(m.n_states(), 781);
    assert_eq!(m.label(0), "agent=(15,1,east) holding=no blocks=(9,1),(13,1)");
    assert_eq!(shortest_to_reward(&m), Some(19));
    let sol = solve(&m, &opts()).unwrap();
    assert!((sol.gain - (-17.0 / 19.0)).abs() < 1e-9, "gain {}", sol.gain);
}

#[test]
fn json_round_trip_keeps_fingerprint() {
    for spec in ["combination-lock:n=7", "grid-world", "block-dude"] {
        let m = domains::load(spec).unwrap();
        let text = json::to_json_string(&m);
        let back = json::from_json_str(&text, "x").unwrap();
        assert_eq!(back.fingerprint(), m.fingerprint(), "{spec}");
        assert_eq!(back.n_transitions(), m.n_transitions());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("task.json");
        std::fs::write(&path, &text).unwrap();
        let loaded = domains::load(&format!("mdp:{}", path.display())).unwrap();
        assert_eq!(loaded.fingerprint(), m.fingerprint());
    }
    let a = domains::load("grid-world").unwrap();
    let b = domains::load("grid-world:p=0.7").unwrap();
    assert_ne!(a.fingerprint(), b.fingerprint());
}

#[test]
fn teacher_kinds_are_ordered_by_gain() {
    for spec in ["combination-lock", "grid-world", "block-dude"] {
        let m = domains::load(spec).unwrap();
        let sol = solve(&m, &opts()).unwrap();
        let gain = |kind: &str| {
            let p = Policy::build(&kind.parse::<PolicyKind>().unwrap(), &m, &sol).unwrap();
            evaluate_deterministic(&m, &p.actions).unwrap().start
        };
        let optimal = gain("optimal");
        assert!((optimal - sol.gain).abs() < 1e-9, "{spec}: optimal teacher {optimal} vs {}", sol.gain);
        let worst = gain("worst");
        for kind in ["random:1", "random:2", "random:3", "epsilon:0.1:4", "epsilon:0.5:5", "optimal"] {
            let g = gain(kind);
            assert!(g <= sol.gain + 1e-9, "{spec}: {kind} gain {g} exceeds optimal {}", sol.gain);
            assert!(worst <= g + 1e-9, "{spec}: worst {worst} above {kind} {g}");
        }
    }
}

#[test]
fn policy_files_are_checked() {
    let m = domains::load("combination-lock").unwrap();
    let other = domains::load("combination-lock:n=5").unwrap();
    let sol = solve(&m, &opts()).unwrap();
    let p = Policy::build(&PolicyKind::Worst, &m, &sol).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.json");
    std::fs::write(&path, p.to_json(&m)).unwrap();
    let back = Policy::load(&path, &m).unwrap();
    assert_eq!(back.actions, p.actions);
    let e = Policy::load(&path, &other).unwrap_err().to_string();
    assert!(e.contains("fingerprint: the policy is for task"), "{e}");
    std::fs::write(&path, format!(r#"{{"fingerprint": "{}", "policy": [0,0,0,0,0,0,0,0,0,0,1]}}"#, m.fingerprint()))
        .unwrap();
    let e = Policy::load(&path, &m).unwrap_err().to_string();
    assert!(e.ends_with("policy[10]: action 1 is not available in state 10"), "{e}");
    assert!("random:x".parse::<PolicyKind>().is_err());
    assert!("epsilon:2".parse::<PolicyKind>().is_err());
    assert_eq!("epsilon:0.25:3".parse::<PolicyKind>().unwrap().to_string(), "epsilon:0.25:3");
}

#[test]
fn exact_evaluation_leaves_the_paper_domains_solutions_alone() {
    // The teachers are built from Q*: the policy-iteration shortcut must not change them.
    for spec in ["combination-lock", "grid-world", "block-dude"] {
        let m = domains::load(spec).unwrap();
        let fast = solve(&m, &opts()).unwrap();
        let plain = solve(&m, &SolveOptions { exact_evaluations: 0, ..opts() }).unwrap();
        assert_eq!(fast.policy, plain.policy, "{spec}");
        assert!((fast.gain - plain.gain).abs() < 1e-9, "{spec}");
        let worst = |q: &[f64], r: &[f64]| q.iter().zip(r).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst(&fast.q, &plain.q) < 1e-6, "{spec}: Q differs by {}", worst(&fast.q, &plain.q));
        assert!(fast.sweeps <= plain.sweeps, "{spec}: {} vs {} sweeps", fast.sweeps, plain.sweeps);
    }
}

//! Criterion benchmark of REGAL.C's planner (span-constrained extended value iteration):
//! * one planning call, from a cold start, on each domain after 10,000 steps of REGAL.C's own
//!   data, at confidence scale 1 (the paper's radius) and 0.1;
//! * one sweep of the truncated operator (sort-and-shift inner maximisation) on random sparse
//!   MDPs of 500, 2,000 and 8,000 states (4 actions, 5 successors per pair, 200 visits of every
//!   pair, the confidence scale chosen so every size has the same radius 0.4), with its
//!   O(S) part (finding the best and worst states) and the O(nnz) preparation of the confidence set;
//! * one cold planning call per learner (REGAL.C, R-max, TSDE) after 10,000 steps of its own data.
//!
//! `cargo bench --bench regal`; the figures are in docs/learning.md.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use policy_advice::learn::baselines::regal::RegalRun;
use policy_advice::learn::baselines::{Horizon, Run};
use policy_advice::learn::regal::inner::extreme_states;
use policy_advice::learn::regal::{l1_radius, Counts, Planner, RegalConfig};
use policy_advice::task::domains;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

fn plan(c: &mut Criterion) {
    let mut group = c.benchmark_group("regal-plan");
    group.sample_size(20).measurement_time(Duration::from_secs(4));
    for spec in ["combination-lock", "grid-world", "block-dude"] {
        let m = Arc::new(domains::load(spec).unwrap());
        for scale in [1.0, 0.1] {
            let config = RegalConfig { confidence_scale: scale, ..RegalConfig::default() };
            let horizon = Horizon { iterations: 1, steps: 10_000, record_step_rewards: false };
            let mut run = RegalRun::new(m.clone(), config.clone(), horizon, 1).unwrap();
            run.next_iteration().unwrap();
            let counts = run.learner().counts().clone();
            let sweeps = Planner::new().plan(&m, &counts, &config).stats.sweeps;
            eprintln!(
                "{spec} scale {scale}: 10,000 steps, {} pairs tried, nnz {}, cold plan {sweeps} sweeps",
                counts.pairs_tried(),
                counts.nnz()
            );
            group.bench_function(BenchmarkId::new(format!("cold-scale-{scale}"), spec), |b| {
                b.iter(|| black_box(Planner::new().plan(&m, black_box(&counts), &config)))
            });
        }
    }
    group.finish();
}

/// One cold planning call per learner (the learner seam, issue 11) on each domain after 10,000
/// steps of that learner's own data alone: REGAL.C (paper radius), R-max (m = 16) and TSDE (one
/// posterior draw and its exact solve per call), so every learner's cost is a ratio to REGAL.C's
/// measured in the same run.
fn learners(c: &mut Criterion) {
    let mut group = c.benchmark_group("learner-plan");
    group.sample_size(20).measurement_time(Duration::from_secs(4));
    for spec in ["combination-lock", "grid-world", "block-dude"] {
        let m = Arc::new(domains::load(spec).unwrap());
        for learner in ["regal", "rmax:16", "tsde"] {
            let config = RegalConfig { optimism: learner.parse().unwrap(), ..RegalConfig::default() };
            let horizon = Horizon { iterations: 1, steps: 10_000, record_step_rewards: false };
            let mut run = RegalRun::new(m.clone(), config.clone(), horizon, 1).unwrap();
            run.next_iteration().unwrap();
            let counts = run.learner().counts().clone();
            let mut rng = policy_advice::task::seeding::rng(1, policy_advice::task::seeding::streams::POSTERIOR);
            let sweeps = Planner::new().plan_with(&m, &counts, &config, Some(&mut rng)).stats.sweeps;
            eprintln!(
                "{spec} {learner}: 10,000 steps, {} pairs tried, cold plan {sweeps} sweeps",
                counts.pairs_tried()
            );
            group.bench_function(BenchmarkId::new(learner.to_string(), spec), |b| {
                b.iter(|| black_box(Planner::new().plan_with(&m, black_box(&counts), &config, Some(&mut rng))))
            });
        }
    }
    group.finish();
}

fn sweep(c: &mut Criterion) {
    let mut group = c.benchmark_group("regal-sweep");
    group.sample_size(30).measurement_time(Duration::from_secs(4));
    for states in [500, 2000, 8000] {
        let m = domains::random_mdp::build(states, 4, 5, 1);
        let mut counts = Counts::new(&m);
        for p in 0..m.n_pairs() {
            for t in m.transitions(p).collect::<Vec<_>>() {
                for _ in 0..((t.prob * 200.0).round() as usize).max(1) {
                    counts.record(p, t.next, t.reward);
                }
            }
        }
        // The same radius (0.4) at every size, so only the size changes.
        let unit = l1_radius(states, 4, counts.total(), 0.8, counts.n(0), 1.0);
        let config = RegalConfig { confidence_scale: 0.4 / unit, ..RegalConfig::default() };
        let mut planner = Planner::new();
        planner.plan(&m, &counts, &config);
        let radius = planner.confidence_set(&counts, 0).1;
        eprintln!("random-mdp S={states}: nnz {}, pairs {}, radius of pair 0 = {radius:.3}", counts.nnz(), m.n_pairs());
        group.bench_function(BenchmarkId::new("sweep", states), |b| b.iter(|| black_box(planner.sweep(&m, 0.9))));
        let u: Vec<f64> = planner.values().to_vec();
        group.bench_function(BenchmarkId::new("extreme-states", states), |b| {
            b.iter(|| black_box(extreme_states(black_box(&u))))
        });
        group.bench_function(BenchmarkId::new("prepare", states), |b| {
            b.iter(|| planner.prepare(&m, black_box(&counts), &config))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    // No plots: criterion's plotting backend needs fonts a headless machine may not have.
    config = Criterion::default().without_plots();
    targets = plan, learners, sweep
}
criterion_main!(benches);

//! Criterion benchmark of the exact solver: one sweep and one full solve (to 1e-8) on the three
//! domains and on random sparse MDPs with 2,000, 20,000 and 200,000 states (4 actions and 5
//! successors per pair: nnz = 20 |S|), where the time per solve should grow about linearly in nnz.
//! Each task's solve work (full sweeps, partial evaluation sweeps, sweep-equivalents) is printed
//! before its timings.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use policy_advice::task::domains;
use policy_advice::task::solver::{solve, sweep, SolveOptions};
use std::hint::black_box;
use std::time::Duration;

const TASKS: [&str; 6] = [
    "combination-lock",
    "grid-world",
    "block-dude",
    "random-mdp:states=2000,actions=4,successors=5,seed=1",
    "random-mdp:states=20000,actions=4,successors=5,seed=1",
    "random-mdp:states=200000,actions=4,successors=5,seed=1",
];

fn bench(c: &mut Criterion) {
    let opts = SolveOptions { epsilon: 1e-8, ..SolveOptions::default() };
    let mut group = c.benchmark_group("solver");
    for spec in TASKS {
        let m = domains::load(spec).unwrap();
        let short = match spec.split_once("states=") {
            Some((_, rest)) => format!("random-{}", rest.split(',').next().unwrap()),
            None => spec.to_string(),
        };
        let large = m.n_states() >= 20_000;
        if large {
            group.sample_size(10).measurement_time(Duration::from_secs(8));
        } else {
            group.sample_size(100).measurement_time(Duration::from_secs(5));
        }
        let sol = solve(&m, &opts).unwrap();
        eprintln!(
            "{short}: {} states, nnz {}, {} full sweeps + {} evaluation sweeps = {:.1} sweep-equivalents",
            m.n_states(),
            m.n_transitions(),
            sol.sweeps,
            sol.evaluation_sweeps,
            sol.sweep_equivalents(&m)
        );
        let u: Vec<f64> = (0..m.n_states()).map(|s| (s % 7) as f64).collect();
        let mut out = vec![0.0; m.n_states()];
        let mut choice = vec![0; m.n_states()];
        group.bench_function(BenchmarkId::new("sweep", &short), |b| {
            b.iter(|| black_box(sweep(&m, 0.9, black_box(&u), &mut out, &mut choice)))
        });
        group.bench_function(BenchmarkId::new("solve-1e-8", &short), |b| {
            b.iter(|| black_box(solve(&m, &opts).unwrap()))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    // No plots: criterion's plotting backend needs fonts a headless machine may not have.
    config = Criterion::default().without_plots();
    targets = bench
}
criterion_main!(benches);

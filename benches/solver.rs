//! Criterion benchmark of the exact solver: one sweep and one full solve (to 1e-8) on the three
//! domains and on a random sparse MDP with 2000 states, 4 actions and 5 successors per pair.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use policy_advice::task::domains;
use policy_advice::task::solver::{solve, sweep, SolveOptions};
use std::hint::black_box;

const TASKS: [&str; 4] =
    ["combination-lock", "grid-world", "block-dude", "random-mdp:states=2000,actions=4,successors=5,seed=1"];

fn bench(c: &mut Criterion) {
    let opts = SolveOptions { epsilon: 1e-8, ..SolveOptions::default() };
    let mut group = c.benchmark_group("solver");
    for spec in TASKS {
        let m = domains::load(spec).unwrap();
        let short = spec.split(':').next().unwrap();
        let u: Vec<f64> = (0..m.n_states()).map(|s| (s % 7) as f64).collect();
        let mut out = vec![0.0; m.n_states()];
        let mut choice = vec![0; m.n_states()];
        group.bench_function(BenchmarkId::new("sweep", short), |b| {
            b.iter(|| black_box(sweep(&m, 0.9, black_box(&u), &mut out, &mut choice)))
        });
        group
            .bench_function(BenchmarkId::new("solve-1e-8", short), |b| b.iter(|| black_box(solve(&m, &opts).unwrap())));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

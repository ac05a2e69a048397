//! Mutation fuzzing of everything a teacher or a student reads from disk: exported task files,
//! ledgers (real redb files) and mixing-run checkpoints, each truncated, byte-flipped,
//! overwritten or with a field edited. Every mutated input must give an error or a valid result:
//! no panic, no abort, no hang. Deterministic (fixed proptest seeds); `FUZZ_CASES=N` raises the
//! number of cases per target for release checks (`scripts/fuzz.sh`).

use policy_advice::learn::advisor::LocalAdvisor;
use policy_advice::learn::mixing::{MixingConfig, MixingRun};
use policy_advice::task::mdp::{json, Mdp};
use policy_advice::task::policies::{Policy, PolicyKind};
use policy_advice::task::solver::{solve, SolveOptions};
use policy_advice::teacher::ledger::{Ledger, LedgerMeta, LedgerOptions};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Cases per target: 256 in `cargo test`, `FUZZ_CASES` for longer runs.
fn cases(default: u32) -> u32 {
    std::env::var("FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn runner(cases: u32, seed: u8) -> TestRunner {
    let config = Config { cases, failure_persistence: None, max_shrink_iters: 256, ..Config::default() };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]))
}

/// One mutation of a byte string.
#[derive(Clone, Debug)]
enum Mutation {
    /// Keep the first fraction of the bytes.
    Truncate(f64),
    /// XOR one byte.
    Flip(f64, u8),
    /// Overwrite a run of bytes with one value.
    Overwrite(f64, usize, u8),
    /// Replace the n-th number in the text with a hostile one.
    Number(usize, &'static str),
}

const HOSTILE: &[&str] = &[
    "18446744073709551615",
    "9223372036854775808",
    "1000000000000",
    "100000000",
    "4294967296",
    "-1",
    "0",
    "99",
    "1e308",
    "-1e308",
    "1.7976931348623157e308",
    "5e-324",
    "0.5",
    "1e6",
    "\"x\"",
    "null",
    "[]",
];

fn mutation() -> impl Strategy<Value = Mutation> {
    // Field edits most often: they keep the text parseable and so reach the checks behind the parser.
    prop_oneof![
        1 => (0.0..1.0f64).prop_map(Mutation::Truncate),
        2 => (0.0..1.0f64, 1..=255u8).prop_map(|(at, x)| Mutation::Flip(at, x)),
        1 => (0.0..1.0f64, 1..4096usize, any::<u8>()).prop_map(|(at, n, b)| Mutation::Overwrite(at, n, b)),
        8 => (0..4000usize, proptest::sample::select(HOSTILE)).prop_map(|(n, v)| Mutation::Number(n, v)),
    ]
}

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    proptest::collection::vec(mutation(), 1..3)
}

fn apply(bytes: &[u8], ms: &[Mutation]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for m in ms {
        let at = |f: f64, len: usize| ((f * len as f64) as usize).min(len.saturating_sub(1));
        match *m {
            Mutation::Truncate(f) => b.truncate((f * b.len() as f64) as usize),
            Mutation::Flip(f, x) if !b.is_empty() => {
                let i = at(f, b.len());
                b[i] ^= x;
            }
            Mutation::Overwrite(f, n, v) if !b.is_empty() => {
                let i = at(f, b.len());
                let end = (i + n).min(b.len());
                b[i..end].fill(v);
            }
            Mutation::Number(n, v) => {
                let text = String::from_utf8_lossy(&b).into_owned();
                let mut spans = Vec::new();
                let mut start = None;
                for (i, c) in text.char_indices() {
                    let num = c.is_ascii_digit() || c == '.' || c == '-' || c == 'e';
                    match (num, start) {
                        (true, None) => start = Some(i),
                        (false, Some(s)) => {
                            spans.push((s, i));
                            start = None;
                        }
                        _ => {}
                    }
                }
                if let Some(&(s, e)) = spans.get(n % spans.len().max(1)) {
                    b = format!("{}{v}{}", &text[..s], &text[e..]).into_bytes();
                }
            }
            _ => {}
        }
    }
    b
}

/// Run `f`; a panic fails the case with `what`, and so does taking longer than `LIMIT`.
fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> Result<T, TestCaseError> {
    const LIMIT: Duration = Duration::from_secs(10);
    let started = Instant::now();
    let r = catch_unwind(AssertUnwindSafe(f)).map_err(|p| {
        let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
        TestCaseError::fail(format!("{what} panicked: {msg:?}"))
    })?;
    if started.elapsed() > LIMIT {
        return Err(TestCaseError::fail(format!("{what} took {:?}", started.elapsed())));
    }
    Ok(r)
}

/// Counts printed at the end of each target (the docs quote them).
#[derive(Default, Debug)]
struct Tally {
    cases: u32,
    refused: u32,
    accepted: u32,
}

fn report(target: &str, t: &Tally, started: Instant) {
    println!(
        "fuzz {target}: {} cases, {} refused with an error, {} accepted, 0 panics, in {:?}",
        t.cases,
        t.refused,
        t.accepted,
        started.elapsed()
    );
}

#[test]
fn mutated_task_files_never_panic() {
    let mut bases = Vec::new();
    for spec in ["combination-lock:n=4", "grid-world", "random-mdp:states=30,actions=3,successors=3,seed=2"] {
        bases.push(json::to_json_string(&policy_advice::task::domains::load(spec).unwrap()).into_bytes());
    }
    let tally = std::cell::RefCell::new(Tally::default());
    let started = Instant::now();
    runner(cases(256), 1)
        .run(&(0..bases.len(), mutations()), |(base, ms)| {
            let text = apply(&bases[base], &ms);
            let text = String::from_utf8_lossy(&text);
            let loaded = no_panic("from_json_str", || json::from_json_str(&text, "fuzz"))?;
            let mut t = tally.borrow_mut();
            t.cases += 1;
            match loaded {
                Err(e) => {
                    t.refused += 1;
                    prop_assert!(e.to_string().len() < 4096, "a long error: {} bytes", e.to_string().len());
                }
                Ok(m) => {
                    t.accepted += 1;
                    let opts = SolveOptions { max_sweeps: 20_000, ..SolveOptions::default() };
                    if let Ok(sol) = no_panic("solve", || solve(&m, &opts))? {
                        prop_assert!(sol.gain.is_finite());
                        no_panic("policy", || Policy::build(&PolicyKind::Optimal, &m, &sol))?.unwrap();
                    }
                }
            }
            Ok(())
        })
        .unwrap();
    report("task files", &tally.borrow(), started);
}

#[test]
fn mutated_ledgers_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let original = dir.path().join("original.redb");
    let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let l = Arc::new(Ledger::open(&original, &meta, 8, LedgerOptions::default()).unwrap());
        for s in 0..200 {
            l.charge(&format!("student-{s}"), (0..8).map(|x| (x, (s % 3) as u32)).collect()).await.unwrap();
        }
        l.close_async().await;
    });
    let bytes = std::fs::read(&original).unwrap();
    let path = dir.path().join("mutated.redb");
    let shown = path.display().to_string();
    let tally = std::cell::RefCell::new(Tally::default());
    let started = Instant::now();
    runner(cases(96), 2)
        .run(&mutations(), |ms| {
            std::fs::write(&path, apply(&bytes, &ms)).unwrap();
            let opened = no_panic("Ledger::open", || Ledger::open(&path, &meta, 8, LedgerOptions::default()))?;
            let mut t = tally.borrow_mut();
            t.cases += 1;
            match opened {
                Err(e) => {
                    t.refused += 1;
                    prop_assert!(e.to_string().contains(&shown), "the error names the file: {e}");
                    prop_assert!(e.to_string().len() < 1024, "a long error: {e}");
                }
                Ok(l) => {
                    t.accepted += 1;
                    // Whatever it loaded is consistent: no student holds more than its budget, and
                    // the writer takes (or cleanly refuses) a new charge.
                    let l = Arc::new(l);
                    for s in 0..200 {
                        let spent = l.spent(&format!("student-{s}"));
                        prop_assert!(spent <= 8, "student {} spent {}", s, spent);
                    }
                    let r = no_panic("charge", || rt.block_on(l.charge("new", vec![(1, 0)])))?;
                    if let Ok(out) = r {
                        prop_assert_eq!(out.len(), 1);
                    }
                    rt.block_on(l.close_async());
                }
            }
            Ok(())
        })
        .unwrap();
    report("ledgers", &tally.borrow(), started);
}

/// A mixing run's state after `iterations` iterations on the lock with 3 optimal teachers.
fn checkpoint(m: &Arc<Mdp>, iterations: usize) -> String {
    let sol = solve(m, &SolveOptions::default()).unwrap();
    let policy = Policy::build(&PolicyKind::Optimal, m, &sol).unwrap();
    let config = MixingConfig { iterations: iterations + 2, steps: 300, ..MixingConfig::default() };
    let mut run = MixingRun::new(Arc::clone(m), config, 7).unwrap();
    let mut advisor = LocalAdvisor::new(&[policy.clone(), policy.clone(), policy], m.n_states() as u64);
    for _ in 0..iterations {
        run.run_iteration(&mut advisor).unwrap();
    }
    run.to_json()
}

#[test]
fn mutated_checkpoints_never_panic() {
    let m = Arc::new(policy_advice::task::domains::load("combination-lock:n=6").unwrap());
    let sol = solve(&m, &SolveOptions::default()).unwrap();
    let policy = Policy::build(&PolicyKind::Optimal, &m, &sol).unwrap();
    let bases = [checkpoint(&m, 1).into_bytes(), checkpoint(&m, 3).into_bytes()];
    let tally = std::cell::RefCell::new(Tally::default());
    let started = Instant::now();
    runner(cases(256), 3)
        .run(&(0..bases.len(), mutations()), |(base, ms)| {
            let text = String::from_utf8_lossy(&apply(&bases[base], &ms)).into_owned();
            let resumed = no_panic("from_json", || MixingRun::from_json(Arc::clone(&m), &text))?;
            let mut t = tally.borrow_mut();
            t.cases += 1;
            match resumed {
                Err(_) => t.refused += 1,
                Ok(mut run) => {
                    t.accepted += 1;
                    // An accepted state is one the run can continue from (for one iteration, when
                    // an edit left the settings small enough to run one quickly).
                    let config = &run.state().config;
                    if config.steps <= 10_000 && config.regal.max_sweeps <= 1_000_000 {
                        let mut advisor = LocalAdvisor::new(std::slice::from_ref(&policy), 7);
                        no_panic("run_iteration", || run.run_iteration(&mut advisor))?.ok();
                    }
                }
            }
            Ok(())
        })
        .unwrap();
    report("checkpoints", &tally.borrow(), started);
}

/// The checkpoint edits, each refused with the reason.
#[test]
fn edited_checkpoints_are_refused_with_the_reason() {
    let m = Arc::new(policy_advice::task::domains::load("combination-lock:n=3").unwrap());
    let text = checkpoint(&m, 2);
    assert!(MixingRun::from_json(Arc::clone(&m), &text).is_ok());
    // Edit the value after the `nth` occurrence of `key` (text edits: the RNG state holds 128-bit
    // integers that a JSON value round trip would not keep).
    let edit = |key: &str, nth: usize, value: &str| {
        let at = text.match_indices(key).nth(nth).expect("key present").0 + key.len();
        let end = at + text[at..].find([',', '}']).unwrap();
        let edited = format!("{}{value}{}", &text[..at], &text[end..]);
        MixingRun::from_json(Arc::clone(&m), &edited).map(|_| ()).expect_err("refused").to_string()
    };
    let e = edit("\"completed\":", 0, "1");
    assert!(e.contains("iterations completed"), "{e}");
    let e = edit("\"cumulative_steps\":", 1, "7");
    assert!(e.contains("does not follow from the ones before"), "{e}");
    let e = edit("{\"Advice\":", 0, "99");
    assert!(e.contains("action 99"), "{e}");
    let e = edit("\"total\":", 0, "5");
    assert!(e.contains("counts"), "{e}");
    let states = text.match_indices("\"state\":").count();
    let e = edit("\"state\":", states - 1, "1000000");
    assert!(e.contains("current state 1000000"), "{e}");
}

//! Replicas of one logical teacher over a shared PostgreSQL ledger, against a real PostgreSQL
//! server started for each test (tests/common's `postgres`: initdb in a temp folder, a unix
//! socket, stopped at the end): one budget for all replicas under 64 racing students, failover
//! of the student between replicas when one is SIGKILLed, and a database that goes away and
//! comes back.

mod common;

use common::{ask, client_of, fingerprint, postgres, spawn_teacher, start, wait_health};
use policy_advice::learn::advisor::Reply;
use policy_advice::student::remote::{RemoteAdvisor, RemoteOptions};
use policy_advice::task::policies::PolicyKind;
use policy_advice::teacher::ledger::{Ledger, LedgerError, LedgerMeta, LedgerOptions};
use policy_advice::teacher::proto::v1::{BudgetRequest, DescribeRequest};
use policy_advice::teacher::{BudgetSpec, TeacherConfig};
use rand::{Rng, SeedableRng};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

const DOMAIN: &str = "combination-lock:n=30";

fn replica(url: &str, budget: u64, id: Option<&str>) -> TeacherConfig {
    let mut c = TeacherConfig::new(DOMAIN, PolicyKind::Optimal, PathBuf::from(url));
    c.budget = BudgetSpec::Fixed(budget);
    c.ledger_options.teacher_id = id.map(str::to_string);
    c.ledger_options.retry_interval = Duration::from_millis(50);
    c
}

/// 3 replicas of one teacher, 64 concurrent clients (16 students, 4 clients each) asking random
/// states of random replicas: no budget exceeded, no pair charged twice, one action per pair,
/// every re-ask free and the same on every replica, every replica's Budget the database's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_share_one_budget_under_64_racing_students() {
    let dir = tempfile::tempdir().unwrap();
    let Some(db) = postgres(dir.path(), "replicas_share_one_budget_under_64_racing_students") else { return };
    let url = db.url();
    const BUDGET: u64 = 12;
    // Started at once: their schema set-up races too.
    let replicas =
        futures_util::future::join_all((0..3).map(|_| start(replica(&url, BUDGET, Some("lock-optimal"))))).await;
    let mut clients = Vec::new();
    for r in &replicas {
        clients.push(r.client().await);
    }
    let fp = fingerprint(&mut clients[0]).await;
    for c in &mut clients {
        let d = c.describe(DescribeRequest {}).await.unwrap().into_inner();
        assert_eq!(d.teacher_id, "lock-optimal");
    }
    let mut tasks = Vec::new();
    for k in 0..64u64 {
        let clients = clients.clone();
        let fp = fp.clone();
        tasks.push(tokio::spawn(async move {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(k);
            let student = format!("s{}", k % 16);
            let mut seen = Vec::new();
            for _ in 0..30 {
                let state = rng.random_range(0..31u64);
                let mut c = clients[rng.random_range(0..3usize)].clone();
                match c.advise(ask(&student, &fp, state)).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        seen.push((student.clone(), state, Some((r.action, r.charged))));
                    }
                    Err(s) if s.code() == Code::ResourceExhausted => seen.push((student.clone(), state, None)),
                    Err(s) => panic!("unexpected error: {s:?}"),
                }
            }
            seen
        }));
    }
    let mut charged: HashMap<String, u64> = HashMap::new();
    let mut charged_pairs: HashSet<(String, u64)> = HashSet::new();
    let mut actions: HashMap<(String, u64), u32> = HashMap::new();
    let mut refused: HashSet<String> = HashSet::new();
    for t in tasks {
        for (student, state, r) in t.await.unwrap() {
            match r {
                Some((action, was_charged)) => {
                    let a = *actions.entry((student.clone(), state)).or_insert(action);
                    assert_eq!(a, action, "{student} state {state}: two actions");
                    if was_charged {
                        assert!(
                            charged_pairs.insert((student.clone(), state)),
                            "{student} state {state} charged twice"
                        );
                        *charged.entry(student.clone()).or_default() += 1;
                    }
                }
                None => {
                    refused.insert(student);
                }
            }
        }
    }
    assert_eq!(charged_pairs.len(), actions.len(), "every answered pair was charged exactly once");
    for s in 0..16 {
        let student = format!("s{s}");
        let n = charged.get(&student).copied().unwrap_or(0);
        assert!(n <= BUDGET, "{student}: {n} charges, budget {BUDGET}");
        if refused.contains(&student) {
            assert_eq!(n, BUDGET, "{student} was refused before its budget was spent");
        }
    }
    assert!(!refused.is_empty(), "30 random asks of 31 states exhaust a budget of 12: the test must reach the limit");
    // Every replica: re-asks free and the same, Budget from the database.
    for c in &mut clients {
        for ((student, state), action) in &actions {
            let r = c.advise(ask(student, &fp, *state)).await.unwrap().into_inner();
            assert_eq!((r.action, r.charged), (*action, false), "{student} state {state}");
        }
        for s in 0..16 {
            let student = format!("s{s}");
            let b = c.budget(BudgetRequest { student_id: student.clone() }).await.unwrap().into_inner();
            assert_eq!(b.spent, charged.get(&student).copied().unwrap_or(0), "{student}");
            assert_eq!(b.total, BUDGET);
        }
    }
    for r in replicas {
        r.stop().await;
    }
}

/// A student with 3 replicas of one teacher (default teacher id, shared ledger) and one other
/// teacher (its own redb ledger): two votes per round; the replica answering is SIGKILLed
/// between rounds and the next round fails over to another replica with no lost vote, re-asks
/// free and unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_replica_fails_over_without_losing_a_vote() {
    let dir = tempfile::tempdir().unwrap();
    let Some(db) = postgres(&dir.path().join("pg"), "a_killed_replica_fails_over_without_losing_a_vote") else {
        return;
    };
    let url = db.url();
    let args = ["--domain", DOMAIN, "--ledger", url.as_str(), "--budget", "100"];
    let mut replicas = Vec::new();
    for _ in 0..3 {
        replicas.push(spawn_teacher(&args, &[]).await);
    }
    let redb = dir.path().join("other.redb");
    let other = spawn_teacher(&["--domain", DOMAIN, "--ledger", redb.to_str().unwrap(), "--budget", "100"], &[]).await;
    let mut ids = Vec::new();
    for b in replicas.iter().chain([&other]) {
        ids.push(client_of(&b.url(), None).await.describe(DescribeRequest {}).await.unwrap().into_inner().teacher_id);
    }
    assert!(ids[0].starts_with("pg-") && ids[0] == ids[1] && ids[1] == ids[2], "{ids:?}");
    assert!(ids[3].starts_with("redb-"), "{ids:?}");

    let mdp = policy_advice::task::domains::load(DOMAIN).unwrap();
    let mut addrs: Vec<String> = replicas.iter().map(|b| b.url()).collect();
    addrs.push(other.url());
    let options = RemoteOptions {
        student_id: "failover".into(),
        // A liveness bound: every round below is answered well before it.
        deadline: Duration::from_secs(10),
        ..RemoteOptions::default()
    };
    let mut advisor = RemoteAdvisor::connect(&addrs, mdp.name(), mdp.fingerprint(), options).await.unwrap();
    // One round: exactly one replica and the other teacher vote; the answering replica's slot.
    let vote = |replies: &[Reply], state: usize, expect_charged: Option<bool>| -> (usize, usize) {
        let answering: Vec<usize> = (0..3).filter(|&i| matches!(replies[i], Reply::Action { .. })).collect();
        assert_eq!(answering.len(), 1, "state {state}: one vote from the replicated teacher, got {replies:?}");
        let Reply::Action { action, charged } = replies[answering[0]] else { unreachable!() };
        assert!(matches!(replies[3], Reply::Action { .. }), "state {state}: the other teacher votes: {replies:?}");
        if let Some(c) = expect_charged {
            assert_eq!(charged, c, "state {state}");
        }
        (answering[0], action)
    };
    let mut given = HashMap::new();
    let mut last = 0;
    for state in 0..10 {
        let replies = advisor.ask_round(state).await;
        let (slot, action) = vote(&replies, state, Some(true));
        given.insert(state, action);
        last = slot;
    }
    // SIGKILL the replica that answered last (the one asked first next round).
    replicas[last].process.signal(libc::SIGKILL);
    let _ = replicas[last].process.wait().await;
    for state in 0..20 {
        let replies = advisor.ask_round(state).await;
        let (slot, action) = vote(&replies, state, Some(state >= 10));
        assert_ne!(slot, last, "the killed replica cannot answer");
        match given.get(&state) {
            Some(&a) => assert_eq!(a, action, "state {state}: re-ask on another replica"),
            None => {
                given.insert(state, action);
            }
        }
    }
    let status = advisor.status();
    assert!(status[last].failures >= 1 && !status[last].alive, "{:?}", status[last]);
    assert_eq!(status.iter().map(|s| s.answers).sum::<u64>(), 60, "30 rounds, two votes each: {status:?}");
    // The replicas' shared ledger holds exactly the 20 charges.
    let alive = (0..3).find(|&i| i != last).unwrap();
    let b = client_of(&replicas[alive].url(), None)
        .await
        .budget(BudgetRequest { student_id: "failover".into() })
        .await
        .unwrap();
    assert_eq!(b.into_inner().spent, 20);
    drop(advisor);
}

/// The database stops: health NOT_SERVING, new charges refused with an error naming the ledger,
/// recorded pairs still answered; it comes back: SERVING again, and every acknowledged charge is
/// there (seen by a fresh replica with an empty cache).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_database_is_not_serving_and_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let Some(mut db) = postgres(dir.path(), "a_stopped_database_is_not_serving_and_loses_nothing_acknowledged") else {
        return;
    };
    let url = db.url();
    let t = start(replica(&url, 20, None)).await;
    let mut c = t.client().await;
    let fp = fingerprint(&mut c).await;
    let mut acked = HashMap::new();
    for state in 0..6 {
        let r = c.advise(ask("s", &fp, state)).await.unwrap().into_inner();
        assert!(r.charged);
        acked.insert(state, r.action);
    }
    db.stop().unwrap();
    wait_health(&t.url(), ServingStatus::NotServing).await;
    let e = c.advise(ask("s", &fp, 6)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(e.message().contains("cannot record charges now") && e.message().contains("postgresql://"), "{e:?}");
    let r = c.advise(ask("s", &fp, 0)).await.unwrap().into_inner();
    assert_eq!((r.action, r.charged), (acked[&0], false), "a recorded pair is still answered");
    let e = c.budget(BudgetRequest { student_id: "s".into() }).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");

    db.resume().unwrap();
    wait_health(&t.url(), ServingStatus::Serving).await;
    let r = c.advise(ask("s", &fp, 6)).await.unwrap().into_inner();
    assert!(r.charged);
    acked.insert(6, r.action);
    t.stop().await;
    // A fresh replica (empty cache) finds every acknowledged charge.
    let fresh = start(replica(&url, 20, None)).await;
    let mut c = fresh.client().await;
    for (&state, &action) in &acked {
        let r = c.advise(ask("s", &fp, state)).await.unwrap().into_inner();
        assert_eq!((r.action, r.charged), (action, false), "state {state}");
    }
    let b = c.budget(BudgetRequest { student_id: "s".into() }).await.unwrap().into_inner();
    assert_eq!(b.spent, 7);
    fresh.stop().await;
}

fn open(url: &str, meta: &LedgerMeta, budget: u64, options: LedgerOptions) -> Result<Ledger, LedgerError> {
    Ledger::open_location(Path::new(url), meta, budget, options)
}

/// A teacher id is bound to its task, policy and budget as a redb file is; a bad URL or an
/// unreachable server is a clear error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_teacher_id_is_bound_to_its_task_policy_and_budget() {
    let dir = tempfile::tempdir().unwrap();
    let Some(mut db) = postgres(dir.path(), "a_teacher_id_is_bound_to_its_task_policy_and_budget") else { return };
    let url = db.url();
    let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
    let id = |s: &str| LedgerOptions { teacher_id: Some(s.into()), ..LedgerOptions::default() };
    let u = url.clone();
    let (m, o) = (meta.clone(), id("t1"));
    let l = std::sync::Arc::new(tokio::task::spawn_blocking(move || open(&u, &m, 3, o)).await.unwrap().unwrap());
    assert_eq!(l.teacher_id(), "t1");
    let out = l.charge("s", vec![(1, 0), (2, 1), (1, 1), (3, 0), (4, 0)]).await.unwrap();
    use policy_advice::teacher::ledger::ChargeOutcome::*;
    assert_eq!(
        out,
        vec![
            Charged { action: 0, left: 2 },
            Charged { action: 1, left: 1 },
            Recorded { action: 0, left: 1 },
            Charged { action: 0, left: 0 },
            Exhausted { budget: 3, spent: 3 },
        ]
    );
    l.close_async().await;
    let cases: Vec<(LedgerMeta, u64, LedgerOptions, &str)> = vec![
        (LedgerMeta { policy: "worst".into(), ..meta.clone() }, 3, id("t1"), "policy \"optimal\""),
        (LedgerMeta { fingerprint: "other".into(), ..meta.clone() }, 3, id("t1"), "task fingerprint \"fp\""),
        (meta.clone(), 5, id("t1"), "budget of 3 queries per student"),
        (meta.clone(), 3, id("bad id"), "character ' ' is not allowed"),
    ];
    for (m, budget, o, needle) in cases {
        let u = url.clone();
        let e = tokio::task::spawn_blocking(move || open(&u, &m, budget, o)).await.unwrap().unwrap_err().to_string();
        assert!(e.contains(needle) && e.contains("postgresql://"), "{needle}: {e}");
    }
    // Another id on the same database is another teacher; a recorded budget change is accepted.
    let u = url.clone();
    let (m, o) = (meta.clone(), LedgerOptions { budget_change: true, ..id("t1") });
    let l = std::sync::Arc::new(tokio::task::spawn_blocking(move || open(&u, &m, 5, o)).await.unwrap().unwrap());
    assert_eq!(l.spent_now("s").await.unwrap(), 3);
    assert_eq!(l.charge("s", vec![(9, 1)]).await.unwrap(), vec![Charged { action: 1, left: 1 }]);
    l.close_async().await;
    let e =
        tokio::task::spawn_blocking(move || open("postgresql://nobody@/x?host=/nonexistent-dir", &meta, 3, id("t")))
            .await
            .unwrap()
            .unwrap_err()
            .to_string();
    assert!(e.contains("postgresql://nobody@/x"), "{e}");
    db.stop().unwrap();
}

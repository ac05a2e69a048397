//! The real `teacher` binary under load, killed with SIGKILL and restarted on the same ledger:
//! every charge whose reply reached a client is still recorded, and retrying everything never
//! charges a pair twice.

mod common;

use common::{ask, client_of, fingerprint, spawn_teacher};
use policy_advice::teacher::proto::v1::BudgetRequest;
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

const STUDENTS: u64 = 8;
const STATES: u64 = 100; // combination-lock:n=99
const CLIENTS: u64 = 32;
const KILL_AFTER: usize = 400; // replies received before the SIGKILL

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_under_load_loses_no_answered_charge_and_retries_are_free() {
    let dir = tempfile::tempdir().unwrap();
    let ledger = dir.path().join("ledger.redb");
    let ledger = ledger.to_str().unwrap();
    let args = ["--domain", "combination-lock:n=99", "--budget", "states", "--ledger", ledger];

    let mut teacher = spawn_teacher(&args, &[]).await;
    let fp = fingerprint(&mut client_of(&teacher.url(), None).await).await;

    // 32 clients on their own connections; client c asks student c % 8 the states s with
    // s % 4 == c / 8, so every (student, state) pair is asked by exactly one client.
    let received: Arc<Mutex<HashMap<(u64, u64), u32>>> = Arc::default();
    let attempted: Arc<Mutex<HashSet<(u64, u64)>>> = Arc::default();
    let count = Arc::new(AtomicUsize::new(0));
    let (kill_tx, kill_rx) = tokio::sync::oneshot::channel::<()>();
    let kill_tx = Arc::new(Mutex::new(Some(kill_tx)));
    let mut tasks = Vec::new();
    for c in 0..CLIENTS {
        let mut client = client_of(&teacher.url(), None).await;
        let (fp, received, attempted, count, kill_tx) =
            (fp.clone(), received.clone(), attempted.clone(), count.clone(), kill_tx.clone());
        tasks.push(tokio::spawn(async move {
            let student = c % STUDENTS;
            for state in (0..STATES).filter(|s| s % 4 == c / STUDENTS) {
                attempted.lock().unwrap().insert((student, state));
                match client.advise(ask(&format!("s{student}"), &fp, state)).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        assert!(r.charged, "a fresh pair must be charged");
                        received.lock().unwrap().insert((student, state), r.action);
                        if count.fetch_add(1, Ordering::SeqCst) + 1 == KILL_AFTER {
                            if let Some(tx) = kill_tx.lock().unwrap().take() {
                                let _ = tx.send(());
                            }
                        }
                    }
                    Err(_) => return, // the teacher is gone
                }
            }
        }));
    }
    kill_rx.await.unwrap();
    teacher.process.signal(libc::SIGKILL);
    let status = teacher.process.wait().await.unwrap();
    assert!(!status.success(), "the teacher was killed: {status:?}");
    for t in tasks {
        t.await.unwrap();
    }
    let received = received.lock().unwrap().clone();
    let attempted = attempted.lock().unwrap().clone();
    assert!(received.len() >= KILL_AFTER, "{} replies", received.len());
    assert!(
        attempted.len() < (STUDENTS * STATES) as usize,
        "the kill must land mid-load ({} of {} pairs attempted)",
        attempted.len(),
        STUDENTS * STATES
    );

    // Restart on the same ledger.
    let mut teacher = spawn_teacher(&args, &[]).await;
    let mut client = client_of(&teacher.url(), None).await;
    for student in 0..STUDENTS {
        let b = client.budget(BudgetRequest { student_id: format!("s{student}") }).await.unwrap().into_inner();
        let got = received.keys().filter(|k| k.0 == student).count() as u64;
        let tried = attempted.iter().filter(|k| k.0 == student).count() as u64;
        // Every answered charge is recorded; nothing that was never asked is.
        assert!(
            got <= b.spent && b.spent <= tried,
            "student {student}: {got} answered, {} recorded, {tried} asked",
            b.spent
        );
    }
    // Answered pairs: the same action, not charged again.
    for (&(student, state), &action) in &received {
        let r = client.advise(ask(&format!("s{student}"), &fp, state)).await.unwrap().into_inner();
        assert_eq!((r.action, r.charged), (action, false), "s{student} state {state}");
    }
    // Retry everything (the pairs in flight at the kill included) and finish the rest: each pair is
    // charged at most once, so every student ends with exactly |S| charges.
    let mut newly_charged = 0;
    for student in 0..STUDENTS {
        for state in 0..STATES {
            let r = client.advise(ask(&format!("s{student}"), &fp, state)).await.unwrap().into_inner();
            if r.charged {
                newly_charged += 1;
                assert!(!received.contains_key(&(student, state)), "s{student} state {state} charged twice");
            }
        }
        let b = client.budget(BudgetRequest { student_id: format!("s{student}") }).await.unwrap().into_inner();
        assert_eq!((b.spent, b.left), (STATES, 0), "student {student}");
    }
    assert!(newly_charged <= STUDENTS * STATES - received.len() as u64);

    // SIGTERM: a clean exit with the ledger closed.
    drop(client);
    teacher.process.signal(libc::SIGTERM);
    let status = teacher.process.wait().await.unwrap();
    assert!(status.success(), "{status:?}");
}

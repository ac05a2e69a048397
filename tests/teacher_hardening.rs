//! A teacher under hostile or failing conditions, over real sockets on 127.0.0.1:0 with a real
//! redb ledger: idle streams, a failing disk (fault injection, and a real full tmpfs when the
//! test may mount one), damaged and empty ledgers, a changed budget, oversized client strings.

mod common;

use common::{ask, fingerprint, start, wait_health, LIVE};
use policy_advice::task::policies::PolicyKind;
use policy_advice::teacher::ledger::{FaultSwitch, Ledger, LedgerMeta, LedgerOptions};
use policy_advice::teacher::proto::v1::{AdviseBatchRequest, AdviseRequest, BudgetRequest};
use policy_advice::teacher::{BudgetSpec, Teacher, TeacherConfig};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

fn config(dir: &tempfile::TempDir, domain: &str) -> TeacherConfig {
    TeacherConfig::new(domain, PolicyKind::Optimal, dir.path().join("ledger.redb"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_streams_do_not_starve_a_bystander() {
    let dir = tempfile::tempdir().unwrap();
    // Default limits: 1,024 concurrency slots, 256 streams per connection.
    let t = start(config(&dir, "combination-lock:n=5")).await;
    let mut bystander = t.client().await;
    let fp = fingerprint(&mut bystander).await;

    // 1,024 AdviseStreams over 4 connections, opened and never sent on.
    let mut senders = Vec::new();
    let mut streams = Vec::new();
    let opening = async {
        for _ in 0..4 {
            let c = t.client().await;
            for _ in 0..256 {
                let (tx, rx) = tokio::sync::mpsc::channel::<AdviseRequest>(1);
                let mut c = c.clone();
                streams.push(tokio::spawn(async move {
                    c.advise_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.map(|r| r.into_inner())
                }));
                senders.push(tx);
            }
        }
        let mut open = Vec::new();
        for s in streams.drain(..) {
            open.push(s.await.unwrap().expect("stream opened"));
        }
        open
    };
    let open = tokio::time::timeout(Duration::from_secs(60), opening).await.expect("1,024 streams open");
    assert_eq!(open.len(), 1024);

    // A bystander on its own connection still gets Budget and Advise answers.
    let mut latencies = Vec::new();
    for state in 0..20u64 {
        let started = Instant::now();
        let b = tokio::time::timeout(LIVE, bystander.budget(BudgetRequest { student_id: "by".into() }))
            .await
            .expect("Budget answered while 1,024 streams are idle")
            .unwrap();
        assert_eq!(b.into_inner().total, 6);
        let a = tokio::time::timeout(LIVE, bystander.advise(ask("by", &fp, state % 6)))
            .await
            .expect("Advise answered while 1,024 streams are idle")
            .unwrap();
        assert_eq!(a.into_inner().action, 0);
        latencies.push(started.elapsed());
    }
    latencies.sort();
    println!("bystander Budget+Advise with 1,024 idle streams: median {:?}, max {:?}", latencies[10], latencies[19]);

    // The idle streams still work: one of them asks and is answered.
    let mut open = open;
    senders[0].send(ask("idle", &fp, 1)).await.unwrap();
    let r = tokio::time::timeout(LIVE, open[0].message()).await.expect("stream answered").unwrap().unwrap();
    assert!(r.result.is_some());
    drop(senders);
    drop(open);
    t.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_stream_is_closed_after_the_idle_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir, "combination-lock:n=5");
    cfg.limits.stream_idle_timeout = Duration::from_millis(300);
    let t = start(cfg).await;
    let mut c = t.client().await;
    let fp = fingerprint(&mut c).await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut stream = c.advise_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    // A query first: the timeout counts silence, not the stream's age.
    tx.send(ask("s1", &fp, 2)).await.unwrap();
    assert!(stream.message().await.unwrap().is_some());
    let end = tokio::time::timeout(LIVE, stream.message()).await.expect("the silent stream is closed");
    let status = end.expect_err("closed with a status");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("no query"), "{}", status.message());
    drop(tx);
    t.stop().await;
}

/// A failing disk (every write and sync fails with ENOSPC through the fault seam): the charge that
/// hit it is refused, health says NOT_SERVING, re-asks and Budget still answer, and once writes
/// work again the ledger recovers by itself and new charges succeed, all durable.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ledger_recovers_after_a_failed_commit() {
    let dir = tempfile::tempdir().unwrap();
    let faults = Arc::new(FaultSwitch::default());
    let mut cfg = config(&dir, "combination-lock:n=5");
    cfg.ledger_options.faults = Some(faults.clone());
    cfg.ledger_options.retry_interval = Duration::from_millis(20);
    let t = start(cfg).await;
    let mut c = t.client().await;
    let fp = fingerprint(&mut c).await;
    assert!(c.advise(ask("s", &fp, 0)).await.unwrap().into_inner().charged);

    faults.set(true);
    let e = c.advise(ask("s", &fp, 1)).await.expect_err("a charge that cannot be recorded is refused");
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(e.message().contains("nothing was charged"), "{}", e.message());
    wait_health(&t.url(), ServingStatus::NotServing).await;
    // What is recorded is still answered, and nothing was spent by the refused charge.
    let again = c.advise(ask("s", &fp, 0)).await.unwrap().into_inner();
    assert!(!again.charged);
    assert_eq!(c.budget(BudgetRequest { student_id: "s".into() }).await.unwrap().into_inner().spent, 1);
    let e = c.advise(ask("s", &fp, 2)).await.expect_err("still refused while the disk fails");
    assert_eq!(e.code(), Code::Unavailable);

    faults.set(false);
    wait_health(&t.url(), ServingStatus::Serving).await;
    let r = c.advise(ask("s", &fp, 1)).await.unwrap().into_inner();
    assert!(r.charged);
    assert_eq!(r.budget_left, 4);
    t.stop().await;

    let meta = LedgerMeta { fingerprint: fp, policy: "optimal".into() };
    let l = Arc::new(Ledger::open(&dir.path().join("ledger.redb"), &meta, 6, LedgerOptions::default()).unwrap());
    assert_eq!(l.spent("s"), 2);
    l.close_async().await;
}

/// The reproduction on a real file system: a ledger on a small tmpfs charged until the
/// disk is full, the mount enlarged, and new charges succeed without a restart. Needs root (mount);
/// skipped with the reason printed where mounting is not permitted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ledger_on_a_full_tmpfs_recovers_when_space_is_freed() {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("mnt");
    std::fs::create_dir(&mnt).unwrap();
    let mount = std::process::Command::new("mount").args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"]).arg(&mnt).output();
    match mount {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            println!("skipped: cannot mount a tmpfs here: {}", String::from_utf8_lossy(&o.stderr).trim());
            return;
        }
        Err(e) => {
            println!("skipped: cannot run mount: {e}");
            return;
        }
    }
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(mnt.clone());

    let mut cfg = TeacherConfig::new("combination-lock:n=1000", PolicyKind::Optimal, mnt.join("ledger.redb"));
    cfg.ledger_options.retry_interval = Duration::from_millis(50);
    cfg.budget = BudgetSpec::States;
    let t = start(cfg).await;
    let mut c = t.client().await;
    let fp = fingerprint(&mut c).await;
    let states: Vec<u64> = (0..1001).collect();
    let mut charged = 0u64;
    let mut full = None;
    for i in 0..200 {
        let student = format!("student-{i:04}-{}", "x".repeat(100));
        let r = c
            .advise_batch(AdviseBatchRequest {
                student_id: student.clone(),
                fingerprint: fp.clone(),
                states: states.clone(),
            })
            .await;
        match r {
            Ok(r) => charged += r.into_inner().charged,
            Err(e) => {
                full = Some((student, e));
                break;
            }
        }
    }
    let (student, e) = full.expect("a 2 MiB tmpfs fills up");
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(charged > 0);
    wait_health(&t.url(), ServingStatus::NotServing).await;

    let grow = std::process::Command::new("mount").args(["-o", "remount,size=64m"]).arg(&mnt).status().unwrap();
    assert!(grow.success());
    wait_health(&t.url(), ServingStatus::Serving).await;
    let r = c
        .advise_batch(AdviseBatchRequest {
            student_id: student.clone(),
            fingerprint: fp.clone(),
            states: states.clone(),
        })
        .await
        .expect("charges succeed again once space is freed")
        .into_inner();
    assert_eq!(r.charged, 1001);
    t.stop().await;
    let meta = LedgerMeta { fingerprint: fp, policy: "optimal".into() };
    let l = Arc::new(Ledger::open(&mnt.join("ledger.redb"), &meta, 1001, LedgerOptions::default()).unwrap());
    assert_eq!(l.spent(&student), 1001);
    l.close_async().await;
}

fn open_error(path: &std::path::Path, options: LedgerOptions) -> String {
    let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
    Ledger::open(path, &meta, 5, options).map(|_| ()).expect_err("refused").to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_empty_ledger_is_refused_unless_init() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("l.redb");
    std::fs::write(&path, b"").unwrap();
    let e = open_error(&path, LedgerOptions::default());
    assert!(e.contains(&path.display().to_string()) && e.contains("empty") && e.contains("--init"), "{e}");
    let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
    let l = Ledger::open(&path, &meta, 5, LedgerOptions { init: true, ..LedgerOptions::default() }).unwrap();
    drop(l);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_changed_budget_is_refused_or_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir, "combination-lock:n=30");
    cfg.budget = BudgetSpec::Fixed(20);
    let t = start(cfg.clone()).await;
    let mut c = t.client().await;
    let fp = fingerprint(&mut c).await;
    let r = c
        .advise_batch(AdviseBatchRequest { student_id: "s".into(), fingerprint: fp.clone(), states: (0..20).collect() })
        .await
        .unwrap();
    assert_eq!(r.into_inner().charged, 20);
    t.stop().await;

    cfg.budget = BudgetSpec::Fixed(5);
    // Open the teacher and close its ledger again (releasing the file lock before the next open).
    let open = |cfg: TeacherConfig| tokio::task::spawn_blocking(move || Teacher::open(cfg).map(|t| t.ledger().close()));
    let e = open(cfg.clone()).await.unwrap().expect_err("a smaller budget is refused").to_string();
    assert!(e.contains("budget of 20") && e.contains("5") && e.contains("--budget-change"), "{e}");
    cfg.budget = BudgetSpec::Fixed(50);
    assert!(open(cfg.clone()).await.unwrap().is_err(), "a larger budget is refused too");
    // With --budget-change the new budget is taken, and recorded: the next start needs it.
    cfg.ledger_options.budget_change = true;
    open(cfg.clone()).await.unwrap().unwrap();
    cfg.ledger_options.budget_change = false;
    open(cfg.clone()).await.unwrap().unwrap();
    cfg.budget = BudgetSpec::Fixed(20);
    assert!(open(cfg).await.unwrap().is_err(), "the recorded budget is now 50");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_fingerprint_is_not_echoed_back_whole() {
    let dir = tempfile::tempdir().unwrap();
    let t = start(config(&dir, "combination-lock:n=5")).await;
    let mut c = t.client().await;
    let e = c.advise(ask("s", &"f".repeat(1_000_000), 0)).await.expect_err("wrong fingerprint");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().len() < 1024, "{} bytes", e.message().len());
    assert!(e.message().contains("1000000 bytes"), "{}", e.message());
    t.stop().await;
}

/// A ledger with a few hundred records, closed cleanly; returns its bytes.
async fn written_ledger(path: &std::path::Path) -> Vec<u8> {
    let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
    let l = Arc::new(Ledger::open(path, &meta, 5, LedgerOptions::default()).unwrap());
    for s in 0..100 {
        l.charge(&format!("student-{s}"), (0..5).map(|x| (x, 1)).collect()).await.unwrap();
    }
    l.close_async().await;
    std::fs::read(path).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_ledger_gives_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("l.redb");
    let bytes = written_ledger(&path).await;
    let shown = path.display().to_string();
    let mut damaged = Vec::new();
    damaged.push(("truncated to half", bytes[..bytes.len() / 2].to_vec()));
    damaged.push(("truncated to 100 bytes", bytes[..100].to_vec()));
    for at in [bytes.len() / 4, bytes.len() / 2, 3 * bytes.len() / 4] {
        let mut b = bytes.clone();
        let end = (at + 4096).min(b.len());
        b[at..end].fill(0xA5);
        damaged.push(("4 KiB overwritten", b));
    }
    for (what, b) in damaged {
        std::fs::write(&path, &b).unwrap();
        let meta = LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() };
        let r = std::panic::catch_unwind(|| {
            Ledger::open(&path, &meta, 5, LedgerOptions::default()).map(|l| (l.students(), l.spent("student-7")))
        });
        match r.unwrap_or_else(|_| panic!("{what}: panicked")) {
            Err(e) => assert!(e.to_string().contains(&shown), "{what}: {e}"),
            // A change in free pages may leave every record intact: then it must read them all.
            Ok((students, spent)) => assert_eq!((students, spent), (100, 5), "{what}: opened with other records"),
        }
    }
}

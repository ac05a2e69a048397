//! The load and fault tools, small and bounded: a few seconds of soak (teachers SIGKILLed and
//! SIGTERMed and restarted, students SIGKILLed and resumed, simulated students charging all the
//! while) must end with every acknowledged charge in the ledgers and no budget over-spent; the
//! fan-out and memory measurements run end to end on a tiny scale; the CLI refuses bad settings.

use policy_advice::ops::soak::{soak, SoakOptions};
use policy_advice::ops::{fanout, memory, FanoutOptions, MemoryOptions};
use policy_advice::teacher::harness::TeacherLaunch;
use std::path::PathBuf;
use std::time::Duration;

fn exe(name: &str) -> PathBuf {
    PathBuf::from(match name {
        "teacher" => env!("CARGO_BIN_EXE_teacher"),
        "student" => env!("CARGO_BIN_EXE_student"),
        _ => env!("CARGO_BIN_EXE_experiment"),
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn short_soak_loses_no_charge_and_overspends_no_budget() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = SoakOptions::new(exe("teacher"), exe("student"), dir.path().to_path_buf(), Duration::from_secs(6), 5);
    o.teachers = 3;
    o.students = 2;
    o.probers = 3;
    o.mean_interval = Duration::from_millis(400);
    o.student_iterations = 30;
    let r = soak(&o).await.unwrap();
    println!("{r}");
    assert!(r.ok(), "{r}");
    // The faults happened and the load was real: every kind of event at least once, charges
    // acknowledged, budgets filled up to (never past) the limit.
    assert!(r.teacher_kills >= 1 && r.teacher_stops >= 1 && r.student_kills >= 1, "{r}");
    assert!(r.teacher_restarts >= 1, "{r}");
    assert!(r.acknowledged_charges > 100, "{r}");
    assert!(r.exhausted > 0 && r.max_spent == o.budget, "budgets must run out during the soak: {r}");
    assert_eq!(r.ledger_records.len(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fanout_and_memory_measure_real_teachers() {
    let dir = tempfile::tempdir().unwrap();
    let f = fanout(&FanoutOptions {
        teacher_exe: exe("teacher"),
        dir: dir.path().join("fanout"),
        domain: "grid-world".into(),
        teachers: vec![1, 3],
        rounds: 20,
        deadline: Duration::from_secs(5),
    })
    .await
    .unwrap();
    assert_eq!(f.rows.len(), 16, "2 teacher counts x stream/unary x early close off/on x charged/uncharged");
    assert_eq!(f.rows.iter().filter(|r| r.unary).count(), 8);
    for r in &f.rows {
        assert_eq!(r.latency.n, 20);
        // Without early close every teacher answers every round (a 5 s deadline on loopback).
        if !r.early_close {
            assert_eq!(r.incomplete, 0, "{f}");
        }
    }
    assert!(f.to_string().contains("3 teachers"));

    let m = memory(&MemoryOptions {
        teacher_exe: exe("teacher"),
        dir: dir.path().join("memory"),
        domain: "grid-world".into(),
        students: 20,
        concurrency: 4,
    })
    .await
    .unwrap();
    assert_eq!(m.records, 20 * 103, "every student's whole budget is charged");
    assert!(m.rss_empty > 0 && m.rss_reloaded > 0 && m.ledger_bytes > 0, "{m}");
}

#[test]
fn soak_and_load_commands_refuse_bad_settings() {
    for (args, needle) in [
        (vec!["soak", "--minutes", "0"], "--minutes 0"),
        (vec!["soak", "--minutes", "1", "--mean-interval-secs=-1"], "--mean-interval-secs -1"),
        (vec!["soak", "--minutes", "0.01", "--budget", "500"], "must be below |S| = 103"),
        (vec!["load", "fanout", "--teachers", "0"], "teacher counts of at least 1"),
        (vec!["load", "fanout", "--bin-dir", "/nonexistent"], "/nonexistent/teacher not found"),
    ] {
        let out = std::process::Command::new(exe("experiment")).args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} must fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn teacher_health_command_follows_the_health_service() {
    let dir = tempfile::tempdir().unwrap();
    let launch = TeacherLaunch::new(exe("teacher"))
        .args(["--domain", "combination-lock", "--listen", "127.0.0.1:0", "--ledger"])
        .args([dir.path().join("t.redb")])
        .log(dir.path().join("t.log"));
    let mut t = launch.timeout(Duration::from_secs(30)).spawn().await.unwrap();
    let url = t.url();
    let health = |extra: &[&str]| {
        let out =
            std::process::Command::new(exe("teacher")).args(["health", "--addr", &url]).args(extra).output().unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
        )
    };
    let (ok, text) = tokio::task::block_in_place(|| health(&[]));
    assert!(ok && text.contains("advice.v1.Teacher: SERVING"), "{text}");
    let (ok, text) = tokio::task::block_in_place(|| health(&["--service", ""]));
    assert!(ok && text.contains("server: SERVING"), "{text}");
    let (ok, text) = tokio::task::block_in_place(|| health(&["--service", "no.such.Service"]));
    assert!(!ok && text.contains("NOT_FOUND"), "{text}");
    assert!(t.process.terminate(Duration::from_secs(10)).await, "a clean exit on SIGTERM");
    let (ok, text) = tokio::task::block_in_place(|| health(&[]));
    assert!(!ok && text.contains("cannot connect"), "{text}");
}

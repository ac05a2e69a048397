//! The student daemon against real teacher servers on loopback: same result as in-process,
//! teachers killed mid-run, all teachers down, a wrong fingerprint, budgets running out, and a
//! student killed with SIGKILL and resumed to byte-identical output; the persistent
//! `AdviseStream` a round's queries go over.

use policy_advice::lab::experiment::csv::to_csv;
use policy_advice::lab::experiment::{Experiment, RunArgs};
use policy_advice::learn::advisor::Reply;
use policy_advice::student::remote::{RemoteAdvisor, RemoteError, RemoteOptions};
use policy_advice::student::{self, StudentConfig, StudentError};
use policy_advice::task::policies::PolicyKind;
use policy_advice::teacher::harness::{TeacherLaunch, TeacherPool, TeacherProcess};
use policy_advice::teacher::proto::v1::teacher_server::{Teacher, TeacherServer};
use policy_advice::teacher::proto::v1::{
    advise_result, AdviseBatchRequest, AdviseBatchResponse, AdviseError, AdviseRequest, AdviseResponse, AdviseResult,
    BudgetRequest, BudgetResponse, DescribeRequest, DescribeResponse,
};
use policy_advice::teacher::{BudgetSpec, TeacherConfig};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tonic::{Request, Response, Status, Streaming};

fn learner(domain: &str, seed: u64) -> RunArgs {
    let mut args = RunArgs::for_domain(domain);
    args.trials = 1;
    args.seed = seed;
    args.learner.iterations = 6;
    args
}

/// `n` in-process teachers of `domain` on `127.0.0.1:0`, ledgers `t<i>.redb` in `dir`.
async fn start_teachers(n: usize, domain: &str, policy: PolicyKind, budget: BudgetSpec, dir: &Path) -> TeacherPool {
    let configs = (0..n).map(|i| {
        let mut config = TeacherConfig::new(domain, policy.clone(), dir.join(format!("t{i}.redb")));
        config.budget = budget;
        config
    });
    TeacherPool::start(configs).await.unwrap()
}

fn config(args: RunArgs, teachers: &[String], out: &Path, early_close: bool) -> StudentConfig {
    StudentConfig {
        learner: args,
        teachers: teachers.to_vec(),
        remote: RemoteOptions {
            student_id: format!("s-{}", out.file_name().unwrap().to_string_lossy()),
            deadline: Duration::from_secs(5),
            early_close,
            ..RemoteOptions::default()
        },
        out: out.to_path_buf(),
        resume: false,
        status: None,
        progress: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_result_equals_in_process_result() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(10, "grid-world", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let args = learner("grid-world", 11);
    // Without early close every teacher votes in every round, exactly as in-process.
    let report =
        student::run(config(args.clone(), teachers.urls(), &dir.path().join("exact"), false), |_| {}).await.unwrap();
    let exp = Experiment::from_args(&args).unwrap();
    let local = exp.run_trial(0).unwrap();
    assert_eq!(report.csv, to_csv(&exp, std::slice::from_ref(&local)), "gRPC and in-process runs differ");
    assert_eq!(std::fs::read_to_string(dir.path().join("exact/curve.csv")).unwrap(), report.csv);
    for f in ["curve.json", "grand_teacher.json", "summary.json", "checkpoint.json"] {
        assert!(dir.path().join("exact").join(f).exists(), "{f} missing");
    }
    // With early close (the default) the vote is the same, so the rewards are too.
    let early = student::run(config(args, teachers.urls(), &dir.path().join("early"), true), |_| {}).await.unwrap();
    let rewards =
        |r: &[policy_advice::learn::measures::IterationRecord]| r.iter().map(|x| x.total_reward).collect::<Vec<_>>();
    assert_eq!(rewards(&early.records), rewards(&local));
    assert_eq!(early.status.teachers_alive, 10);
    teachers.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_fingerprint_is_refused_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    let good = start_teachers(2, "grid-world", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let bad_dir = dir.path().join("bad");
    std::fs::create_dir_all(&bad_dir).unwrap();
    let bad = start_teachers(1, "combination-lock", PolicyKind::Optimal, BudgetSpec::States, &bad_dir).await;
    let mut addrs = good.urls().to_vec();
    addrs.push(bad.urls()[0].clone());
    let err = student::run(config(learner("grid-world", 1), &addrs, &dir.path().join("out"), true), |_| {})
        .await
        .unwrap_err();
    match &err {
        StudentError::Remote(RemoteError::FingerprintMismatch { teacher, their_task, .. }) => {
            assert_eq!(teacher, &bad.urls()[0]);
            assert_eq!(their_task, "combination-lock:n=10");
        }
        other => panic!("expected a fingerprint mismatch, got {other}"),
    }
    assert!(err.to_string().contains(&bad.urls()[0]), "the message names the teacher: {err}");
    good.stop().await.unwrap();
    bad.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn all_teachers_down_the_student_learns_alone() {
    let dir = tempfile::tempdir().unwrap();
    // Ports that nobody listens on, held for the whole test so that no parallel test's server
    // can be given one of them.
    let held: Vec<tokio::net::TcpSocket> = (0..3).map(|_| hold_port("127.0.0.1:0".parse().unwrap())).collect();
    let addrs: Vec<String> = held.iter().map(|s| format!("http://{}", s.local_addr().unwrap())).collect();
    let report =
        student::run(config(learner("grid-world", 2), &addrs, &dir.path().join("out"), true), |_| {}).await.unwrap();
    assert_eq!(report.records.len(), 6);
    assert!(report.records.iter().all(|r| r.advised_steps == 0));
    assert_eq!(report.status.teachers_alive, 0);
    assert!(report.status.teachers.iter().all(|t| !t.alive && t.last_error.is_some()));
    drop(held);
}

/// Bind `addr` without listening: connections to it are refused, and while the socket lives
/// the kernel gives the port to nobody else (so a dead teacher's port cannot come back to life
/// as another test's server).
fn hold_port(addr: std::net::SocketAddr) -> tokio::net::TcpSocket {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    // The killed teacher's connections may linger in TIME_WAIT on the port.
    socket.set_reuseaddr(true).unwrap();
    socket.bind(addr).unwrap_or_else(|e| panic!("cannot hold {addr}: {e}"));
    socket
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn budget_exhaustion_mid_run_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(3, "grid-world", PolicyKind::Optimal, BudgetSpec::Fixed(5), dir.path()).await;
    let report =
        student::run(config(learner("grid-world", 3), teachers.urls(), &dir.path().join("out"), false), |_| {})
            .await
            .unwrap();
    assert_eq!(report.records.len(), 6);
    assert_eq!(report.status.budget_spent, vec![5, 5, 5]);
    assert!(report.status.teachers.iter().all(|t| t.exhausted > 0 && t.alive), "{:?}", report.status.teachers);
    let summary = std::fs::read_to_string(dir.path().join("out/summary.json")).unwrap();
    assert!(summary.contains("\"exhausted\""));
    teachers.stop().await.unwrap();
}

/// `n` teacher processes (the real binary, optimal policy) of `domain` on `127.0.0.1:0`, their
/// ledgers `t<i>.redb` in `dir`; killed when dropped.
async fn spawn_many(domain: &str, n: usize, dir: &Path) -> Vec<TeacherProcess> {
    let mut procs = Vec::with_capacity(n);
    for i in 0..n {
        let launch = TeacherLaunch::new(env!("CARGO_BIN_EXE_teacher"))
            .args(["--domain", domain, "--policy", "optimal", "--listen", "127.0.0.1:0", "--ledger"])
            .args([dir.join(format!("t{i}.redb"))]);
        procs.push(launch.spawn().await.unwrap());
    }
    procs
}

/// SIGKILL the teacher, reap it (from the student's synchronous progress callback) and hold its
/// port so that no parallel server can take it.
fn kill_and_hold(t: &mut TeacherProcess) -> tokio::net::TcpSocket {
    tokio::task::block_in_place(|| tokio::runtime::Handle::current().block_on(t.process.kill()));
    hold_port(t.addr.parse().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_of_ten_teachers_killed_mid_run() {
    let dir = tempfile::tempdir().unwrap();
    // A random MDP of 2,000 states, so the student keeps meeting new states (and asking) all run
    // (on Block Dude's 781 states a student that follows the advice stops meeting new ones).
    let domain = "random-mdp:states=2000,actions=4,successors=5,seed=1";
    let procs: Vec<TeacherProcess> = spawn_many(domain, 10, dir.path()).await;
    let addrs: Vec<String> = procs.iter().map(TeacherProcess::url).collect();
    let procs = Arc::new(Mutex::new(procs));
    let votes_at_kill = Arc::new(Mutex::new(Vec::new()));
    let held = Arc::new(Mutex::new(Vec::new()));
    let (p, v, h) = (Arc::clone(&procs), Arc::clone(&votes_at_kill), Arc::clone(&held));
    let mut args = learner(domain, 4);
    args.learner.iterations = 8;
    args.learner.beta = "const:0.5".parse().unwrap();
    let report = student::run(config(args, &addrs, &dir.path().join("out"), false), move |s| {
        if s.iteration == 1 {
            let mut procs = p.lock().unwrap();
            for t in procs.iter_mut().take(3) {
                h.lock().unwrap().push(kill_and_hold(t));
            }
            *v.lock().unwrap() = s.votes.clone();
        }
    })
    .await
    .unwrap();
    assert_eq!(report.records.len(), 8, "the student finishes");
    let before = votes_at_kill.lock().unwrap().clone();
    for i in 0..10 {
        if i < 3 {
            assert_eq!(report.status.votes[i], before[i], "teacher {i} was killed: its votes stop");
            let t = &report.status.teachers[i];
            assert!(!t.alive && t.failures > 0, "teacher {i} was killed: {t:?}");
        } else {
            assert!(
                report.status.votes[i] > before[i],
                "teacher {i} keeps voting: {:?} then {:?}; {:?}",
                before,
                report.status.votes,
                report.status.teachers[i]
            );
            assert!(report.status.teachers[i].alive);
        }
    }
    assert_eq!(report.status.teachers_alive, 7);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["teachers_alive"], 7);
    assert_eq!(summary["teachers"][0]["alive"], false);
}

/// Run the student binary to the end and return its curve.
fn student_cmd(addrs: &[String], out: &Path, id: &str, resume: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_student"));
    c.args(["run", "--domain", "grid-world", "--iterations", "40", "--steps", "400", "--seed", "9", "--quiet"])
        .args(["--no-early-close", "--deadline-ms", "5000", "--student-id", id, "--out"])
        .arg(out)
        .arg("--teacher")
        .arg(addrs.join(","));
    if resume {
        c.arg("--resume");
    }
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_student_resumes_to_identical_output() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(5, "grid-world", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let addrs = teachers.urls().to_vec();
    let d = dir.path().to_path_buf();
    tokio::task::spawn_blocking(move || {
        // Uninterrupted reference run.
        let full = student_cmd(&addrs, &d.join("full"), "a", false).output().unwrap();
        assert!(full.status.success(), "{}", String::from_utf8_lossy(&full.stderr));
        // A run killed with SIGKILL once its second checkpoint is durable.
        let mut child = student_cmd(&addrs, &d.join("crash"), "b", false)
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        loop {
            let line = lines.next().expect("the student reports its iterations").unwrap();
            if line.starts_with("iteration 2/") {
                break;
            }
        }
        // SIGPIPE must stay ignored: hyper writes with writev(2), and a teacher that resets its
        // connection would otherwise kill the student with the signal.
        let proc_status = std::fs::read_to_string(format!("/proc/{}/status", child.id())).unwrap();
        let ignored = proc_status.lines().find_map(|l| l.strip_prefix("SigIgn:")).unwrap().trim();
        let ignored = u64::from_str_radix(ignored, 16).unwrap();
        assert!(ignored & (1 << (libc::SIGPIPE - 1)) != 0, "SIGPIPE is not ignored: SigIgn {ignored:x}");
        child.kill().unwrap();
        let status = child.wait().unwrap();
        assert!(!status.success(), "the student was killed");
        assert!(!d.join("crash/summary.json").exists(), "killed before the end");
        // Without --resume the student refuses to overwrite the run.
        let refused = student_cmd(&addrs, &d.join("crash"), "b", false).output().unwrap();
        assert!(!refused.status.success());
        assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));
        let resumed = student_cmd(&addrs, &d.join("crash"), "b", true).output().unwrap();
        assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
        let a = std::fs::read_to_string(d.join("full/curve.csv")).unwrap();
        let b = std::fs::read_to_string(d.join("crash/curve.csv")).unwrap();
        assert_eq!(a.lines().count(), 41);
        assert_eq!(a, b, "resumed output differs from the uninterrupted run");
    })
    .await
    .unwrap();
    teachers.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_endpoint_reports_progress() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(2, "combination-lock", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let mut cfg = config(learner("combination-lock", 5), teachers.urls(), &dir.path().join("out"), true);
    cfg.status = Some("127.0.0.1:0".parse().unwrap());
    let seen = Arc::new(Mutex::new(None));
    let s2 = Arc::clone(&seen);
    let handle = tokio::runtime::Handle::current();
    let report = student::run(cfg, move |s| {
        if s.iteration == 3 {
            let addr = s.status_endpoint.expect("the status endpoint reports where it listens");
            let body = handle.block_on(policy_advice::http::get(addr, "/status")).unwrap();
            let page = handle.block_on(policy_advice::http::get(addr, "/status.html")).unwrap();
            assert!(page.contains("data-points=\"3\"") && page.contains("http-equiv=\"refresh\""), "{page}");
            assert_eq!(page.matches("data-health=\"alive\"").count(), 2, "{page}");
            *s2.lock().unwrap() = Some(body);
        }
    })
    .await
    .unwrap();
    let body = seen.lock().unwrap().clone().expect("status fetched during the run");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["iteration"], 3);
    assert_eq!(v["teachers_alive"], 2);
    assert_eq!(v["votes"].as_array().unwrap().len(), 2);
    assert!(report.status.done);
    teachers.stop().await.unwrap();
}

/// With early close (the default) the two live teachers decide every round before the killed
/// one's retries end; its cut-short queries must still count as failures.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_teacher_is_reported_failed_with_early_close() {
    let dir = tempfile::tempdir().unwrap();
    // A random MDP of 2,000 states: the student keeps meeting new states (and asking) all run.
    let domain = "random-mdp:states=2000,actions=4,successors=5,seed=1";
    let procs: Vec<TeacherProcess> = spawn_many(domain, 3, dir.path()).await;
    let addrs: Vec<String> = procs.iter().map(TeacherProcess::url).collect();
    let procs = Arc::new(Mutex::new(procs));
    let held = Arc::new(Mutex::new(Vec::new()));
    let (p, h) = (Arc::clone(&procs), Arc::clone(&held));
    let mut args = learner(domain, 4);
    args.learner.iterations = 6;
    args.learner.beta = "const:0.5".parse().unwrap();
    let report = student::run(config(args, &addrs, &dir.path().join("out"), true), move |s| {
        if s.iteration == 1 {
            let mut procs = p.lock().unwrap();
            h.lock().unwrap().push(kill_and_hold(&mut procs[0]));
        }
    })
    .await
    .unwrap();
    assert_eq!(report.records.len(), 6);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out/summary.json")).unwrap()).unwrap();
    let killed = &summary["teachers"][0];
    assert_eq!(killed["alive"], false, "{killed}");
    assert!(killed["failures"].as_u64().unwrap() > 0, "{killed}");
    assert_eq!(summary["teachers_alive"], 2, "{summary}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_empty_student_id_is_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(1, "combination-lock", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    for id in ["", "a\u{7}b"] {
        let mut cfg = config(learner("combination-lock", 5), teachers.urls(), &dir.path().join("out"), true);
        cfg.remote.student_id = id.into();
        let e = student::run(cfg, |_| {}).await.expect_err("refused");
        assert!(matches!(e, StudentError::StudentId(_)), "{e}");
        assert!(!dir.path().join("out/summary.json").exists());
    }
    let out = Command::new(env!("CARGO_BIN_EXE_student"))
        .args(["run", "--domain", "combination-lock", "--student-id", "", "--teacher", &teachers.urls()[0], "--out"])
        .arg(dir.path().join("cli"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("student id"), "{}", String::from_utf8_lossy(&out.stderr));
    teachers.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_edited_checkpoint_is_refused_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(1, "combination-lock", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let out = dir.path().join("out");
    let mut args = learner("combination-lock", 5);
    args.learner.iterations = 2;
    student::run(config(args.clone(), teachers.urls(), &out, true), |_| {}).await.unwrap();
    let path = out.join("checkpoint.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let at = text.rfind("\"state\":").unwrap() + "\"state\":".len();
    let end = at + text[at..].find(',').unwrap();
    std::fs::write(&path, format!("{}1000000{}", &text[..at], &text[end..])).unwrap();
    let mut cfg = config(args, teachers.urls(), &out, true);
    cfg.resume = true;
    let e = student::run(cfg, |_| {}).await.expect_err("an edited checkpoint is refused").to_string();
    assert!(e.contains("checkpoint.json") && e.contains("checksum"), "{e}");
    teachers.stop().await.unwrap();
}

/// Every reply a round counts is that teacher's recorded action for that very state, although
/// rounds close early: the slower teachers' results of a round arrive on their persistent
/// `AdviseStream` after the round has moved on, and the next query must read past them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cut_short_queries_never_answer_a_later_state() {
    let dir = tempfile::tempdir().unwrap();
    let domain = "random-mdp:states=200,actions=4,successors=5,seed=3";
    let policies = (0..7).map(|i| if i < 4 { PolicyKind::Optimal } else { PolicyKind::Random { seed: i } });
    let configs: Vec<TeacherConfig> = policies
        .enumerate()
        .map(|(i, p)| TeacherConfig::new(domain, p, dir.path().join(format!("t{i}.redb"))))
        .collect();
    let teachers = TeacherPool::start(configs).await.unwrap();
    let mdp = policy_advice::task::domains::load(domain).unwrap();
    let options = RemoteOptions {
        student_id: "early".into(),
        deadline: Duration::from_secs(5),
        early_close: true,
        ..RemoteOptions::default()
    };
    let mut advisor = RemoteAdvisor::connect(teachers.urls(), mdp.name(), mdp.fingerprint(), options).await.unwrap();
    let mut rounds = Vec::new();
    for state in 0..mdp.n_states() {
        rounds.push(advisor.ask_round(state).await);
    }
    let cut_short = rounds.iter().flatten().filter(|r| !matches!(r, Reply::Action { .. })).count();
    assert!(cut_short > 0, "early close cut no query short: the test shows nothing");
    // One stream per teacher for the whole run: no result was ever taken for another state.
    assert!(advisor.status().iter().all(|t| t.failures == 0 && t.alive && t.streams == 1), "{:?}", advisor.status());
    for (i, url) in teachers.urls().iter().enumerate() {
        let mut c = policy_advice::teacher::client::teacher_client(
            policy_advice::teacher::client::connect(url, None).await.unwrap(),
            None,
        )
        .unwrap();
        for (state, replies) in rounds.iter().enumerate() {
            if let Reply::Action { action, .. } = replies[i] {
                let req = AdviseRequest {
                    student_id: "early".into(),
                    fingerprint: mdp.fingerprint().into(),
                    state: state as u64,
                };
                let recorded = c.advise(req).await.unwrap().into_inner();
                assert_eq!(recorded.action as usize, action, "teacher {i}, state {state}");
                assert!(!recorded.charged, "teacher {i}, state {state}: the round's query was charged");
            }
        }
    }
    drop(advisor);
    teachers.stop().await.unwrap();
}

/// How [`Proxy`] serves `AdviseStream`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum StreamMode {
    /// Every query forwarded, the stream kept open.
    Forward,
    /// One query answered, then the stream ends (as a teacher's idle timeout or restart ends it).
    OneAnswer,
    /// UNIMPLEMENTED, as from a teacher that predates the stream.
    Unimplemented,
}

/// A real gRPC server in front of a teacher: forwards `Describe` and `Advise` to it and serves
/// `AdviseStream` as `mode` says, counting the streams opened and the unary calls.
struct Proxy {
    upstream: policy_advice::teacher::client::Client,
    mode: StreamMode,
    streams: Arc<AtomicUsize>,
    unary: Arc<AtomicUsize>,
}

type ResultStream = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<AdviseResult, Status>> + Send>>;

#[tonic::async_trait]
impl Teacher for Proxy {
    async fn describe(&self, r: Request<DescribeRequest>) -> Result<Response<DescribeResponse>, Status> {
        self.upstream.clone().describe(r.into_inner()).await
    }

    async fn advise(&self, r: Request<AdviseRequest>) -> Result<Response<AdviseResponse>, Status> {
        self.unary.fetch_add(1, Ordering::SeqCst);
        self.upstream.clone().advise(r.into_inner()).await
    }

    async fn advise_batch(&self, _: Request<AdviseBatchRequest>) -> Result<Response<AdviseBatchResponse>, Status> {
        Err(Status::unimplemented("proxy"))
    }

    type AdviseStreamStream = ResultStream;

    async fn advise_stream(&self, r: Request<Streaming<AdviseRequest>>) -> Result<Response<ResultStream>, Status> {
        self.streams.fetch_add(1, Ordering::SeqCst);
        if self.mode == StreamMode::Unimplemented {
            return Err(Status::unimplemented("this teacher has no AdviseStream"));
        }
        let (mut incoming, upstream, mode) = (r.into_inner(), self.upstream.clone(), self.mode);
        let results = async_stream_of(move |tx| async move {
            while let Ok(Some(req)) = incoming.message().await {
                let state = req.state;
                let result = match upstream.clone().advise(req).await {
                    Ok(a) => advise_result::Result::Advice(a.into_inner()),
                    Err(s) => advise_result::Result::Error(AdviseError {
                        code: s.code() as i32,
                        message: s.message().into(),
                        state,
                    }),
                };
                if tx.send(Ok(AdviseResult { result: Some(result) })).await.is_err() || mode == StreamMode::OneAnswer {
                    break;
                }
            }
        });
        Ok(Response::new(results))
    }

    async fn budget(&self, _: Request<BudgetRequest>) -> Result<Response<BudgetResponse>, Status> {
        Err(Status::unimplemented("proxy"))
    }
}

/// The results `produce` sends, as a response stream (it runs as a task of its own).
fn async_stream_of<F, Fut>(produce: F) -> ResultStream
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<AdviseResult, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(produce(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// A stream the teacher ended is replaced by a fresh one within the same query (no failure, no
/// lost vote), a teacher without `AdviseStream` is asked by unary `Advise` from then on, and
/// `unary` asks every teacher that way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_streams_are_reopened_and_old_teachers_are_asked_by_unary_advise() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = start_teachers(1, "grid-world", PolicyKind::Optimal, BudgetSpec::States, dir.path()).await;
    let mdp = policy_advice::task::domains::load("grid-world").unwrap();
    let rounds = 5;
    // (how the teacher serves AdviseStream, the student's `unary`, (streams opened, unary calls))
    for (mode, unary_only, want) in [
        (StreamMode::Forward, false, (1, 0)),
        (StreamMode::OneAnswer, false, (rounds, 0)),
        (StreamMode::Unimplemented, false, (1, rounds)),
        (StreamMode::Forward, true, (0, rounds)),
    ] {
        let upstream = policy_advice::teacher::client::teacher_client(
            policy_advice::teacher::client::connect(&teachers.urls()[0], None).await.unwrap(),
            None,
        )
        .unwrap();
        let (streams, unary) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let proxy = Proxy { upstream, mode, streams: Arc::clone(&streams), unary: Arc::clone(&unary) };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(TeacherServer::new(proxy))
                .serve_with_incoming_shutdown(tokio_stream::wrappers::TcpListenerStream::new(listener), async move {
                    drop(stopped.await)
                }),
        );
        let options = RemoteOptions {
            student_id: format!("{mode:?}-{unary_only}"),
            deadline: Duration::from_secs(5),
            unary: unary_only,
            ..RemoteOptions::default()
        };
        let mut advisor = RemoteAdvisor::connect(&[url], mdp.name(), mdp.fingerprint(), options).await.unwrap();
        for state in 0..rounds {
            let replies = advisor.ask_round(state).await;
            assert!(matches!(replies[0], Reply::Action { charged: true, .. }), "{mode:?}, state {state}: {replies:?}");
        }
        let s = &advisor.status()[0];
        assert_eq!((s.answers, s.failures), (rounds as u64, 0), "{mode:?}: {s:?}");
        assert_eq!(s.streams as usize, if mode == StreamMode::Unimplemented { 0 } else { want.0 }, "{mode:?}: {s:?}");
        assert_eq!(s.streams == 0, unary.load(Ordering::SeqCst) == rounds, "{mode:?}: {s:?}");
        assert_eq!((streams.load(Ordering::SeqCst), unary.load(Ordering::SeqCst)), want, "{mode:?}: (streams, unary)");
        drop(advisor);
        stop.send(()).unwrap();
        server.await.unwrap().unwrap();
    }
    teachers.stop().await.unwrap();
}

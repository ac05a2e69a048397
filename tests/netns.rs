//! Several hosts on one machine: teachers in network namespaces of their own, the student in
//! another, joined by veth links to a bridge in a switch namespace (`deploy/netns/lab.sh`). The
//! student finds the teachers by name (an /etc/hosts inside its namespace that answers with five
//! addresses: the real `lookup_host` path) and learns; after its first iteration one teacher's
//! cable is cut (`ip link set down`) and another is slowed by 300 ms (`tc netem delay 300ms`, or,
//! where the kernel has no netem qdisc, a delaying relay inside that teacher's namespace). The
//! student must finish; the cut and the slow teacher must stop voting and miss the round deadline
//! (recorded in its summary); the three healthy teachers keep voting.
//!
//! Needs root and iproute2. Where namespaces cannot be made it prints `skipped: <reason>` and
//! passes. Every namespace, link and process it makes is removed at the end, also on failure
//! (the `Lab` guard). Traffic only goes to addresses of the lab (10.213.0.0/24 on its veths).

use policy_advice::teacher::harness::{TeacherLaunch, TeacherProcess};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, BufReader};

const TEACHERS: usize = 5;
const CUT: usize = 3;
const SLOW: usize = 4;
const ITERATIONS: usize = 7;
const NAME: &str = "teachers.lab";

fn lab_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/netns/lab.sh")
}

/// Run `lab.sh ARGS`; its exit code and stderr.
fn run_lab(args: &[&str]) -> (i32, String) {
    let out = Command::new("bash").arg(lab_script()).args(args).output().expect("running bash");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn lab_ok(args: &[&str]) {
    let (code, err) = run_lab(args);
    assert_eq!(code, 0, "lab.sh {args:?}: {err}");
}

/// Why this machine cannot run the test, if it cannot.
fn cannot_run(prefix: &str) -> Option<String> {
    // SAFETY: geteuid(2) has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root: network namespaces need root (CI runs as root)".into());
    }
    match Command::new("ip").arg("-V").output() {
        Ok(o) if o.status.success() => {}
        _ => return Some("no `ip` binary: install iproute2".into()),
    }
    let probe = format!("{prefix}-probe");
    match Command::new("ip").args(["netns", "add", &probe]).output() {
        Ok(o) if o.status.success() => {
            let _ = Command::new("ip").args(["netns", "del", &probe]).status();
            None
        }
        Ok(o) => Some(format!("cannot make a network namespace: {}", String::from_utf8_lossy(&o.stderr).trim())),
        Err(e) => Some(format!("cannot run ip: {e}")),
    }
}

/// Remove labs left by earlier runs of this test whose process is gone.
fn remove_stale_labs() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else { return };
    let mut stale = std::collections::BTreeSet::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(rest) = name.strip_prefix("pa") else { continue };
        let Some((pid, _)) = rest.split_once('-') else { continue };
        let Ok(pid) = pid.parse::<i32>() else { continue };
        // SAFETY: kill(2) with signal 0 only checks whether the process exists.
        let gone =
            unsafe { libc::kill(pid, 0) } != 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
        if gone {
            stale.insert(format!("pa{pid}"));
        }
    }
    for p in stale {
        let _ = run_lab(&["down", &p]);
    }
}

/// The lab and everything started in it; dropping it stops the processes and removes the
/// namespaces (and their veths and bridge) and the lab's /etc/netns files.
struct Lab {
    prefix: String,
    teachers: Vec<TeacherProcess>,
    student: Option<tokio::process::Child>,
    relay: Option<Relay>,
}

impl Drop for Lab {
    fn drop(&mut self) {
        if let Some(mut s) = self.student.take() {
            let _ = s.start_kill();
        }
        self.teachers.clear(); // SIGKILL each (by pid, see Proc's Drop)
        self.relay.take();
        let (code, err) = run_lab(&["down", &self.prefix]);
        if code != 0 {
            eprintln!("lab.sh down {}: {err}", self.prefix);
        }
    }
}

fn teacher_addr(i: usize) -> String {
    format!("10.213.0.{}", 10 + i)
}

/// A TCP relay inside a namespace that holds every chunk for `delay` before passing it on: the
/// stand-in for `tc netem delay` on kernels without the netem qdisc. It runs on a thread that
/// has entered the namespace (setns), so all its sockets live there.
struct Relay {
    delay_ms: Arc<AtomicU64>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Relay {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    delay_ms: Arc<AtomicU64>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
    let writer = tokio::spawn(async move {
        while let Some((at, data)) = rx.recv().await {
            tokio::time::sleep_until(at).await;
            if to.write_all(&data).await.is_err() {
                return;
            }
        }
        let _ = to.shutdown().await;
    });
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        match from.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => {
                let at = tokio::time::Instant::now() + Duration::from_millis(delay_ms.load(Ordering::Relaxed));
                if tx.send((at, buf[..n].to_vec())).is_err() {
                    break;
                }
            }
        }
    }
    drop(tx);
    let _ = writer.await;
}

fn relay(netns: &str, listen: SocketAddr, target: SocketAddr) -> std::io::Result<Relay> {
    use std::os::fd::AsRawFd;
    let delay_ms = Arc::new(AtomicU64::new(0));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<std::io::Result<()>>();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let path = format!("/run/netns/{netns}");
    let delay = delay_ms.clone();
    let thread = std::thread::spawn(move || {
        let setup = || -> std::io::Result<(std::net::TcpListener, tokio::runtime::Runtime)> {
            let f = std::fs::File::open(&path)?;
            // SAFETY: setns(2) on an open namespace file descriptor; it changes only this thread's
            // network namespace.
            if unsafe { libc::setns(f.as_raw_fd(), libc::CLONE_NEWNET) } != 0 {
                return Err(std::io::Error::last_os_error());
            }
            let l = std::net::TcpListener::bind(listen)?;
            l.set_nonblocking(true)?;
            Ok((l, tokio::runtime::Builder::new_current_thread().enable_all().build()?))
        };
        let (listener, rt) = match setup() {
            Ok(v) => v,
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return;
            }
        };
        let _ = ready_tx.send(Ok(()));
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener).expect("listener");
            let mut stop_rx = stop_rx;
            loop {
                tokio::select! {
                    _ = &mut stop_rx => break,
                    accepted = listener.accept() => {
                        let Ok((down, _)) = accepted else { continue };
                        let delay = delay.clone();
                        tokio::spawn(async move {
                            let Ok(up) = tokio::net::TcpStream::connect(target).await else { return };
                            let _ = (down.set_nodelay(true), up.set_nodelay(true));
                            let (dr, dw) = down.into_split();
                            let (ur, uw) = up.into_split();
                            tokio::join!(pump(dr, uw, delay.clone()), pump(ur, dw, delay));
                        });
                    }
                }
            }
        });
    });
    ready_rx.recv().map_err(|_| std::io::Error::other("relay thread died"))??;
    Ok(Relay { delay_ms, stop: Some(stop_tx), thread: Some(thread) })
}

/// `student status` inside the student's namespace, as JSON.
fn student_status(prefix: &str) -> serde_json::Value {
    let out = Command::new("ip")
        .args(["netns", "exec", &format!("{prefix}-st"), env!("CARGO_BIN_EXE_student"), "status", "--addr"])
        .arg("127.0.0.1:7070")
        .output()
        .unwrap();
    assert!(out.status.success(), "student status: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("status JSON")
}

/// Per-teacher counters of a status, by teacher address.
fn by_addr(status: &serde_json::Value, addr: &str, field: &str) -> u64 {
    let teachers = status["teachers"].as_array().expect("teachers");
    let i = teachers.iter().position(|t| t["addr"] == addr).unwrap_or_else(|| panic!("{addr} not in {status}"));
    if field == "votes" {
        status["votes"][i].as_u64().unwrap_or(0)
    } else {
        teachers[i][field].as_u64().unwrap()
    }
}

async fn next_iteration_line(lines: &mut tokio::io::Lines<BufReader<tokio::process::ChildStderr>>, k: usize) {
    let want = format!("iteration {k}/{ITERATIONS} done");
    let found = tokio::time::timeout(Duration::from_secs(60), async {
        while let Ok(Some(line)) = lines.next_line().await {
            if line.starts_with(&want) {
                return true;
            }
        }
        false
    })
    .await;
    assert_eq!(found, Ok(true), "the student never reported {want:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partitions_and_slow_teachers_are_survived_across_namespaces() {
    let prefix = format!("pa{}", std::process::id());
    if let Some(reason) = cannot_run(&prefix) {
        println!("skipped: {reason}");
        return;
    }
    remove_stale_labs();
    let dir = tempfile::tempdir().unwrap();
    let mut lab = Lab { prefix: prefix.clone(), teachers: Vec::new(), student: None, relay: None };
    lab_ok(&["up", &prefix, &TEACHERS.to_string()]);

    // Latency: tc netem where the kernel has it, else the relay.
    let netem = match run_lab(&["slow", &prefix, &format!("t{SLOW}"), "0"]) {
        (0, _) => {
            lab_ok(&["fast", &prefix, &format!("t{SLOW}")]);
            true
        }
        (3, _) => false,
        (code, err) => panic!("lab.sh slow: exit {code}: {err}"),
    };
    println!(
        "latency by {}",
        if netem { "tc netem" } else { "a delaying relay in the teacher's namespace (this kernel has no netem qdisc)" }
    );

    let wrap = |host: &str| vec!["ip".to_string(), "netns".into(), "exec".into(), format!("{prefix}-{host}")];
    for i in 0..TEACHERS {
        let args: Vec<String> = [
            "--domain",
            "random-mdp:states=2000,actions=4,successors=5,seed=1",
            "--listen",
            &format!("{}:50051", teacher_addr(i)),
            "--log",
            "warn",
            "--ledger",
            &dir.path().join(format!("t{i}.redb")).display().to_string(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let exe = Path::new(env!("CARGO_BIN_EXE_teacher"));
        let log = dir.path().join(format!("t{i}.log"));
        let launch = TeacherLaunch::new(exe).wrapper(&wrap(&format!("t{i}"))).args(args).log(log);
        let t = launch.timeout(Duration::from_secs(30)).spawn().await.unwrap();
        lab.teachers.push(t);
    }
    let mut addrs: Vec<String> = (0..TEACHERS).map(teacher_addr).collect();
    if !netem {
        // The slow teacher is reached through the relay, on a second address of its host.
        let front = "10.213.0.24";
        lab_ok(&["alias", &prefix, &format!("t{SLOW}"), &format!("{front}/24")]);
        let r = relay(
            &format!("{prefix}-t{SLOW}"),
            format!("{front}:50051").parse().unwrap(),
            format!("{}:50051", teacher_addr(SLOW)).parse().unwrap(),
        )
        .unwrap();
        lab.relay = Some(r);
        addrs[SLOW] = front.to_string();
    }
    let mut hosts_args = vec!["hosts", &prefix, "st", NAME];
    hosts_args.extend(addrs.iter().map(String::as_str));
    lab_ok(&hosts_args);
    let url = |i: usize| format!("http://{}:50051", addrs[i]);

    let out = dir.path().join("student");
    let mut student = tokio::process::Command::new("ip")
        .args(["netns", "exec", &format!("{prefix}-st"), env!("CARGO_BIN_EXE_student"), "run"])
        .args([
            "--domain",
            "random-mdp:states=2000,actions=4,successors=5,seed=1",
            "--teachers-dns",
            &format!("{NAME}:50051"),
            "--dns-interval-ms",
            "1000",
        ])
        .args(["--deadline-ms", "100", "--no-early-close", "--beta", "const:0.5", "--seed", "3"])
        .args(["--iterations", &ITERATIONS.to_string(), "--steps", "120", "--student-id", "netns-student"])
        .args(["--status", "127.0.0.1:7070", "--quiet", "--out"])
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(student.stderr.take().unwrap()).lines();
    lab.student = Some(student);

    // Before the faults every teacher votes.
    next_iteration_line(&mut lines, 1).await;
    let before = student_status(&prefix);
    for i in 0..TEACHERS {
        assert!(by_addr(&before, &url(i), "votes") > 0, "teacher {i} votes before the faults: {before}");
    }

    // Cut t3's cable; slow t4 by 300 ms (the round deadline is 100 ms).
    lab_ok(&["cut", &prefix, &format!("t{CUT}")]);
    if netem {
        lab_ok(&["slow", &prefix, &format!("t{SLOW}"), "300"]);
    } else {
        lab.relay.as_ref().unwrap().delay_ms.store(300, Ordering::Relaxed);
    }
    // The iteration under way during the change may mix both worlds. `a0` was finished when the
    // faults were already in place, so iteration a0 + 1 had started (maybe before the faults)
    // and every iteration after it starts with the faults in place: count from the end of a0 + 1.
    let a0 = student_status(&prefix)["iteration"].as_u64().unwrap() as usize;
    next_iteration_line(&mut lines, a0 + 1).await;
    let snap = student_status(&prefix);
    let at = snap["iteration"].as_u64().unwrap() as usize;
    assert!(at < ITERATIONS, "the run must go on after the faults (it was at iteration {at})");

    let status = tokio::time::timeout(Duration::from_secs(120), lab.student.as_mut().unwrap().wait())
        .await
        .expect("the student finishes in time")
        .unwrap();
    let mut rest = String::new();
    while let Ok(Ok(Some(l))) = tokio::time::timeout(Duration::from_secs(5), lines.next_line()).await {
        rest.push_str(&l);
        rest.push('\n');
    }
    assert!(status.success(), "the student survives partitions and slow teachers: {status}\n{rest}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["iteration"], ITERATIONS as u64);
    assert_eq!(summary["done"], true);
    assert_eq!(summary["teachers"].as_array().unwrap().len(), TEACHERS, "one slot per resolved address");
    for i in 0..TEACHERS {
        let (v0, v1) = (by_addr(&snap, &url(i), "votes"), by_addr(&summary, &url(i), "votes"));
        let (m0, m1) = (by_addr(&snap, &url(i), "timeouts"), by_addr(&summary, &url(i), "timeouts"));
        if i == CUT || i == SLOW {
            assert_eq!(v1, v0, "teacher {i} ({}) no longer votes: {summary}", if i == CUT { "cut" } else { "slow" });
            assert!(m1 > m0, "teacher {i} misses the deadline of the later rounds: {m0} then {m1}");
        } else {
            assert!(v1 > v0, "healthy teacher {i} keeps voting: {v0} then {v1}");
        }
    }

    // Stop the teachers cleanly, then take the lab down and check that nothing is left.
    for t in lab.teachers.iter_mut() {
        t.process.terminate(Duration::from_secs(10)).await;
    }
    drop(lab);
    let list = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let left = String::from_utf8_lossy(&list.stdout).lines().filter(|l| l.starts_with(&format!("{prefix}-"))).count();
    assert_eq!(left, 0, "every namespace of the lab is gone");
    assert!(!Path::new(&format!("/etc/netns/{prefix}-st")).exists());
}

//! Load and fault tools behind `experiment load` and `experiment soak`, run against the real
//! `teacher` and `student` binaries (child processes on loopback):
//!
//! * [`fanout`]: one student's round latency (a round of [`RemoteAdvisor`]'s `ask_all`: one
//!   state asked of every teacher at once) with 1 teacher against 10, charged and uncharged, over
//!   the student's persistent `AdviseStream`s and over unary `Advise` calls;
//! * [`memory`]: the resident memory of a teacher holding many students' ledgers, before and
//!   after a restart (which reloads the ledger into memory);
//! * [`soak`]: teachers and students restarted at random for a bounded time, then the ledgers
//!   are checked: no acknowledged charge lost, no budget over-spent.
//!
//! Throughput and per-query latency of one teacher under 1, 8 or 64 concurrent clients is
//! `teacher bench` ([`crate::ops::bench`], with its floors in [`crate::ops::floor`]); these tools
//! add what needs several processes.

pub mod bench;
pub mod cli;
pub mod floor;
pub mod soak;

use crate::learn::advisor::{Advisor, Reply};
use crate::ops::bench::Latency;
use crate::student::remote::{RemoteAdvisor, RemoteError, RemoteOptions};
use crate::teacher::client::{connect, teacher_client, ClientError};
use crate::teacher::harness::{cpu_time, rss, ProcError, TeacherLaunch, TeacherProcess};
use crate::teacher::proto::v1::{AdviseBatchRequest, DescribeRequest};
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Errors of the load tools.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A child process failed.
    #[error(transparent)]
    Proc(#[from] ProcError),
    /// Connecting to a teacher failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The student side refused the teachers.
    #[error(transparent)]
    Remote(#[from] RemoteError),
    /// A call failed.
    #[error("{what}: {status}")]
    Rpc {
        /// The call.
        what: String,
        /// Its status.
        status: tonic::Status,
    },
    /// The settings cannot work.
    #[error("{0}")]
    Invalid(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> LoadError + '_ {
    move |source| LoadError::Io { path: path.display().to_string(), source }
}

/// Start `n` teachers of `domain` (budget |S|) in `dir`, ledgers `t<i>.redb`.
async fn start_teachers(exe: &Path, dir: &Path, domain: &str, n: usize) -> Result<Vec<TeacherProcess>, LoadError> {
    let mut v = Vec::with_capacity(n);
    for i in 0..n {
        let ledger = dir.join(format!("t{i}.redb"));
        let launch = TeacherLaunch::new(exe)
            .args(["--domain", domain, "--listen", "127.0.0.1:0", "--log", "warn", "--ledger"])
            .args([ledger])
            .log(dir.join(format!("t{i}.log")));
        v.push(launch.spawn().await?);
    }
    Ok(v)
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

/// What [`fanout`] measures.
#[derive(Clone, Debug)]
pub struct FanoutOptions {
    /// The `teacher` binary.
    pub teacher_exe: PathBuf,
    /// Scratch folder (ledgers, logs).
    pub dir: PathBuf,
    /// The task.
    pub domain: String,
    /// Teacher counts to compare (the largest is started).
    pub teachers: Vec<usize>,
    /// Rounds timed per configuration (at most |S|: charged rounds need fresh states).
    pub rounds: usize,
    /// Per-round deadline.
    pub deadline: Duration,
}

/// One configuration's round latency.
#[derive(Clone, Debug)]
pub struct FanoutRow {
    /// Teachers asked per round.
    pub teachers: usize,
    /// Whether every query of the round was charged (a state new to this student).
    pub charged: bool,
    /// Whether the round closed as soon as the vote was certain.
    pub early_close: bool,
    /// Whether the queries were unary `Advise` calls (else messages on persistent `AdviseStream`s).
    pub unary: bool,
    /// Round latency.
    pub latency: Latency,
    /// Rounds in which not every teacher voted.
    pub incomplete: usize,
    /// CPU time per round of the student's process (every thread of it).
    pub student_cpu: Duration,
    /// CPU time per round of all teacher processes together.
    pub teachers_cpu: Duration,
}

/// [`fanout`]'s result.
#[derive(Clone, Debug)]
pub struct FanoutReport {
    /// The task.
    pub task: String,
    /// One row per (teachers, early close, charged).
    pub rows: Vec<FanoutRow>,
}

impl fmt::Display for FanoutReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "fan-out: one round of RemoteAdvisor::ask_all (one state asked of every teacher), task {}",
            self.task
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "  {:>3} teachers  {:<6} {:<9} early close {:<3}  n={:<5} p50 {:>8.1} us  p99 {:>8.1} us  mean {:>8.1} us  max {:>9.1} us  CPU per round: student {:>6.1} us, teachers {:>7.1} us  rounds without every vote {}",
                r.teachers,
                if r.unary { "unary" } else { "stream" },
                if r.charged { "charged" } else { "uncharged" },
                if r.early_close { "on" } else { "off" },
                r.latency.n,
                us(r.latency.p50),
                us(r.latency.p99),
                us(r.latency.mean),
                us(r.latency.max),
                us(r.student_cpu),
                us(r.teachers_cpu),
                r.incomplete
            )?;
        }
        Ok(())
    }
}

/// Time one student's rounds against 1 and N teacher processes: for each count, over streams
/// and over unary calls, with early close off and on, `rounds` charged rounds (fresh states of
/// a fresh student) then the same states again (free re-asks), with the CPU time they took.
pub async fn fanout(opts: &FanoutOptions) -> Result<FanoutReport, LoadError> {
    let mdp = crate::task::domains::load(&opts.domain).map_err(|e| LoadError::Invalid(format!("domain: {e}")))?;
    let rounds = opts.rounds.min(mdp.n_states());
    if rounds == 0 || opts.teachers.is_empty() || opts.teachers.contains(&0) {
        return Err(LoadError::Invalid("fan-out: need at least one round and teacher counts of at least 1".into()));
    }
    std::fs::create_dir_all(&opts.dir).map_err(io(&opts.dir))?;
    let max = *opts.teachers.iter().max().expect("non-empty");
    let procs = start_teachers(&opts.teacher_exe, &opts.dir, &opts.domain, max).await?;
    let urls: Vec<String> = procs.iter().map(TeacherProcess::url).collect();
    let mut rows = Vec::new();
    for &n in &opts.teachers {
        for (unary, early_close) in [(false, false), (false, true), (true, false), (true, true)] {
            let options = RemoteOptions {
                student_id: format!("fanout-{}-{n}-{early_close}-{unary}", std::process::id()),
                deadline: opts.deadline,
                early_close,
                unary,
                ..RemoteOptions::default()
            };
            let mut advisor = RemoteAdvisor::connect(&urls[..n], mdp.name(), mdp.fingerprint(), options).await?;
            for charged in [true, false] {
                let cpu = || {
                    let student = cpu_time(std::process::id()).unwrap_or_default();
                    let teachers = procs[..n].iter().filter_map(|p| cpu_time(p.process.pid)).sum::<Duration>();
                    (student, teachers)
                };
                let before = cpu();
                // As the student daemon asks: `ask_all` from a blocking thread (the learner's).
                let timed = tokio::task::spawn_blocking(move || {
                    let mut samples = Vec::with_capacity(rounds);
                    let mut incomplete = 0;
                    for state in 0..rounds {
                        let t = Instant::now();
                        let replies = advisor.ask_all(state);
                        samples.push(t.elapsed());
                        if replies.iter().filter(|r| matches!(r, Reply::Action { .. })).count() < n {
                            incomplete += 1;
                        }
                    }
                    (advisor, samples, incomplete)
                })
                .await
                .map_err(|e| LoadError::Invalid(format!("fan-out: the rounds' thread failed: {e}")))?;
                let (returned, mut samples, incomplete) = timed;
                advisor = returned;
                let after = cpu();
                rows.push(FanoutRow {
                    teachers: n,
                    charged,
                    early_close,
                    unary,
                    latency: Latency::of(&mut samples),
                    incomplete,
                    student_cpu: after.0.saturating_sub(before.0) / rounds as u32,
                    teachers_cpu: after.1.saturating_sub(before.1) / rounds as u32,
                });
            }
        }
    }
    for mut p in procs {
        p.process.terminate(Duration::from_secs(10)).await;
    }
    Ok(FanoutReport { task: mdp.name().to_string(), rows })
}

/// What [`memory`] measures.
#[derive(Clone, Debug)]
pub struct MemoryOptions {
    /// The `teacher` binary.
    pub teacher_exe: PathBuf,
    /// Scratch folder (ledger, log).
    pub dir: PathBuf,
    /// The task.
    pub domain: String,
    /// Students whose whole budget (|S| states) is charged.
    pub students: usize,
    /// Concurrent `AdviseBatch` calls while charging.
    pub concurrency: usize,
}

/// [`memory`]'s result. Sizes in bytes.
#[derive(Clone, Debug)]
pub struct MemoryReport {
    /// The task.
    pub task: String,
    /// |S| (records per student).
    pub states: u64,
    /// Students charged.
    pub students: usize,
    /// Records in the ledger.
    pub records: u64,
    /// RSS of the fresh teacher, no students.
    pub rss_empty: u64,
    /// RSS after charging every student.
    pub rss_full: u64,
    /// Peak RSS while charging.
    pub peak_full: u64,
    /// RSS after a restart that reloaded the ledger.
    pub rss_reloaded: u64,
    /// Ledger file size.
    pub ledger_bytes: u64,
    /// Time to charge everything.
    pub charge_time: Duration,
    /// Time from restart to `listening on` (ledger load included).
    pub reload_time: Duration,
}

impl fmt::Display for MemoryReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
        writeln!(f, "teacher memory, task {} ({} states)", self.task, self.states)?;
        writeln!(
            f,
            "  students charged          {} x {} states = {} records",
            self.students, self.states, self.records
        )?;
        writeln!(
            f,
            "  charging took             {:.2} s ({:.0} records/s, AdviseBatch)",
            self.charge_time.as_secs_f64(),
            self.records as f64 / self.charge_time.as_secs_f64()
        )?;
        writeln!(f, "  RSS, no students          {:>8.1} MiB", mib(self.rss_empty))?;
        writeln!(
            f,
            "  RSS, all charged          {:>8.1} MiB (peak {:.1} MiB)",
            mib(self.rss_full),
            mib(self.peak_full)
        )?;
        writeln!(
            f,
            "  RSS, restarted (reloaded) {:>8.1} MiB (restart to listening: {:.2} s)",
            mib(self.rss_reloaded),
            self.reload_time.as_secs_f64()
        )?;
        writeln!(f, "  ledger file               {:>8.1} MiB", mib(self.ledger_bytes))?;
        let per = self.rss_reloaded.saturating_sub(self.rss_empty) as f64 / self.records.max(1) as f64;
        writeln!(f, "  memory per record         {per:>8.1} bytes (reloaded RSS minus empty RSS)")
    }
}

/// Charge `students` students' whole budgets on one teacher process and read its RSS from
/// /proc, then restart it on the same ledger and read it again.
pub async fn memory(opts: &MemoryOptions) -> Result<MemoryReport, LoadError> {
    std::fs::create_dir_all(&opts.dir).map_err(io(&opts.dir))?;
    let ledger = opts.dir.join("t0.redb");
    let _ = std::fs::remove_file(&ledger);
    let mut procs = start_teachers(&opts.teacher_exe, &opts.dir, &opts.domain, 1).await?;
    let mut teacher = procs.pop().expect("one teacher");
    let rss_of = |p: &TeacherProcess| {
        rss(p.process.pid).ok_or_else(|| LoadError::Invalid("cannot read /proc/PID/status".into()))
    };
    let (rss_empty, _) = rss_of(&teacher)?;
    let channel = connect(&teacher.url(), None).await?;
    let mut client = teacher_client(channel, None)?;
    let d = client
        .describe(DescribeRequest {})
        .await
        .map_err(|status| LoadError::Rpc { what: "Describe".into(), status })?
        .into_inner();
    if d.default_budget < d.states {
        return Err(LoadError::Invalid("memory: the teacher's budget must be |S|".into()));
    }
    let start = Instant::now();
    let mut next = 0usize;
    let mut tasks = tokio::task::JoinSet::new();
    let concurrency = opts.concurrency.max(1);
    let mut records = 0u64;
    while next < opts.students || !tasks.is_empty() {
        while next < opts.students && tasks.len() < concurrency {
            let mut c = client.clone();
            let req = AdviseBatchRequest {
                student_id: format!("mem-{next:05}"),
                fingerprint: d.fingerprint.clone(),
                states: (0..d.states).collect(),
            };
            tasks.spawn(async move { c.advise_batch(req).await.map(|r| r.into_inner().charged) });
            next += 1;
        }
        if let Some(r) = tasks.join_next().await {
            let charged = r
                .map_err(|e| LoadError::Invalid(format!("charging task: {e}")))?
                .map_err(|status| LoadError::Rpc { what: "AdviseBatch".into(), status })?;
            records += charged;
        }
    }
    let charge_time = start.elapsed();
    let (rss_full, peak_full) = rss_of(&teacher)?;
    drop(client);
    teacher.process.terminate(Duration::from_secs(30)).await;
    let t = Instant::now();
    let mut again = start_teachers(&opts.teacher_exe, &opts.dir, &opts.domain, 1).await?;
    let reload_time = t.elapsed();
    let teacher = again.pop().expect("one teacher");
    let (rss_reloaded, _) = rss_of(&teacher)?;
    let ledger_bytes = std::fs::metadata(&ledger).map_err(io(&ledger))?.len();
    let mut teacher = teacher;
    teacher.process.terminate(Duration::from_secs(30)).await;
    Ok(MemoryReport {
        task: d.task,
        states: d.states,
        students: opts.students,
        records,
        rss_empty,
        rss_full,
        peak_full,
        rss_reloaded,
        ledger_bytes,
        charge_time,
        reload_time,
    })
}

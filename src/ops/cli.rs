//! The command lines of the operations tools: `teacher bench` ([`bench()`]), `experiment load`
//! ([`load()`]) and `experiment soak` ([`soak()`]): their clap structs and what each prints.

use crate::ops::bench::{self, BenchOptions};
use crate::ops::floor;
use crate::process::{Machine, ProcessError};
use crate::settings::positive_secs;
use crate::teacher::harness::{ProcError, TeacherLaunch, TeacherProcess};
use crate::{out, outln};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Errors of the operations commands.
#[derive(Debug, thiserror::Error)]
pub enum OpsCliError {
    /// Settings that cannot work.
    #[error("{0}")]
    Invalid(String),
    /// The benchmark or its floor comparison failed.
    #[error(transparent)]
    Bench(#[from] bench::BenchError),
    /// A load tool or the soak failed.
    #[error(transparent)]
    Load(#[from] super::LoadError),
    /// A teacher process failed.
    #[error(transparent)]
    Proc(#[from] ProcError),
    /// A runtime could not start.
    #[error(transparent)]
    Process(#[from] ProcessError),
    /// A file or folder.
    #[error("{what}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The local PostgreSQL of `teacher bench --postgres local`.
    #[error("starting a local PostgreSQL for the benchmark: {0}")]
    Postgres(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// A binary the tool runs is missing.
    #[error("{} not found: build it (cargo build --release) or give --bin-dir", .0.display())]
    Missing(PathBuf),
    /// The soak found a broken invariant.
    #[error("the soak found lost charges, changed answers, over-spent budgets or failed students")]
    SoakFailed,
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> OpsCliError {
    let what = what.into();
    move |source| OpsCliError::Io { what, source }
}

fn current_thread() -> Result<tokio::runtime::Runtime, OpsCliError> {
    Ok(crate::process::runtime(Some(1))?)
}

/// `teacher bench-floors` (hidden): the floors `teacher bench` starts as a process of its own.
#[derive(Args)]
pub struct BenchFloorsArgs {
    /// Worker threads of the floors' runtime.
    #[arg(long, default_value_t = 1)]
    pub server_threads: usize,
}

/// `teacher bench-floors`: serve the floors until stdin closes.
pub fn bench_floors(args: &BenchFloorsArgs) -> Result<(), OpsCliError> {
    Ok(floor::serve(args.server_threads)?)
}

#[derive(Args)]
pub struct BenchArgs {
    /// Benchmark this (token-less) teacher instead of starting one.
    #[arg(long, value_name = "URL")]
    pub addr: Option<String>,
    /// Domain of the teacher started by the benchmark.
    #[arg(long, default_value = "block-dude", value_name = "SPEC")]
    pub domain: String,
    /// Sequential uncharged queries timed.
    #[arg(long, default_value_t = 20_000)]
    pub uncharged_samples: usize,
    /// Sequential charged queries timed.
    #[arg(long, default_value_t = 2_000)]
    pub charged_samples: usize,
    /// Concurrent clients of the throughput runs.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64")]
    pub clients: Vec<usize>,
    /// Seconds per throughput run.
    #[arg(long, default_value = "3", value_parser = positive_secs)]
    pub seconds: Duration,
    /// Connections shared by a run's clients [default: one per client].
    #[arg(long)]
    pub connections: Option<usize>,
    /// Queries in flight per client in the AdviseStream runs (0 skips them).
    #[arg(long, default_value_t = 32)]
    pub stream_window: usize,
    /// --worker-threads of the teacher started by the benchmark.
    #[arg(long, default_value_t = 1)]
    pub server_threads: usize,
    /// Also benchmark a teacher started on this PostgreSQL ledger (a postgres:// URL, or `local` for a
    /// temporary server started by the benchmark with PostgreSQL's durable defaults), in the same run, and
    /// print both teachers' charged throughput side by side. Not with --addr.
    #[arg(long, value_name = "URL|local")]
    pub postgres: Option<String>,
    /// Round trips per round of the floor comparison: the teacher's uncharged Advise against a bare
    /// tonic echo (same proto, constant reply) and a bare TCP echo, interleaved, unpinned and pinned
    /// to one CPU (0 skips it).
    #[arg(long, default_value_t = 2_000)]
    pub floor_samples: usize,
    /// Rounds of the floor comparison.
    #[arg(long, default_value_t = 5)]
    pub floor_rounds: usize,
}

/// Load tools over real teacher processes (throughput and per-query latency: `teacher bench`).
#[derive(Subcommand)]
pub enum LoadCommand {
    /// One student's round latency (a RemoteAdvisor::ask_all round) against 1 and N teachers.
    Fanout {
        /// Teacher counts to compare.
        #[arg(long, value_delimiter = ',', default_value = "1,10")]
        teachers: Vec<usize>,
        /// The task the teachers serve.
        #[arg(long, default_value = "block-dude")]
        domain: String,
        /// Rounds timed per configuration (at most |S|).
        #[arg(long, default_value_t = 500)]
        rounds: usize,
        /// Per-round deadline in milliseconds.
        #[arg(long, default_value_t = 500)]
        deadline_ms: u64,
        #[command(flatten)]
        bins: BinArgs,
    },
    /// Resident memory of one teacher holding N students' ledgers (each student's whole budget).
    Memory {
        /// Students charged.
        #[arg(long, default_value_t = 1000)]
        students: usize,
        /// The task (each student is charged every state).
        #[arg(long, default_value = "block-dude")]
        domain: String,
        /// Concurrent AdviseBatch calls while charging.
        #[arg(long, default_value_t = 8)]
        concurrency: usize,
        #[command(flatten)]
        bins: BinArgs,
    },
}

/// Where the binaries and the scratch files are.
#[derive(Args)]
pub struct BinArgs {
    /// Folder holding the teacher and student binaries [default: this program's folder].
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Scratch folder for ledgers and logs [default: a new folder under the system temp dir].
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
}

/// Settings of the soak.
#[derive(Args)]
pub struct SoakArgs {
    /// How long the faults go on, in minutes (fractions allowed: 0.1 is 6 s).
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Seed of the fault schedule and of the simulated students.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Teacher processes.
    #[arg(long, default_value_t = 5)]
    pub teachers: usize,
    /// Student daemons running at once.
    #[arg(long, default_value_t = 3)]
    pub students: usize,
    /// Simulated students (unary Advise loops) inside this process.
    #[arg(long, default_value_t = 6)]
    pub probers: usize,
    /// The task.
    #[arg(long, default_value = "grid-world")]
    pub domain: String,
    /// Every student's budget at every teacher (below |S|).
    #[arg(long, default_value_t = 40)]
    pub budget: u64,
    /// Mean seconds between fault events.
    #[arg(long, default_value_t = 2.0)]
    pub mean_interval_secs: f64,
    /// Iterations of each student daemon's run.
    #[arg(long, default_value_t = 20)]
    pub student_iterations: usize,
    /// Steps per iteration of each student daemon's run.
    #[arg(long, default_value_t = 300)]
    pub student_steps: u64,
    #[command(flatten)]
    pub bins: BinArgs,
}

// ---------------------------------------------------------------------------------------------
// teacher bench

/// Start a teacher process for `teacher bench` (in the process-managing runtime `rt`): this
/// program (the `teacher` binary) on a redb ledger in `dir`, or on the PostgreSQL ledger
/// `postgres` (under a teacher id of its own).
fn start_teacher(
    rt: &tokio::runtime::Runtime,
    domain: &str,
    threads: usize,
    dir: &Path,
    postgres: Option<&str>,
) -> Result<TeacherProcess, OpsCliError> {
    std::fs::create_dir_all(dir).map_err(io(format!("creating {}", dir.display())))?;
    let exe = std::env::current_exe().map_err(io("locating the teacher binary"))?;
    let launch = TeacherLaunch::new(exe)
        .args(["--domain", domain, "--listen", "127.0.0.1:0", "--log", "warn", "--worker-threads"])
        .args([threads.to_string(), "--ledger".to_string()]);
    let launch = match postgres {
        Some(url) => launch.args([url.to_string(), "--teacher-id".into(), format!("bench-{}", std::process::id())]),
        None => launch.args([dir.join("bench.redb")]),
    };
    Ok(rt.block_on(launch.spawn())?)
}

/// Stop a teacher started by [`start_teacher`] and remove its folder.
fn stop_teacher(rt: &tokio::runtime::Runtime, mut teacher: TeacherProcess, dir: &Path) {
    rt.block_on(teacher.process.terminate(Duration::from_secs(10)));
    let _ = std::fs::remove_dir_all(dir);
}

/// `teacher bench`: latency and throughput of a teacher (started here unless `--addr`), and
/// with `--postgres` the same on a PostgreSQL ledger beside it.
pub fn bench(args: &BenchArgs) -> Result<(), OpsCliError> {
    if args.addr.is_some() && args.postgres.is_some() {
        return Err(OpsCliError::Invalid("--postgres starts its own teacher: not with --addr".into()));
    }
    // Teacher processes are started and stopped on their own runtime.
    let procs = current_thread()?;
    let dir = std::env::temp_dir().join(format!("teacher-bench-{}-redb", std::process::id()));
    let child = match &args.addr {
        Some(_) => None,
        None => Some(start_teacher(&procs, &args.domain, args.server_threads, &dir, None)?),
    };
    let addr = args.addr.clone().unwrap_or_else(|| child.as_ref().map(TeacherProcess::url).unwrap_or_default());
    let mut opts = BenchOptions::new(addr.clone());
    opts.uncharged_samples = args.uncharged_samples;
    opts.charged_samples = args.charged_samples;
    opts.clients = args.clients.clone();
    opts.duration = args.seconds;
    opts.connections = args.connections;
    opts.stream_window = args.stream_window;
    // The load generator runs on one thread, like a student daemon's network loop; the other
    // core is left to the teacher. A runtime per run: dropping it closes the run's connections,
    // so that its teacher stops at once.
    let run = |opts: &BenchOptions| -> Result<bench::BenchReport, OpsCliError> {
        Ok(current_thread()?.block_on(bench::run(opts))?)
    };
    let machine = Machine::now();
    let report = run(&opts);
    let floors = match (&report, args.floor_samples) {
        (Ok(_), 1..) => {
            let floor_opts = floor::FloorOptions {
                samples: args.floor_samples,
                rounds: args.floor_rounds,
                server_threads: args.server_threads,
            };
            Some(
                std::env::current_exe()
                    .map_err(|source| bench::BenchError::Io { what: "locating the teacher binary", source })
                    .and_then(|exe| floor::measure(&exe, &addr, child.as_ref().map(|c| c.process.pid), &floor_opts)),
            )
        }
        _ => None,
    };
    let started = child.is_some();
    if let Some(c) = child {
        stop_teacher(&procs, c, &dir);
    }
    let report = report?;
    outln!(
        "teacher at {addr}{}",
        if started { " (started by the benchmark, durable redb ledger in a temp dir)" } else { "" }
    );
    outln!("{machine}");
    out!("{report}");
    if let Some(floors) = floors {
        outln!("uncharged unary Advise against its floors (same run, interleaved, p50):");
        for f in floors? {
            out!("{f}");
        }
    }
    let Some(pg) = &args.postgres else { return Ok(()) };

    // The same benchmark on a PostgreSQL ledger, then both side by side.
    let dir = std::env::temp_dir().join(format!("teacher-bench-{}-postgres", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (cluster, url, shown) = if pg == "local" {
        let c = crate::teacher::ledger::pg_cluster::LocalCluster::start(&dir, true)
            .map_err(|e| OpsCliError::Postgres(e.into()))?;
        let url = c.url();
        (
            Some(c),
            url,
            "a local PostgreSQL started by the benchmark (unix socket, fsync and synchronous_commit on)".to_string(),
        )
    } else {
        (None, pg.clone(), crate::teacher::ledger::postgres::redact(pg))
    };
    let result = (|| -> Result<(), OpsCliError> {
        let pg_child = start_teacher(&procs, &args.domain, args.server_threads, &dir, Some(&url))?;
        let pg_addr = pg_child.url();
        let mut pg_opts = opts.clone();
        pg_opts.addr = pg_addr.clone();
        let pg_report = run(&pg_opts);
        stop_teacher(&procs, pg_child, &dir.join("teacher"));
        let pg_report = pg_report?;
        outln!();
        outln!("teacher at {pg_addr} on a PostgreSQL ledger: {shown}");
        out!("{pg_report}");
        outln!();
        outln!("charged throughput, redb vs PostgreSQL ledger (same run, same machine, queries/s):");
        outln!("  {:<18} {:>7} {:>10} {:>11} {:>15}", "mode", "clients", "redb", "postgres", "postgres/redb");
        for t in report.throughput.iter().filter(|t| t.charged) {
            let Some(p) = pg_report.throughput.iter().find(|p| p.charged && p.mode == t.mode && p.clients == t.clients)
            else {
                continue;
            };
            let mode = match t.mode {
                bench::Mode::Unary => "unary Advise".to_string(),
                bench::Mode::Stream { window } => format!("AdviseStream w={window}"),
            };
            outln!("  {mode:<18} {:>7} {:>10.0} {:>11.0} {:>15.2}", t.clients, t.qps(), p.qps(), p.qps() / t.qps());
        }
        Ok(())
    })();
    drop(cluster);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

// ---------------------------------------------------------------------------------------------
// experiment load, experiment soak

impl BinArgs {
    fn exe(&self, name: &str) -> Result<PathBuf, OpsCliError> {
        let p = crate::teacher::harness::sibling_exe(self.bin_dir.as_deref(), name);
        if !p.exists() {
            return Err(OpsCliError::Missing(p));
        }
        Ok(p)
    }

    /// The scratch folder and, when it is a temporary one, its guard.
    fn work(&self, what: &str) -> Result<(PathBuf, Option<TempDir>), OpsCliError> {
        match &self.work_dir {
            Some(d) => Ok((d.clone(), None)),
            None => {
                let t = TempDir::new(what)?;
                Ok((t.0.clone(), Some(t)))
            }
        }
    }
}

/// A scratch folder removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(what: &str) -> Result<TempDir, OpsCliError> {
        let p = std::env::temp_dir().join(format!("policy-advice-{what}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).map_err(io(format!("creating {}", p.display())))?;
        Ok(TempDir(p))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `experiment load fanout|memory`: the machine, then the tool's report.
pub fn load(cmd: LoadCommand) -> Result<(), OpsCliError> {
    let rt = crate::process::runtime(None)?;
    match cmd {
        LoadCommand::Fanout { teachers, domain, rounds, deadline_ms, bins } => {
            let (dir, _guard) = bins.work("fanout")?;
            let opts = super::FanoutOptions {
                teacher_exe: bins.exe("teacher")?,
                dir,
                domain,
                teachers,
                rounds,
                deadline: Duration::from_millis(deadline_ms),
            };
            outln!("{}", Machine::now());
            out!("{}", rt.block_on(super::fanout(&opts))?);
        }
        LoadCommand::Memory { students, domain, concurrency, bins } => {
            let (dir, _guard) = bins.work("memory")?;
            let opts = super::MemoryOptions { teacher_exe: bins.exe("teacher")?, dir, domain, students, concurrency };
            outln!("{}", Machine::now());
            out!("{}", rt.block_on(super::memory(&opts))?);
        }
    }
    Ok(())
}

/// `experiment soak`: the machine, the soak's report, and an error when it found a fault.
pub fn soak(a: SoakArgs) -> Result<(), OpsCliError> {
    if !(a.minutes.is_finite() && a.minutes > 0.0) {
        return Err(OpsCliError::Invalid(format!("--minutes {}: expected a positive number", a.minutes)));
    }
    if !(a.mean_interval_secs.is_finite() && a.mean_interval_secs > 0.0) {
        return Err(OpsCliError::Invalid(format!(
            "--mean-interval-secs {}: expected a positive number",
            a.mean_interval_secs
        )));
    }
    let (dir, _guard) = a.bins.work("soak")?;
    let mut o = super::soak::SoakOptions::new(
        a.bins.exe("teacher")?,
        a.bins.exe("student")?,
        dir,
        Duration::from_secs_f64(a.minutes * 60.0),
        a.seed,
    );
    o.teachers = a.teachers;
    o.students = a.students;
    o.probers = a.probers;
    o.domain = a.domain;
    o.budget = a.budget;
    o.mean_interval = Duration::from_secs_f64(a.mean_interval_secs);
    o.student_iterations = a.student_iterations;
    o.student_steps = a.student_steps;
    outln!("{}", Machine::now());
    eprintln!("soak: {} min, files in {}", a.minutes, o.dir.display());
    let report = crate::process::runtime(None)?.block_on(super::soak::soak(&o))?;
    outln!("{report}");
    if !report.ok() {
        return Err(OpsCliError::SoakFailed);
    }
    Ok(())
}

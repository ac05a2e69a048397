//! `student`: the student daemon. Connects to live teacher servers, builds the online grand
//! teacher from their majority vote and runs the REGAL.C mixing loop (Algorithm 3) locally.
//! A thin clap wrapper around `policy_advice::student`.

use anyhow::{bail, Context, Result};
use clap::{Args, CommandFactory, Parser, Subcommand};
use policy_advice::lab::experiment::{LearnerArgs, RunArgs};
use policy_advice::student::remote::{Discovery, RemoteOptions};
use policy_advice::student::{self, StudentConfig};
use policy_advice::teacher::client::ClientTls;
use policy_advice::{out, outln};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "student",
    version,
    about = "The student daemon: majority-votes live teachers over gRPC and learns with the REGAL.C mixing loop",
    args_override_self = true
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Learn on a task with advice from teacher servers; writes curve.csv, curve.json,
    /// grand_teacher.json, summary.json and checkpoint.json into --out.
    Run(Box<RunCommand>),
    /// Print a running student's status (GET /status on its --status address) as JSON.
    Status {
        /// The student's status address, for example 127.0.0.1:7070.
        #[arg(long)]
        addr: SocketAddr,
    },
}

#[derive(Args)]
#[command(args_override_self = true)]
struct RunCommand {
    /// Read flags from a TOML file (keys are the long flag names: `domain = "grid-world"`,
    /// `teacher = ["http://127.0.0.1:50051"]`); flags and environment variables win over the file.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The task: combination-lock[:n=..], grid-world[:map=..,p=..], block-dude, mdp:<file.json>.
    /// Every teacher must serve the same task (fingerprints are compared).
    #[arg(long, env = "STUDENT_DOMAIN")]
    domain: String,
    /// A teacher's address (http://host:port or https://host:port); repeat for each teacher.
    #[arg(long = "teacher", value_name = "URL", env = "STUDENT_TEACHERS", value_delimiter = ',')]
    teachers: Vec<String>,
    /// A file with one teacher address per line (`#` starts a comment).
    #[arg(long, value_name = "FILE")]
    teachers_file: Option<PathBuf>,
    /// Find the teachers by resolving a name to many addresses, e.g. a Kubernetes headless
    /// Service `teacher.advice.svc:50051` (also http://NAME:PORT or https://NAME:PORT; https is
    /// the default with --tls-ca). Re-resolved every --dns-interval-ms: new teachers are
    /// fingerprint-checked and then vote, vanished ones stop voting.
    #[arg(long, value_name = "NAME:PORT", env = "STUDENT_TEACHERS_DNS")]
    teachers_dns: Option<String>,
    /// Milliseconds between re-resolutions of --teachers-dns (at least 10).
    #[arg(long, default_value_t = 5000, value_name = "MS")]
    dns_interval_ms: u64,
    /// How long to wait at start-up for --teachers-dns to resolve to at least one teacher.
    #[arg(long, default_value_t = 60_000, value_name = "MS")]
    dns_wait_ms: u64,
    /// Most teachers --teachers-dns may add over a run (every address ever seen keeps a slot).
    #[arg(long, default_value_t = 256, value_name = "N")]
    max_teachers: usize,
    /// ours (the mixing loop) or reuse:PSI (probabilistic policy reuse).
    #[arg(long, default_value = "ours")]
    method: String,
    /// Seed of every random choice of the run.
    #[arg(long, default_value_t = 0, env = "STUDENT_SEED")]
    seed: u64,
    /// The learner's knobs, the same as `experiment run`'s.
    #[command(flatten)]
    learner: LearnerArgs,
    /// Output folder.
    #[arg(long, default_value = "student-run", env = "STUDENT_OUT")]
    out: PathBuf,
    /// Continue the run whose checkpoint is in --out.
    #[arg(long)]
    resume: bool,
    /// The student id sent to the teachers (teachers with tokens take it from the token).
    #[arg(long, default_value = "student", env = "STUDENT_ID")]
    student_id: String,
    /// Bearer token for teachers that require one.
    #[arg(long, env = "STUDENT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) for https:// teachers.
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// Client key (PEM) for mutual TLS.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Server name to verify when it differs from the address's host.
    #[arg(long)]
    tls_domain: Option<String>,
    /// Per-round deadline in milliseconds: replies after it do not vote.
    #[arg(long, default_value_t = 500)]
    deadline_ms: u64,
    /// Retries of a query that failed in transport (UNAVAILABLE, a dropped connection), within the round.
    #[arg(long, default_value_t = 3)]
    retries: u32,
    /// Wait for every reply (up to the deadline) even when the vote is already decided.
    #[arg(long)]
    no_early_close: bool,
    /// Serve GET /status (JSON) and GET /status.html (a live page) on this address, for example 127.0.0.1:7070.
    #[arg(long, value_name = "ADDR")]
    status: Option<SocketAddr>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

fn read(path: &PathBuf) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

impl RunCommand {
    fn teachers(&self) -> Result<Vec<String>> {
        let mut all = self.teachers.clone();
        if let Some(path) = &self.teachers_file {
            let text = std::fs::read_to_string(path).with_context(|| format!("teachers file {}", path.display()))?;
            for line in text.lines() {
                let line = line.split('#').next().unwrap_or("").trim();
                if !line.is_empty() {
                    all.push(line.to_string());
                }
            }
        }
        if all.is_empty() && self.teachers_dns.is_none() {
            bail!(
                "no teachers: give --teacher <URL> (repeatable), --teachers-file <FILE> or --teachers-dns <NAME:PORT>"
            );
        }
        Ok(all)
    }

    fn config(&self) -> Result<StudentConfig> {
        let mut args = RunArgs::for_domain(&self.domain);
        args.method = self.method.clone();
        args.trials = 1;
        args.seed = self.seed;
        args.learner = self.learner.clone();
        args.quiet = true;
        let tls = if self.tls_ca.is_some() || self.tls_cert.is_some() || self.tls_domain.is_some() {
            Some(ClientTls {
                ca: self.tls_ca.as_ref().map(read).transpose()?,
                identity: match (&self.tls_cert, &self.tls_key) {
                    (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
                    _ => None,
                },
                domain: self.tls_domain.clone(),
            })
        } else {
            None
        };
        let discovery = match &self.teachers_dns {
            Some(spec) => {
                let mut d = Discovery::parse(spec, tls.is_some())?;
                if self.max_teachers == 0 {
                    bail!("--max-teachers: at least 1");
                }
                d.interval = Duration::from_millis(self.dns_interval_ms);
                d.startup_wait = Duration::from_millis(self.dns_wait_ms);
                d.max_teachers = self.max_teachers;
                Some(d)
            }
            None => None,
        };
        Ok(StudentConfig {
            learner: args,
            teachers: self.teachers()?,
            remote: RemoteOptions {
                student_id: self.student_id.clone(),
                token: self.token.clone(),
                tls,
                deadline: Duration::from_millis(self.deadline_ms),
                retries: self.retries,
                early_close: !self.no_early_close,
                discovery,
                ..RemoteOptions::default()
            },
            out: self.out.clone(),
            resume: self.resume,
            status: self.status,
            progress: !self.quiet,
        })
    }
}

async fn run(cmd: RunCommand) -> Result<()> {
    let config = cmd.config()?;
    let out = config.out.clone();
    let work = student::run(config, |s| {
        eprintln!(
            "iteration {}/{} done: average reward {:.4} (lambda* {:.4}), regret {:.1}, teachers alive {}, checkpoint written",
            s.iteration, s.iterations, s.last_average_reward, s.lambda_star, s.cumulative_regret, s.teachers_alive
        );
    });
    tokio::select! {
        r = work => {
            let report = r?;
            outln!("{}", report.csv.trim_end());
            eprintln!("results in {}", out.display());
            Ok(())
        }
        _ = shutdown_signal() => {
            eprintln!("interrupted; the last iteration's checkpoint is in {}: continue with --resume", out.display());
            std::process::exit(130);
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing a SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

fn main() {
    // `error: ...` with its causes, and no backtrace even under RUST_BACKTRACE=1: an input
    // error is not a crash.
    if let Err(e) = try_main() {
        eprintln!("error: {}", policy_advice::text::error_chain(e.as_ref()));
        std::process::exit(1);
    }
}

fn try_main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "policy_advice=warn".into()),
        )
        .init();
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    let run_cmd = Cli::command().find_subcommand("run").cloned().expect("run is a subcommand");
    let argv = if argv.get(1).is_some_and(|a| a == "run") {
        policy_advice::settings::expand(argv, 2, &run_cmd, None)?
    } else {
        argv
    };
    let cli = Cli::parse_from(argv);
    let runtime = tokio::runtime::Runtime::new()?;
    match cli.command {
        Command::Run(cmd) => runtime.block_on(run(*cmd)),
        Command::Status { addr } => {
            let body = runtime.block_on(policy_advice::http::get(addr, "/status"))?;
            out!("{body}");
            Ok(())
        }
    }
}

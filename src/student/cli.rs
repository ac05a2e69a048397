//! The `student` command line: its clap structs, the run's settings ([`RunCommand::config`],
//! through [`crate::settings`]: flag > env > file > default) and [`run`], the daemon until it
//! finishes or a shutdown signal stops it between checkpoints.

use crate::lab::experiment::{LearnerArgs, RunArgs};
use crate::outln;
use crate::student::remote::{Discovery, RemoteOptions};
use crate::student::{StudentConfig, StudentError};
use crate::teacher::client::{ClientError, ClientTls};
use clap::{Args, Parser, Subcommand};
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Errors of the `student` commands.
#[derive(Debug, thiserror::Error)]
pub enum StudentCliError {
    /// Settings that cannot work.
    #[error("{0}")]
    Invalid(&'static str),
    /// The teachers file.
    #[error("teachers file {}", path.display())]
    TeachersFile {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A TLS file.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The run.
    #[error(transparent)]
    Student(#[from] StudentError),
    /// The discovery name.
    #[error(transparent)]
    Remote(#[from] crate::student::remote::RemoteError),
}

/// The `student` command line with `student run`'s config file expanded (see
/// [`crate::settings::parse`]).
pub fn parse(argv: Vec<std::ffi::OsString>) -> Result<Cli, crate::settings::ConfigError> {
    crate::settings::parse(argv, Some("STUDENT_CONFIG"))
}

/// The `student` command line.
#[derive(Parser)]
#[command(
    name = "student",
    version,
    about = "The student daemon: majority-votes live teachers over gRPC and learns with the REGAL.C mixing loop",
    args_override_self = true
)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands of `student`.
#[derive(Subcommand)]
pub enum Command {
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
pub struct RunCommand {
    /// Read flags from a TOML file (keys are the long flag names: `domain = "grid-world"`,
    /// `teacher = ["http://127.0.0.1:50051"]`); flags and environment variables win over the file.
    #[arg(long, value_name = "FILE", env = "STUDENT_CONFIG")]
    pub config: Option<PathBuf>,
    /// The task: combination-lock[:n=..], grid-world[:map=..,p=..], block-dude, mdp:<file.json>.
    /// Every teacher must serve the same task (fingerprints are compared).
    #[arg(long, env = "STUDENT_DOMAIN")]
    pub domain: String,
    /// A teacher's address (http://host:port or https://host:port); repeat for each teacher.
    #[arg(long = "teacher", value_name = "URL", env = "STUDENT_TEACHERS", value_delimiter = ',')]
    pub teachers: Vec<String>,
    /// A file with one teacher address per line (`#` starts a comment).
    #[arg(long, value_name = "FILE")]
    pub teachers_file: Option<PathBuf>,
    /// Find the teachers by resolving a name to many addresses, e.g. a Kubernetes headless
    /// Service `teacher.advice.svc:50051` (also http://NAME:PORT or https://NAME:PORT; https is
    /// the default with --tls-ca). Re-resolved every --dns-interval-ms: new teachers are
    /// fingerprint-checked and then vote, vanished ones stop voting.
    #[arg(long, value_name = "NAME:PORT", env = "STUDENT_TEACHERS_DNS")]
    pub teachers_dns: Option<String>,
    /// Milliseconds between re-resolutions of --teachers-dns (at least 10).
    #[arg(long, default_value_t = 5000, value_name = "MS")]
    pub dns_interval_ms: u64,
    /// How long to wait at start-up for --teachers-dns to resolve to at least one teacher.
    #[arg(long, default_value_t = 60_000, value_name = "MS")]
    pub dns_wait_ms: u64,
    /// Most teachers --teachers-dns may add over a run (every address ever seen keeps a slot).
    #[arg(long, default_value_t = 256, value_name = "N")]
    pub max_teachers: usize,
    /// ours (the mixing loop) or reuse:PSI (probabilistic policy reuse).
    #[arg(long, default_value = "ours")]
    pub method: crate::learn::run::Method,
    /// Seed of every random choice of the run.
    #[arg(long, default_value_t = 0, env = "STUDENT_SEED")]
    pub seed: u64,
    /// The learner's knobs, the same as `experiment run`'s.
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Output folder.
    #[arg(long, default_value = "student-run", env = "STUDENT_OUT")]
    pub out: PathBuf,
    /// Continue the run whose checkpoint is in --out.
    #[arg(long)]
    pub resume: bool,
    /// The student id sent to the teachers (teachers with tokens take it from the token).
    #[arg(long, default_value = "student", env = "STUDENT_ID")]
    pub student_id: String,
    /// Bearer token for teachers that require one.
    #[arg(long, env = "STUDENT_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// CA certificate (PEM) for https:// teachers.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// Client key (PEM) for mutual TLS.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Server name to verify when it differs from the address's host.
    #[arg(long)]
    pub tls_domain: Option<String>,
    /// Per-round deadline in milliseconds: replies after it do not vote.
    #[arg(long, default_value_t = 500)]
    pub deadline_ms: u64,
    /// Retries of a query that failed in transport (UNAVAILABLE, a dropped connection), within the round.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
    /// Wait for every reply (up to the deadline) even when the vote is already decided.
    #[arg(long)]
    pub no_early_close: bool,
    /// Ask each query by a unary Advise call instead of over one persistent AdviseStream per
    /// teacher (for a path that cannot carry a bidirectional stream; slower).
    #[arg(long)]
    pub unary: bool,
    /// Serve GET /status (JSON) and GET /status.html (a live page) on this address, for example 127.0.0.1:7070.
    #[arg(long, value_name = "ADDR")]
    pub status: Option<SocketAddr>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl RunCommand {
    /// The teacher addresses: `--teacher` and the lines of `--teachers-file`.
    pub fn teachers(&self) -> Result<Vec<String>, StudentCliError> {
        let mut all = self.teachers.clone();
        if let Some(path) = &self.teachers_file {
            let text = std::fs::read_to_string(path)
                .map_err(|source| StudentCliError::TeachersFile { path: path.clone(), source })?;
            for line in text.lines() {
                let line = line.split('#').next().unwrap_or("").trim();
                if !line.is_empty() {
                    all.push(line.to_string());
                }
            }
        }
        if all.is_empty() && self.teachers_dns.is_none() {
            return Err(StudentCliError::Invalid(
                "no teachers: give --teacher <URL> (repeatable), --teachers-file <FILE> or --teachers-dns <NAME:PORT>",
            ));
        }
        Ok(all)
    }

    /// The daemon's settings.
    pub fn config(&self) -> Result<StudentConfig, StudentCliError> {
        let mut args = RunArgs::for_domain(&self.domain);
        args.method = self.method;
        args.trials = 1;
        args.seed = self.seed;
        args.learner = self.learner.clone();
        args.quiet = true;
        let tls = if self.tls_ca.is_some() || self.tls_cert.is_some() || self.tls_domain.is_some() {
            let identity = self.tls_cert.as_deref().zip(self.tls_key.as_deref());
            Some(ClientTls::from_files(self.tls_ca.as_deref(), identity, self.tls_domain.clone())?)
        } else {
            None
        };
        let discovery = match &self.teachers_dns {
            Some(spec) => {
                let mut d = Discovery::parse(spec, tls.is_some())?;
                if self.max_teachers == 0 {
                    return Err(StudentCliError::Invalid("--max-teachers: at least 1"));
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
                unary: self.unary,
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

/// How a [`run`] ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunEnd {
    /// Every iteration is done; the curve is printed.
    Finished,
    /// `shutdown` came first; the last iteration's checkpoint is in `--out`.
    Interrupted,
}

/// `student run`: the daemon, with a line on stderr per iteration; the curve on stdout at the
/// end. When `shutdown` resolves first, says where the checkpoint is and returns
/// [`RunEnd::Interrupted`] (the binary then exits with status 130).
pub async fn run<F>(cmd: &RunCommand, shutdown: F) -> Result<RunEnd, StudentCliError>
where
    F: Future<Output = ()>,
{
    let config = cmd.config()?;
    let out = config.out.clone();
    let work = crate::student::run(config, |s| {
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
            Ok(RunEnd::Finished)
        }
        _ = shutdown => {
            eprintln!("interrupted; the last iteration's checkpoint is in {}: continue with --resume", out.display());
            Ok(RunEnd::Interrupted)
        }
    }
}

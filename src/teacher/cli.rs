//! The `teacher` command line: its clap structs, the merged settings of `teacher serve`
//! ([`ServeArgs::settings`], through [`crate::settings`]: flag > env > file > default), the
//! serving loop ([`run`]) and the client commands `ask`, `budget`, `describe` and `health`
//! (`bench` is [`crate::ops::cli`]). `bin/teacher.rs` only parses, binds and calls these.

use crate::outln;
use crate::process::shutdown_signal;
use crate::settings::positive_secs;
use crate::task::policies::PolicyKind;
use crate::teacher::client::{connect, teacher_client, Client, ClientError, ClientTls};
use crate::teacher::error::ServeError;
use crate::teacher::proto::v1::{
    advise_result, AdviseBatchRequest, AdviseRequest, BudgetRequest, DescribeRequest, DescribeResponse,
};
use crate::teacher::{BudgetSpec, Limits, Teacher, TeacherConfig, TlsPem, TokenMap};
use clap::{Args, Parser, Subcommand};
use std::future::Future;
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;
use tokio::net::TcpListener;

/// An error that came as text or as an error of its own (kept as the source either way).
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Errors of the `teacher` commands.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A required setting is missing.
    #[error("no {what}: give {from}")]
    Missing {
        /// The setting.
        what: &'static str,
        /// Where it can come from.
        from: String,
    },
    /// Settings that do not fit together.
    #[error("{0}")]
    Conflict(&'static str),
    /// The tokens file.
    #[error("tokens file {0}")]
    Tokens(#[source] BoxError),
    /// The teacher id.
    #[error("--teacher-id: {0}")]
    TeacherId(#[source] BoxError),
    /// The teacher could not start or stopped serving.
    #[error(transparent)]
    Serve(#[from] ServeError),
    /// Opening the teacher failed unexpectedly.
    #[error("opening the teacher")]
    Open(#[source] tokio::task::JoinError),
    /// The teacher could not be reached.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The teacher answered with an error.
    #[error("{}: {message}", code_name(*code))]
    Status {
        /// The gRPC code.
        code: tonic::Code,
        /// The teacher's message.
        message: String,
    },
    /// No answer in time.
    #[error("no answer from {addr} within {timeout:?}")]
    Timeout {
        /// The teacher.
        addr: String,
        /// How long it was given.
        timeout: Duration,
    },
    /// Some states of a batch were refused.
    #[error("{failed} of {total} states were refused")]
    Refused {
        /// Refused states.
        failed: usize,
        /// States asked.
        total: usize,
    },
    /// A health check found the service not serving.
    #[error("{name}: {status}")]
    NotServing {
        /// The service (`server` for the whole server).
        name: String,
        /// Its status.
        status: &'static str,
    },
}

impl From<tonic::Status> for CliError {
    fn from(s: tonic::Status) -> CliError {
        CliError::Status { code: s.code(), message: s.message().to_string() }
    }
}

/// The `teacher` command line.
#[derive(Parser)]
#[command(
    name = "teacher",
    version,
    about = "A policy-advice teacher: answers \"which action in state s?\" over gRPC, charging each student's budget durably",
    long_about = "A policy-advice teacher (Zhan, Bou Ammar & Taylor, IJCAI 2016).\n\n\
        `teacher serve` holds one policy for one task and answers students' per-state queries over gRPC \
        (service advice.v1.Teacher, plus gRPC health and reflection), charging one unit of the student's budget \
        the first time a (student, state) pair is asked and recording it durably in an embedded database before \
        replying; asking again is free and returns the same action.\n\n\
        `teacher ask`, `teacher budget` and `teacher describe` query a running teacher; `teacher bench` measures one."
)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands of `teacher`.
#[derive(Subcommand)]
pub enum Command {
    /// Serve a teacher policy (settings from flags, TEACHER_* environment variables or a TOML file).
    #[command(
        after_help = "Each setting comes from its flag, else its environment variable, else the --config file, else \
        its default.\n\nExample:\n  teacher serve --domain grid-world --policy optimal --listen 127.0.0.1:50051 \
        --ledger teacher-1.redb --budget states --metrics 127.0.0.1:9464\n\nOn startup it prints `listening on ADDR` \
        on stdout. SIGINT/SIGTERM stop it gracefully: in-flight charges finish and are durable."
    )]
    Serve(Box<ServeArgs>),
    /// Ask a teacher for its action in one or more states (charged the first time).
    Ask(AskArgs),
    /// Show a student's budget: spent, left, total.
    Budget(BudgetArgs),
    /// Show the task, the policy and the default budget of a teacher.
    Describe(DescribeArgs),
    /// Measure Advise latency and throughput (starts its own teacher unless --addr is given).
    #[cfg(feature = "ops")]
    Bench(crate::ops::cli::BenchArgs),
    /// The floors of `teacher bench` as a process of their own (started by the bench).
    #[cfg(feature = "ops")]
    #[command(hide = true)]
    BenchFloors(crate::ops::cli::BenchFloorsArgs),
    /// Ask a teacher's gRPC health service; exit 0 when it is SERVING (for container and
    /// supervisor health checks).
    Health(HealthArgs),
}

#[derive(Args)]
pub struct HealthArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// The service to check ("" is the server as a whole).
    #[arg(long, default_value = "advice.v1.Teacher")]
    pub service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value = "3", value_parser = positive_secs)]
    pub timeout_secs: Duration,
}

/// Settings of `teacher serve`. Precedence: flag, then environment variable, then the --config
/// file, then the default.
#[derive(Args, Default)]
pub struct ServeArgs {
    /// TOML file with any of the settings below (keys: domain, policy, listen, ledger, teacher_id, budget, tokens, tls_cert,
    /// tls_key, client_ca, metrics, max_message_bytes, max_batch, concurrency, max_streams_per_connection,
    /// request_timeout_secs, shutdown_grace_secs, stream_idle_timeout_secs, keepalive_secs, worker_threads, log).
    #[arg(long, env = "TEACHER_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The task: combination-lock[:n=10], grid-world[:map=FILE,p=0.8], block-dude or mdp:FILE.json. Required.
    #[arg(long, env = "TEACHER_DOMAIN", value_name = "SPEC")]
    pub domain: Option<String>,
    /// The policy: optimal, worst, random:SEED, epsilon:E or epsilon:E:SEED, or file:PATH (default: optimal).
    #[arg(long, env = "TEACHER_POLICY", value_name = "KIND")]
    pub policy: Option<PolicyKind>,
    /// Address to listen on; port 0 picks a free port (the bound address is printed) [default: 127.0.0.1:50051].
    #[arg(long, env = "TEACHER_LISTEN", value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// The budget ledger: a redb database file (created if missing), or a PostgreSQL URL
    /// (postgres://USER:PASSWORD@HOST:PORT/DB) shared by every replica of one logical teacher. Required.
    #[arg(long, env = "TEACHER_LEDGER", value_name = "PATH|URL")]
    pub ledger: Option<PathBuf>,
    /// The logical teacher's id, told by Describe: students count one vote per id and fail over between the
    /// replicas that share it [default: for a redb file, an id kept in the file; for PostgreSQL, one derived from
    /// the task and the policy].
    #[arg(long, env = "TEACHER_TEACHER_ID", value_name = "ID")]
    pub teacher_id: Option<String>,
    /// Each student's budget: a number of charged queries, or `states` for |S| [default: states].
    #[arg(long, env = "TEACHER_BUDGET", value_name = "N|states")]
    pub budget: Option<BudgetSpec>,
    /// TOML file mapping bearer tokens to student ids (`[tokens]` then `"TOKEN" = "STUDENT"`); when given, every call
    /// needs `authorization: Bearer TOKEN` and the student id comes from the token.
    #[arg(long, env = "TEACHER_TOKENS", value_name = "FILE")]
    pub tokens: Option<PathBuf>,
    /// Serve TLS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, env = "TEACHER_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The TLS private key (PEM).
    #[arg(long, env = "TEACHER_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Require client certificates signed by this CA (PEM): mutual TLS. Needs --tls-cert and --tls-key.
    #[arg(long, env = "TEACHER_CLIENT_CA", value_name = "FILE")]
    pub client_ca: Option<PathBuf>,
    /// Serve Prometheus metrics at http://ADDR/metrics.
    #[arg(long, env = "TEACHER_METRICS", value_name = "ADDR")]
    pub metrics: Option<SocketAddr>,
    /// Largest gRPC message accepted or sent, in bytes [default: 4194304].
    #[arg(long, env = "TEACHER_MAX_MESSAGE_BYTES", value_name = "BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Most states in one AdviseBatch [default: 16384].
    #[arg(long, env = "TEACHER_MAX_BATCH", value_name = "N")]
    pub max_batch: Option<usize>,
    /// Most Teacher calls handled at once; more wait [default: 1024].
    #[arg(long, env = "TEACHER_CONCURRENCY", value_name = "N")]
    pub concurrency: Option<usize>,
    /// Most concurrent HTTP/2 streams per connection [default: 256].
    #[arg(long, env = "TEACHER_MAX_STREAMS_PER_CONNECTION", value_name = "N")]
    pub max_streams_per_connection: Option<u32>,
    /// Close an AdviseStream that sends no query for this many seconds [default: 60].
    #[arg(long, env = "TEACHER_STREAM_IDLE_TIMEOUT_SECS", value_name = "SECS", value_parser = positive_secs)]
    pub stream_idle_timeout_secs: Option<Duration>,
    /// HTTP/2 keepalive: ping idle connections this often, in seconds; a ping unanswered for 20 s drops the
    /// connection [default: 30].
    #[arg(long, env = "TEACHER_KEEPALIVE_SECS", value_name = "SECS", value_parser = positive_secs)]
    pub keepalive_secs: Option<Duration>,
    /// Start a new ledger in an existing empty (0-byte) --ledger file (refused otherwise, since a ledger that lost
    /// its contents would give every student a fresh budget).
    #[arg(long)]
    pub init: bool,
    /// Accept a --budget other than the one recorded in the ledger, and record the change in it (refused
    /// otherwise).
    #[arg(long)]
    pub budget_change: bool,
    /// Per-request timeout in seconds [default: 30].
    #[arg(long, env = "TEACHER_REQUEST_TIMEOUT_SECS", value_name = "SECS", value_parser = positive_secs)]
    pub request_timeout_secs: Option<Duration>,
    /// On SIGINT/SIGTERM, how long in-flight requests may take before connections are dropped [default: 10].
    #[arg(long, env = "TEACHER_SHUTDOWN_GRACE_SECS", value_name = "SECS", value_parser = positive_secs)]
    pub shutdown_grace_secs: Option<Duration>,
    /// Threads of the async runtime serving gRPC; 1 runs a single-threaded runtime (the ledger writer always has
    /// its own thread). One thread serves well over 10,000 queries/s; raise it for many busy connections on a
    /// machine with cores to spare [default: 1].
    #[arg(long, env = "TEACHER_WORKER_THREADS", value_name = "N")]
    pub worker_threads: Option<usize>,
    /// Log filter (tracing EnvFilter syntax, e.g. info, debug, policy_advice=debug); RUST_LOG overrides [default: info].
    #[arg(long, env = "TEACHER_LOG", value_name = "FILTER")]
    pub log: Option<String>,
}

/// How to reach a teacher.
#[derive(Args)]
pub struct Connection {
    /// The teacher: http://HOST:PORT, or https://HOST:PORT for TLS.
    #[arg(long, env = "TEACHER_ADDR", default_value = "http://127.0.0.1:50051", value_name = "URL")]
    pub addr: String,
    /// Bearer token (required when the teacher has a tokens file).
    #[arg(long, env = "TEACHER_TOKEN", value_name = "TOKEN")]
    pub token: Option<String>,
    /// CA certificate (PEM) to verify the teacher's TLS certificate.
    #[arg(long, env = "TEACHER_CA", value_name = "FILE")]
    pub ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS; needs --key.
    #[arg(long, env = "TEACHER_CLIENT_CERT", value_name = "FILE")]
    pub cert: Option<PathBuf>,
    /// Client private key (PEM) for mutual TLS.
    #[arg(long, env = "TEACHER_CLIENT_KEY", value_name = "FILE")]
    pub key: Option<PathBuf>,
    /// Server name to verify in the teacher's certificate, if not the host of --addr.
    #[arg(long, env = "TEACHER_TLS_DOMAIN", value_name = "NAME")]
    pub tls_domain: Option<String>,
}

#[derive(Args)]
pub struct AskArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// The state(s) to ask: --state 17, or --state 1,2,3 (several are sent as one AdviseBatch).
    #[arg(long, required = true, num_args = 1.., value_delimiter = ',', value_name = "STATE")]
    pub state: Vec<u64>,
    /// The student (may be omitted with --token: the token names the student).
    #[arg(long, env = "TEACHER_STUDENT", value_name = "ID", default_value = "")]
    pub student: String,
    /// The task fingerprint; fetched with Describe when not given.
    #[arg(long, value_name = "HEX")]
    pub fingerprint: Option<String>,
}

#[derive(Args)]
pub struct BudgetArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// The student (may be omitted with --token).
    #[arg(long, env = "TEACHER_STUDENT", value_name = "ID", default_value = "")]
    pub student: String,
}

#[derive(Args)]
pub struct DescribeArgs {
    #[command(flatten)]
    pub conn: Connection,
}

// ---------------------------------------------------------------------------------------------
// serve

/// The merged settings of `teacher serve`.
pub struct ServeSettings {
    /// The teacher.
    pub config: TeacherConfig,
    /// The gRPC address.
    pub listen: SocketAddr,
    /// The metrics address, if any.
    pub metrics: Option<SocketAddr>,
    /// Threads of the serving runtime (at least 1).
    pub worker_threads: usize,
    /// The log filter.
    pub log: String,
}

impl ServeArgs {
    /// Check the settings and fill in the defaults.
    pub fn settings(self) -> Result<ServeSettings, CliError> {
        let args = self;
        let from = |what: &str| match &args.config {
            Some(p) => format!(
                "--{what} (or TEACHER_{} or `{}` in {})",
                what.to_uppercase().replace('-', "_"),
                what.replace('-', "_"),
                p.display()
            ),
            None => format!("--{what} (or TEACHER_{})", what.to_uppercase().replace('-', "_")),
        };
        let domain = args.domain.clone().ok_or_else(|| CliError::Missing { what: "domain", from: from("domain") })?;
        let ledger = args.ledger.clone().ok_or_else(|| CliError::Missing { what: "ledger", from: from("ledger") })?;
        let policy = args.policy.clone().unwrap_or(PolicyKind::Optimal);
        let mut config = TeacherConfig::new(domain, policy, ledger);
        config.budget = args.budget.unwrap_or_default();
        if let Some(path) = &args.tokens {
            config.tokens = Some(TokenMap::load(path).map_err(|e| CliError::Tokens(e.into()))?);
        }
        config.tls = match (&args.tls_cert, &args.tls_key, &args.client_ca) {
            (Some(cert), Some(key), ca) => Some(TlsPem::load(cert, key, ca.as_deref())?),
            (None, None, Some(_)) => {
                return Err(CliError::Conflict("--client-ca needs --tls-cert and --tls-key: mutual TLS is TLS first"))
            }
            (None, None, None) => None,
            (Some(_), None, _) => return Err(CliError::Conflict("--tls-cert needs --tls-key")),
            (None, Some(_), _) => return Err(CliError::Conflict("--tls-key needs --tls-cert")),
        };
        let d = Limits::default();
        config.limits = Limits {
            max_message_bytes: args.max_message_bytes.unwrap_or(d.max_message_bytes),
            max_batch: args.max_batch.unwrap_or(d.max_batch),
            concurrency: args.concurrency.unwrap_or(d.concurrency),
            max_streams_per_connection: args.max_streams_per_connection.unwrap_or(d.max_streams_per_connection),
            request_timeout: args.request_timeout_secs.unwrap_or(d.request_timeout),
            shutdown_grace: args.shutdown_grace_secs.unwrap_or(d.shutdown_grace),
            stream_idle_timeout: args.stream_idle_timeout_secs.unwrap_or(d.stream_idle_timeout),
            keepalive_interval: args.keepalive_secs.unwrap_or(d.keepalive_interval),
            keepalive_timeout: d.keepalive_timeout,
        };
        config.ledger_options.init = args.init;
        if let Some(id) = &args.teacher_id {
            crate::teacher::ledger::postgres::check_teacher_id(id).map_err(|e| CliError::TeacherId(e.into()))?;
            config.ledger_options.teacher_id = Some(id.clone());
        }
        config.ledger_options.budget_change = args.budget_change;
        Ok(ServeSettings {
            config,
            listen: args.listen.unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 50051))),
            metrics: args.metrics,
            worker_threads: match args.worker_threads.unwrap_or(1) {
                0 => return Err(CliError::Conflict("worker threads: at least 1")),
                n => n,
            },
            log: args.log.unwrap_or_else(|| "info".into()),
        })
    }
}

/// The `teacher` command line with `teacher serve`'s config file expanded (see
/// [`crate::settings::parse`]); clap's own errors, `--help` and `--version` end the process.
pub fn parse(argv: Vec<std::ffi::OsString>) -> Result<Cli, crate::settings::ConfigError> {
    crate::settings::parse(argv, Some("TEACHER_CONFIG"))
}

/// Open the teacher of `config` and serve it on `listener` (and its metrics on `metrics`) until
/// `shutdown` resolves. Prints `listening on ADDR`, `metrics on http://ADDR/metrics` and the
/// task's fingerprint on stdout once the teacher is open.
pub async fn run<F>(
    listener: TcpListener,
    metrics: Option<TcpListener>,
    config: TeacherConfig,
    shutdown: F,
) -> Result<(), CliError>
where
    F: Future<Output = ()>,
{
    let teacher = tokio::task::spawn_blocking(move || Teacher::open(config)).await.map_err(CliError::Open)??;
    let addr = |l: &TcpListener| {
        l.local_addr().map_err(|source| ServeError::Io { context: "the listening address".into(), source })
    };
    // A closed stdout (a supervisor that stopped reading) must not stop the teacher.
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "listening on {}", addr(&listener)?);
    if let Some(m) = &metrics {
        let _ = writeln!(out, "metrics on http://{}/metrics", addr(m)?);
    }
    let _ = writeln!(out, "task {} fingerprint {}", teacher.info().task, teacher.info().fingerprint);
    let _ = out.flush();
    drop(out);
    teacher.serve(listener, metrics, shutdown).await?;
    Ok(())
}

/// `teacher serve` on SIGINT/SIGTERM: [`run`] with [`shutdown_signal`].
pub async fn serve(listener: TcpListener, metrics: Option<TcpListener>, config: TeacherConfig) -> Result<(), CliError> {
    run(listener, metrics, config, shutdown_signal()).await
}

// ---------------------------------------------------------------------------------------------
// client commands

impl Connection {
    /// A channel to the teacher: TLS when `--ca` or `--cert` is given or the address is
    /// `https://` (a scheme-less address gets the matching one).
    pub async fn channel(&self) -> Result<tonic::transport::Channel, CliError> {
        let tls = self.ca.is_some() || self.cert.is_some() || self.addr.starts_with("https://");
        let addr = if self.addr.contains("://") {
            self.addr.clone()
        } else {
            format!("{}://{}", if tls { "https" } else { "http" }, self.addr)
        };
        let tls = if tls {
            let identity = match (&self.cert, &self.key) {
                (Some(c), Some(k)) => Some((c.as_path(), k.as_path())),
                (None, None) => None,
                _ => return Err(CliError::Conflict("--cert and --key go together")),
            };
            if self.ca.is_none() {
                return Err(CliError::Conflict(
                    "an https:// teacher needs --ca (the CA certificate that signed the teacher's certificate)",
                ));
            }
            Some(ClientTls::from_files(self.ca.as_deref(), identity, self.tls_domain.clone())?)
        } else {
            None
        };
        Ok(connect(&addr, tls.as_ref()).await?)
    }

    /// A `Teacher` client sending `--token`.
    pub async fn client(&self) -> Result<Client, CliError> {
        Ok(teacher_client(self.channel().await?, self.token.as_deref())?)
    }
}

/// The name of a gRPC code as the gRPC specification spells it (`RESOURCE_EXHAUSTED`).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

async fn fetch_describe(c: &mut Client) -> Result<DescribeResponse, CliError> {
    Ok(c.describe(DescribeRequest {}).await?.into_inner())
}

fn action_name(d: &DescribeResponse, a: u32) -> String {
    d.action_names.get(a as usize).cloned().unwrap_or_else(|| a.to_string())
}

/// `teacher ask`: one state as an Advise, several as one AdviseBatch; a line per state.
pub async fn ask(args: &AskArgs) -> Result<(), CliError> {
    let mut c = args.conn.client().await?;
    let d = fetch_describe(&mut c).await?;
    let fingerprint = args.fingerprint.clone().unwrap_or_else(|| d.fingerprint.clone());
    let line = |state: u64, action: u32, charged: bool, left: u64| {
        outln!(
            "state {state}: action {action} ({}), {}, budget left {left}",
            action_name(&d, action),
            if charged { "charged" } else { "not charged (asked before)" }
        )
    };
    if let [state] = args.state[..] {
        let r = c.advise(AdviseRequest { student_id: args.student.clone(), fingerprint, state }).await?.into_inner();
        line(r.state, r.action, r.charged, r.budget_left);
        return Ok(());
    }
    let r = c
        .advise_batch(AdviseBatchRequest { student_id: args.student.clone(), fingerprint, states: args.state.clone() })
        .await?
        .into_inner();
    let mut failed = 0;
    for (state, result) in args.state.iter().zip(&r.results) {
        match &result.result {
            Some(advise_result::Result::Advice(a)) => line(a.state, a.action, a.charged, a.budget_left),
            Some(advise_result::Result::Error(e)) => {
                failed += 1;
                outln!("state {state}: {}: {}", code_name(tonic::Code::from_i32(e.code)), e.message)
            }
            None => {
                failed += 1;
                outln!("state {state}: no result")
            }
        }
    }
    outln!("{} charged, budget left {}", r.charged, r.budget_left);
    if failed > 0 {
        return Err(CliError::Refused { failed, total: args.state.len() });
    }
    Ok(())
}

/// `teacher budget`: a student's spent, left and total.
pub async fn budget(args: &BudgetArgs) -> Result<(), CliError> {
    let mut c = args.conn.client().await?;
    let r = c.budget(BudgetRequest { student_id: args.student.clone() }).await?.into_inner();
    outln!("student {}: spent {}, left {}, total {}", r.student_id, r.spent, r.left, r.total);
    Ok(())
}

/// `teacher health`: `NAME: SERVING`, or an error with the status.
pub async fn health(args: &HealthArgs) -> Result<(), CliError> {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    let timeout = args.timeout_secs;
    let check = async {
        let r = HealthClient::new(args.conn.channel().await?)
            .check(HealthCheckRequest { service: args.service.clone() })
            .await?
            .into_inner();
        Ok::<_, CliError>(r.status())
    };
    let s = tokio::time::timeout(timeout, check)
        .await
        .map_err(|_| CliError::Timeout { addr: args.conn.addr.clone(), timeout })??;
    let name = if args.service.is_empty() { "server" } else { &args.service };
    if s == ServingStatus::Serving {
        outln!("{name}: SERVING");
        Ok(())
    } else {
        Err(CliError::NotServing { name: name.to_string(), status: s.as_str_name() })
    }
}

/// `teacher describe`: the task, the policy and the budget.
pub async fn describe(args: &DescribeArgs) -> Result<(), CliError> {
    let mut c = args.conn.client().await?;
    let d = fetch_describe(&mut c).await?;
    outln!("task         {}", d.task);
    outln!("fingerprint  {}", d.fingerprint);
    outln!("states       {}", d.states);
    outln!("actions      {} ({})", d.actions, d.action_names.join(", "));
    outln!("policy       {}", d.policy);
    outln!("budget       {} per student", d.default_budget);
    outln!("tokens       {}", if d.tokens_required { "required" } else { "not required" });
    outln!("teacher id   {}", if d.teacher_id.is_empty() { "(none)" } else { &d.teacher_id });
    Ok(())
}

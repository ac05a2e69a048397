//! The grand teacher's network side: an [`Advisor`] whose teachers are live gRPC servers.
//!
//! At start-up every teacher is asked to `Describe` itself and its fingerprint is compared with
//! the student's task; a mismatch is an error naming the teacher. A teacher that is down at
//! start-up is verified the first time it answers. Each round (one state) asks every teacher
//! at once and closes when the majority is certain (the leading action has more votes than the
//! runner-up could still reach) or the per-round deadline passes; stragglers are cancelled.
//! Transport failures (UNAVAILABLE, CANCELLED and UNKNOWN from a dropped connection, INTERNAL,
//! DEADLINE_EXCEEDED) are retried with exponential backoff within the round; RESOURCE_EXHAUSTED
//! (for this round) and refusals (FAILED_PRECONDITION, INVALID_ARGUMENT, authentication,
//! UNIMPLEMENTED) are final, and a refused teacher no longer votes. A teacher whose
//! transport keeps failing is skipped for a cool-down period (doubling up to [`MAX_COOLDOWN`])
//! so that dead teachers do not cost every round its whole deadline; it is probed again after.
//! A teacher that is down, slow or out of budget simply does not vote.
//!
//! # Discovery
//! With [`RemoteOptions::discovery`] the teachers are the addresses a name resolves to (a
//! Kubernetes headless Service, `teacher.advice.svc:50051`, answers with one A record per ready
//! pod). The name is resolved at start-up (waiting up to [`Discovery::startup_wait`] for a first
//! non-empty answer), then again every [`Discovery::interval`] by a background task, and once more
//! whenever the learning loop calls [`RemoteAdvisor::refresh`] (the student daemon does at every
//! iteration boundary). A new answer is applied at the next round boundary by
//! [`RemoteAdvisor::reconcile`]:
//! * every address ever seen keeps a **stable slot** (its position in [`Advisor::ask_all`]'s
//!   replies), so the grand teacher's per-teacher counters keep meaning the same teacher;
//! * an address that left the answer keeps its slot but is no longer asked: it replies
//!   `Unavailable` and stops voting ([`TeacherStatus::present`] is false);
//! * a new address gets a new slot at the end and is fingerprint-checked (`Describe`) before its
//!   first vote; one serving another task is refused for good and never votes;
//! * an address that comes back is checked again (a new pod may reuse an old pod's address).
//!
//! A failed lookup keeps the current set (a resolver hiccup must not drop every teacher); a
//! successful empty answer drops them all. At most [`Discovery::max_teachers`] slots are made.
//!
//! # Replicas: one vote per logical teacher
//! `Describe` tells each address's teacher id; addresses (listed or discovered) that report the
//! same non-empty id are replicas of one logical teacher over one shared ledger. A round asks
//! **one** replica of each logical teacher, so it votes once however many addresses it has: the
//! replica that answered last (else the first in slot order). If that query fails in transport
//! (the replica is down, its connection dropped) the next replica is asked at once, inside the
//! same round and deadline, with the same request: the shared ledger makes the retry free if
//! the first replica had charged it. Replicas not asked in a round reply `Unavailable`
//! ("standby", counted in [`TeacherStatus::standby`], not as a failure). A slot is described
//! before its first round, so that its id is known before it can vote. An empty id (a teacher
//! older than the field) makes the address a teacher of its own, as before.

use crate::learn::advisor::{Advisor, Reply};
use crate::teacher::client::{connect, teacher_client, Client, ClientError, ClientTls};
use crate::teacher::proto::v1::{AdviseRequest, DescribeRequest};
use futures_util::stream::{FuturesUnordered, StreamExt};
use serde::Serialize;
use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use tokio::runtime::Handle;
use tokio::sync::watch;
use tokio::time::Instant;
use tonic::Code;

/// Longest time a failing teacher is skipped before it is probed again.
pub const MAX_COOLDOWN: Duration = Duration::from_secs(5);

/// How the student talks to its teachers.
#[derive(Clone, Debug)]
pub struct RemoteOptions {
    /// The student id sent with every query (ignored by teachers that take it from the token).
    pub student_id: String,
    /// Bearer token, if the teachers require one.
    pub token: Option<String>,
    /// TLS settings for `https://` teachers.
    pub tls: Option<ClientTls>,
    /// Per-round deadline: replies after it do not vote.
    pub deadline: Duration,
    /// Retries of a query that failed in transport (UNAVAILABLE, a dropped connection) within a round.
    pub retries: u32,
    /// First retry delay; doubles with every retry.
    pub backoff: Duration,
    /// Close a round as soon as its majority is certain (and it has `quorum` votes).
    pub early_close: bool,
    /// Votes the grand teacher needs for advice: a round never closes early below it.
    pub quorum: usize,
    /// Find the teachers by resolving a name instead of (or besides) a fixed list.
    pub discovery: Option<Discovery>,
}

impl Default for RemoteOptions {
    fn default() -> Self {
        RemoteOptions {
            student_id: "student".into(),
            token: None,
            tls: None,
            deadline: Duration::from_millis(500),
            retries: 3,
            backoff: Duration::from_millis(20),
            early_close: true,
            quorum: 1,
            discovery: None,
        }
    }
}

/// A future returned by [`Resolve::resolve`].
pub type ResolveFuture<'a> = Pin<Box<dyn Future<Output = std::io::Result<Vec<SocketAddr>>> + Send + 'a>>;

/// Turns a `host:port` name into socket addresses. [`SystemResolver`] asks the system
/// (`tokio::net::lookup_host`: `/etc/hosts`, DNS); tests substitute an answer they control.
pub trait Resolve: Send + Sync + 'static {
    /// The addresses `target` (`host:port`) resolves to now.
    fn resolve<'a>(&'a self, target: &'a str) -> ResolveFuture<'a>;
}

/// The system resolver (`getaddrinfo` through `tokio::net::lookup_host`).
#[derive(Clone, Copy, Debug, Default)]
pub struct SystemResolver;

impl Resolve for SystemResolver {
    fn resolve<'a>(&'a self, target: &'a str) -> ResolveFuture<'a> {
        Box::pin(async move { Ok(tokio::net::lookup_host(target).await?.collect()) })
    }
}

/// Where and how often to look for teachers (see the module docs).
#[derive(Clone)]
pub struct Discovery {
    /// The name to resolve, `host:port` (for example `teacher.advice.svc:50051`).
    pub target: String,
    /// `http` or `https`: the scheme of the teacher URLs made from the answer.
    pub scheme: String,
    /// Time between background re-resolutions.
    pub interval: Duration,
    /// How long to wait at start-up for the name to resolve to at least one address.
    pub startup_wait: Duration,
    /// Most teacher slots ever made (addresses beyond it are ignored, with a warning).
    pub max_teachers: usize,
    /// The resolver.
    pub resolver: Arc<dyn Resolve>,
}

impl std::fmt::Debug for Discovery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Discovery")
            .field("target", &self.target)
            .field("scheme", &self.scheme)
            .field("interval", &self.interval)
            .field("startup_wait", &self.startup_wait)
            .field("max_teachers", &self.max_teachers)
            .finish_non_exhaustive()
    }
}

/// Shortest background re-resolution interval accepted.
pub const MIN_DNS_INTERVAL: Duration = Duration::from_millis(10);

impl Discovery {
    /// Parse `host:port`, `http://host:port` or `https://host:port` (IPv6 literals in brackets).
    /// Without a scheme, `https` is used when `tls` is true. Defaults: re-resolve every 5 s, wait
    /// up to 60 s at start-up, at most 256 slots, the system resolver.
    pub fn parse(spec: &str, tls: bool) -> Result<Discovery, RemoteError> {
        let bad = |message: &str| RemoteError::Discovery { target: spec.to_string(), message: message.to_string() };
        let (scheme, rest) = match spec.split_once("://") {
            Some(("http", r)) => ("http", r),
            Some(("https", r)) => ("https", r),
            Some((other, _)) => return Err(bad(&format!("unknown scheme {other:?}: expected http or https"))),
            None => (if tls { "https" } else { "http" }, spec),
        };
        let rest = rest.trim_end_matches('/');
        let Some((host, port)) = rest.rsplit_once(':') else {
            return Err(bad("expected host:port, for example teacher.advice.svc:50051"));
        };
        let host_ok = !host.is_empty()
            && (host.starts_with('[') && host.ends_with(']') || !host.contains(':') && !host.contains('/'));
        if !host_ok {
            return Err(bad("expected host:port, for example teacher.advice.svc:50051"));
        }
        match port.parse::<u16>() {
            Ok(p) if p > 0 => {}
            _ => return Err(bad(&format!("port {port:?} is not a number in 1..65535"))),
        }
        Ok(Discovery {
            target: rest.to_string(),
            scheme: scheme.to_string(),
            interval: Duration::from_secs(5),
            startup_wait: Duration::from_secs(60),
            max_teachers: 256,
            resolver: Arc::new(SystemResolver),
        })
    }

    /// The host part of the target (without brackets), the server name for TLS.
    pub fn host(&self) -> &str {
        let host = self.target.rsplit_once(':').map_or(self.target.as_str(), |(h, _)| h);
        host.trim_start_matches('[').trim_end_matches(']')
    }

    /// The teacher URL for one resolved address.
    pub fn url(&self, addr: &SocketAddr) -> String {
        format!("{}://{addr}", self.scheme)
    }

    async fn lookup(&self) -> Result<Vec<SocketAddr>, String> {
        let mut addrs = self.resolver.resolve(&self.target).await.map_err(|e| e.to_string())?;
        let mut seen = std::collections::HashSet::new();
        addrs.retain(|a| seen.insert(*a));
        Ok(addrs)
    }
}

/// Errors that stop the student from starting.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    /// A teacher serves another task.
    #[error("teacher {teacher} serves task {their_task:?} (fingerprint {theirs}), but the student's task {our_task:?} has fingerprint {ours}")]
    FingerprintMismatch {
        /// The teacher's address.
        teacher: String,
        /// The teacher's task.
        their_task: String,
        /// The teacher's fingerprint.
        theirs: String,
        /// The student's task.
        our_task: String,
        /// The student's fingerprint.
        ours: String,
    },
    /// A teacher refused the student's credentials.
    #[error("teacher {teacher} refused the student: {message}")]
    Refused {
        /// The teacher's address.
        teacher: String,
        /// The teacher's message.
        message: String,
    },
    /// A teacher address or the token is unusable.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// No teacher addresses were given.
    #[error("no teachers given")]
    NoTeachers,
    /// The discovery name is malformed or did not resolve.
    #[error("teachers name {target:?}: {message}")]
    Discovery {
        /// The name as given.
        target: String,
        /// What went wrong.
        message: String,
    },
}

/// What the student knows about one teacher, for the status endpoint and the summary.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TeacherStatus {
    /// The teacher's address.
    pub addr: String,
    /// Its policy kind, once it has described itself.
    pub policy: Option<String>,
    /// Its logical teacher id, once it has described itself (`None` or empty: none told).
    pub teacher_id: Option<String>,
    /// The gain it declares for its policy (`Describe.policy_gain`), once it has described itself.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy_gain: Option<f64>,
    /// Whether its fingerprint has been checked.
    pub verified: bool,
    /// Whether its last contact succeeded (a teacher that refused the student is not alive).
    pub alive: bool,
    /// Whether it refused the student for good (fingerprint, credentials).
    pub refused: bool,
    /// Whether it is in the current discovery answer (always true for a listed teacher).
    pub present: bool,
    /// Whether it was found by discovery rather than listed.
    pub discovered: bool,
    /// Actions received.
    pub answers: u64,
    /// RESOURCE_EXHAUSTED replies.
    pub exhausted: u64,
    /// Queries that failed (transport, UNAVAILABLE after retries, other errors).
    pub failures: u64,
    /// Queries that missed the round deadline.
    pub timeouts: u64,
    /// Queries cancelled because the vote was already decided.
    pub cancelled: u64,
    /// Rounds skipped while the teacher was cooling down after failures.
    pub skipped: u64,
    /// Rounds in which the teacher was not asked because it had left the discovery answer.
    pub absent: u64,
    /// Rounds in which another replica of the same logical teacher was asked instead.
    pub standby: u64,
    /// Last error seen, if any.
    pub last_error: Option<String>,
}

struct TeacherSlot {
    client: Option<Client>,
    status: TeacherStatus,
    consecutive_failures: u32,
    down_until: Option<Instant>,
}

/// How far a round got with one slot's query (shared with the query while it runs, so that a
/// query cut short by early close or the deadline still tells what happened).
#[derive(Debug, Default)]
enum Attempt {
    /// Never started (a replica on standby).
    #[default]
    Untried,
    /// Started, no failure yet.
    Trying,
    /// Failed in transport; `settled`: the round moved on to another replica.
    Failed { message: String, settled: bool },
}

type AttemptCell = Arc<std::sync::Mutex<Attempt>>;

fn set_attempt(cell: &AttemptCell, a: Attempt) {
    *cell.lock().unwrap_or_else(|p| p.into_inner()) = a;
}

/// What `Describe` told.
#[derive(Clone)]
struct Described {
    client: Client,
    policy: String,
    teacher_id: String,
    /// The gain it declares for its policy (`Describe.policy_gain`).
    policy_gain: Option<f64>,
}

/// The outcome of one teacher's query within a round.
enum QueryOutcome {
    Answer {
        action: usize,
        charged: bool,
    },
    Exhausted,
    /// A final refusal (fingerprint, credentials, bad request).
    Refused(String),
    /// A transport-level failure (down, UNAVAILABLE after retries).
    Failed(String),
}

impl TeacherSlot {
    fn verified(&mut self, d: Described) {
        self.client = Some(d.client);
        self.status.policy = Some(d.policy);
        self.status.teacher_id = Some(d.teacher_id);
        self.status.policy_gain = d.policy_gain;
        self.status.verified = true;
    }

    /// The key grouping replicas: the teacher id, or the slot itself when none was told.
    fn group_key(&self, slot: usize) -> String {
        match self.status.teacher_id.as_deref() {
            Some(id) if !id.is_empty() => format!("id:{id}"),
            _ => format!("slot:{slot}"),
        }
    }

    fn new(addr: String, discovered: bool, present: bool) -> TeacherSlot {
        TeacherSlot {
            client: None,
            status: TeacherStatus { addr, present, discovered, ..Default::default() },
            consecutive_failures: 0,
            down_until: None,
        }
    }
}

/// The live side of discovery: the background resolver's latest answer.
struct Discovered {
    spec: Discovery,
    /// Shared with the background task, so that a [`RemoteAdvisor::refresh`] answer is the
    /// latest one too.
    publish: Arc<watch::Sender<Vec<SocketAddr>>>,
    answers: watch::Receiver<Vec<SocketAddr>>,
    task: tokio::task::JoinHandle<()>,
    warned_full: bool,
}

/// What one [`RemoteAdvisor::reconcile`] changed (slot indices).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Reconciled {
    /// New slots, for addresses never seen before.
    pub added: Vec<usize>,
    /// Slots whose address left the answer.
    pub dropped: Vec<usize>,
    /// Slots whose address came back (checked again before voting).
    pub returned: Vec<usize>,
}

impl Reconciled {
    /// Whether nothing changed.
    pub fn is_empty(&self) -> bool {
        self.added.is_empty() && self.dropped.is_empty() && self.returned.is_empty()
    }
}

/// An [`Advisor`] over live gRPC teachers. `ask_all` blocks on the runtime, so call it from a
/// blocking thread (`spawn_blocking` or a plain thread), never from inside an async task.
pub struct RemoteAdvisor {
    runtime: Handle,
    options: RemoteOptions,
    fingerprint: String,
    task: String,
    teachers: Vec<TeacherSlot>,
    discovery: Option<Discovered>,
    /// Per logical teacher id, the slot that answered last (asked first next round).
    preferred: HashMap<String, usize>,
}

impl Drop for RemoteAdvisor {
    fn drop(&mut self) {
        if let Some(d) = &self.discovery {
            d.task.abort();
        }
    }
}

impl RemoteAdvisor {
    /// Connect to every teacher and check its fingerprint against `fingerprint` (of `task`).
    /// Teachers that cannot be reached are kept (they vote once they answer); a teacher that
    /// serves another task, or refuses the student, is an error. With
    /// [`RemoteOptions::discovery`] set, the teachers found by resolving its name are added
    /// after `addrs` (which may then be empty); see [`RemoteAdvisor::discover`].
    pub async fn connect(
        addrs: &[String],
        task: &str,
        fingerprint: &str,
        options: RemoteOptions,
    ) -> Result<RemoteAdvisor, RemoteError> {
        RemoteAdvisor::discover(addrs, &[], task, fingerprint, options).await
    }

    /// Like [`RemoteAdvisor::connect`], with discovery: `known` are discovered addresses of an
    /// earlier run of the same student (its checkpoint), given back their old slots, in order,
    /// after the listed `addrs`, so that a resumed run's per-teacher counters still line up. They
    /// are asked only once the name resolves to them again.
    pub async fn discover(
        addrs: &[String],
        known: &[String],
        task: &str,
        fingerprint: &str,
        mut options: RemoteOptions,
    ) -> Result<RemoteAdvisor, RemoteError> {
        let discovery = options.discovery.take();
        if addrs.is_empty() && discovery.is_none() {
            return Err(RemoteError::NoTeachers);
        }
        crate::teacher::client::BearerToken::new(options.token.as_deref())?;
        let mut advisor = RemoteAdvisor {
            runtime: Handle::current(),
            options,
            fingerprint: fingerprint.to_string(),
            task: task.to_string(),
            teachers: addrs.iter().map(|a| TeacherSlot::new(a.clone(), false, true)).collect(),
            discovery: None,
            preferred: HashMap::new(),
        };
        if let Some(spec) = discovery {
            if spec.interval < MIN_DNS_INTERVAL {
                return Err(RemoteError::Discovery {
                    target: spec.target,
                    message: format!("re-resolution interval {:?} is below {MIN_DNS_INTERVAL:?}", spec.interval),
                });
            }
            let first = first_answer(&spec).await?;
            for a in known {
                if !advisor.teachers.iter().any(|t| &t.status.addr == a) {
                    advisor.teachers.push(TeacherSlot::new(a.clone(), true, false));
                }
            }
            let (tx, rx) = watch::channel(first.clone());
            let publish = Arc::new(tx);
            let task = tokio::spawn(resolve_forever(spec.clone(), Arc::clone(&publish)));
            advisor.discovery = Some(Discovered { spec, publish, answers: rx, task, warned_full: false });
            let change = advisor.reconcile(&first);
            tracing::info!(slots = advisor.teachers.len(), added = change.added.len(), "teachers discovered");
        }
        advisor.verify_all().await?;
        Ok(advisor)
    }

    /// Describe every present, unverified teacher at once; a fingerprint mismatch or a refusal
    /// is an error, a teacher that is down is kept (it is checked when it first answers).
    async fn verify_all(&mut self) -> Result<(), RemoteError> {
        let todo: Vec<usize> = (0..self.teachers.len())
            .filter(|&i| self.teachers[i].status.present && !self.teachers[i].status.verified)
            .collect();
        let checks: Vec<_> = todo.iter().map(|&i| self.describe(i)).collect();
        let results = futures_util::future::join_all(checks).await;
        for (&i, r) in todo.iter().zip(results) {
            let t = &mut self.teachers[i];
            match r {
                Ok(d) => {
                    t.verified(d);
                    t.status.alive = true;
                }
                Err(DescribeFailure::Fatal(e)) => return Err(e),
                Err(DescribeFailure::Down(message)) => {
                    tracing::warn!(teacher = %t.status.addr, %message, "teacher not reachable at start-up; it votes once it answers");
                    t.status.last_error = Some(message);
                }
            }
        }
        Ok(())
    }

    /// Apply a discovery answer (see the module docs): addresses never seen get new slots at the
    /// end, discovered slots whose address is missing stop being asked, returning ones are
    /// checked again. Listed (non-discovered) teachers are never touched. Call it between rounds.
    pub fn reconcile(&mut self, addrs: &[SocketAddr]) -> Reconciled {
        let Some(d) = &mut self.discovery else { return Reconciled::default() };
        let urls: Vec<String> = addrs.iter().map(|a| d.spec.url(a)).collect();
        let mut change = Reconciled::default();
        for (i, t) in self.teachers.iter_mut().enumerate() {
            if !t.status.discovered {
                continue;
            }
            let listed = urls.contains(&t.status.addr);
            if t.status.present && !listed {
                tracing::info!(teacher = %t.status.addr, slot = i, "teacher left the discovery answer; it no longer votes");
                t.status.present = false;
                t.status.alive = false;
                t.status.last_error = Some(format!("no longer in the answer for {}", d.spec.target));
                t.client = None;
                change.dropped.push(i);
            } else if !t.status.present && listed {
                tracing::info!(teacher = %t.status.addr, slot = i, "teacher is back in the discovery answer; checking it again");
                t.status.present = true;
                t.status.verified = false;
                t.status.refused = false;
                t.client = None;
                t.consecutive_failures = 0;
                t.down_until = None;
                change.returned.push(i);
            }
        }
        for url in urls {
            if self.teachers.iter().any(|t| t.status.addr == url) {
                continue;
            }
            if self.teachers.len() >= d.spec.max_teachers {
                if !d.warned_full {
                    tracing::warn!(max = d.spec.max_teachers, teacher = %url, "too many teacher slots; new addresses are ignored");
                    d.warned_full = true;
                }
                continue;
            }
            tracing::info!(teacher = %url, slot = self.teachers.len(), "new teacher discovered; it is checked before it votes");
            change.added.push(self.teachers.len());
            self.teachers.push(TeacherSlot::new(url, true, true));
        }
        change
    }

    /// Apply the background resolver's latest answer, if it changed since the last one applied.
    fn poll_discovery(&mut self) -> Reconciled {
        let answer = match &mut self.discovery {
            Some(d) if d.answers.has_changed().unwrap_or(false) => d.answers.borrow_and_update().clone(),
            _ => return Reconciled::default(),
        };
        self.reconcile(&answer)
    }

    /// Resolve the discovery name now and apply the answer (blocking: call it from the learning
    /// loop's thread, between rounds). A failed lookup changes nothing. Without discovery this
    /// does nothing.
    pub fn refresh(&mut self) -> Reconciled {
        let Some(d) = &self.discovery else { return Reconciled::default() };
        let spec = d.spec.clone();
        let timeout = self.options.deadline.max(Duration::from_secs(1));
        let runtime = self.runtime.clone();
        let answer = runtime.block_on(async { tokio::time::timeout(timeout, spec.lookup()).await });
        match answer {
            Ok(Ok(addrs)) => {
                if let Some(d) = &mut self.discovery {
                    d.publish.send_replace(addrs.clone());
                    d.answers.borrow_and_update();
                }
                self.reconcile(&addrs)
            }
            Ok(Err(message)) => {
                tracing::warn!(target_name = %spec.target, %message, "teachers name did not resolve; keeping the current teachers");
                Reconciled::default()
            }
            Err(_) => {
                tracing::warn!(target_name = %spec.target, "teachers name lookup timed out; keeping the current teachers");
                Reconciled::default()
            }
        }
    }

    /// Describe every slot that could be asked this round but has not described itself yet, so
    /// that its teacher id is known before it votes. A refusal makes it refused (as in a round);
    /// a teacher that is down cools down. Returns the slots that failed or were refused, with
    /// the message that is their reply in this round.
    async fn verify_pending(&mut self) -> HashMap<usize, String> {
        let now = Instant::now();
        let todo: Vec<usize> = (0..self.teachers.len())
            .filter(|&i| {
                let t = &self.teachers[i];
                t.status.present && !t.status.verified && !t.status.refused && t.down_until.is_none_or(|u| u <= now)
            })
            .collect();
        let mut unanswered = HashMap::new();
        if todo.is_empty() {
            return unanswered;
        }
        let checks: Vec<_> = todo.iter().map(|&i| self.describe(i)).collect();
        let results = futures_util::future::join_all(checks).await;
        for (&i, r) in todo.iter().zip(results) {
            match r {
                Ok(d) => self.teachers[i].verified(d),
                Err(DescribeFailure::Fatal(e)) => {
                    let t = &mut self.teachers[i];
                    tracing::warn!(teacher = %t.status.addr, error = %e, "teacher refused the student; it no longer votes");
                    t.status.refused = true;
                    t.status.alive = false;
                    t.status.last_error = Some(e.to_string());
                    unanswered.insert(i, e.to_string());
                }
                Err(DescribeFailure::Down(message)) => {
                    self.failed(i, message.clone());
                    unanswered.insert(i, message);
                }
            }
        }
        unanswered
    }

    /// Count a transport failure of slot `i`: not alive, cooling down.
    fn failed(&mut self, i: usize, message: String) {
        let t = &mut self.teachers[i];
        if t.status.alive {
            tracing::warn!(teacher = %t.status.addr, %message, "teacher failed; it does not vote until it answers again");
        }
        t.status.alive = false;
        t.status.failures += 1;
        t.consecutive_failures += 1;
        let cooldown = (self.options.backoff * 2u32.saturating_pow(t.consecutive_failures)).min(MAX_COOLDOWN);
        t.down_until = Some(Instant::now() + cooldown);
        t.status.last_error = Some(message);
    }

    /// Connect to teacher `i` and check its fingerprint.
    fn describe(&self, i: usize) -> impl std::future::Future<Output = Result<Described, DescribeFailure>> {
        let addr = self.teachers[i].status.addr.clone();
        let existing = self.teachers[i].client.clone();
        let mut tls = self.options.tls.clone();
        if let (true, Some(d), Some(tls)) = (self.teachers[i].status.discovered, &self.discovery, &mut tls) {
            // A discovered teacher's certificate names the service, not its resolved address.
            if tls.domain.is_none() {
                tls.domain = Some(d.spec.host().to_string());
            }
        }
        let token = self.options.token.clone();
        let timeout = self.options.deadline;
        let (ours, our_task) = (self.fingerprint.clone(), self.task.clone());
        async move {
            let attempt = async {
                let mut client = match existing {
                    Some(c) => c,
                    None => {
                        let channel = connect(&addr, tls.as_ref()).await.map_err(|e| match e {
                            ClientError::Connect { .. } => DescribeFailure::Down(e.to_string()),
                            other => DescribeFailure::Fatal(other.into()),
                        })?;
                        teacher_client(channel, token.as_deref()).map_err(|e| DescribeFailure::Fatal(e.into()))?
                    }
                };
                let d = client.describe(DescribeRequest {}).await.map_err(|s| match s.code() {
                    Code::Unauthenticated | Code::PermissionDenied => DescribeFailure::Fatal(RemoteError::Refused {
                        teacher: addr.clone(),
                        message: s.message().to_string(),
                    }),
                    _ => DescribeFailure::Down(format!("Describe failed: {}: {}", s.code(), s.message())),
                })?;
                let d = d.into_inner();
                if d.fingerprint != ours {
                    return Err(DescribeFailure::Fatal(RemoteError::FingerprintMismatch {
                        teacher: addr.clone(),
                        their_task: d.task,
                        theirs: d.fingerprint,
                        our_task,
                        ours,
                    }));
                }
                if d.tokens_required && token.is_none() {
                    return Err(DescribeFailure::Fatal(RemoteError::Refused {
                        teacher: addr.clone(),
                        message: "the teacher requires a bearer token (--token)".into(),
                    }));
                }
                Ok(Described { client, policy: d.policy, teacher_id: d.teacher_id, policy_gain: d.policy_gain })
            };
            match tokio::time::timeout(timeout, attempt).await {
                Ok(r) => r,
                Err(_) => Err(DescribeFailure::Down(format!("no answer to Describe within {timeout:?}"))),
            }
        }
    }

    /// What the student knows about each teacher.
    pub fn status(&self) -> Vec<TeacherStatus> {
        self.teachers.iter().map(|t| t.status.clone()).collect()
    }

    /// Teachers whose last contact succeeded (and that are in the discovery answer).
    pub fn alive(&self) -> usize {
        self.teachers.iter().filter(|t| t.status.alive && t.status.present).count()
    }

    /// One round (one state asked of every teacher), as the grand teacher runs it: for
    /// measurements, the same as [`Advisor::ask_all`] from async code.
    pub async fn ask_round(&mut self, state: usize) -> Vec<Reply> {
        self.round(state).await
    }

    /// Query one teacher for `state`, retrying UNAVAILABLE with backoff (the round's deadline
    /// bounds it). A teacher not yet verified is described first; its new client comes back.
    /// The latest transport failure of a query still retrying goes to `failed`, so that a query
    /// cancelled by early close (or the deadline) still counts its teacher's failure.
    fn query(
        &self,
        i: usize,
        state: usize,
        retries: u32,
        attempt_cell: AttemptCell,
    ) -> impl std::future::Future<Output = (usize, Option<Described>, QueryOutcome)> {
        let needs_describe = !self.teachers[i].status.verified;
        let describe = needs_describe.then(|| self.describe(i));
        let client = self.teachers[i].client.clone();
        let request = AdviseRequest {
            student_id: self.options.student_id.clone(),
            fingerprint: self.fingerprint.clone(),
            state: state as u64,
        };
        let backoff = self.options.backoff;
        async move {
            set_attempt(&attempt_cell, Attempt::Trying);
            let (mut client, described) = match (describe, client) {
                (Some(d), _) => match d.await {
                    Ok(d) => (d.client.clone(), Some(d)),
                    Err(DescribeFailure::Fatal(e)) => return (i, None, QueryOutcome::Refused(e.to_string())),
                    Err(DescribeFailure::Down(m)) => return (i, None, QueryOutcome::Failed(m)),
                },
                (None, Some(c)) => (c, None),
                (None, None) => return (i, None, QueryOutcome::Failed("not connected".into())),
            };
            let mut delay = backoff;
            let mut attempt = 0;
            loop {
                match client.advise(request.clone()).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        return (i, described, QueryOutcome::Answer { action: r.action as usize, charged: r.charged });
                    }
                    Err(s) => match s.code() {
                        Code::ResourceExhausted => return (i, described, QueryOutcome::Exhausted),
                        code if is_refusal(code) => {
                            return (i, described, QueryOutcome::Refused(format!("{code}: {}", s.message())))
                        }
                        code if attempt < retries => {
                            set_attempt(
                                &attempt_cell,
                                Attempt::Failed {
                                    message: format!("{code}: {}", crate::text::truncate(s.message(), 300)),
                                    settled: false,
                                },
                            );
                            attempt += 1;
                            tokio::time::sleep(delay).await;
                            delay *= 2;
                        }
                        code => return (i, described, QueryOutcome::Failed(format!("{code}: {}", s.message()))),
                    },
                }
            }
        }
    }

    /// One logical teacher's query: its replicas `members` (preferred first) in turn, moving on
    /// at once when one fails in transport; the last one retries as a lone teacher would.
    fn query_group(
        &self,
        members: Vec<usize>,
        state: usize,
        cells: &[AttemptCell],
    ) -> impl std::future::Future<Output = (usize, Option<Described>, QueryOutcome)> {
        let n = members.len();
        let tries: Vec<_> = members
            .iter()
            .enumerate()
            .map(|(k, &i)| {
                let retries = if k + 1 < n { 0 } else { self.options.retries };
                (Arc::clone(&cells[i]), self.query(i, state, retries, Arc::clone(&cells[i])))
            })
            .collect();
        async move {
            let mut last = None;
            for (k, (cell, q)) in tries.into_iter().enumerate() {
                let (i, described, outcome) = q.await;
                match outcome {
                    QueryOutcome::Failed(message) if k + 1 < n => {
                        // Moved on: this replica's failure is final for the round.
                        set_attempt(
                            &cell,
                            Attempt::Failed {
                                message: format!("{message} (failed over to another replica)"),
                                settled: true,
                            },
                        );
                        last = Some((i, described));
                        continue;
                    }
                    other => return (i, described, other),
                }
            }
            let (i, described) = last.expect("a group has at least one member");
            (i, described, QueryOutcome::Failed("no replica answered".into()))
        }
    }

    async fn round(&mut self, state: usize) -> Vec<Reply> {
        self.poll_discovery();
        let mut unverified = self.verify_pending().await;
        let now = Instant::now();
        let n = self.teachers.len();
        let mut replies: Vec<Option<Reply>> = vec![None; n];
        let mut asked = Vec::with_capacity(n);
        for (i, (t, reply)) in self.teachers.iter_mut().zip(replies.iter_mut()).enumerate() {
            if let Some(message) = unverified.remove(&i) {
                *reply = Some(Reply::Unavailable(message));
            } else if !t.status.present {
                t.status.absent += 1;
                *reply = Some(Reply::Unavailable("not in the discovery answer".into()));
            } else if t.status.refused {
                *reply = Some(Reply::Unavailable("refused the student".into()));
            } else if t.down_until.is_some_and(|until| until > now) {
                t.status.skipped += 1;
                *reply = Some(Reply::Unavailable("cooling down after failures".into()));
            } else {
                asked.push(i);
            }
        }
        // One query per logical teacher: its replicas in turn, the one that answered last first.
        let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
        for &i in &asked {
            let key = self.teachers[i].group_key(i);
            match groups.iter_mut().find(|(k, _)| *k == key) {
                Some((_, members)) => members.push(i),
                None => groups.push((key, vec![i])),
            }
        }
        for (key, members) in &mut groups {
            if let Some(&p) = self.preferred.get(key.as_str()) {
                if let Some(pos) = members.iter().position(|&m| m == p) {
                    members[..=pos].rotate_right(1);
                }
            }
        }
        let cells: Vec<AttemptCell> = (0..n).map(|_| Arc::default()).collect();
        let mut pending: FuturesUnordered<_> =
            groups.iter().map(|(_, members)| self.query_group(members.clone(), state, &cells)).collect();
        let deadline = now + self.options.deadline;
        let mut votes: HashMap<usize, usize> = HashMap::new();
        let mut outstanding = pending.len();
        let mut outcomes = Vec::with_capacity(outstanding);
        while outstanding > 0 {
            let next = tokio::time::timeout_at(deadline, pending.next()).await;
            let Ok(Some((i, described, outcome))) = next else { break };
            if let Some(d) = described {
                self.teachers[i].verified(d);
            }
            outstanding -= 1;
            if let QueryOutcome::Answer { action, .. } = outcome {
                *votes.entry(action).or_default() += 1;
                self.preferred.insert(self.teachers[i].group_key(i), i);
            }
            outcomes.push((i, outcome));
            if self.options.early_close && decided(&votes, outstanding, self.options.quorum) {
                break;
            }
        }
        let timed_out = Instant::now() >= deadline;
        drop(pending);
        // Slots without an outcome: replicas that failed over, queries cut short while retrying
        // a transport failure (their teacher failed), replicas never tried (standby).
        let mut standby = Vec::new();
        for &i in &asked {
            if outcomes.iter().any(|(j, _)| *j == i) {
                continue;
            }
            match std::mem::take(&mut *cells[i].lock().unwrap_or_else(|p| p.into_inner())) {
                Attempt::Failed { message, settled: true } => outcomes.push((i, QueryOutcome::Failed(message))),
                Attempt::Failed { message, settled: false } => {
                    outcomes.push((i, QueryOutcome::Failed(format!("{message} (then cut short while retrying)"))))
                }
                Attempt::Untried if groups.iter().any(|(_, m)| m.len() > 1 && m.contains(&i)) => standby.push(i),
                Attempt::Untried | Attempt::Trying => {}
            }
        }
        for i in standby {
            self.teachers[i].status.standby += 1;
            let id = self.teachers[i].status.teacher_id.clone().unwrap_or_default();
            replies[i] = Some(Reply::Unavailable(format!("standby: another replica of teacher {id} was asked")));
        }
        for (i, outcome) in outcomes {
            let t = &mut self.teachers[i];
            replies[i] = Some(match outcome {
                QueryOutcome::Answer { action, charged } => {
                    t.status.alive = true;
                    t.status.answers += 1;
                    t.consecutive_failures = 0;
                    t.down_until = None;
                    Reply::Action { action, charged }
                }
                QueryOutcome::Exhausted => {
                    t.status.alive = true;
                    t.status.exhausted += 1;
                    Reply::Exhausted
                }
                QueryOutcome::Refused(message) => {
                    tracing::warn!(teacher = %t.status.addr, %message, "teacher refused the student; it no longer votes");
                    t.status.refused = true;
                    t.status.alive = false;
                    t.status.last_error = Some(message.clone());
                    Reply::Unavailable(message)
                }
                QueryOutcome::Failed(message) => {
                    self.failed(i, message.clone());
                    Reply::Unavailable(message)
                }
            });
        }
        for (i, reply) in replies.iter_mut().enumerate() {
            if reply.is_none() {
                let t = &mut self.teachers[i];
                *reply = Some(if timed_out {
                    t.status.timeouts += 1;
                    Reply::Unavailable("missed the round deadline".into())
                } else {
                    t.status.cancelled += 1;
                    Reply::Unavailable("cancelled: the vote was already decided".into())
                });
            }
        }
        replies.into_iter().map(|r| r.expect("every teacher has a reply")).collect()
    }
}

enum DescribeFailure {
    Fatal(RemoteError),
    Down(String),
}

/// Resolve `spec` until it names at least one address, or fail after `startup_wait`.
async fn first_answer(spec: &Discovery) -> Result<Vec<SocketAddr>, RemoteError> {
    let start = Instant::now();
    let retry = spec.interval.clamp(MIN_DNS_INTERVAL, Duration::from_secs(1));
    loop {
        let last = match spec.lookup().await {
            Ok(addrs) if !addrs.is_empty() => return Ok(addrs),
            Ok(_) => "it resolves to no address".to_string(),
            Err(e) => e,
        };
        if start.elapsed() >= spec.startup_wait {
            return Err(RemoteError::Discovery {
                target: spec.target.clone(),
                message: format!("no teacher address after waiting {:?}: {last}", spec.startup_wait),
            });
        }
        tracing::info!(target_name = %spec.target, reason = %last, "waiting for teachers to appear");
        tokio::time::sleep(retry).await;
    }
}

/// The background resolver: publish every successful answer; keep the last one on failure.
async fn resolve_forever(spec: Discovery, tx: Arc<watch::Sender<Vec<SocketAddr>>>) {
    let mut ticks = tokio::time::interval(spec.interval);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    ticks.tick().await;
    loop {
        ticks.tick().await;
        match spec.lookup().await {
            Ok(addrs) => {
                tx.send_if_modified(|current| {
                    let changed = *current != addrs;
                    if changed {
                        *current = addrs;
                    }
                    changed
                });
            }
            Err(message) => {
                tracing::warn!(target_name = %spec.target, %message, "teachers name did not resolve; keeping the current teachers")
            }
        }
    }
}

/// Whether a status is the teacher's deliberate, final answer to this student (wrong task,
/// bad request, credentials, not an advice server) rather than a failure of the teacher or the
/// transport. A connection that drops mid-call surfaces as CANCELLED or UNKNOWN, a server
/// that is going away as UNAVAILABLE: those are retried, never taken as a refusal.
fn is_refusal(code: Code) -> bool {
    matches!(
        code,
        Code::InvalidArgument
            | Code::FailedPrecondition
            | Code::Unauthenticated
            | Code::PermissionDenied
            | Code::Unimplemented
            | Code::NotFound
            | Code::OutOfRange
            | Code::AlreadyExists
    )
}

/// Whether the leading action wins whatever the `outstanding` replies say (strictly, so no
/// tie rule can change the result), with at least `quorum` votes in (below it, the vote would
/// give no advice and the state would be asked again).
fn decided(votes: &HashMap<usize, usize>, outstanding: usize, quorum: usize) -> bool {
    if votes.values().sum::<usize>() < quorum {
        return false;
    }
    let mut counts: Vec<usize> = votes.values().copied().collect();
    counts.sort_unstable_by(|a, b| b.cmp(a));
    let leader = counts.first().copied().unwrap_or(0);
    let second = counts.get(1).copied().unwrap_or(0);
    leader > second + outstanding
}

impl Advisor for RemoteAdvisor {
    fn n_teachers(&self) -> usize {
        self.teachers.len()
    }

    fn ask_all(&mut self, state: usize) -> Vec<Reply> {
        let runtime = self.runtime.clone();
        runtime.block_on(self.round(state))
    }

    fn labels(&self) -> Vec<String> {
        self.teachers.iter().map(|t| t.status.addr.clone()).collect()
    }

    fn declared_gains(&self) -> Vec<Option<f64>> {
        self.teachers.iter().map(|t| t.status.policy_gain).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::{decided, is_refusal, Discovery};
    use std::collections::HashMap;
    use tonic::Code;

    #[test]
    fn a_dropped_connection_is_not_a_refusal() {
        // A teacher SIGKILLed mid-call surfaces as CANCELLED ("operation was canceled").
        for code in [Code::Cancelled, Code::Unknown, Code::Unavailable, Code::Internal, Code::DeadlineExceeded] {
            assert!(!is_refusal(code), "{code:?}");
        }
        for code in [Code::FailedPrecondition, Code::InvalidArgument, Code::PermissionDenied, Code::Unimplemented] {
            assert!(is_refusal(code), "{code:?}");
        }
    }

    #[test]
    fn discovery_names() {
        let d = Discovery::parse("teacher.advice.svc:50051", false).unwrap();
        assert_eq!(
            (d.scheme.as_str(), d.target.as_str(), d.host()),
            ("http", "teacher.advice.svc:50051", "teacher.advice.svc")
        );
        assert_eq!(d.url(&"10.0.0.7:50051".parse().unwrap()), "http://10.0.0.7:50051");
        assert_eq!(d.url(&"[fd00::7]:50051".parse().unwrap()), "http://[fd00::7]:50051");
        let d = Discovery::parse("teacher:1", true).unwrap();
        assert_eq!(d.scheme, "https");
        let d = Discovery::parse("http://[::1]:7/", true).unwrap();
        assert_eq!((d.scheme.as_str(), d.target.as_str(), d.host()), ("http", "[::1]:7", "::1"));
        for (spec, needle) in [
            ("teacher.advice.svc", "expected host:port"),
            (":50051", "expected host:port"),
            ("teacher:http", "port \"http\""),
            ("teacher:0", "port \"0\""),
            ("teacher:70000", "port \"70000\""),
            ("ftp://teacher:1", "unknown scheme \"ftp\""),
            ("::1:50051", "expected host:port"),
        ] {
            let e = Discovery::parse(spec, false).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains(spec), "{spec}: {e}");
        }
    }

    #[test]
    fn majority_certainty() {
        let v: HashMap<usize, usize> = [(0, 6)].into_iter().collect();
        assert!(decided(&v, 3, 1));
        assert!(!decided(&v, 6, 1));
        let v: HashMap<usize, usize> = [(0, 4), (1, 2)].into_iter().collect();
        assert!(decided(&v, 1, 1));
        assert!(!decided(&v, 2, 1), "a tie is still possible");
        assert!(!decided(&HashMap::new(), 0, 1), "no votes decide nothing");
        // Quorum 3: two agreeing votes with one reply outstanding are a certain majority, but
        // closing would leave the state below quorum (no advice, asked again).
        let v: HashMap<usize, usize> = [(0, 2)].into_iter().collect();
        assert!(decided(&v, 1, 2));
        assert!(!decided(&v, 1, 3));
    }
}

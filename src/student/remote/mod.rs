//! The grand teacher's network side: an [`Advisor`] whose teachers are live gRPC servers.
//!
//! At start-up every teacher is asked to `Describe` itself and its fingerprint is compared with
//! the student's task; a mismatch is an error naming the teacher. A teacher that is down at
//! start-up is verified the first time it answers. Each round (one state) asks every teacher
//! at once and closes when the majority is certain (the leading action has more votes than the
//! runner-up could still reach) or the per-round deadline passes; stragglers' replies are dropped.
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
//!
//! The parts: `discovery.rs` (resolving a name to teachers and applying each answer),
//! `health.rs` (describing and verifying teachers, cooling down failing ones), `link.rs` (one
//! persistent `AdviseStream` per teacher, which carries the queries) and `round.rs` (one state
//! asked of every teacher, the vote's early close).

mod discovery;
mod health;
mod link;
mod round;

pub use discovery::{Discovery, Reconciled, Resolve, ResolveFuture, SystemResolver, MIN_DNS_INTERVAL};
pub use health::MAX_COOLDOWN;

use crate::learn::advisor::{Advisor, Reply};
use crate::teacher::client::{Client, ClientError, ClientTls};
use discovery::{first_answer, resolve_forever, Discovered};
use health::Described;
use serde::Serialize;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::runtime::Handle;
use tokio::sync::watch;
use tokio::time::Instant;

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
    /// Ask by unary `Advise` only, instead of over one persistent `AdviseStream` per teacher.
    pub unary: bool,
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
            unary: false,
            discovery: None,
        }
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
    /// `AdviseStream`s opened to it: one carries every query until the teacher ends it (its
    /// idle timeout, a restart), a failure, or too many unread results; 0 for a teacher asked
    /// by unary `Advise` (it has no stream).
    pub streams: u64,
    /// Last error seen, if any.
    pub last_error: Option<String>,
}

struct TeacherSlot {
    client: Option<Client>,
    link: link::LinkCell,
    status: TeacherStatus,
    consecutive_failures: u32,
    down_until: Option<Instant>,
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
            link: Default::default(),
            status: TeacherStatus { addr, present, discovered, ..Default::default() },
            consecutive_failures: 0,
            down_until: None,
        }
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

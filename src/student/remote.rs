//! The grand teacher's network side: an [`Advisor`] whose teachers are live gRPC servers.
//!
//! At start-up every teacher is asked to `Describe` itself and its fingerprint is compared with
//! the student's task; a mismatch is an error naming the teacher. A teacher that is down at
//! start-up is verified the first time it answers. Each round (one state) asks every teacher
//! at once and closes when the majority is certain (the leading action has more votes than the
//! runner-up could still reach) or the per-round deadline passes; stragglers are cancelled.
//! UNAVAILABLE and transport failures are retried with exponential backoff within the round;
//! RESOURCE_EXHAUSTED, FAILED_PRECONDITION and authentication errors are final. A teacher whose
//! transport keeps failing is skipped for a cool-down period (doubling up to [`MAX_COOLDOWN`])
//! so that dead teachers do not cost every round its whole deadline; it is probed again after.
//! A teacher that is down, slow or out of budget simply does not vote.

use crate::advisor::{Advisor, Reply};
use crate::proto::v1::{AdviseRequest, DescribeRequest};
use crate::service::client::{connect, teacher_client, Client, ClientError, ClientTls};
use futures_util::stream::{FuturesUnordered, StreamExt};
use serde::Serialize;
use std::collections::HashMap;
use std::time::Duration;
use tokio::runtime::Handle;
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
    /// Retries of a query that failed with UNAVAILABLE (or a transport error) within a round.
    pub retries: u32,
    /// First retry delay; doubles with every retry.
    pub backoff: Duration,
    /// Close a round as soon as its majority is certain.
    pub early_close: bool,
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
}

/// What the student knows about one teacher, for the status endpoint and the summary.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TeacherStatus {
    /// The teacher's address.
    pub addr: String,
    /// Its policy kind, once it has described itself.
    pub policy: Option<String>,
    /// Whether its fingerprint has been checked.
    pub verified: bool,
    /// Whether its last contact succeeded.
    pub alive: bool,
    /// Whether it refused the student for good (fingerprint, credentials).
    pub refused: bool,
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
    /// Last error seen, if any.
    pub last_error: Option<String>,
}

struct Teacher {
    client: Option<Client>,
    status: TeacherStatus,
    consecutive_failures: u32,
    down_until: Option<Instant>,
}

/// The outcome of one teacher's query within a round.
enum Outcome {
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

/// An [`Advisor`] over live gRPC teachers. `ask_all` blocks on the runtime, so call it from a
/// blocking thread (`spawn_blocking` or a plain thread), never from inside an async task.
pub struct RemoteAdvisor {
    runtime: Handle,
    options: RemoteOptions,
    fingerprint: String,
    task: String,
    teachers: Vec<Teacher>,
}

impl RemoteAdvisor {
    /// Connect to every teacher and check its fingerprint against `fingerprint` (of `task`).
    /// Teachers that cannot be reached are kept (they vote once they answer); a teacher that
    /// serves another task, or refuses the student, is an error.
    pub async fn connect(
        addrs: &[String],
        task: &str,
        fingerprint: &str,
        options: RemoteOptions,
    ) -> Result<RemoteAdvisor, RemoteError> {
        if addrs.is_empty() {
            return Err(RemoteError::NoTeachers);
        }
        crate::service::client::BearerToken::new(options.token.as_deref())?;
        let mut advisor = RemoteAdvisor {
            runtime: Handle::current(),
            options,
            fingerprint: fingerprint.to_string(),
            task: task.to_string(),
            teachers: addrs
                .iter()
                .map(|a| Teacher {
                    client: None,
                    status: TeacherStatus { addr: a.clone(), ..Default::default() },
                    consecutive_failures: 0,
                    down_until: None,
                })
                .collect(),
        };
        let checks: Vec<_> = (0..addrs.len()).map(|i| advisor.describe(i)).collect();
        let results = futures_util::future::join_all(checks).await;
        for (i, r) in results.into_iter().enumerate() {
            match r {
                Ok((client, policy)) => {
                    let t = &mut advisor.teachers[i];
                    t.client = Some(client);
                    t.status.policy = Some(policy);
                    t.status.verified = true;
                    t.status.alive = true;
                }
                Err(DescribeFailure::Fatal(e)) => return Err(e),
                Err(DescribeFailure::Down(message)) => {
                    tracing::warn!(teacher = %addrs[i], %message, "teacher not reachable at start-up; it votes once it answers");
                    let t = &mut advisor.teachers[i];
                    t.status.last_error = Some(message);
                }
            }
        }
        Ok(advisor)
    }

    /// Connect to teacher `i` and check its fingerprint.
    fn describe(&self, i: usize) -> impl std::future::Future<Output = Result<(Client, String), DescribeFailure>> {
        let addr = self.teachers[i].status.addr.clone();
        let existing = self.teachers[i].client.clone();
        let tls = self.options.tls.clone();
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
                Ok((client, d.policy))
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

    /// Teachers whose last contact succeeded.
    pub fn alive(&self) -> usize {
        self.teachers.iter().filter(|t| t.status.alive).count()
    }

    /// Query one teacher for `state`, retrying UNAVAILABLE with backoff (the round's deadline
    /// bounds it). A teacher not yet verified is described first; its new client comes back.
    fn query(
        &self,
        i: usize,
        state: usize,
    ) -> impl std::future::Future<Output = (usize, Option<(Client, String)>, Outcome)> {
        let needs_describe = !self.teachers[i].status.verified;
        let describe = needs_describe.then(|| self.describe(i));
        let client = self.teachers[i].client.clone();
        let request = AdviseRequest {
            student_id: self.options.student_id.clone(),
            fingerprint: self.fingerprint.clone(),
            state: state as u64,
        };
        let (retries, backoff) = (self.options.retries, self.options.backoff);
        async move {
            let (mut client, described) = match (describe, client) {
                (Some(d), _) => match d.await {
                    Ok((c, policy)) => (c.clone(), Some((c, policy))),
                    Err(DescribeFailure::Fatal(e)) => return (i, None, Outcome::Refused(e.to_string())),
                    Err(DescribeFailure::Down(m)) => return (i, None, Outcome::Failed(m)),
                },
                (None, Some(c)) => (c, None),
                (None, None) => return (i, None, Outcome::Failed("not connected".into())),
            };
            let mut delay = backoff;
            let mut attempt = 0;
            loop {
                match client.advise(request.clone()).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        return (i, described, Outcome::Answer { action: r.action as usize, charged: r.charged });
                    }
                    Err(s) => match s.code() {
                        Code::ResourceExhausted => return (i, described, Outcome::Exhausted),
                        Code::Unavailable | Code::Unknown | Code::Internal if attempt < retries => {
                            attempt += 1;
                            tokio::time::sleep(delay).await;
                            delay *= 2;
                        }
                        Code::Unavailable | Code::Unknown | Code::Internal => {
                            return (i, described, Outcome::Failed(format!("{}: {}", s.code(), s.message())))
                        }
                        _ => return (i, described, Outcome::Refused(format!("{}: {}", s.code(), s.message()))),
                    },
                }
            }
        }
    }

    // The loop over teacher indices both mutates a teacher and borrows `self` to build its query.
    #[allow(clippy::needless_range_loop)]
    async fn round(&mut self, state: usize) -> Vec<Reply> {
        let now = Instant::now();
        let n = self.teachers.len();
        let mut replies: Vec<Option<Reply>> = vec![None; n];
        let mut pending = FuturesUnordered::new();
        for i in 0..n {
            let t = &mut self.teachers[i];
            if t.status.refused {
                replies[i] = Some(Reply::Unavailable("refused the student".into()));
            } else if t.down_until.is_some_and(|until| until > now) {
                t.status.skipped += 1;
                replies[i] = Some(Reply::Unavailable("cooling down after failures".into()));
            } else {
                pending.push(self.query(i, state));
            }
        }
        let deadline = now + self.options.deadline;
        let mut votes: HashMap<usize, usize> = HashMap::new();
        let mut outstanding = pending.len();
        let mut outcomes = Vec::with_capacity(outstanding);
        while outstanding > 0 {
            let next = tokio::time::timeout_at(deadline, pending.next()).await;
            let Ok(Some((i, described, outcome))) = next else { break };
            if let Some((client, policy)) = described {
                let t = &mut self.teachers[i];
                t.client = Some(client);
                t.status.policy = Some(policy);
                t.status.verified = true;
            }
            outstanding -= 1;
            if let Outcome::Answer { action, .. } = outcome {
                *votes.entry(action).or_default() += 1;
            }
            outcomes.push((i, outcome));
            if self.options.early_close && decided(&votes, outstanding) {
                break;
            }
        }
        let timed_out = Instant::now() >= deadline;
        drop(pending);
        for (i, outcome) in outcomes {
            let t = &mut self.teachers[i];
            replies[i] = Some(match outcome {
                Outcome::Answer { action, charged } => {
                    t.status.alive = true;
                    t.status.answers += 1;
                    t.consecutive_failures = 0;
                    t.down_until = None;
                    Reply::Action { action, charged }
                }
                Outcome::Exhausted => {
                    t.status.alive = true;
                    t.status.exhausted += 1;
                    Reply::Exhausted
                }
                Outcome::Refused(message) => {
                    tracing::warn!(teacher = %t.status.addr, %message, "teacher refused the student; it no longer votes");
                    t.status.refused = true;
                    t.status.last_error = Some(message.clone());
                    Reply::Unavailable(message)
                }
                Outcome::Failed(message) => {
                    if t.status.alive {
                        tracing::warn!(teacher = %t.status.addr, %message, "teacher failed; it does not vote until it answers again");
                    }
                    t.status.alive = false;
                    t.status.failures += 1;
                    t.consecutive_failures += 1;
                    let cooldown =
                        (self.options.backoff * 2u32.saturating_pow(t.consecutive_failures)).min(MAX_COOLDOWN);
                    t.down_until = Some(Instant::now() + cooldown);
                    t.status.last_error = Some(message.clone());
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

/// Whether the leading action wins whatever the `outstanding` replies say (strictly, so no
/// tie rule can change the result).
fn decided(votes: &HashMap<usize, usize>, outstanding: usize) -> bool {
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
}

#[cfg(test)]
mod tests {
    use super::decided;
    use std::collections::HashMap;

    #[test]
    fn majority_certainty() {
        let v: HashMap<usize, usize> = [(0, 6)].into_iter().collect();
        assert!(decided(&v, 3));
        assert!(!decided(&v, 6));
        let v: HashMap<usize, usize> = [(0, 4), (1, 2)].into_iter().collect();
        assert!(decided(&v, 1));
        assert!(!decided(&v, 2), "a tie is still possible");
        assert!(!decided(&HashMap::new(), 0), "no votes decide nothing");
    }
}

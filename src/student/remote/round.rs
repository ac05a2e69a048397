//! One round: a state asked of every logical teacher at once (one replica each, failing over
//! between replicas), closed early when the majority is certain or at the deadline.

use super::health::{DescribeFailure, Described};
use super::RemoteAdvisor;
use crate::learn::advisor::Reply;
use crate::teacher::proto::v1::AdviseRequest;
use futures_util::stream::{FuturesUnordered, StreamExt};
use std::collections::HashMap;
use std::sync::Arc;
use tokio::time::Instant;
use tonic::Code;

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

impl RemoteAdvisor {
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
        let link = Arc::clone(&self.teachers[i].link);
        let request = AdviseRequest {
            student_id: self.options.student_id.clone(),
            fingerprint: self.fingerprint.clone(),
            state: state as u64,
        };
        let backoff = self.options.backoff;
        let unary = self.options.unary;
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
            let mut link = link.lock().await;
            let mut delay = backoff;
            let mut attempt = 0;
            loop {
                match link.ask(&mut client, request.clone(), unary).await {
                    Ok(r) => {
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

    pub(super) async fn round(&mut self, state: usize) -> Vec<Reply> {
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
        for &i in &asked {
            let t = &mut self.teachers[i];
            if let Ok(link) = t.link.try_lock() {
                t.status.streams = link.opened;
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

#[cfg(test)]
mod tests {
    use super::{decided, is_refusal};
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

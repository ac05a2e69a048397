//! The teacher's budget ledger: one durable record per (student, state) charged, with the action
//! that was given (docs/design.md §4).
//!
//! # Semantics
//! * The first query of a (student, state) pair costs one unit of the student's budget and is
//!   recorded with the action the teacher gave; asking the same pair again returns the recorded
//!   action and costs nothing (so a retry after a lost reply never double-charges).
//! * A student's budget is spent when it holds `budget` records; a new pair is then refused
//!   ([`Outcome::Exhausted`]), while recorded pairs are still answered.
//! * A charge is **durable before its caller hears of it**: [`Ledger::charge`] resolves only after
//!   the write transaction holding the record has been committed with
//!   [`redb::Durability::Immediate`] (data and header fsync'ed).
//!
//! # Group commit
//! A single writer thread owns the database. Callers send charge jobs over a channel; the writer
//! takes the first job, drains every job that is already waiting (up to
//! [`LedgerOptions::max_batch`] charges), decides them all in arrival order against the
//! committed index plus the charges of the same batch, writes every new record in **one** write
//! transaction, commits it with **one** fsync, then publishes the records to the in-memory index
//! and answers every job. While it waits on the disk, new jobs queue up and form the next batch,
//! so throughput grows with concurrency instead of collapsing to one fsync per query. Because one
//! thread decides every charge, budgets are exact under any concurrency.
//!
//! # Reads
//! The committed records are also held in an in-memory index (loaded from the database when the
//! ledger opens). Re-asks, budget reads and the "budget already spent" check are answered from it
//! without touching the database. Only committed records are ever in the index, so a reader never
//! sees a charge that could still be lost.
//!
//! # Storage layout (redb)
//! redb is an embedded, pure-Rust, copy-on-write B-tree store with ACID transactions, a
//! crash-safe commit (checksummed, no recovery log to replay) and a file lock that stops two
//! teachers from sharing one ledger. It needs no C toolchain, which keeps `cargo build` on a fresh
//! machine to the Rust toolchain alone.
//! * table `charges`: `u64` charge sequence number -> `(student, state, action)`. Keying by a
//!   monotone sequence number makes every commit append at the right edge of the B-tree, so a
//!   group commit of 64 charges dirties a handful of pages instead of one leaf per student (which
//!   measured 2-3x slower per commit). Uniqueness of (student, state) is enforced by the single
//!   writer against the index, and checked again when the ledger is loaded: a duplicate pair in
//!   the file is reported as corruption.
//! * table `meta`: the task fingerprint and policy the ledger was written for. A ledger is
//!   refused by a teacher serving another task or another policy, since its recorded actions
//!   would not be that teacher's.

use redb::{Database, Durability, ReadableTable, TableDefinition};
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use tokio::sync::{mpsc, oneshot};

const CHARGES: TableDefinition<u64, (&str, u64, u32)> = TableDefinition::new("charges");
const META: TableDefinition<&str, &str> = TableDefinition::new("meta");

/// Errors of the ledger.
#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    /// The database could not be opened, read or written.
    #[error("ledger {path}: {message}")]
    Storage {
        /// The ledger file.
        path: String,
        /// What failed.
        message: String,
    },
    /// The ledger belongs to another task or another policy.
    #[error("ledger {path} was written for {field} {found:?}, but this teacher serves {field} {expected:?}; use another --ledger file")]
    Mismatch {
        /// The ledger file.
        path: String,
        /// `task fingerprint` or `policy`.
        field: &'static str,
        /// What the ledger holds.
        found: String,
        /// What the teacher serves.
        expected: String,
    },
    /// The file holds the same (student, state) pair twice.
    #[error("ledger {path} is corrupt: record {seq} charges student {student:?} state {state} a second time")]
    Corrupt {
        /// The ledger file.
        path: String,
        /// Sequence number of the duplicate record.
        seq: u64,
        /// The student.
        student: String,
        /// The state.
        state: u64,
    },
    /// The ledger is closed (the teacher is shutting down); nothing was charged.
    #[error("the ledger is closed")]
    Closed,
}

/// Tuning of a [`Ledger`].
#[derive(Clone, Copy, Debug)]
pub struct LedgerOptions {
    /// Most charges decided and committed in one write transaction.
    pub max_batch: usize,
    /// Capacity of the queue of charge jobs waiting for the writer (callers wait when it is full).
    pub queue: usize,
}

impl Default for LedgerOptions {
    fn default() -> Self {
        LedgerOptions { max_batch: 4096, queue: 16384 }
    }
}

/// What the ledger was written for; checked every time it is opened.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LedgerMeta {
    /// The task fingerprint.
    pub fingerprint: String,
    /// The policy kind, displayed.
    pub policy: String,
}

/// The answer to one charge request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// A new record: one unit was spent.
    Charged {
        /// The recorded action.
        action: u32,
        /// Budget left after this charge.
        left: u64,
    },
    /// The pair was already recorded (before or earlier in the same batch): nothing was spent.
    Recorded {
        /// The recorded action (the one given the first time).
        action: u32,
        /// Budget left.
        left: u64,
    },
    /// The pair is new and the student's budget is spent: nothing was recorded.
    Exhausted {
        /// The student's budget.
        budget: u64,
        /// Units spent (at least `budget`).
        spent: u64,
    },
}

/// What the committed index knows about a (student, state) pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Peek {
    /// Recorded with this action; `spent` units spent by the student.
    Recorded {
        /// The recorded action.
        action: u32,
        /// Units spent by the student.
        spent: u64,
    },
    /// Not recorded; `spent` units spent by the student.
    New {
        /// Units spent by the student.
        spent: u64,
    },
}

/// A queued charge job (see [`Ledger::submit`]).
#[derive(Debug)]
pub struct Pending(oneshot::Receiver<Result<Vec<Outcome>, LedgerError>>);

impl Pending {
    /// The outcomes, once they are durable.
    pub async fn wait(self) -> Result<Vec<Outcome>, LedgerError> {
        self.0.await.map_err(|_| LedgerError::Closed)?
    }
}

/// Counters of the writer, for metrics.
#[derive(Debug, Default)]
pub struct LedgerStats {
    /// Write transactions committed.
    pub commits: AtomicU64,
    /// Records written.
    pub records: AtomicU64,
    /// Jobs answered.
    pub jobs: AtomicU64,
    /// Largest number of records in one commit.
    pub max_batch: AtomicU64,
}

#[derive(Default)]
struct StudentRecords {
    spent: u64,
    actions: HashMap<u64, u32>,
}

type Index = HashMap<String, StudentRecords>;

struct Job {
    student: String,
    /// (state, action to record if the pair is new).
    items: Vec<(u64, u32)>,
    reply: oneshot::Sender<Result<Vec<Outcome>, LedgerError>>,
}

enum Message {
    Charge(Job),
    Stop,
}

struct Shared {
    path: String,
    budget: u64,
    index: RwLock<Index>,
    stats: LedgerStats,
    closed: AtomicBool,
}

/// The durable per-student budget ledger. Cheap to share behind an `Arc`; all methods take `&self`.
pub struct Ledger {
    shared: Arc<Shared>,
    tx: mpsc::Sender<Message>,
    writer: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl std::fmt::Debug for Ledger {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ledger").field("path", &self.shared.path).field("budget", &self.shared.budget).finish()
    }
}

fn storage(path: &str) -> impl Fn(&dyn std::fmt::Display) -> LedgerError + '_ {
    move |e| LedgerError::Storage { path: path.to_string(), message: e.to_string() }
}

impl Ledger {
    /// Open (or create) the ledger at `path` for a teacher serving `meta`, giving every student
    /// `budget` units. Loads every committed record into memory and starts the writer thread.
    /// Fails if the file belongs to another task or policy, is locked by another process, or is
    /// corrupt.
    pub fn open(path: &Path, meta: &LedgerMeta, budget: u64, options: LedgerOptions) -> Result<Ledger, LedgerError> {
        let shown = path.display().to_string();
        let db = Database::create(path).map_err(|e| match &e {
            redb::DatabaseError::Storage(redb::StorageError::Io(io))
                if io.kind() == std::io::ErrorKind::InvalidData =>
            {
                storage(&shown)(&format!("{e}: not a ledger (redb database) file, or a damaged one"))
            }
            _ => storage(&shown)(&e),
        })?;
        let (index, next_seq) = Self::load(&db, &shown, meta)?;
        let shared = Arc::new(Shared {
            path: shown,
            budget,
            index: RwLock::new(index),
            stats: LedgerStats::default(),
            closed: AtomicBool::new(false),
        });
        let (tx, rx) = mpsc::channel(options.queue.max(1));
        let writer_shared = shared.clone();
        let max_batch = options.max_batch.max(1);
        let writer = std::thread::Builder::new()
            .name("ledger-writer".into())
            .spawn(move || writer_loop(db, writer_shared, rx, next_seq, max_batch))
            .map_err(|e| LedgerError::Storage { path: shared.path.clone(), message: format!("writer thread: {e}") })?;
        Ok(Ledger { shared, tx, writer: Mutex::new(Some(writer)) })
    }

    fn load(db: &Database, path: &str, meta: &LedgerMeta) -> Result<(Index, u64), LedgerError> {
        let err = storage(path);
        // Create the tables and check or write the metadata in one transaction.
        let w = db.begin_write().map_err(|e| err(&e))?;
        {
            let mut m = w.open_table(META).map_err(|e| err(&e))?;
            for (field, key, expected) in
                [("task fingerprint", "fingerprint", &meta.fingerprint), ("policy", "policy", &meta.policy)]
            {
                let found = m.get(key).map_err(|e| err(&e))?.map(|v| v.value().to_string());
                match found {
                    Some(found) if &found != expected => {
                        return Err(LedgerError::Mismatch {
                            path: path.to_string(),
                            field,
                            found,
                            expected: expected.clone(),
                        })
                    }
                    Some(_) => {}
                    None => {
                        m.insert(key, expected.as_str()).map_err(|e| err(&e))?;
                    }
                }
            }
            w.open_table(CHARGES).map_err(|e| err(&e))?;
        }
        w.commit().map_err(|e| err(&e))?;

        let r = db.begin_read().map_err(|e| err(&e))?;
        let charges = r.open_table(CHARGES).map_err(|e| err(&e))?;
        let mut index = Index::new();
        let mut next_seq = 0;
        for entry in charges.iter().map_err(|e| err(&e))? {
            let (seq, rec) = entry.map_err(|e| err(&e))?;
            let seq = seq.value();
            let (student, state, action) = rec.value();
            let records = index.entry(student.to_string()).or_default();
            if records.actions.insert(state, action).is_some() {
                return Err(LedgerError::Corrupt { path: path.to_string(), seq, student: student.to_string(), state });
            }
            records.spent += 1;
            next_seq = seq + 1;
        }
        Ok((index, next_seq))
    }

    /// The ledger file, displayed.
    pub fn path(&self) -> &str {
        &self.shared.path
    }

    /// Every student's budget.
    pub fn budget(&self) -> u64 {
        self.shared.budget
    }

    /// Units spent by `student` (committed charges).
    pub fn spent(&self, student: &str) -> u64 {
        self.read_index().get(student).map_or(0, |r| r.spent)
    }

    /// What the committed index knows of (student, state), without a write.
    pub fn peek(&self, student: &str, state: u64) -> Peek {
        let index = self.read_index();
        match index.get(student) {
            None => Peek::New { spent: 0 },
            Some(r) => match r.actions.get(&state) {
                Some(&action) => Peek::Recorded { action, spent: r.spent },
                None => Peek::New { spent: r.spent },
            },
        }
    }

    /// Number of students with at least one charge.
    pub fn students(&self) -> usize {
        self.read_index().len()
    }

    /// The writer's counters.
    pub fn stats(&self) -> &LedgerStats {
        &self.shared.stats
    }

    /// Charge `student` for each `(state, action)` in order: a new pair is recorded with `action`
    /// while the budget lasts, a recorded pair returns its recorded action. Resolves after the
    /// records are durable. One call is decided as a unit (no other job's charges interleave).
    pub async fn charge(&self, student: &str, items: Vec<(u64, u32)>) -> Result<Vec<Outcome>, LedgerError> {
        self.submit(student, items).await?.wait().await
    }

    /// Queue a charge job like [`Ledger::charge`] but return as soon as it is queued (waiting only
    /// while the queue is full): jobs submitted in order are decided in order, so a pipelined
    /// caller can keep many jobs in flight. The outcomes come from [`Pending::wait`].
    pub async fn submit(&self, student: &str, items: Vec<(u64, u32)>) -> Result<Pending, LedgerError> {
        if self.shared.closed.load(Ordering::Acquire) {
            return Err(LedgerError::Closed);
        }
        let (reply, rx) = oneshot::channel();
        let job = Job { student: student.to_string(), items, reply };
        self.tx.send(Message::Charge(job)).await.map_err(|_| LedgerError::Closed)?;
        Ok(Pending(rx))
    }

    /// Stop taking charges, let the writer commit and answer every job queued so far, and wait
    /// for it to finish and close the database. Idempotent. Blocks: call it from a blocking
    /// context (see [`Ledger::close_async`]).
    pub fn close(&self) {
        self.shared.closed.store(true, Ordering::Release);
        let handle = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(handle) = handle {
            // The writer answers everything queued before Stop; a full queue makes this wait.
            let _ = self.tx.blocking_send(Message::Stop);
            let _ = handle.join();
        }
    }

    /// [`Ledger::close`] from async code.
    pub async fn close_async(self: &Arc<Self>) {
        let me = self.clone();
        let _ = tokio::task::spawn_blocking(move || me.close()).await;
    }

    fn read_index(&self) -> std::sync::RwLockReadGuard<'_, Index> {
        self.shared.index.read().unwrap_or_else(|p| p.into_inner())
    }
}

impl Drop for Ledger {
    fn drop(&mut self) {
        // Called from async code this would block a runtime thread, so `close` is the normal path;
        // here only make sure the writer exits once the queue drains.
        self.shared.closed.store(true, Ordering::Release);
        let _ = self.tx.try_send(Message::Stop);
    }
}

fn writer_loop(
    db: Database,
    shared: Arc<Shared>,
    mut rx: mpsc::Receiver<Message>,
    mut next_seq: u64,
    max_batch: usize,
) {
    let budget = shared.budget;
    let mut stop = false;
    while !stop {
        let Some(first) = rx.blocking_recv() else { break };
        let mut jobs = Vec::new();
        let mut n_items = 0;
        match first {
            Message::Stop => stop = true,
            Message::Charge(job) => {
                n_items += job.items.len();
                jobs.push(job);
            }
        }
        while !stop && n_items < max_batch {
            match rx.try_recv() {
                Ok(Message::Charge(job)) => {
                    n_items += job.items.len();
                    jobs.push(job);
                }
                Ok(Message::Stop) => stop = true,
                Err(_) => break,
            }
        }
        if jobs.is_empty() {
            continue;
        }

        // Decide every job in arrival order against the committed index and this batch.
        let mut new_records: Vec<(u64, String, u64, u32)> = Vec::new();
        let mut decided = Vec::with_capacity(jobs.len());
        {
            let index = shared.index.read().unwrap_or_else(|p| p.into_inner());
            let mut pending: HashMap<(&str, u64), u32> = HashMap::new();
            let mut pending_spent: HashMap<&str, u64> = HashMap::new();
            for job in &jobs {
                let committed = index.get(job.student.as_str());
                let base = committed.map_or(0, |r| r.spent);
                let mut outcomes = Vec::with_capacity(job.items.len());
                for &(state, action) in &job.items {
                    let extra = pending_spent.get(job.student.as_str()).copied().unwrap_or(0);
                    let spent = base + extra;
                    let recorded = committed
                        .and_then(|r| r.actions.get(&state).copied())
                        .or_else(|| pending.get(&(job.student.as_str(), state)).copied());
                    let outcome = match recorded {
                        Some(action) => Outcome::Recorded { action, left: budget.saturating_sub(spent) },
                        None if spent < budget => {
                            pending.insert((job.student.as_str(), state), action);
                            pending_spent.insert(job.student.as_str(), extra + 1);
                            new_records.push((next_seq + new_records.len() as u64, job.student.clone(), state, action));
                            Outcome::Charged { action, left: budget - spent - 1 }
                        }
                        None => Outcome::Exhausted { budget, spent },
                    };
                    outcomes.push(outcome);
                }
                decided.push(outcomes);
            }
        }

        let committed = if new_records.is_empty() {
            Ok(())
        } else {
            let started = std::time::Instant::now();
            let r = commit(&db, &new_records);
            tracing::debug!(records = new_records.len(), jobs = jobs.len(), elapsed = ?started.elapsed(), "ledger commit");
            r
        };
        match committed {
            Ok(()) => {
                if !new_records.is_empty() {
                    let mut index = shared.index.write().unwrap_or_else(|p| p.into_inner());
                    for (_, student, state, action) in &new_records {
                        let r = index.entry(student.clone()).or_default();
                        r.actions.insert(*state, *action);
                        r.spent += 1;
                    }
                    next_seq += new_records.len() as u64;
                    let stats = &shared.stats;
                    stats.commits.fetch_add(1, Ordering::Relaxed);
                    stats.records.fetch_add(new_records.len() as u64, Ordering::Relaxed);
                    stats.max_batch.fetch_max(new_records.len() as u64, Ordering::Relaxed);
                }
                shared.stats.jobs.fetch_add(jobs.len() as u64, Ordering::Relaxed);
                for (job, outcomes) in jobs.into_iter().zip(decided) {
                    let _ = job.reply.send(Ok(outcomes));
                }
            }
            Err(e) => {
                tracing::error!(ledger = %shared.path, error = %e, "ledger commit failed; nothing of this batch was charged");
                for job in jobs {
                    let _ = job.reply.send(Err(LedgerError::Storage { path: shared.path.clone(), message: e.clone() }));
                }
            }
        }
    }
    // Jobs still queued after Stop get no answer: their callers see `Closed`, nothing was charged.
    rx.close();
    drop(db);
}

fn commit(db: &Database, records: &[(u64, String, u64, u32)]) -> Result<(), String> {
    let mut w = db.begin_write().map_err(|e| e.to_string())?;
    w.set_durability(Durability::Immediate);
    {
        let mut t = w.open_table(CHARGES).map_err(|e| e.to_string())?;
        for (seq, student, state, action) in records {
            t.insert(*seq, (student.as_str(), *state, *action)).map_err(|e| e.to_string())?;
        }
    }
    w.commit().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> LedgerMeta {
        LedgerMeta { fingerprint: "fp".into(), policy: "optimal".into() }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn charges_are_exact_idempotent_and_durable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.redb");
        {
            let l = Arc::new(Ledger::open(&path, &meta(), 3, LedgerOptions::default()).unwrap());
            let out = l.charge("s1", vec![(5, 1), (5, 0), (6, 0), (7, 1), (8, 1)]).await.unwrap();
            assert_eq!(
                out,
                vec![
                    Outcome::Charged { action: 1, left: 2 },
                    Outcome::Recorded { action: 1, left: 2 },
                    Outcome::Charged { action: 0, left: 1 },
                    Outcome::Charged { action: 1, left: 0 },
                    Outcome::Exhausted { budget: 3, spent: 3 },
                ]
            );
            assert_eq!(l.peek("s1", 5), Peek::Recorded { action: 1, spent: 3 });
            assert_eq!(l.peek("s2", 5), Peek::New { spent: 0 });
            l.close_async().await;
            assert!(matches!(l.charge("s1", vec![(1, 0)]).await, Err(LedgerError::Closed)));
        }
        let l = Arc::new(Ledger::open(&path, &meta(), 3, LedgerOptions::default()).unwrap());
        assert_eq!(l.spent("s1"), 3);
        assert_eq!(l.peek("s1", 7), Peek::Recorded { action: 1, spent: 3 });
        let out = l.charge("s1", vec![(6, 1)]).await.unwrap();
        assert_eq!(out, vec![Outcome::Recorded { action: 0, left: 0 }]);
        l.close_async().await;

        let other = LedgerMeta { fingerprint: "fp".into(), policy: "worst".into() };
        let e = Ledger::open(&path, &other, 3, LedgerOptions::default()).unwrap_err().to_string();
        assert!(e.contains("policy \"optimal\"") && e.contains("\"worst\""), "{e}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_charges_never_exceed_the_budget() {
        let dir = tempfile::tempdir().unwrap();
        let l = Arc::new(Ledger::open(&dir.path().join("l.redb"), &meta(), 10, LedgerOptions::default()).unwrap());
        let mut tasks = Vec::new();
        for c in 0..32u64 {
            let l = l.clone();
            tasks.push(tokio::spawn(async move {
                let mut charged = 0;
                for s in 0..4u64 {
                    for o in l.charge("s", vec![((c * 4 + s) % 40, 0)]).await.unwrap() {
                        charged += matches!(o, Outcome::Charged { .. }) as u64;
                    }
                }
                charged
            }));
        }
        let mut total = 0;
        for t in tasks {
            total += t.await.unwrap();
        }
        assert_eq!(total, 10);
        assert_eq!(l.spent("s"), 10);
        assert!(l.stats().commits.load(Ordering::Relaxed) >= 1);
        l.close_async().await;
    }
}

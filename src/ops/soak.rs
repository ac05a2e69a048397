//! The soak: teacher and student processes restarted at random (seeded) for a bounded time while
//! simulated students hammer the teachers, then every teacher's ledger is opened and checked.
//!
//! * **Teachers**: `teachers` real `teacher` processes on loopback, each with its own ledger and a
//!   fixed budget per student. Events kill one with SIGKILL (a crash) or stop it with SIGTERM (a
//!   graceful stop), and restart it on the same port and ledger after a random pause.
//! * **Student daemons**: `students` real `student run --resume` processes asking all teachers.
//!   Events kill one with SIGKILL; it is started again with `--resume` at once. When a run
//!   finishes, its summary is kept and a new student (a new id) takes its place.
//! * **Probers**: `probers` simulated students inside the soak process, each sending unary
//!   `Advise` calls (random teacher, random state, a new student id every 300 calls so that budgets
//!   both fill up and keep being spent) and remembering every reply.
//!
//! At the end the teachers are stopped and each ledger is opened from its file (the same load
//! path a restarting teacher takes, which also rejects a pair recorded twice). The checks:
//! * **no lost charge**: every reply a prober saw with `charged = true` is recorded, with the
//!   action that reply carried;
//! * **no changed answer**: every reply (charged or free) for a pair carried the recorded action;
//! * **no double charge**: no prober saw `charged = true` twice for one (teacher, student, state);
//! * **no over-spent budget**: every student's recorded charges are at most the budget;
//! * **student daemons**: every finished run's own count of charged replies per teacher is at most
//!   what that teacher recorded for it, and no run failed.

use super::LoadError;
use crate::task::seeding;
use crate::teacher::client::{connect, teacher_client, Client};
use crate::teacher::harness::{spawn_quiet, Process, TeacherLaunch, TeacherProcess};
use crate::teacher::ledger::{Ledger, LedgerMeta, LedgerOptions, Peek};
use crate::teacher::proto::v1::{AdviseRequest, DescribeRequest};
use rand::Rng;
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::PathBuf;
use std::time::Duration;
use tokio::time::Instant;

/// Settings of a soak.
#[derive(Clone, Debug)]
pub struct SoakOptions {
    /// The `teacher` binary.
    pub teacher_exe: PathBuf,
    /// The `student` binary.
    pub student_exe: PathBuf,
    /// Scratch folder: ledgers, logs, student outputs.
    pub dir: PathBuf,
    /// How long the faults go on.
    pub duration: Duration,
    /// Seed of every random choice (event times and kinds, probers' queries).
    pub seed: u64,
    /// Teacher processes.
    pub teachers: usize,
    /// Student daemons running at once.
    pub students: usize,
    /// Simulated students inside the soak process.
    pub probers: usize,
    /// The task.
    pub domain: String,
    /// Every student's budget at every teacher (below |S|, so that budgets run out).
    pub budget: u64,
    /// Mean time between fault events (exponentially distributed).
    pub mean_interval: Duration,
    /// Pause of a prober between its calls.
    pub prober_pause: Duration,
    /// Iterations of each student daemon's run.
    pub student_iterations: usize,
    /// Steps per iteration of each student daemon's run.
    pub student_steps: u64,
}

impl SoakOptions {
    /// Defaults: 5 teachers, 3 students, 6 probers on grid-world with budget 40, an event every
    /// 2 s on average.
    pub fn new(teacher_exe: PathBuf, student_exe: PathBuf, dir: PathBuf, duration: Duration, seed: u64) -> Self {
        SoakOptions {
            teacher_exe,
            student_exe,
            dir,
            duration,
            seed,
            teachers: 5,
            students: 3,
            probers: 6,
            domain: "grid-world".into(),
            budget: 40,
            mean_interval: Duration::from_secs(2),
            prober_pause: Duration::from_millis(2),
            student_iterations: 20,
            student_steps: 300,
        }
    }
}

/// What a soak did and found.
#[derive(Clone, Debug, Default)]
pub struct SoakReport {
    /// Wall time of the fault phase.
    pub elapsed: Duration,
    /// Teachers killed with SIGKILL.
    pub teacher_kills: u64,
    /// Teachers stopped with SIGTERM.
    pub teacher_stops: u64,
    /// Teacher restarts.
    pub teacher_restarts: u64,
    /// Student daemons killed with SIGKILL (each resumed).
    pub student_kills: u64,
    /// Student runs that finished.
    pub student_runs: u64,
    /// Student runs that failed by themselves (not killed).
    pub student_failures: Vec<String>,
    /// Prober calls made.
    pub queries: u64,
    /// Replies with `charged = true`.
    pub acknowledged_charges: u64,
    /// Replies with `charged = false` (re-asks).
    pub free_answers: u64,
    /// RESOURCE_EXHAUSTED replies.
    pub exhausted: u64,
    /// Calls that failed otherwise (teacher down, restarting, ...).
    pub failed: u64,
    /// Acknowledged charges missing from the ledger (must be 0).
    pub lost_charges: u64,
    /// Replies whose action differs from the recorded one (must be 0).
    pub changed_answers: u64,
    /// Pairs seen charged twice (must be 0).
    pub double_charges: u64,
    /// Students whose recorded charges exceed the budget (must be 0).
    pub overspent: u64,
    /// Finished student runs whose charged count exceeds a ledger's (must be 0).
    pub student_mismatches: u64,
    /// Students with records that no prober or student daemon was (must be 0).
    pub unknown_students: u64,
    /// (student, teacher) budgets checked.
    pub budgets_checked: u64,
    /// Largest number of charges recorded for one student at one teacher.
    pub max_spent: u64,
    /// The budget.
    pub budget: u64,
    /// Records per ledger.
    pub ledger_records: Vec<u64>,
    /// Students per ledger.
    pub ledger_students: Vec<usize>,
}

impl SoakReport {
    /// Whether every check passed.
    pub fn ok(&self) -> bool {
        self.lost_charges == 0
            && self.changed_answers == 0
            && self.double_charges == 0
            && self.overspent == 0
            && self.student_mismatches == 0
            && self.unknown_students == 0
            && self.student_failures.is_empty()
    }
}

impl fmt::Display for SoakReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "soak: {:.1} s of faults", self.elapsed.as_secs_f64())?;
        writeln!(
            f,
            "  faults            {} teacher SIGKILLs, {} teacher SIGTERMs, {} teacher restarts, {} student SIGKILLs (resumed)",
            self.teacher_kills, self.teacher_stops, self.teacher_restarts, self.student_kills
        )?;
        writeln!(f, "  student runs      {} finished, {} failed", self.student_runs, self.student_failures.len())?;
        for e in &self.student_failures {
            writeln!(f, "    failed: {e}")?;
        }
        writeln!(
            f,
            "  prober calls      {} ({} charged, {} free re-asks, {} budget exhausted, {} failed while teachers were down)",
            self.queries, self.acknowledged_charges, self.free_answers, self.exhausted, self.failed
        )?;
        writeln!(
            f,
            "  ledgers           records per teacher {:?}, students per teacher {:?}",
            self.ledger_records, self.ledger_students
        )?;
        writeln!(
            f,
            "  budgets           {} (student, teacher) budgets checked, largest spent {} of {}",
            self.budgets_checked, self.max_spent, self.budget
        )?;
        writeln!(
            f,
            "  lost charges {}, changed answers {}, double charges {}, over-spent budgets {}, student/ledger mismatches {}, unknown students {}",
            self.lost_charges,
            self.changed_answers,
            self.double_charges,
            self.overspent,
            self.student_mismatches,
            self.unknown_students
        )?;
        write!(f, "  result: {}", if self.ok() { "PASS" } else { "FAIL" })
    }
}

/// One prober's memory: per (teacher, student, state), the action seen and how often a reply
/// said `charged`.
#[derive(Default)]
struct Seen {
    pairs: HashMap<(usize, String, u64), (u32, u32, bool)>,
    students: HashSet<String>,
    queries: u64,
    charged: u64,
    free: u64,
    exhausted: u64,
    failed: u64,
    changed: u64,
}

struct TeacherSlot {
    port: u16,
    proc: Option<TeacherProcess>,
    restart_at: Option<Instant>,
    ledger: PathBuf,
    log: PathBuf,
}

struct StudentSlot {
    generation: usize,
    proc: Option<Process>,
}

#[derive(Clone, Copy, Debug)]
enum Event {
    KillTeacher,
    StopTeacher,
    KillStudent,
}

fn teacher_args(o: &SoakOptions, slot: &TeacherSlot) -> Vec<String> {
    vec![
        "--domain".into(),
        o.domain.clone(),
        "--budget".into(),
        o.budget.to_string(),
        "--ledger".into(),
        slot.ledger.display().to_string(),
        "--listen".into(),
        format!("127.0.0.1:{}", slot.port),
        "--log".into(),
        "warn".into(),
        "--shutdown-grace-secs".into(),
        "2".into(),
    ]
}

/// Start (or restart) a teacher on its port; a restart may meet the port still held for a
/// moment, so it is tried a few times.
async fn start_teacher(o: &SoakOptions, slot: &mut TeacherSlot) -> Result<(), LoadError> {
    let mut last = None;
    for attempt in 0..20 {
        match TeacherLaunch::new(&o.teacher_exe).args(teacher_args(o, slot)).log(&slot.log).spawn().await {
            Ok(p) => {
                if slot.port == 0 {
                    slot.port = p.addr.rsplit(':').next().and_then(|s| s.parse().ok()).unwrap_or(0);
                }
                slot.proc = Some(p);
                return Ok(());
            }
            Err(e) => {
                last = Some(e);
                tokio::time::sleep(Duration::from_millis(50 * (attempt + 1))).await;
            }
        }
    }
    Err(last.expect("at least one attempt").into())
}

fn student_id(j: usize, generation: usize) -> String {
    format!("soak-s{j}-g{generation}")
}

fn student_out(o: &SoakOptions, j: usize, generation: usize) -> PathBuf {
    o.dir.join("students").join(student_id(j, generation))
}

fn start_student(o: &SoakOptions, urls: &[String], j: usize, generation: usize) -> Result<Process, LoadError> {
    let out = student_out(o, j, generation);
    let args: Vec<String> = vec![
        "run".into(),
        "--domain".into(),
        o.domain.clone(),
        "--teacher".into(),
        urls.join(","),
        "--out".into(),
        out.display().to_string(),
        "--student-id".into(),
        student_id(j, generation),
        "--iterations".into(),
        o.student_iterations.to_string(),
        "--steps".into(),
        o.student_steps.to_string(),
        "--seed".into(),
        (o.seed + 1000 * j as u64 + generation as u64).to_string(),
        "--deadline-ms".into(),
        "300".into(),
        "--beta".into(),
        "const:0.5".into(),
        "--quiet".into(),
        "--resume".into(),
    ];
    let log = o.dir.join("students").join(format!("{}.log", student_id(j, generation)));
    Ok(spawn_quiet(&o.student_exe, &args, &log)?)
}

async fn prober(
    k: usize,
    seed: u64,
    urls: Vec<String>,
    fingerprint: String,
    states: u64,
    pause: Duration,
    stop: tokio::sync::watch::Receiver<bool>,
) -> Seen {
    let mut rng = seeding::rng(seeding::derive(seed, k as u64), 7);
    let mut clients: Vec<Option<Client>> = vec![None; urls.len()];
    let mut seen = Seen::default();
    while !*stop.borrow() {
        let t = rng.random_range(0..urls.len());
        let student = format!("soak-p{k}-{}", seen.queries / 300);
        let state = rng.random_range(0..states);
        seen.queries += 1;
        seen.students.insert(student.clone());
        if clients[t].is_none() {
            if let Ok(Ok(ch)) = tokio::time::timeout(Duration::from_millis(300), connect(&urls[t], None)).await {
                clients[t] = teacher_client(ch, None).ok();
            }
        }
        let Some(client) = clients[t].as_mut() else {
            seen.failed += 1;
            tokio::time::sleep(pause).await;
            continue;
        };
        let req = AdviseRequest { student_id: student.clone(), fingerprint: fingerprint.clone(), state };
        match tokio::time::timeout(Duration::from_secs(2), client.advise(req)).await {
            Ok(Ok(r)) => {
                let r = r.into_inner();
                let e = seen.pairs.entry((t, student, state)).or_insert((r.action, 0, false));
                if e.0 != r.action {
                    seen.changed += 1;
                }
                if r.charged {
                    e.1 += 1;
                    seen.charged += 1;
                } else {
                    e.2 = true;
                    seen.free += 1;
                }
            }
            Ok(Err(s)) if s.code() == tonic::Code::ResourceExhausted => seen.exhausted += 1,
            Ok(Err(_)) => seen.failed += 1,
            Err(_) => {
                seen.failed += 1;
                clients[t] = None;
            }
        }
        tokio::time::sleep(pause).await;
    }
    seen
}

/// Run the soak and check the ledgers. Errors are setup failures; check failures are in the
/// report ([`SoakReport::ok`]).
pub async fn soak(o: &SoakOptions) -> Result<SoakReport, LoadError> {
    if o.teachers == 0 || o.budget == 0 {
        return Err(LoadError::Invalid("soak: need at least one teacher and a positive budget".into()));
    }
    let mdp = crate::task::domains::load(&o.domain).map_err(|e| LoadError::Invalid(format!("domain: {e}")))?;
    if o.budget >= mdp.n_states() as u64 {
        return Err(LoadError::Invalid(format!(
            "soak: budget {} must be below |S| = {} so that budgets run out",
            o.budget,
            mdp.n_states()
        )));
    }
    let students_dir = o.dir.join("students");
    let mut teachers: Vec<TeacherSlot> = (0..o.teachers)
        .map(|i| TeacherSlot {
            port: 0,
            proc: None,
            restart_at: None,
            ledger: o.dir.join(format!("t{i}.redb")),
            log: o.dir.join(format!("t{i}.log")),
        })
        .collect();
    // A soak starts from nothing: a previous soak's ledgers and student folders in the same
    // work folder would be resumed (student ids repeat) and spoil the checks. Only the soak's
    // own files are removed, never the folder itself.
    if students_dir.exists() {
        std::fs::remove_dir_all(&students_dir).map_err(super::io(&students_dir))?;
    }
    for slot in &teachers {
        for f in [&slot.ledger, &slot.log] {
            if f.exists() {
                std::fs::remove_file(f).map_err(super::io(f))?;
            }
        }
    }
    std::fs::create_dir_all(&students_dir).map_err(super::io(&students_dir))?;
    let mut rng = seeding::rng(o.seed, 11);
    for slot in &mut teachers {
        start_teacher(o, slot).await?;
    }
    let urls: Vec<String> = teachers.iter().map(|t| format!("http://127.0.0.1:{}", t.port)).collect();
    let mut c = teacher_client(connect(&urls[0], None).await?, None)?;
    let d = c
        .describe(DescribeRequest {})
        .await
        .map_err(|status| LoadError::Rpc { what: "Describe".into(), status })?
        .into_inner();
    drop(c);

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut probers = tokio::task::JoinSet::new();
    for k in 0..o.probers {
        probers.spawn(prober(
            k,
            o.seed,
            urls.clone(),
            d.fingerprint.clone(),
            d.states,
            o.prober_pause,
            stop_rx.clone(),
        ));
    }
    let mut students: Vec<StudentSlot> = Vec::new();
    for j in 0..o.students {
        students.push(StudentSlot { generation: 0, proc: Some(start_student(o, &urls, j, 0)?) });
    }
    let mut finished: Vec<(String, PathBuf)> = Vec::new();
    let mut report = SoakReport { budget: o.budget, ..SoakReport::default() };

    // The first three events are one of each kind (in a seeded order), then kinds are drawn.
    let mut first = vec![Event::KillTeacher, Event::StopTeacher, Event::KillStudent];
    for i in (1..first.len()).rev() {
        first.swap(i, rng.random_range(0..=i));
    }
    let mean = o.mean_interval.as_secs_f64().max(0.001);
    let gap = |rng: &mut rand_pcg::Pcg64| Duration::from_secs_f64(-mean * (1.0 - rng.random::<f64>()).ln());
    let start = Instant::now();
    let end = start + o.duration;
    let mut next_event = start + gap(&mut rng);
    let mut housekeeping = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            _ = tokio::time::sleep_until(next_event.min(end)) => {}
            _ = housekeeping.tick() => {}
        }
        let now = Instant::now();
        // Restart teachers whose pause is over.
        for slot in teachers.iter_mut() {
            if slot.restart_at.is_some_and(|t| t <= now) {
                slot.restart_at = None;
                start_teacher(o, slot).await?;
                report.teacher_restarts += 1;
            }
        }
        // Students that finished start anew; a failed run is recorded and resumed.
        for (j, s) in students.iter_mut().enumerate() {
            let status = s.proc.as_mut().and_then(|p| p.try_wait());
            if let Some(status) = status {
                if status.success() {
                    finished.push((student_id(j, s.generation), student_out(o, j, s.generation)));
                    report.student_runs += 1;
                    s.generation += 1;
                } else {
                    report.student_failures.push(format!(
                        "{} exited with {status} (log {})",
                        student_id(j, s.generation),
                        students_dir.join(format!("{}.log", student_id(j, s.generation))).display()
                    ));
                }
                s.proc = Some(start_student(o, &urls, j, s.generation)?);
            }
        }
        if now >= end {
            break;
        }
        if now < next_event {
            continue;
        }
        next_event = now + gap(&mut rng);
        let event = if first.is_empty() {
            match rng.random_range(0..10) {
                0..=3 => Event::KillTeacher,
                4..=5 => Event::StopTeacher,
                _ => Event::KillStudent,
            }
        } else {
            first.remove(0)
        };
        match event {
            Event::KillTeacher | Event::StopTeacher => {
                let up: Vec<usize> = (0..teachers.len()).filter(|&i| teachers[i].proc.is_some()).collect();
                if up.is_empty() {
                    continue;
                }
                let i = up[rng.random_range(0..up.len())];
                let mut p = teachers[i].proc.take().expect("up");
                if matches!(event, Event::KillTeacher) {
                    p.process.kill().await;
                    report.teacher_kills += 1;
                } else {
                    p.process.terminate(Duration::from_secs(10)).await;
                    report.teacher_stops += 1;
                }
                let pause = Duration::from_millis(rng.random_range(100..1500));
                teachers[i].restart_at = Some(Instant::now() + pause);
            }
            Event::KillStudent => {
                if students.is_empty() {
                    continue;
                }
                let j = rng.random_range(0..students.len());
                if let Some(mut p) = students[j].proc.take() {
                    p.kill().await;
                    report.student_kills += 1;
                }
                students[j].proc = Some(start_student(o, &urls, j, students[j].generation)?);
            }
        }
    }
    report.elapsed = start.elapsed();

    // Stop everything: probers first (they finish their call), then students, then teachers.
    let _ = stop_tx.send(true);
    let mut seen = Vec::new();
    while let Some(r) = probers.join_next().await {
        seen.push(r.map_err(|e| LoadError::Invalid(format!("prober task: {e}")))?);
    }
    let mut student_ids: HashSet<String> = HashSet::new();
    for (j, s) in students.iter_mut().enumerate() {
        for g in 0..=s.generation {
            student_ids.insert(student_id(j, g));
        }
        if let Some(mut p) = s.proc.take() {
            p.kill().await;
        }
    }
    for slot in teachers.iter_mut() {
        if let Some(mut p) = slot.proc.take() {
            p.process.terminate(Duration::from_secs(10)).await;
        }
    }

    // Check the ledgers.
    let meta = LedgerMeta { fingerprint: d.fingerprint.clone(), policy: d.policy.clone() };
    let paths: Vec<PathBuf> = teachers.iter().map(|t| t.ledger.clone()).collect();
    let budget = o.budget;
    let ledgers = tokio::task::spawn_blocking(move || -> Result<Vec<Ledger>, LoadError> {
        paths
            .iter()
            .map(|p| {
                Ledger::open(p, &meta, budget, LedgerOptions::default())
                    .map_err(|e| LoadError::Invalid(format!("opening ledger for the check: {e}")))
            })
            .collect()
    })
    .await
    .map_err(|e| LoadError::Invalid(format!("ledger check: {e}")))??;
    let mut all_students = student_ids.clone();
    for s in &seen {
        report.queries += s.queries;
        report.acknowledged_charges += s.charged;
        report.free_answers += s.free;
        report.exhausted += s.exhausted;
        report.failed += s.failed;
        report.changed_answers += s.changed;
        all_students.extend(s.students.iter().cloned());
        for ((t, student, state), &(action, charged, _)) in &s.pairs {
            if charged > 1 {
                report.double_charges += 1;
            }
            match ledgers[*t].peek(student, *state) {
                Peek::Recorded { action: recorded, .. } => {
                    if recorded != action {
                        report.changed_answers += 1;
                    }
                }
                Peek::New { .. } => {
                    // A free re-ask of a pair that was never recorded is a lost charge too.
                    report.lost_charges += 1;
                }
            }
        }
    }
    for l in &ledgers {
        let (mut records, mut with_records) = (0, 0);
        for s in &all_students {
            let spent = l.spent(s);
            records += spent;
            with_records += usize::from(spent > 0);
            report.budgets_checked += 1;
            report.max_spent = report.max_spent.max(spent);
            if spent > budget {
                report.overspent += 1;
            }
        }
        report.ledger_records.push(records);
        report.ledger_students.push(l.students());
        report.unknown_students += l.students().saturating_sub(with_records) as u64;
    }
    for (id, out) in &finished {
        let path = out.join("summary.json");
        let text = std::fs::read_to_string(&path).map_err(super::io(&path))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| LoadError::Invalid(format!("{}: not a summary: {e}", path.display())))?;
        let spent: Vec<u64> =
            v["budget_spent"].as_array().map(|a| a.iter().filter_map(|x| x.as_u64()).collect()).unwrap_or_default();
        if spent.len() != ledgers.len() {
            report.student_mismatches += 1;
            continue;
        }
        for (i, l) in ledgers.iter().enumerate() {
            if spent[i] > l.spent(id) {
                report.student_mismatches += 1;
            }
        }
    }
    let _ = tokio::task::spawn_blocking(move || ledgers.iter().for_each(Ledger::close)).await;
    Ok(report)
}

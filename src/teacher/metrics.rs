//! The teacher's metrics and the Prometheus text-format endpoint that serves them.
//!
//! Counters are plain atomics updated on the request path; [`Metrics::render`] writes them in
//! the Prometheus text exposition format (version 0.0.4). [`serve_metrics`] answers
//! `GET /metrics` on its own listener through the crate's small HTTP responder ([`crate::http`]).

use crate::teacher::ledger::Ledger;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::net::TcpListener;

/// Upper bounds of the latency histogram buckets, in seconds.
pub const LATENCY_BUCKETS: [f64; 16] =
    [25e-6, 50e-6, 100e-6, 150e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 25e-3, 50e-3, 100e-3, 250e-3, 1.0, 5.0];

/// A latency histogram with fixed buckets ([`LATENCY_BUCKETS`]).
#[derive(Debug, Default)]
pub struct Histogram {
    buckets: [AtomicU64; LATENCY_BUCKETS.len()],
    count: AtomicU64,
    sum_nanos: AtomicU64,
}

impl Histogram {
    /// Record one observation.
    pub fn observe(&self, d: Duration) {
        let secs = d.as_secs_f64();
        if let Some(i) = LATENCY_BUCKETS.iter().position(|&b| secs <= b) {
            self.buckets[i].fetch_add(1, Ordering::Relaxed);
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_nanos.fetch_add(d.as_nanos().min(u64::MAX as u128) as u64, Ordering::Relaxed);
    }

    /// Number of observations.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let mut cumulative = 0;
        for (b, n) in LATENCY_BUCKETS.iter().zip(&self.buckets) {
            cumulative += n.load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{b}\"}} {cumulative}");
        }
        let count = self.count();
        let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {count}");
        let sum = self.sum_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
        let _ = writeln!(out, "{name}_sum{{{labels}}} {sum}");
        let _ = writeln!(out, "{name}_count{{{labels}}} {count}");
    }
}

/// The RPCs whose latency is measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rpc {
    /// `Advise`.
    Advise,
    /// `AdviseBatch`.
    AdviseBatch,
    /// One query of an `AdviseStream`.
    AdviseStream,
    /// `Budget`.
    Budget,
    /// `Describe`.
    Describe,
}

impl Rpc {
    const ALL: [Rpc; 5] = [Rpc::Advise, Rpc::AdviseBatch, Rpc::AdviseStream, Rpc::Budget, Rpc::Describe];
    fn name(self) -> &'static str {
        match self {
            Rpc::Advise => "Advise",
            Rpc::AdviseBatch => "AdviseBatch",
            Rpc::AdviseStream => "AdviseStream",
            Rpc::Budget => "Budget",
            Rpc::Describe => "Describe",
        }
    }
}

/// gRPC codes counted in `teacher_errors_total`.
const CODES: [tonic::Code; 8] = [
    tonic::Code::InvalidArgument,
    tonic::Code::FailedPrecondition,
    tonic::Code::ResourceExhausted,
    tonic::Code::Unauthenticated,
    tonic::Code::PermissionDenied,
    tonic::Code::Unavailable,
    tonic::Code::Internal,
    tonic::Code::Unknown,
];

/// Everything the teacher counts.
#[derive(Debug, Default)]
pub struct Metrics {
    /// States asked (one per `Advise`, one per state of an `AdviseBatch`).
    pub queries: AtomicU64,
    /// Queries that spent a unit of budget.
    pub charges: AtomicU64,
    /// Queries answered from a previous charge, for free.
    pub uncharged: AtomicU64,
    /// Queries refused because the budget was spent.
    pub budget_exhausted: AtomicU64,
    errors: [AtomicU64; CODES.len()],
    latency: [Histogram; 5],
}

impl Metrics {
    /// Count an error by its status code.
    pub fn error(&self, code: tonic::Code) {
        let i = CODES.iter().position(|&c| c == code).unwrap_or(CODES.len() - 1);
        self.errors[i].fetch_add(1, Ordering::Relaxed);
        if code == tonic::Code::ResourceExhausted {
            self.budget_exhausted.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Record the latency of one RPC.
    pub fn observe(&self, rpc: Rpc, d: Duration) {
        self.latency[Rpc::ALL.iter().position(|&r| r == rpc).unwrap_or(0)].observe(d);
    }

    /// The latency histogram of one RPC.
    pub fn latency(&self, rpc: Rpc) -> &Histogram {
        &self.latency[Rpc::ALL.iter().position(|&r| r == rpc).unwrap_or(0)]
    }

    /// The Prometheus text exposition of the metrics (and of the ledger's counters, if given).
    pub fn render(&self, ledger: Option<&Ledger>) -> String {
        let mut out = String::with_capacity(4096);
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        };
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        counter(
            &mut out,
            "teacher_queries_total",
            "States asked (Advise calls and AdviseBatch entries).",
            load(&self.queries),
        );
        counter(
            &mut out,
            "teacher_charges_total",
            "Queries that spent one unit of a student's budget.",
            load(&self.charges),
        );
        counter(
            &mut out,
            "teacher_uncharged_total",
            "Queries answered from an earlier charge, for free.",
            load(&self.uncharged),
        );
        counter(
            &mut out,
            "teacher_budget_exhausted_total",
            "Queries refused with RESOURCE_EXHAUSTED because the budget was spent.",
            load(&self.budget_exhausted),
        );
        let _ = writeln!(out, "# HELP teacher_errors_total Refused queries and calls, by gRPC status code.");
        let _ = writeln!(out, "# TYPE teacher_errors_total counter");
        for (code, n) in CODES.iter().zip(&self.errors) {
            let _ = writeln!(out, "teacher_errors_total{{code=\"{code:?}\"}} {}", load(n));
        }
        let name = "teacher_rpc_latency_seconds";
        let _ = writeln!(out, "# HELP {name} Server-side latency of Teacher RPCs, durable commit included.");
        let _ = writeln!(out, "# TYPE {name} histogram");
        for (rpc, h) in Rpc::ALL.iter().zip(&self.latency) {
            h.render(&mut out, name, &format!("rpc=\"{}\"", rpc.name()));
        }
        if let Some(l) = ledger {
            let s = l.stats();
            counter(
                &mut out,
                "teacher_ledger_commits_total",
                "Durable write transactions (one fsync each).",
                load(&s.commits),
            );
            counter(&mut out, "teacher_ledger_records_total", "Charge records written.", load(&s.records));
            let _ = writeln!(
                out,
                "# HELP teacher_ledger_max_batch Most charges group-committed in one transaction.\n# TYPE teacher_ledger_max_batch gauge\nteacher_ledger_max_batch {}",
                load(&s.max_batch)
            );
            let _ = writeln!(
                out,
                "# HELP teacher_students Students with at least one charge.\n# TYPE teacher_students gauge\nteacher_students {}",
                l.students()
            );
            let _ = writeln!(
                out,
                "# HELP teacher_budget_per_student Budget of every student.\n# TYPE teacher_budget_per_student gauge\nteacher_budget_per_student {}",
                l.budget()
            );
        }
        out
    }
}

/// Serve `GET /metrics` (Prometheus text format, from `render`) on `listener` until `shutdown`.
pub async fn serve_metrics<F, R>(listener: TcpListener, render: R, shutdown: F)
where
    F: std::future::Future<Output = ()>,
    R: Fn() -> String + Clone + Send + 'static,
{
    let route = move |path: &str| {
        (path == "/metrics")
            .then(|| crate::http::Page { content_type: "text/plain; version=0.0.4; charset=utf-8", body: render() })
    };
    crate::http::serve(listener, route, shutdown).await
}

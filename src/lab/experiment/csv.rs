//! The CSV of `experiment run`: one row per trial and iteration.
//!
//! Columns: `domain, method, teachers, trial, iteration, steps, total_reward, average_reward,
//! cumulative_steps, cumulative_reward, cumulative_regret, lambda_star, beta, advised_steps,
//! advice_queries, budget_spent, budget_spent_total, ties, learner`. `steps` is the iteration's own steps;
//! `budget_spent` lists the units spent so far per teacher, separated by `;`, in configuration
//! order (empty when the method has no teachers); `ties` is the tie rule of the method's REGAL.C
//! (`advice` or `least-tried`; empty for methods without one) and `learner` the method's own
//! learner (`regal`, `rmax:<m>`, with `+conservative:<alpha>` for a conservative mixing loop; empty for methods that do not learn). Floats are written in Rust's shortest
//! round-trip form, so equal runs give byte-identical files. Fields containing a comma or a quote
//! are quoted (RFC 4180).

use super::Experiment;
use crate::learn::measures::IterationRecord;
use std::fmt::Write as _;

/// The header line's columns.
pub const COLUMNS: [&str; 19] = [
    "domain",
    "method",
    "teachers",
    "trial",
    "iteration",
    "steps",
    "total_reward",
    "average_reward",
    "cumulative_steps",
    "cumulative_reward",
    "cumulative_regret",
    "lambda_star",
    "beta",
    "advised_steps",
    "advice_queries",
    "budget_spent",
    "budget_spent_total",
    "ties",
    "learner",
];

/// Quote a field if it needs it.
pub fn field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The CSV text of an experiment's curves.
pub fn to_csv(exp: &Experiment, curves: &[Vec<IterationRecord>]) -> String {
    let mut out = String::new();
    out.push_str(&COLUMNS.join(","));
    out.push('\n');
    let lambda = exp.lambda_star();
    let (domain, method, teachers) =
        (field(exp.mdp.name()), field(&exp.method.to_string()), field(exp.teachers_label()));
    let ties = exp.tie_rule().map(|t| t.to_string()).unwrap_or_default();
    let learner = exp.learner_label().unwrap_or_default();
    for (trial, curve) in curves.iter().enumerate() {
        for r in curve {
            let spent: Vec<String> = r.budget_spent.iter().map(u64::to_string).collect();
            let total: u64 = r.budget_spent.iter().sum();
            let _ = writeln!(
                out,
                "{domain},{method},{teachers},{trial},{},{},{},{},{},{},{},{},{},{},{},{},{},{ties},{learner}",
                r.iteration,
                r.steps,
                r.total_reward,
                r.average_reward,
                r.cumulative_steps,
                r.cumulative_reward,
                r.regret(lambda),
                lambda,
                r.beta,
                r.advised_steps,
                r.advice_queries,
                field(&spent.join(";")),
                total
            );
        }
    }
    out
}

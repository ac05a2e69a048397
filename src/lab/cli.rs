//! The `experiment` command line: its clap structs (the lab's subcommands, `experiment
//! domains`, the demo's settings) and [`run`], which does what each subcommand says and prints
//! its result. `experiment load` and `experiment soak` are [`crate::ops::cli`].

use crate::lab::evaluation::{self, manifest::Manifest};
use crate::settings::Configured;
use crate::task::domains;
use crate::task::mdp::{json, Mdp};
use crate::task::policies::{Policy, PolicyKind};
use crate::task::solver::{evaluate_deterministic, solve, SolveOptions};
use crate::{out, outln};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// Errors of the `experiment` commands.
#[derive(Debug, thiserror::Error)]
pub enum LabCliError {
    /// A domain spec.
    #[error("domain {spec:?}")]
    Domain {
        /// The spec.
        spec: String,
        /// What is wrong with it.
        #[source]
        source: domains::DomainError,
    },
    /// Neither `--mdp` nor `--domain`.
    #[error("give --mdp <file.json> or --domain <spec>")]
    NoTask,
    /// A JSON MDP file.
    #[error(transparent)]
    Mdp(#[from] crate::task::mdp::MdpError),
    /// The solver.
    #[error(transparent)]
    Solver(#[from] crate::task::solver::SolverError),
    /// A teacher policy.
    #[error(transparent)]
    Policy(#[from] crate::task::policies::PolicyError),
    /// `experiment run`.
    #[error(transparent)]
    Experiment(#[from] crate::lab::experiment::ExperimentError),
    /// The evaluation commands.
    #[error(transparent)]
    Eval(#[from] evaluation::EvalError),
    /// The demo (boxed: its error is large).
    #[error(transparent)]
    Demo(Box<crate::lab::demo::DemoError>),
    /// A file.
    #[error("{what} {}", path.display())]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The subcommand's `--config` file.
    #[error(transparent)]
    Config(#[from] crate::settings::ConfigError),
    /// The async runtime.
    #[error(transparent)]
    Process(#[from] crate::process::ProcessError),
    /// `experiment load` or `experiment soak`.
    #[cfg(feature = "ops")]
    #[error(transparent)]
    Ops(#[from] crate::ops::cli::OpsCliError),
}

impl From<crate::lab::demo::DemoError> for LabCliError {
    fn from(e: crate::lab::demo::DemoError) -> LabCliError {
        LabCliError::Demo(Box::new(e))
    }
}

fn load_domain(spec: &str) -> Result<Mdp, LabCliError> {
    domains::load(spec).map_err(|source| LabCliError::Domain { spec: spec.to_string(), source })
}

/// The `experiment` command line.
#[derive(Parser)]
#[command(
    name = "experiment",
    version,
    about = "Reproduce and extend multi-teacher policy advice (Zhan, Bou Ammar & Taylor, IJCAI 2016)",
    long_about = "Reproduce and extend multi-teacher policy advice (Zhan, Bou Ammar & Taylor, IJCAI 2016).\n\n\
        Domains are named by specs: combination-lock[:n=10], grid-world[:map=rooms.txt,p=0.8], \
        block-dude[:level=level.txt] or mdp:<file.json>."
)]
pub struct Cli {
    /// What to do (default: `domains`).
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// The subcommands of `experiment`.
#[derive(Subcommand)]
pub enum Command {
    /// The networked demo (the default): teacher servers on loopback, students over gRPC, a
    /// results table beside REGAL.C alone and lambda*, and plots.
    Demo(Configured<DemoArgs>),
    /// List domains with |S|, |A|, (s,a) pairs, optimal gain and span.
    Domains {
        /// Domain specs to list (default: the three built-in domains).
        #[arg(long = "domain", value_name = "SPEC")]
        domains: Vec<String>,
        /// Print JSON lines instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write a domain as a JSON MDP file (docs/design.md §2 format).
    Export {
        /// The domain spec.
        #[arg(long, value_name = "SPEC")]
        domain: String,
        /// Output file (default: standard output).
        #[arg(long, short)]
        out: Option<PathBuf>,
    },
    /// Solve a task exactly: optimal gain, bias span and the optimal policy, as JSON.
    Solve {
        #[command(flatten)]
        task: TaskArgs,
        #[command(flatten)]
        solver: SolverArgs,
        /// Also print the bias h* and Q*(s,a).
        #[arg(long)]
        full: bool,
        /// Solve this many times and report the median solve time (file loading excluded).
        #[arg(long, value_name = "RUNS")]
        timing: Option<usize>,
    },
    /// Load tools over real teacher processes: fan-out latency, memory (see docs/operations.md).
    #[cfg(feature = "ops")]
    #[command(subcommand)]
    Load(crate::ops::cli::LoadCommand),
    /// Restart teachers and students at random for a while, then check every ledger: no lost
    /// charge, no over-spent budget (see docs/operations.md).
    #[cfg(feature = "ops")]
    Soak(crate::ops::cli::SoakArgs),
    /// Write a teacher policy file (`{"fingerprint": ..., "policy": [...]}`) and print its gain.
    Policy {
        #[command(flatten)]
        task: TaskArgs,
        /// optimal, worst, random or random:SEED, epsilon:E or epsilon:E:SEED, or file:PATH.
        #[arg(long, default_value = "optimal")]
        kind: PolicyKind,
        /// Output file (default: standard output).
        #[arg(long, short)]
        out: Option<PathBuf>,
    },
    /// Run a learning experiment (the mixing loop or a baseline) and print its learning curve.
    Run(Box<Configured<crate::lab::experiment::RunArgs>>),
    /// The paper's Figure 1: every method on every domain, CSVs, plots and a manifest.
    Figure1(Box<Configured<evaluation::figure1::Figure1Args>>),
    /// The regret ratio rho of the grand teacher vs REGAL.C beside Theorem 2's factor.
    Rho(Box<Configured<evaluation::rho::RhoOptions>>),
    /// The negative-transfer test of Section 5 (a source policy as teacher on a target task).
    Transfer(Box<Configured<evaluation::transfer::TransferOptions>>),
    /// Learning curves of `experiment run` CSVs side by side (average reward and regret, SVG and PNG).
    Plot(Box<evaluation::curves::PlotArgs>),
    /// A sharded sweep over (domain, teachers, method, beta, budget, seed).
    Sweep(Box<Configured<evaluation::sweep::SweepOptions>>),
    /// Merge sweep shards into one CSV ordered by grid point.
    Merge {
        /// Shard CSV files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Output CSV.
        #[arg(long, short)]
        out: PathBuf,
    },
}

/// Settings of the demo.
#[derive(Parser)]
pub struct DemoArgs {
    /// The task.
    #[arg(long, default_value = "grid-world")]
    pub domain: String,
    /// Number of teacher servers.
    #[arg(long, default_value_t = 10)]
    pub teachers: usize,
    /// The teachers' policy: optimal, worst, random:SEED, epsilon:E, file:PATH.
    #[arg(long, default_value = "optimal")]
    pub policy: PolicyKind,
    /// Trials (one student each).
    #[arg(long, default_value_t = 5)]
    pub trials: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Iterations per student.
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    /// Steps per iteration.
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    /// beta schedule.
    #[arg(long, default_value = "exp:0.5")]
    pub beta: crate::learn::mixing::BetaSchedule,
    /// REGAL.C's tie rule in the students' mixing loop: advice or least-tried (the earlier rule).
    #[arg(long, value_enum, default_value_t = crate::learn::regal::TieBreak::Advice)]
    pub ties: crate::learn::regal::TieBreak,
    /// Output folder.
    #[arg(long, default_value = "demo-results")]
    pub out: PathBuf,
}

impl Default for DemoArgs {
    fn default() -> Self {
        DemoArgs::parse_from(["demo"])
    }
}

/// Which task to work on.
#[derive(Args)]
pub struct TaskArgs {
    /// A JSON MDP file.
    #[arg(long, value_name = "FILE", conflicts_with = "domain", required_unless_present = "domain")]
    pub mdp: Option<PathBuf>,
    /// A domain spec.
    #[arg(long, value_name = "SPEC")]
    pub domain: Option<String>,
}

impl TaskArgs {
    /// The task: the JSON file, or the domain spec.
    pub fn load(&self) -> Result<Mdp, LabCliError> {
        match (&self.mdp, &self.domain) {
            (Some(path), _) => Ok(json::load(path)?),
            (None, Some(spec)) => load_domain(spec),
            (None, None) => Err(LabCliError::NoTask),
        }
    }
}

/// Solver settings.
#[derive(Args)]
pub struct SolverArgs {
    /// Stop when sp(u_{n+1} - u_n) < epsilon.
    #[arg(long, default_value_t = 1e-10)]
    pub epsilon: f64,
    /// Aperiodicity transform weight tau in (0, 1].
    #[arg(long, default_value_t = 0.9)]
    pub tau: f64,
    /// Partial evaluations of the greedy policy after a full sweep that changed it (0: plain RVI).
    #[arg(long, default_value_t = SolveOptions::default().evaluation_steps)]
    pub evaluation_steps: usize,
    /// At most this many partial evaluations after a full sweep that kept the greedy policy,
    /// stopping once they converge or stop contracting (0: as after a change).
    #[arg(long, default_value_t = SolveOptions::default().stable_evaluation_steps)]
    pub stable_evaluation_steps: usize,
    /// Exact evaluations of a stable greedy policy whose chain branches in at most 128 states (0: none).
    #[arg(long, default_value_t = SolveOptions::default().exact_evaluations)]
    pub exact_evaluations: usize,
}

impl SolverArgs {
    /// The solver's options.
    pub fn options(&self) -> SolveOptions {
        SolveOptions {
            tau: self.tau,
            epsilon: self.epsilon,
            evaluation_steps: self.evaluation_steps,
            stable_evaluation_steps: self.stable_evaluation_steps,
            exact_evaluations: self.exact_evaluations,
            ..SolveOptions::default()
        }
    }
}

fn demo(args: DemoArgs) -> Result<(), LabCliError> {
    let options = crate::lab::demo::DemoOptions {
        domain: args.domain,
        teachers: args.teachers,
        policy: args.policy,
        trials: args.trials,
        seed: args.seed,
        iterations: args.iterations,
        steps: args.steps,
        beta: args.beta,
        ties: args.ties,
        out: args.out,
        progress: true,
    };
    let report = crate::process::runtime(None)?.block_on(crate::lab::demo::run(options))?;
    outln!("{}", report.table);
    for f in &report.files {
        outln!("wrote {}", f.display());
    }
    Ok(())
}

fn write_out(out: &Option<PathBuf>, text: &str) -> Result<(), LabCliError> {
    match out {
        Some(path) => {
            std::fs::write(path, text).map_err(|source| LabCliError::Io { what: "writing", path: path.clone(), source })
        }
        None => {
            out!("{text}");
            Ok(())
        }
    }
}

/// `experiment domains`: |S|, |A|, pairs, transitions, gain, span and fingerprint of each
/// domain, as a table or as JSON lines.
pub fn domains_table(specs: &[String], as_json: bool) -> Result<(), LabCliError> {
    let defaults: Vec<String> = domains::BUILT_IN.iter().map(|s| s.to_string()).collect();
    let specs = if specs.is_empty() { &defaults } else { specs };
    if !as_json {
        outln!(
            "{:<28} {:>6} {:>4} {:>7} {:>8} {:>12} {:>9}  {:<32}  notes",
            "domain",
            "|S|",
            "|A|",
            "pairs",
            "nnz",
            "gain",
            "span",
            "fingerprint"
        );
    }
    for spec in specs {
        let m = load_domain(spec)?;
        let sol = solve(&m, &SolveOptions::default())?;
        let notes = if spec.starts_with("block-dude") {
            let (_, a) = domains::block_dude_level(spec)
                .map_err(|source| LabCliError::Domain { spec: spec.to_string(), source })?;
            format!(
                "{} puzzle configurations ({} dead ends), {} dead-end states, shortest solution {} steps",
                a.configurations,
                a.dead_ends,
                a.dead_end_states,
                a.shortest_solution.map_or("none".into(), |n| n.to_string())
            )
        } else {
            format!("start {}", m.label(m.start()))
        };
        if as_json {
            let row = serde_json::json!({
                "domain": m.name(), "states": m.n_states(), "actions": m.n_actions(), "pairs": m.n_pairs(),
                "transitions": m.n_transitions(), "gain": sol.gain, "span": sol.span,
                "fingerprint": m.fingerprint(), "notes": notes,
            });
            outln!("{row}");
        } else {
            outln!(
                "{:<28} {:>6} {:>4} {:>7} {:>8} {:>12.6} {:>9.4}  {:<32}  {}",
                m.name(),
                m.n_states(),
                m.n_actions(),
                m.n_pairs(),
                m.n_transitions(),
                sol.gain,
                sol.span,
                m.fingerprint(),
                notes
            );
        }
    }
    Ok(())
}

/// The `experiment` command line with the subcommand's `--config` file expanded (see
/// [`crate::settings::parse`]); clap's own errors, `--help` and `--version` end the process.
pub fn parse(argv: Vec<std::ffi::OsString>) -> Result<Cli, crate::settings::ConfigError> {
    crate::settings::parse(argv, None)
}

/// Do what `command` says (none: the demo) and print its result.
pub fn run(command: Option<Command>) -> Result<(), LabCliError> {
    let command = command.unwrap_or_else(|| Command::Demo(Configured { config: None, args: DemoArgs::default() }));
    match command {
        Command::Demo(c) => demo(c.args),
        #[cfg(feature = "ops")]
        Command::Load(cmd) => Ok(crate::ops::cli::load(cmd)?),
        #[cfg(feature = "ops")]
        Command::Soak(args) => Ok(crate::ops::cli::soak(args)?),
        Command::Domains { domains, json } => domains_table(&domains, json),
        Command::Export { domain, out } => {
            let m = load_domain(&domain)?;
            write_out(&out, &json::to_json_string(&m))
        }
        Command::Solve { task, solver, full, timing } => {
            let m = task.load()?;
            let mut times = Vec::new();
            for _ in 0..timing.unwrap_or(0) {
                let t = std::time::Instant::now();
                std::hint::black_box(solve(&m, &solver.options())?);
                times.push(t.elapsed().as_secs_f64());
            }
            let sol = solve(&m, &solver.options())?;
            let mut v = serde_json::json!({
                "name": m.name(), "fingerprint": m.fingerprint(), "states": m.n_states(),
                "gain": sol.gain, "span": sol.span, "sweeps": sol.sweeps, "evaluation_sweeps": sol.evaluation_sweeps,
                "sweep_equivalents": sol.sweep_equivalents(&m), "policy": sol.policy,
            });
            if !times.is_empty() {
                times.sort_by(f64::total_cmp);
                v["solve_seconds"] = serde_json::json!(times[times.len() / 2]);
            }
            if full {
                v["bias"] = serde_json::json!(sol.bias);
                v["q"] = serde_json::json!(sol.q);
            }
            outln!("{v}");
            Ok(())
        }
        Command::Run(c) => {
            crate::lab::experiment::run(&c.args)?;
            Ok(())
        }
        Command::Figure1(c) => {
            let args = &c.args;
            let fig = evaluation::figure1::run(&args.options(&Manifest::command_line()))?;
            outln!(
                "{}\nruns took {:.2} s; wrote {} files to {}",
                fig.summary,
                fig.run_seconds,
                fig.files.len(),
                args.out.display()
            );
            Ok(())
        }
        Command::Rho(c) => {
            let args = &c.args;
            evaluation::rho::run(args, &Manifest::command_line())?;
            let path = args.out.join("rho.md");
            let text =
                std::fs::read_to_string(&path).map_err(|source| LabCliError::Io { what: "reading", path, source })?;
            out!("{text}");
            Ok(())
        }
        Command::Transfer(c) => {
            let report = evaluation::transfer::run(&c.args, &Manifest::command_line())?;
            out!("{}", evaluation::transfer::markdown(&report));
            Ok(())
        }
        Command::Sweep(c) => {
            let path = evaluation::sweep::run(&c.args, &Manifest::command_line())?;
            outln!("wrote {}", path.display());
            Ok(())
        }
        Command::Plot(args) => {
            for f in evaluation::curves::run(&args)? {
                outln!("wrote {}", f.display());
            }
            Ok(())
        }
        Command::Merge { files, out } => {
            let rows = evaluation::sweep::merge(&files, &out)?;
            outln!("merged {} files, {rows} rows, into {}", files.len(), out.display());
            Ok(())
        }
        Command::Policy { task, kind, out } => {
            let m = task.load()?;
            let sol = solve(&m, &SolveOptions::default())?;
            let policy = Policy::build(&kind, &m, &sol)?;
            let gain = evaluate_deterministic(&m, &policy.actions)?;
            eprintln!(
                "{} on {}: gain from the start {:.6} (optimal {:.6}), {} recurrent class(es)",
                policy.kind,
                m.name(),
                gain.start,
                sol.gain,
                gain.recurrent_classes
            );
            write_out(&out, &(policy.to_json(&m) + "\n"))
        }
    }
}

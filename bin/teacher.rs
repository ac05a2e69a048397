//! `teacher`: serve one teacher policy over gRPC under a durable per-student budget, and query
//! a teacher from the command line. Parses the settings, starts logging and the runtime, binds,
//! and calls `policy_advice::teacher::cli` (and `policy_advice::ops::cli` for `bench`).

use anyhow::Result;
use policy_advice::process;
use policy_advice::teacher::cli::{self, Cli, Command, ServeArgs};

fn main() {
    let result = cli::parse(std::env::args_os().collect()).map_err(anyhow::Error::from).and_then(run);
    if let Err(e) = result {
        eprintln!("error: {}", policy_advice::text::error_chain(e.as_ref()));
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Serve(args) => serve(*args),
        Command::Ask(args) => Ok(process::runtime(None)?.block_on(cli::ask(&args))?),
        Command::Budget(args) => Ok(process::runtime(None)?.block_on(cli::budget(&args))?),
        Command::Describe(args) => Ok(process::runtime(None)?.block_on(cli::describe(&args))?),
        Command::Health(args) => Ok(process::runtime(None)?.block_on(cli::health(&args))?),
        #[cfg(feature = "ops")]
        Command::Bench(args) => Ok(policy_advice::ops::cli::bench(&args)?),
        #[cfg(feature = "ops")]
        Command::BenchFloors(args) => Ok(policy_advice::ops::cli::bench_floors(&args)?),
    }
}

fn serve(args: ServeArgs) -> Result<()> {
    let settings = args.settings()?;
    process::init_tracing(&settings.log)?;
    process::runtime(Some(settings.worker_threads))?.block_on(async move {
        let listener = policy_advice::teacher::bind(settings.listen).await?;
        let metrics = match settings.metrics {
            Some(addr) => Some(policy_advice::teacher::bind(addr).await?),
            None => None,
        };
        cli::serve(listener, metrics, settings.config).await?;
        Ok(())
    })
}

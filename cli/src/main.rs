//! `magail`: the one user-facing binary of the MA-GAIL training service.

mod bench;
mod config;
mod demos;
mod eval;
mod train;

use anyhow::{Result, bail};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "magail",
    version,
    about = "Memory-Augmented GAIL for driving: demos, training, distributed actors, evaluation"
)]
struct Cli {
    /// Log filter (tracing syntax), e.g. `info` or `magail=debug`; `RUST_LOG` also works.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate or inspect expert demonstrations.
    Demos {
        #[command(subcommand)]
        command: demos::DemosCommand,
    },
    /// Start a learner and N actors locally and run the main job end to end.
    Launch(LaunchArgs),
    /// Train one algorithm in a single process (SG, MR, BC, GAIL-GRU, InfoGAIL, MA-GAIL).
    Train(train::TrainArgs),
    /// Run the learner's gRPC service (issue #5).
    Learner(NotYet),
    /// Run an actor that connects to a learner (issue #5).
    Actor(NotYet),
    /// Evaluate a checkpoint or run directory on held-out seeds against the experts.
    Eval(eval::EvalArgs),
    /// Produce the paper's comparison tables and figures (issue #6).
    Report(NotYet),
    /// Measure throughput.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

/// Arguments of a subcommand that is not built yet; it refuses to run instead of pretending.
#[derive(Debug, clap::Args)]
struct NotYet {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    rest: Vec<String>,
}

#[derive(Debug, clap::Args)]
struct LaunchArgs {
    /// Run directory; everything the job writes goes under it.
    #[arg(long, default_value = "runs/launch")]
    run_dir: PathBuf,
    /// Configuration preset (`tiny`, `quick`, `paper`).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// TOML file overriding preset values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Number of actor processes.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Base seed of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&cli.log))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demos { command } => demos::run(command),
        Command::Bench { command } => bench::run(command),
        Command::Launch(args) => launch(args),
        Command::Train(args) => train::run(args),
        Command::Learner(_) => not_built("learner", 5),
        Command::Actor(_) => not_built("actor", 5),
        Command::Eval(args) => eval::run(args),
        Command::Report(_) => not_built("report", 6),
    }
}

fn not_built(what: &str, issue: u32) -> Result<()> {
    bail!("`magail {what}` is not built yet (tracked in issue #{issue}); nothing was run")
}

/// The main job. Until the learner and actors exist (issues #4, #5) it runs the stages that
/// do: demonstration generation and inspection into the run directory.
fn launch(args: LaunchArgs) -> Result<()> {
    let cfg = config::load(&args.preset, args.config.as_deref())?;
    std::fs::create_dir_all(&args.run_dir)?;
    let demo_path = args.run_dir.join("demos.bin");
    tracing::info!(run_dir = %args.run_dir.display(), preset = %args.preset, "launch: generating expert demonstrations");
    demos::generate_to(&cfg, args.seed, &demo_path)?;
    let set = magail_sim::demo::DemoSet::load(&demo_path)?;
    demos::print_stats(&set, &demo_path);
    std::fs::write(
        args.run_dir.join("config.toml"),
        toml::to_string_pretty(&cfg)?,
    )?;
    eprintln!(
        "\nlaunch: demonstrations are in {}. The distributed learner with {} actors is not built \
         yet (issue #5): this run stops after the demo stage. Single-process training works: \
         `magail train --algo ma-gail`.",
        demo_path.display(),
        args.actors
    );
    Ok(())
}

//! `magail`: the one user-facing binary of the MA-GAIL training service.

mod args;
mod bench;
mod compare;
mod config;
mod demos;
mod eval;
mod figures;
mod load;
mod measure;
mod methods;
mod pipeline;
mod report;
mod seeds;
mod service;
mod tables;
mod term;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    Launch(service::LaunchArgs),
    /// Train one algorithm in a single process (SG, MR, BC, GAIL-GRU, InfoGAIL, MA-GAIL).
    Train(train::TrainArgs),
    /// Run the learner's gRPC service: trains with remote actors, serves Evaluate and /metrics.
    Learner(service::LearnerArgs),
    /// Run an actor that connects to a learner and streams episodes to it.
    Actor(service::ActorArgs),
    /// Evaluate a checkpoint or run directory on held-out seeds against the experts.
    Eval(eval::EvalArgs),
    /// Train every method on one demo set and write the paper's tables and figures.
    Report(report::ReportArgs),
    /// Pair two configurations' runs seed by seed: means, paired differences with bootstrap
    /// intervals, closeness to the experts.
    Compare(compare::CompareArgs),
    /// Measure throughput.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&cli.log))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(term::log_writer)
        .with_ansi(term::colour())
        // A child of `launch` outlives a killed launcher (it then checkpoints and exits) with
        // its stderr a broken pipe: losing log lines is fine, a panic in the logger is not.
        .log_internal_errors(false)
        .init();
    if !matches!(cli.command, Command::Actor(_)) {
        keep_freed_memory();
    }
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Keeps the memory the learner frees for its next use (glibc's malloc only). By default
/// glibc unmaps blocks above a dynamic threshold and trims the heap top, so the learner's
/// per-update buffers (tens of MB) page-faulted in afresh on every update: ≈ 17 % of an f64
/// MLP update's time in the kernel's fault path, ≈ 7 % of the f32 one (BENCHMARKS.md, issue
/// #9). Actors keep glibc's defaults: their few buffers are reused anyway, and mimalloc-style
/// retention tripled their resident memory.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // Below this, requests come from the heap rather than their own mmap; above this much
        // free memory at its top, the heap is trimmed.
        const MMAP_THRESHOLD: i32 = 256 << 20;
        const TRIM_THRESHOLD: i32 = 512 << 20;
        #[allow(unsafe_code)]
        // SAFETY: mallopt only changes allocator parameters (it takes the allocator's own
        // locks); it has no memory-safety preconditions.
        let ok = unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        };
        if !ok {
            tracing::debug!("mallopt refused the learner's allocator settings; keeping glibc's");
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demos { command } => demos::run(command),
        Command::Bench { command } => bench::run(command),
        Command::Launch(args) => service::launch(args, &cli.log),
        Command::Train(args) => train::run(args),
        Command::Learner(args) => service::learner(args),
        Command::Actor(args) => service::actor(args),
        Command::Eval(args) => eval::run(args),
        Command::Report(args) => report::run(args),
        Command::Compare(args) => compare::run(args),
    }
}

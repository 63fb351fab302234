//! `magail train`: one algorithm in a single process, with in-process actors.

use crate::args::{ConfigArgs, MethodArgs};
use crate::term::Bar;
use anyhow::{Result, anyhow};
use magail_learner::train::{Progress, TrainOptions, TrainSummary, describe_iteration, train};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub method: MethodArgs,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run directory (default: runs/<variant>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Train on this demo file instead of generating demonstrations.
    #[arg(long)]
    pub demos: Option<PathBuf>,
    /// Continue from the newest valid checkpoint in the run directory (GAIL variants).
    #[arg(long)]
    pub resume: bool,
}

/// The training options of a method with its ablations (`run_dir` left empty).
pub fn train_options(m: &MethodArgs, demos: Option<PathBuf>, resume: bool) -> TrainOptions {
    TrainOptions {
        algo: m.algo,
        run_dir: PathBuf::new(),
        demos,
        no_reward_aug: m.no_reward_aug,
        no_local_memory: m.no_local_memory,
        no_global_memory: m.no_global_memory,
        resume,
    }
}

pub fn run(args: TrainArgs) -> Result<()> {
    let cfg = args.config.load()?;
    let mut opts = train_options(&args.method, args.demos, args.resume);
    let variant = magail_learner::train::run_name(&opts, &cfg);
    opts.run_dir = args
        .run_dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&variant));
    let preset = &args.config.preset;
    tracing::info!(algo = %variant, preset = %preset, run_dir = %opts.run_dir.display(), "training {variant}");
    let bar = Bar::new();
    let summary =
        train(cfg, &opts, &mut progress_logger(&variant, &bar)).map_err(|e| anyhow!(e))?;
    drop(bar);
    print_summary(&summary);
    println!("run directory: {}", opts.run_dir.display());
    Ok(())
}

/// Shows training progress on `bar` (one stage at a time: BC by minibatch, GAIL by
/// iteration, each with its ETA) and logs every stage, BC epoch and GAIL iteration above it.
pub fn progress_logger<'a>(variant: &'a str, bar: &'a Bar) -> impl FnMut(Progress) + 'a {
    move |p| match p {
        Progress::Stage(s) => {
            bar.stage(s, 1);
            tracing::info!("{variant}: {s}");
        }
        Progress::BcStep {
            epoch,
            epochs,
            step,
            steps,
        } => {
            bar.stage("behavioural cloning", (epochs * steps) as u64);
            bar.handle().set_position((epoch * steps + step) as u64);
            if step == 0 {
                bar.handle()
                    .set_message(format!("epoch {}/{epochs}", epoch + 1));
            }
        }
        Progress::BcEpoch {
            epoch,
            epochs,
            train_nll,
            val_nll,
        } => {
            bar.handle().set_message(format!(
                "epoch {}/{epochs} done: NLL train {train_nll:.3}, validation {val_nll:.3}",
                epoch + 1
            ));
            tracing::info!(
                "{variant}: BC epoch {}/{epochs}: NLL train {train_nll:.3}, validation {val_nll:.3}",
                epoch + 1
            );
        }
        Progress::Iteration { stats, of } => {
            bar.stage("GAIL iterations", of as u64);
            bar.handle().set_position(stats.iteration as u64 + 1);
            bar.handle().set_message(format!(
                "KL {:.4}, {:.2} km, {:.1} off-road frames",
                stats.trpo.kl, stats.distance_km, stats.offroad_frames
            ));
            tracing::info!("{variant}: {}", describe_iteration(&stats, of));
        }
    }
}

pub fn print_summary(s: &TrainSummary) {
    println!(
        "{} trained in {:.1}s ({} GAIL iterations); held-out evaluation over {} episodes:",
        s.variant, s.seconds, s.iterations, s.eval.episodes
    );
    if let Some(sel) = &s.selection {
        let c = &sel.chosen;
        println!(
            "  the policy after iteration {} of {} (version {}), chosen on {} validation episodes \
             from {} candidates: {:.3} km, {:.1} off-road frames there (distance floor {:.3} km)",
            c.iteration,
            s.iterations,
            c.version,
            sel.episodes,
            sel.candidates.len(),
            c.distance_km,
            c.offroad_frames,
            sel.min_distance_km
        );
    }
    println!(
        "  {:<12} {}",
        "",
        ["speed", "accel", "turn_rate", "jerk", "ittc"]
            .map(|q| format!("{q:>10}"))
            .join("")
    );
    let kl = |r: &magail_learner::eval::EvalReport| {
        ["speed", "accel", "turn_rate", "jerk", "ittc"]
            .map(|q| format!("{:>10.3}", r.kl.get(q).copied().unwrap_or(f64::NAN)))
            .join("")
    };
    println!("  {:<12} {}", "KL", kl(&s.eval));
    println!(
        "  {:<12} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "", "lane chg", "off-road", "collis.", "hard brk", "km"
    );
    for (name, r) in [(s.variant.as_str(), &s.eval), ("experts", &s.experts)] {
        let e = &r.emergent;
        println!(
            "  {:<12} {:>10.2} {:>10.1} {:>10.2} {:>10.1} {:>10.3}",
            name, e.lane_changes, e.offroad_frames, e.collisions, e.hard_brakes, e.distance_km
        );
    }
}

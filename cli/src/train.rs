//! `magail train`: one algorithm in a single process, with in-process actors.

use crate::args::{ConfigArgs, MethodArgs};
use anyhow::{Result, anyhow};
use indicatif::{ProgressBar, ProgressStyle};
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
    let bar = progress_bar();
    let summary =
        train(cfg, &opts, &mut progress_logger(&variant, &bar)).map_err(|e| anyhow!(e))?;
    bar.finish_and_clear();
    print_summary(&summary);
    println!("run directory: {}", opts.run_dir.display());
    Ok(())
}

/// The progress bar of a training run.
pub fn progress_bar() -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

/// Shows training progress on `bar` and logs every BC epoch and GAIL iteration.
pub fn progress_logger<'a>(variant: &'a str, bar: &'a ProgressBar) -> impl FnMut(Progress) + 'a {
    move |p| match p {
        Progress::Stage(s) => {
            bar.set_message(s.to_string());
            tracing::info!("{variant}: {s}");
        }
        Progress::BcEpoch {
            epoch,
            epochs,
            train_nll,
            val_nll,
        } => {
            bar.set_length(epochs as u64);
            bar.set_position(epoch as u64 + 1);
            bar.set_message(format!("BC nll train {train_nll:.3} val {val_nll:.3}"));
            tracing::info!(
                "{variant}: BC epoch {}/{epochs}: NLL train {train_nll:.3}, validation {val_nll:.3}",
                epoch + 1
            );
        }
        Progress::Iteration { stats, of } => {
            bar.set_length(of as u64);
            bar.set_position(stats.iteration as u64 + 1);
            bar.set_message(format!(
                "GAIL critic {:.4} KL {:.4} gain {:.4} dist {:.2} km",
                stats.critic_loss, stats.trpo.kl, stats.trpo.surrogate_gain, stats.distance_km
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

//! `magail train`: one algorithm in a single process, with in-process actors.

use anyhow::{Result, anyhow};
use indicatif::{ProgressBar, ProgressStyle};
use magail_learner::config::{Algo, ObsChoice};
use magail_learner::train::{Progress, TrainOptions, TrainSummary, train};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Algorithm: sg, mr, bc, gail-gru, info-gail, ma-gail.
    #[arg(long, default_value = "ma-gail", value_parser = parse_algo)]
    pub algo: Algo,
    /// Configuration preset (`tiny`, `quick`, `paper`).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// TOML file overriding preset values.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default: runs/<variant>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Train on this demo file instead of generating demonstrations.
    #[arg(long)]
    pub demos: Option<PathBuf>,
    /// Ablation: no memory-smoothness reward (λ0 = 0).
    #[arg(long)]
    pub no_reward_aug: bool,
    /// Ablation: no local memory.
    #[arg(long)]
    pub no_local_memory: bool,
    /// Ablation: no global memory.
    #[arg(long)]
    pub no_global_memory: bool,
    /// Base seed (demos, initialisation, rollouts, evaluation).
    #[arg(long)]
    pub seed: Option<u64>,
    /// GAIL iterations (overrides the config).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Continue from the newest valid checkpoint in the run directory (GAIL variants).
    #[arg(long)]
    pub resume: bool,
    /// Observation of the neural methods: `features`, or `camera` (the camera raster through a
    /// conv trunk pre-trained by BC and frozen, plus speed, damage and the last two actions).
    /// Overrides the config file's `[camera]` table.
    #[arg(long, value_parser = parse_obs)]
    pub obs: Option<ObsChoice>,
}

fn parse_obs(s: &str) -> Result<ObsChoice, String> {
    s.parse()
}

fn parse_algo(s: &str) -> Result<Algo, String> {
    s.parse()
}

pub fn run(args: TrainArgs) -> Result<()> {
    let mut cfg = crate::config::load(&args.preset, args.config.as_deref())?;
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    if let Some(n) = args.iterations {
        cfg.gail.iterations = n;
    }
    if let Some(obs) = args.obs {
        cfg = cfg.with_obs(obs, &args.preset);
    }
    let mut opts = TrainOptions {
        algo: args.algo,
        run_dir: PathBuf::new(),
        demos: args.demos,
        no_reward_aug: args.no_reward_aug,
        no_local_memory: args.no_local_memory,
        no_global_memory: args.no_global_memory,
        resume: args.resume,
    };
    let variant = magail_learner::train::run_name(&opts, &cfg);
    opts.run_dir = args
        .run_dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&variant));
    tracing::info!(algo = %variant, preset = %args.preset, run_dir = %opts.run_dir.display(), "training {variant}");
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
            tracing::info!(
                "{variant}: iteration {}: critic loss {:.4}, expert/policy score {:.4}/{:.4}, TRPO KL {:.4} ({} backtracks, {}), {:.2} km and {:.1} collisions per episode, {:.1}s",
                stats.iteration + 1,
                stats.critic_loss,
                stats.expert_score,
                stats.policy_score,
                stats.trpo.kl,
                stats.trpo.backtracks,
                if stats.trpo.accepted {
                    "accepted"
                } else {
                    "reverted"
                },
                stats.distance_km,
                stats.collisions,
                stats.rollout_seconds + stats.critic_seconds + stats.policy_seconds
            );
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

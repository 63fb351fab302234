//! `magail eval`: the evaluation protocol of DESIGN.md §7 on a checkpoint or run directory.

use anyhow::{Context, Result, anyhow, bail};
use magail_actor::Agent;
use magail_learner::config::TrainConfig;
use magail_learner::eval::{SCENARIOS, eval_seeds, evaluate, expert_frames, scenario, score};
use magail_model::snapshot::Snapshot;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A run directory (its newest checkpoint and its config are used).
    #[arg(long, conflicts_with = "checkpoint")]
    pub run: Option<PathBuf>,
    /// A checkpoint file (`.safetensors`); the world is the default one unless --run is given.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Episodes (the paper's protocol: 20).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Base seed of the evaluation seeds (never a demo or training seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scenario: default, oval, technical, dense, fast-traffic.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn newest_checkpoint(dir: &Path) -> Result<PathBuf> {
    let ckpts = dir.join("checkpoints");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&ckpts)
        .with_context(|| format!("{} has no checkpoints directory", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    files
        .pop()
        .ok_or_else(|| anyhow!("no checkpoint in {}", ckpts.display()))
}

pub fn run(args: EvalArgs) -> Result<()> {
    if args.episodes == 0 || args.episodes > 1_000 {
        bail!("--episodes must be within 1..=1000 (got {})", args.episodes);
    }
    let (ckpt, base) = match (&args.run, &args.checkpoint) {
        (Some(dir), _) => {
            let cfg_path = dir.join("config.json");
            let text = std::fs::read_to_string(&cfg_path)
                .with_context(|| format!("cannot read {}", cfg_path.display()))?;
            let cfg: TrainConfig = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a training config", cfg_path.display()))?;
            (newest_checkpoint(dir)?, cfg.sim)
        }
        (None, Some(path)) => (path.clone(), TrainConfig::default().sim),
        (None, None) => bail!("give --run DIR or --checkpoint FILE"),
    };
    let sim = scenario(&base, &args.scenario).map_err(|e| anyhow!(e))?;
    let bytes = std::fs::read(&ckpt).with_context(|| format!("cannot read {}", ckpt.display()))?;
    let snap = Snapshot::from_bytes(&bytes)
        .with_context(|| format!("{} is not a valid checkpoint", ckpt.display()))?;
    let policy = snap
        .load_policy::<f64>()
        .with_context(|| format!("{}: cannot load the policy", ckpt.display()))?;
    let track = Arc::new(sim.build_track()?);
    let seeds = eval_seeds(args.seed, args.episodes);
    tracing::info!(checkpoint = %ckpt.display(), scenario = %args.scenario, episodes = args.episodes, "evaluating policy version {}", snap.version);
    let reference = expert_frames(&sim, &track, &seeds)?;
    let name = format!("v{}", snap.version);
    let report = evaluate(
        &name,
        Agent::Policy(&policy),
        &sim,
        &track,
        &seeds,
        &reference,
    )?;
    let experts = score("experts", &reference, &reference);
    println!(
        "scenario {} ({}), {} episodes, checkpoint {}",
        args.scenario,
        SCENARIOS
            .iter()
            .find(|s| s.0 == args.scenario)
            .map_or("", |s| s.1),
        args.episodes,
        ckpt.display()
    );
    println!(
        "  KL(expert ‖ policy): {}",
        report
            .kl
            .iter()
            .map(|(k, v)| format!("{k} {v:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for r in [&report, &experts] {
        let e = &r.emergent;
        println!(
            "  {:<10} lane changes {:.2}, off-road frames {:.1}, collisions {:.2}, hard brakes {:.1}, distance {:.3} km",
            r.agent, e.lane_changes, e.offroad_frames, e.collisions, e.hard_brakes, e.distance_km
        );
    }
    if let Some(path) = args.json {
        let v = serde_json::json!({ "scenario": args.scenario, "checkpoint": ckpt, "policy": report, "experts": experts });
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

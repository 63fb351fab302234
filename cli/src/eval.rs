//! `magail eval`: the evaluation protocol of docs/design.md §7 on a checkpoint or run directory.

use anyhow::{Context, Result, anyhow, bail};
use magail_learner::config::{EvalActions, TrainConfig};
use magail_learner::eval::{
    LoadedAgent, World, describe_world, eval_seeds, evaluate_episodes, expert_frames, score,
    write_frames_csv,
};
use magail_model::snapshot::Snapshot;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A run directory: its config (the world, the action mode) and, unless --checkpoint
    /// names another, its result: the policy model selection chose (`selected.safetensors`)
    /// when the run has one, else its newest checkpoint.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// A checkpoint file (`.safetensors`); the world is the default one unless --run is given
    /// (then it is that run's world: any of the run's checkpoints, in the world it trained in).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Episodes (the paper's protocol: 20).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Base seed of the evaluation seeds (never a demo or training seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scenario: default (the run's evaluation world: its training world, on its `[eval]
    /// layout` when it names one), oval, technical, dense, fast-traffic; then
    /// --layout, --traffic-cars and --speed-limit override what it sets. The same names
    /// locally and with --remote.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Track layout: circuit, oval, technical, generated:SEED or tight:SEED (any seed: a new track).
    #[arg(long)]
    pub layout: Option<String>,
    /// Number of traffic cars (0..=200).
    #[arg(long)]
    pub traffic_cars: Option<usize>,
    /// Speed limit, m/s (5..=80).
    #[arg(long)]
    pub speed_limit: Option<f64>,
    /// Where episodes start: before-merge (the protocol, the default), near-merge (up to 250 m
    /// before or 400 m after it) or anywhere on the loop.
    #[arg(long)]
    pub start: Option<magail_sim::StartPosition>,
    /// How the policy acts: mean or sampled (default: the run's `eval_actions`, which the
    /// training run's own evaluation used; mean for --checkpoint).
    #[arg(long, value_parser = parse_actions)]
    pub actions: Option<EvalActions>,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write every frame of the policy's episodes here as CSV (the columns of a run's
    /// eval-frames.csv): where in this world it left the road, how fast it took each corner.
    #[arg(long, conflicts_with = "remote")]
    pub frames: Option<PathBuf>,
    /// Ask a running learner instead (`http://127.0.0.1:PORT`): its current policy, or
    /// --policy-version / --checkpoint (a path under the learner's run directory).
    #[arg(long, conflicts_with = "run")]
    pub remote: Option<String>,
    /// With --remote: the policy version to evaluate (default: the current one).
    #[arg(long, requires = "remote")]
    pub policy_version: Option<u64>,
    /// With --remote: the learner's shared token (or set MAGAIL_TOKEN).
    #[arg(long, env = "MAGAIL_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// With --remote: PEM file of the CA that signed the learner's TLS certificate (the URL
    /// is then `https://...`).
    #[arg(long, requires = "remote")]
    pub tls_ca: Option<PathBuf>,
    /// MA-GAIL: rewrite the policy's global memory from expert demos driven on these tracks
    /// (comma-separated layouts, e.g. the one it is about to drive) before evaluating. The
    /// weights are unchanged, but the world is then not held out from the memory; the report
    /// says so.
    #[arg(long, value_delimiter = ',', conflicts_with = "remote")]
    pub memory_layouts: Vec<String>,
    /// With --memory-layouts: demos per expert style (seeded from --seed, never an
    /// evaluation episode).
    #[arg(long, default_value_t = 8, requires = "memory_layouts")]
    pub memory_demos_per_style: usize,
}

/// What `--memory-layouts` wrote the global memory from.
#[derive(Debug, serde::Serialize)]
struct RewrittenMemory {
    layouts: Vec<String>,
    demos: usize,
    written_from: usize,
}

/// Rewrites an MA-GAIL policy's M^G from `per_style` expert demos per style driven on
/// `layouts` in `sim`'s world (traffic, frames, speed limit), as training builds it.
fn rewrite_global_memory(
    policy: &mut magail_model::Policy<f64>,
    sim: &magail_sim::SimConfig,
    layouts: &[String],
    per_style: usize,
    seed: u64,
) -> Result<RewrittenMemory> {
    use magail_learner::config::GlobalMemoryConfig;
    if policy.global_memory().is_none() {
        bail!(
            "--memory-layouts needs an MA-GAIL policy with a global memory; this {:?} policy has none",
            policy.config().kind
        );
    }
    let cfg = policy.config().clone();
    let frames_per_demo = sim.episode_frames.max(1);
    let needed = magail_learner::data::global_demos_for(&cfg, frames_per_demo);
    let styles = magail_sim::Style::ALL.len();
    if per_style == 0 || per_style * styles < needed {
        bail!(
            "--memory-demos-per-style {per_style} gives {} demos, and this policy's memory is \
             written from {needed} ({} slots of {frames_per_demo}-frame demos)",
            per_style * styles,
            cfg.global_slots
        );
    }
    if cfg.global_slots / needed > frames_per_demo {
        bail!(
            "this policy's memory needs windows of {} frames, longer than this world's \
             {frames_per_demo}-frame episodes",
            cfg.global_slots / needed
        );
    }
    let demos = GlobalMemoryConfig {
        layouts: layouts.to_vec(),
        demos_per_style: per_style,
    }
    .demos(sim, per_style, seed)
    .with_context(|| format!("--memory-layouts {}", layouts.join(",")))?
    .ok_or_else(|| anyhow!("--memory-layouts names no layout"))?;
    let data = magail_learner::data::ExpertData::from_demos(&demos);
    let (frames, n) = data.global_batch(&cfg, &mut magail_model::Rng::new(seed ^ 0x61));
    policy.rebuild_global(&frames, n);
    Ok(RewrittenMemory {
        layouts: layouts.to_vec(),
        demos: demos.episodes.len(),
        written_from: n,
    })
}

/// `magail eval --remote`: the client of the learner's Evaluate RPC.
fn run_remote(args: &EvalArgs, url: &str) -> Result<()> {
    use magail_proto::v1::{EvaluateRequest, evaluate_request::Policy};
    let mut opts = magail_client::ConnectOptions {
        token: args.auth_token.clone(),
        connect_timeout: Some(std::time::Duration::from_secs(10)),
        ..Default::default()
    };
    if let Some(ca) = &args.tls_ca {
        opts = opts.with_ca_file(ca)?;
    }
    let learner = magail_client::Learner::new(url, &opts)?;
    let policy = match (&args.checkpoint, args.policy_version) {
        (Some(p), _) => Some(Policy::Checkpoint(p.display().to_string())),
        (None, Some(v)) => Some(Policy::Version(v)),
        (None, None) => None,
    };
    let request = EvaluateRequest {
        policy,
        episodes: u32::try_from(args.episodes).map_err(|_| anyhow!("--episodes is too large"))?,
        seed: args.seed,
        scenario: if args.scenario == "default" {
            String::new()
        } else {
            args.scenario.clone()
        },
        frames: 0,
        expert: String::new(),
        layout: args.layout.clone().unwrap_or_default(),
        traffic_cars: args
            .traffic_cars
            .map(u32::try_from)
            .transpose()
            .map_err(|_| anyhow!("--traffic-cars is too large"))?,
        speed_limit: args.speed_limit,
        start: args.start.map(|s| s.name().to_string()).unwrap_or_default(),
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let response = rt.block_on(async {
        let mut client = learner.connect().await?;
        client
            .evaluate(request)
            .await
            .map(|r| r.into_inner())
            .map_err(|s| {
                anyhow!(
                    "the learner refused the evaluation: {} ({:?})",
                    s.message(),
                    s.code()
                )
            })
    })?;
    let kl = response.kl.unwrap_or_default();
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.3}"));
    println!(
        "learner {url}: policy version {}, {} episodes, {} frames, {:.1}s",
        response.policy_version, response.episodes, response.frames, response.seconds
    );
    println!("  world: {}", response.world);
    println!(
        "  KL(expert ‖ policy): speed {}, accel {}, turn_rate {}, jerk {}, ittc {}",
        fmt(kl.speed),
        fmt(kl.acceleration),
        fmt(kl.turn_rate),
        fmt(kl.jerk),
        fmt(kl.inverse_ttc)
    );
    for (name, e) in [("policy", response.policy), ("experts", response.expert)] {
        let e = e.unwrap_or_default();
        println!(
            "  {name:<10} lane changes {:.2}, off-road frames {:.1}, collisions {:.2}, hard brakes {:.1}, distance {:.3} km",
            e.lane_changes, e.offroad_frames, e.collisions, e.hard_brakes, e.distance_km
        );
    }
    Ok(())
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
    if let Some(url) = &args.remote {
        return run_remote(&args, url);
    }
    let (ckpt, base, run_actions) = match (&args.run, &args.checkpoint) {
        (Some(dir), _) => {
            let cfg_path = dir.join("config.json");
            let text = std::fs::read_to_string(&cfg_path)
                .with_context(|| format!("cannot read {}", cfg_path.display()))?;
            let cfg: TrainConfig = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a training config", cfg_path.display()))?;
            let selected = dir.join(magail_learner::train::SELECTED_POLICY);
            let ckpt = match &args.checkpoint {
                Some(path) => path.clone(),
                None if selected.is_file() => selected,
                None => newest_checkpoint(dir)?,
            };
            (ckpt, cfg.evaluation_world(), cfg.eval_actions)
        }
        (None, Some(path)) => {
            let cfg = TrainConfig::default();
            (path.clone(), cfg.evaluation_world(), cfg.eval_actions)
        }
        (None, None) => bail!("give --run DIR, --checkpoint FILE or --remote URL"),
    };
    let sim = world(&args).apply(&base).map_err(|e| anyhow!(e))?;
    let bytes = std::fs::read(&ckpt).with_context(|| format!("cannot read {}", ckpt.display()))?;
    let snap = Snapshot::from_bytes(&bytes)
        .with_context(|| format!("{} is not a valid checkpoint", ckpt.display()))?;
    let mut model = LoadedAgent::from_snapshot(&snap)
        .with_context(|| format!("{}: cannot load its {}", ckpt.display(), snap.kind))?;
    let memory = match (&mut model, args.memory_layouts.is_empty()) {
        (_, true) => None,
        (LoadedAgent::Policy(p), false) => Some(rewrite_global_memory(
            p,
            &sim,
            &args.memory_layouts,
            args.memory_demos_per_style,
            args.seed,
        )?),
        (LoadedAgent::Baseline(_), false) => {
            bail!(
                "--memory-layouts needs an MA-GAIL policy; {} is a {}",
                ckpt.display(),
                snap.kind
            )
        }
    };
    let track = Arc::new(sim.build_tracks()?);
    let seeds = eval_seeds(args.seed, args.episodes);
    tracing::info!(checkpoint = %ckpt.display(), scenario = %args.scenario, episodes = args.episodes, "evaluating {} version {}", snap.kind, snap.version);
    let reference = expert_frames(&sim, &track, &seeds)?;
    let name = format!("v{}", snap.version);
    let actions = args.actions.unwrap_or(run_actions);
    let (report, episodes) = evaluate_episodes(
        &name,
        model.agent(),
        actions,
        &sim,
        &track,
        &seeds,
        &reference,
    )?;
    let experts = score("experts", &reference, &reference);
    println!(
        "scenario {}: {}; {} episodes, {} actions, checkpoint {}",
        args.scenario,
        describe_world(&sim),
        args.episodes,
        actions.name(),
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
    if let Some(m) = &memory {
        println!(
            "  global memory rewritten from {} of {} expert demos on {}: this world is not held out from the memory",
            m.written_from,
            m.demos,
            m.layouts.join(", ")
        );
    }
    for r in [&report, &experts] {
        let e = &r.emergent;
        println!(
            "  {:<10} lane changes {:.2}, off-road frames {:.1}, collisions {:.2}, hard brakes {:.1}, distance {:.3} km",
            r.agent, e.lane_changes, e.offroad_frames, e.collisions, e.hard_brakes, e.distance_km
        );
    }
    if let Some(path) = args.json {
        let mut v = serde_json::json!({ "scenario": args.scenario, "world": describe_world(&sim), "actions": actions.name(), "checkpoint": ckpt, "policy": report, "experts": experts });
        if let Some(m) = &memory {
            v["global_memory"] = serde_json::json!(m);
        }
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = args.frames {
        std::fs::write(&path, write_frames_csv(&episodes))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn parse_actions(s: &str) -> Result<EvalActions, String> {
    EvalActions::parse(s)
}

/// The world `--scenario` and its overrides name.
fn world(args: &EvalArgs) -> World {
    World {
        scenario: Some(args.scenario.clone()),
        layout: args.layout.clone(),
        traffic_cars: args.traffic_cars,
        speed_limit: args.speed_limit,
        frames: None,
        start: args.start,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_learner::config::Algo;

    fn tiny(algo: Algo) -> (magail_model::Policy<f64>, magail_sim::SimConfig) {
        let cfg = TrainConfig::preset("tiny")
            .expect("tiny")
            .for_algo(algo, false, false, false);
        (magail_model::Policy::new(&cfg.model), cfg.sim)
    }

    /// `--memory-layouts` writes M^G from seeded demos of the named tracks (the same seed, the
    /// same memory), and refuses what cannot fill it or has no memory, naming the option.
    #[test]
    fn memory_layouts_rewrite_the_global_memory_from_those_tracks_demos() {
        let (mut policy, sim) = tiny(Algo::MaGail);
        let before = policy.global_memory().cloned().expect("an M^G");
        let oval = ["oval".to_string()];
        let m = rewrite_global_memory(&mut policy, &sim, &oval, 1, 7).expect("rewrite");
        assert_eq!(
            (m.demos, m.written_from),
            (3, 2),
            "tiny: 32 slots of 16-frame demos"
        );
        let oval_memory = policy.global_memory().cloned().expect("an M^G");
        assert_ne!(oval_memory, before);
        rewrite_global_memory(&mut policy, &sim, &oval, 1, 7).expect("again");
        assert_eq!(policy.global_memory(), Some(&oval_memory), "seeded");
        let circuit = ["circuit".to_string()];
        rewrite_global_memory(&mut policy, &sim, &circuit, 1, 7).expect("circuit");
        assert_ne!(policy.global_memory(), Some(&oval_memory), "another track");

        let e = rewrite_global_memory(&mut policy, &sim, &oval, 0, 7).expect_err("no demos");
        assert!(e.to_string().contains("--memory-demos-per-style 0"), "{e}");
        let nowhere = ["nowhere".to_string()];
        let e = rewrite_global_memory(&mut policy, &sim, &nowhere, 1, 7).expect_err("layout");
        assert!(
            format!("{e:#}").contains("--memory-layouts nowhere"),
            "{e:#}"
        );
        let (mut gru, _) = tiny(Algo::GailGru);
        let e = rewrite_global_memory(&mut gru, &sim, &oval, 1, 7).expect_err("no memory");
        assert!(e.to_string().contains("needs an MA-GAIL policy"), "{e}");
    }
}

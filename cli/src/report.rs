//! `magail report`: the paper's comparison reproduced on our simulator. Trains (or reuses) every
//! method on one demo set, reads each method's held-out evaluation, and writes the three tables
//! (Markdown + CSV) and the figures into one report directory:
//!
//! ```text
//! OUT/report.md           the tables, the figures, the run's provenance and timings
//! OUT/kl.csv              KL(expert ‖ method) per quantity            (deterministic)
//! OUT/emergent.csv        emergent metrics per method + the experts   (deterministic)
//! OUT/ablation.csv        emergent metrics of MA-GAIL and its ablations (deterministic)
//! OUT/timings.csv         wall time per method (not deterministic)
//! OUT/figures/*.png       histograms, action traces, training curves, trajectory
//! OUT/demos.bin           the demonstrations every method learnt from
//! OUT/<variant>/          each method's run directory (config, checkpoints, eval, frames)
//! ```

use crate::figures;
use crate::methods::{METHODS, Method, MethodResult};
use crate::tables::Tables;
use anyhow::{Context, Result, anyhow};
use magail_learner::config::TrainConfig;
use magail_learner::eval::{EvalEpisode, eval_seeds, read_frames_csv};
use magail_learner::train::{TrainSummary, run_name, train};
use magail_sim::Style;
use magail_sim::demo::{DemoSet, generate, reference_episode};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// Configuration preset (`tiny`, `quick`, `paper`).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// TOML file overriding preset values (applies to every method).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Report directory (default: runs/report-<preset>). Methods already trained there with
    /// the same configuration are reused, not trained again.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Base seed (demos, initialisation, rollouts, evaluation).
    #[arg(long, conflicts_with = "seeds")]
    pub seed: Option<u64>,
    /// Several seeds, comma-separated (e.g. 0,1,2,3,4): one report per seed in
    /// OUT/seed-S (each seed changes demos, initialisation, rollouts and evaluation seeds;
    /// the methods of one seed share its demos), then tables of the mean and min–max over
    /// seeds, per-seed CSVs and a figure with one dot per seed in OUT. Resumable per
    /// (method, seed).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Vec<u64>,
    /// Methods to include, comma-separated (default: all, fifteen today). The paper's assignment of
    /// inputs: sg, mr, gail-gru on features; bc-camera, info-gail-camera, ma-gail-camera and
    /// ma-gail-no-{local,global,ra}-camera on the camera; and every neural method also on
    /// features: bc, info-gail, ma-gail, ma-gail-no-local, ma-gail-no-global, ma-gail-no-ra.
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
}

fn select(names: &[String]) -> Result<Vec<&'static Method>> {
    if names.is_empty() {
        return Ok(METHODS.iter().collect());
    }
    let mut out = Vec::new();
    for n in names {
        let m = METHODS
            .iter()
            .find(|m| m.variant == n.trim())
            .ok_or_else(|| {
                anyhow!(
                    "unknown method {n:?}; known methods: {}",
                    METHODS.map(|m| m.variant).join(", ")
                )
            })?;
        if !out.iter().any(|o: &&Method| o.variant == m.variant) {
            out.push(m);
        }
    }
    // Table order, whatever order they were named in.
    out.sort_by_key(|m| METHODS.iter().position(|x| x.variant == m.variant));
    Ok(out)
}

pub fn run(args: ReportArgs) -> Result<()> {
    let mut cfg = crate::config::load(&args.preset, args.config.as_deref())?;
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    let methods = select(&args.methods)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("report-{}", args.preset)));
    // Read now: the tree may move on while a long report runs.
    let commit = git_commit();
    if args.seeds.is_empty() {
        return report_one(&args.preset, &commit, &cfg, &methods, &out).map(|_| ());
    }
    let started = std::time::Instant::now();
    let mut per_seed = Vec::with_capacity(args.seeds.len());
    for &seed in &args.seeds {
        tracing::info!("seed {seed} ({} seeds)", args.seeds.len());
        let mut c = cfg.clone();
        c.seed = seed;
        let (results, tables) = report_one(
            &args.preset,
            &commit,
            &c,
            &methods,
            &out.join(format!("seed-{seed}")),
        )?;
        per_seed.push((seed, results, tables));
    }
    crate::seeds::write_multi_seed(&out, &args.preset, &commit, &cfg, &per_seed)?;
    println!(
        "report over {} seeds in {:.1}s: {}",
        args.seeds.len(),
        started.elapsed().as_secs_f64(),
        out.join("report.md").display()
    );
    Ok(())
}

/// The report of one seed in `out`: trains (or reuses) every method, writes the tables,
/// figures and report.md there.
fn report_one(
    preset: &str,
    commit: &str,
    cfg: &TrainConfig,
    methods: &[&'static Method],
    out: &Path,
) -> Result<(Vec<MethodResult>, Tables)> {
    std::fs::create_dir_all(out.join("figures"))
        .with_context(|| format!("cannot create the report directory {}", out.display()))?;
    let started = std::time::Instant::now();
    let out = out.to_path_buf();
    let demos = ensure_demos(&out, cfg)?;
    let mut results = Vec::with_capacity(methods.len());
    for (i, m) in methods.iter().enumerate() {
        tracing::info!(
            "method {}/{}: {} ({})",
            i + 1,
            methods.len(),
            m.label,
            m.variant
        );
        results.push(train_or_reuse(m, &m.config(cfg, preset), &out, &demos)?);
    }
    let world = cfg.evaluation_world();
    let track = Arc::new(world.build_tracks()?);
    let seeds = eval_seeds(cfg.seed, cfg.eval_episodes);
    // The experts' own episodes on the evaluation seeds, for the histograms and traces.
    let mut expert_episodes = Vec::with_capacity(seeds.len() * 3);
    for &seed in &seeds {
        for style in Style::ALL {
            let ep = reference_episode(&world, &track, style, seed)?;
            expert_episodes.push((
                style,
                EvalEpisode {
                    seed,
                    actions: ep
                        .actions
                        .chunks_exact(3)
                        .map(|a| [a[0], a[1], a[2]])
                        .collect(),
                    info: ep.info,
                },
            ));
        }
    }

    let tables = Tables::of(&results, cfg.sim.episode_frames);
    for (name, table) in tables.all() {
        write(&out.join(format!("{name}.csv")), &table.to_csv())?;
    }
    write(&out.join("timings.csv"), &timings_csv(&results))?;
    let figs = figures::draw_all(
        &out.join("figures"),
        &results,
        &expert_episodes,
        &world,
        &track,
    )?;
    let md = report_markdown(preset, commit, cfg, &results, &tables, &figs, &out);
    write(&out.join("report.md"), &md)?;
    let trained = results.iter().filter(|r| !r.reused).count();
    println!(
        "report of {} methods ({} trained now, {} reused) in {:.1}s: {}",
        results.len(),
        trained,
        results.len() - trained,
        started.elapsed().as_secs_f64(),
        out.join("report.md").display()
    );
    println!("{}", tables.emergent.to_markdown());
    Ok((results, tables))
}

fn write(path: &Path, text: &str) -> Result<()> {
    magail_learner::train::write_atomic(path, text.as_bytes()).map_err(|e| anyhow!(e))
}

/// `OUT/demos.bin`, generated from the config unless the one there was generated from this
/// very config (`OUT/report-config.json`).
fn ensure_demos(out: &Path, cfg: &TrainConfig) -> Result<PathBuf> {
    let path = out.join("demos.bin");
    let cfg_path = out.join("report-config.json");
    let wanted = serde_json::to_string_pretty(cfg)?;
    let same_config = std::fs::read_to_string(&cfg_path).is_ok_and(|t| t == wanted);
    if same_config {
        match DemoSet::load(&path) {
            Ok(_) => {
                tracing::info!("reusing the demonstrations in {}", path.display());
                return Ok(path);
            }
            Err(e) => tracing::warn!("{} cannot be reused ({e}); recording again", path.display()),
        }
    }
    tracing::info!(
        "recording {} demonstrations per expert style",
        cfg.demos_per_style
    );
    let set = generate(&cfg.sim, &Style::ALL, cfg.demos_per_style, cfg.seed, |_| {})?;
    set.save(&path)?;
    write(&cfg_path, &wanted)?;
    Ok(path)
}

/// Reads a finished run directory; `None` (with the reason) when it cannot be reused.
fn load_finished(
    m: &'static Method,
    dir: &Path,
    expected_config: &str,
) -> std::result::Result<MethodResult, String> {
    let read =
        |name: &str| std::fs::read_to_string(dir.join(name)).map_err(|e| format!("{name}: {e}"));
    if read("config.json")? != expected_config {
        return Err("it was trained with another configuration".into());
    }
    let summary: TrainSummary =
        serde_json::from_str(&read("eval.json")?).map_err(|e| format!("eval.json: {e}"))?;
    let episodes =
        read_frames_csv(&read("eval-frames.csv")?).map_err(|e| format!("eval-frames.csv: {e}"))?;
    if episodes.len() != summary.eval.episodes {
        return Err(format!(
            "eval-frames.csv holds {} episodes, eval.json {}",
            episodes.len(),
            summary.eval.episodes
        ));
    }
    let mut curve = Vec::new();
    if m.algo.is_gail() {
        for (i, line) in read("metrics.jsonl")?.lines().enumerate() {
            curve.push(
                serde_json::from_str(line)
                    .map_err(|e| format!("metrics.jsonl line {}: {e}", i + 1))?,
            );
        }
        if curve.len() != summary.iterations {
            return Err(format!(
                "metrics.jsonl holds {} iterations, eval.json {}",
                curve.len(),
                summary.iterations
            ));
        }
    }
    let bc_start = read(magail_learner::train::BC_START_EVAL)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    Ok(MethodResult {
        method: m,
        summary,
        episodes,
        curve,
        reused: true,
        bc_start,
    })
}

fn train_or_reuse(
    m: &'static Method,
    cfg: &TrainConfig,
    out: &Path,
    demos: &Path,
) -> Result<MethodResult> {
    let dir = out.join(m.variant);
    let mut opts = m.options(dir.clone(), demos.to_path_buf());
    debug_assert_eq!(run_name(&opts, cfg), m.variant);
    let resolved = cfg.clone().for_algo(
        m.algo,
        m.no_reward_aug,
        m.no_local_memory,
        m.no_global_memory,
    );
    let expected = String::from_utf8(serde_json::to_vec_pretty(&resolved)?)?;
    if dir.exists() {
        match load_finished(m, &dir, &expected) {
            Ok(r) => {
                tracing::info!(
                    "{}: reusing the run in {} (trained in {:.1}s)",
                    m.label,
                    dir.display(),
                    r.summary.seconds
                );
                return Ok(r);
            }
            Err(why) => {
                let same_config =
                    std::fs::read_to_string(dir.join("config.json")).is_ok_and(|c| c == expected);
                if same_config && m.algo.is_gail() {
                    // An interrupted (or damaged) GAIL run of this very config continues from
                    // its newest valid checkpoint; resumption is exact, so the tables are too.
                    tracing::info!(
                        "{}: {} is not finished ({why}); resuming it",
                        m.label,
                        dir.display()
                    );
                    opts.resume = true;
                } else {
                    tracing::info!(
                        "{}: {} cannot be reused ({why}); training again",
                        m.label,
                        dir.display()
                    );
                    std::fs::remove_dir_all(&dir)
                        .with_context(|| format!("cannot clear {}", dir.display()))?;
                }
            }
        }
    }
    let bar = crate::term::Bar::new();
    train(
        cfg.clone(),
        &opts,
        &mut crate::train::progress_logger(m.variant, &bar),
    )
    .map_err(|e| anyhow!(e))
    .with_context(|| format!("training {}", m.label))?;
    drop(bar);
    let mut r = load_finished(m, &dir, &expected).map_err(|why| {
        anyhow!(
            "{} was just trained but its run directory cannot be read back: {why}",
            m.label
        )
    })?;
    r.reused = false;
    Ok(r)
}

fn timings_csv(results: &[MethodResult]) -> String {
    let mut s = String::from("method,variant,seconds,gail_iterations,reused\n");
    for r in results {
        s.push_str(&format!(
            "{},{},{:.1},{},{}\n",
            r.method.label, r.method.variant, r.summary.seconds, r.summary.iterations, r.reused
        ));
    }
    s
}

fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map_or_else(|| "unknown".to_string(), |s| s.trim().to_string())
}

fn report_markdown(
    preset: &str,
    commit: &str,
    cfg: &TrainConfig,
    results: &[MethodResult],
    tables: &Tables,
    figs: &[(String, String)],
    out: &Path,
) -> String {
    let command: Vec<String> = std::env::args().collect();
    let mut s = format!(
        "# MA-GAIL comparison report\n\n\
         - command: `{}`\n- commit: `{}`\n- preset: `{preset}`, seed {}, {} demos per expert style, \
         {} GAIL iterations of {} episodes\n- evaluation: {} held-out seeds × {} frames, the same \
         seeds for every method; the experts (all three styles on every seed) are the human row\n\
         - report directory: `{}`\n\n",
        command.join(" "),
        commit,
        cfg.seed,
        cfg.demos_per_style,
        cfg.gail.iterations,
        cfg.gail.batch_episodes,
        cfg.eval_episodes,
        cfg.sim.episode_frames,
        out.display()
    );
    s.push_str("## Tables\n\n");
    for (name, t) in tables.all() {
        if t.rows.is_empty() {
            continue;
        }
        s.push_str(&t.to_markdown());
        s.push_str(&format!("\n(`{name}.csv`)\n\n"));
    }
    s.push_str(
        "Definitions (docs/design.md §7): KL(expert ‖ method) over 100 equal-width bins with an \
         add-one prior on the method's counts; lane changes, off-road frames (more than 1 m \
         outside the outer marker), collisions and hard brakes (acceleration < −3 m/s²) are \
         counts per trajectory; traverse is the distance along the track in km. Neural \
         policies are evaluated with their mean action; SG and MR are sampled.\n\n",
    );
    s.push_str("## Figures\n\n");
    for (file, caption) in figs {
        s.push_str(&format!("![{caption}](figures/{file})\n\n*{caption}*\n\n"));
    }
    s.push_str("## Training time\n\n| Method | Seconds | GAIL iterations | This invocation |\n|---|---:|---:|---|\n");
    for r in results {
        s.push_str(&format!(
            "| {} | {:.1} | {} | {} |\n",
            r.method.label,
            r.summary.seconds,
            r.summary.iterations,
            if r.reused { "reused" } else { "trained" }
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_are_selected_by_variant_in_table_order() {
        let m = select(&["ma-gail".into(), "sg".into(), "sg".into()]).expect("known");
        assert_eq!(
            m.iter().map(|m| m.variant).collect::<Vec<_>>(),
            ["sg", "ma-gail"]
        );
        let e = select(&["ma-gal".into()]).expect_err("unknown");
        assert!(e.to_string().contains("ma-gal") && e.to_string().contains("info-gail"));
        assert_eq!(select(&[]).expect("all").len(), METHODS.len());
    }

    #[test]
    fn every_method_variant_matches_its_training_run_name() {
        for m in &METHODS {
            let opts = m.options(PathBuf::new(), PathBuf::new());
            let cfg = m.config(&TrainConfig::preset("tiny").expect("tiny"), "tiny");
            assert_eq!(run_name(&opts, &cfg), m.variant);
            // The paper's assignment: SG, MR and GAIL-GRU only ever on features.
            if m.algo.baseline().is_some() || m.algo == magail_learner::config::Algo::GailGru {
                assert!(!m.camera, "{}", m.variant);
            }
        }
    }
}

//! `magail bench`: throughput figures, each the median of repeated runs with min and max.

use crate::measure::{Figure, Machine, machine};
use crate::pipeline::PipelineArgs;
use anyhow::{Context, Result};
use magail_sim::demo::record_episode;
use magail_sim::{Action, Env, Expert, N_FEATURES, SimConfig, Style};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Simulator frames per second on one core (features observation, camera, physics only).
    Sim {
        /// Traffic cars.
        #[arg(long, default_value_t = 20)]
        cars: usize,
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Episodes (of the configured length) per repeat.
        #[arg(long, default_value_t = 40)]
        episodes: usize,
        /// Track layout.
        #[arg(long, default_value = "circuit")]
        layout: String,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// A load generator against a real learner: concurrent actor connections streaming valid
    /// and malformed episodes; reports throughput, ack latency, responsiveness and peak RSS.
    Load(crate::load::LoadArgs),
    /// Policy steps per second per core and the global-memory read rate against plain gemm.
    Model {
        /// Size presets to measure.
        #[arg(long, value_delimiter = ',', default_value = "quick,paper")]
        presets: Vec<String>,
        /// Environments stepped in lockstep.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Lockstep steps per repeat.
        #[arg(long, default_value_t = 200)]
        iters: usize,
        /// Global-memory slots k_G (default: the preset's), for the scaling curve.
        #[arg(long)]
        global_slots: Option<usize>,
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// One TRPO iteration of the learner on a fixed synthetic batch, and the ratio to one
    /// forward+backward pass of the policy over the same batch.
    Learner {
        /// Only the MLP-only work (sb3-contrib TRPO's: 64×64 tanh policy and value net);
        /// without it, a quick-preset MA-GAIL iteration is measured as well.
        #[arg(long)]
        mlp_only: bool,
        /// Frames in the batch (episodes of the configured length, 500).
        #[arg(long, default_value_t = 8_000)]
        samples: usize,
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Threads of the learner's rayon pool.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// `[learner] precision` of every work: f64, f32 or both.
        #[arg(long, default_value = "both")]
        precision: String,
        /// Size preset of the MA-GAIL and GAIL-GRU works: quick or paper (the MLP-only work
        /// has one size).
        #[arg(long, default_value = "quick")]
        preset: String,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// One behavioural-cloning epoch on seeded synthetic demonstrations at a preset's sizes:
    /// unsharded on one thread (the arithmetic of `bc.shards = 1`), then with the minibatches
    /// split in `--shards` parts on each `--threads` count; ratios to the first and to one
    /// forward+backward pass over the same demonstrations.
    Bc {
        /// Size preset (tiny, quick, paper).
        #[arg(long, default_value = "quick")]
        preset: String,
        /// Algorithm whose policy is cloned.
        #[arg(long, default_value = "ma-gail")]
        algo: String,
        /// Synthetic demonstrations (of the preset's episode length).
        #[arg(long, default_value_t = 40)]
        demos: usize,
        /// Parts each minibatch is split into (`bc.shards`).
        #[arg(long, default_value_t = 2)]
        shards: usize,
        /// MA-GAIL: minibatches one global-memory build serves (`bc.global_build_reuse`;
        /// unset: the preset's value for the algorithm).
        #[arg(long)]
        global_build_reuse: Option<usize>,
        /// Thread counts of the learner's rayon pool to measure.
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// `[learner] precision` of the sharded runs: f64, f32 or both (f32 is measured for
        /// recurrent policies only; MLP BC stays f64).
        #[arg(long, default_value = "both")]
        precision: String,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Learner-ingested frames/s with real actor processes on loopback (`magail launch`)
    /// against the in-process rollout rate of `magail train`, same config, same run; beyond
    /// the actor processes, the load generator stands in for more actors.
    Pipeline(PipelineArgs),
    /// PNG scaling curves (median, min–max bars) from saved `--json` reports of the sweeps.
    Plot {
        /// Output directory of the PNGs.
        #[arg(long)]
        out: PathBuf,
        /// `bench sim --json` reports at different `--cars` (frames/s vs traffic cars).
        #[arg(long, value_delimiter = ',')]
        sim: Vec<PathBuf>,
        /// `bench model --json` reports at different `--batch` (policy steps/s vs lockstep batch).
        #[arg(long, value_delimiter = ',')]
        batch: Vec<PathBuf>,
        /// `bench model --json` reports at different `--global-slots`.
        #[arg(long, value_delimiter = ',')]
        slots: Vec<PathBuf>,
        /// `bench learner --json` reports at different `--samples` (iteration time vs batch
        /// episodes of 500 frames).
        #[arg(long, value_delimiter = ',')]
        learner: Vec<PathBuf>,
    },
    /// `sim`, `model`, `learner` and `pipeline` with their default settings, one after the
    /// other.
    All {
        /// Also write all results as one JSON object (`sim`, `model`, `learner`).
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Debug, Serialize)]
struct SimReport {
    machine: Machine,
    traffic_cars: usize,
    layout: String,
    frames_per_repeat: usize,
    figures: Vec<Figure>,
}

#[derive(Debug, Serialize)]
struct ModelReport {
    machine: Machine,
    batch: usize,
    presets: Vec<ModelPresetReport>,
}

#[derive(Debug, Serialize)]
struct ModelPresetReport {
    preset: String,
    embed_dim: usize,
    local_slots: usize,
    global_slots: usize,
    params: usize,
    policy_steps_per_sec: Figure,
    global_read_gflops: Figure,
    plain_gemm_gflops: Figure,
    global_read_ratio: Figure,
}

fn bench_model(
    presets: &[String],
    batch: usize,
    iters: usize,
    repeats: usize,
    global_slots: Option<usize>,
) -> Result<ModelReport> {
    let mut out = Vec::new();
    for name in presets {
        let mut cfg = magail_model::config::ModelConfig::preset(name).ok_or_else(|| {
            anyhow::anyhow!("unknown model preset {name:?}; expected tiny, quick or paper")
        })?;
        if let Some(k) = global_slots {
            if k == 0 {
                anyhow::bail!("--global-slots must be positive");
            }
            cfg.global_slots = k;
        }
        let runs: Vec<_> = (0..repeats.max(1))
            .map(|_| magail_bench::model::bench_policy_step(&cfg, batch.max(1), iters.max(1)))
            .collect();
        let fig = |n: &str, u: &str, f: &dyn Fn(&magail_bench::model::BenchReport) -> f64| {
            Figure::from_samples(n, u, runs.iter().map(f).collect())
        };
        let first = &runs[0];
        out.push(ModelPresetReport {
            preset: name.clone(),
            embed_dim: first.embed_dim,
            local_slots: first.local_slots,
            global_slots: first.global_slots,
            params: first.num_params,
            policy_steps_per_sec: fig("policy steps/s per core", "steps/s", &|r| {
                r.policy_steps_per_sec
            }),
            global_read_gflops: fig("global-memory read", "GFLOP/s", &|r| r.global_read_gflops),
            plain_gemm_gflops: fig("plain gemm, same shapes", "GFLOP/s", &|r| {
                r.plain_gemm_gflops
            }),
            global_read_ratio: fig("global read / gemm", "ratio", &|r| r.global_read_ratio),
        });
    }
    Ok(ModelReport {
        machine: machine(),
        batch,
        presets: out,
    })
}

#[derive(Debug, Serialize)]
struct LearnerReport {
    machine: Machine,
    threads: usize,
    /// Which f32 products ran (`MAGAIL_F32_KERNELS=portable` forces matrixmultiply's).
    f32_kernels: &'static str,
    works: Vec<LearnerWorkReport>,
}

#[derive(Debug, Serialize)]
struct LearnerWorkReport {
    work: String,
    /// `[learner] precision` of the iteration (and of its forward+backward unit).
    precision: String,
    policy_params: usize,
    samples: usize,
    cg_iters: usize,
    value_steps: usize,
    critic_steps: usize,
    iteration_seconds: Figure,
    /// The part of the iteration in GAIL's BC steps (f64 under either precision).
    bc_steps_seconds: Figure,
    forward_backward_seconds: Figure,
    samples_per_sec: Figure,
    /// One iteration / one forward+backward pass, per repeat.
    ratio: Figure,
    /// Repeats whose TRPO step was accepted by the line search.
    accepted: usize,
    kl: f64,
    backtracks: usize,
}

fn bench_learner(
    mlp_only: bool,
    samples: usize,
    repeats: usize,
    threads: usize,
    precision: &str,
    preset: &str,
) -> Result<LearnerReport> {
    use magail_bench::learner::{LearnerBench, LearnerWork, Size, with_threads};
    use magail_learner::config::Precision;
    if samples == 0 || repeats == 0 || threads == 0 {
        anyhow::bail!("--samples, --repeats and --threads must be positive");
    }
    // Every work at the requested precisions (f32 is the `[learner] precision = "f32"` path:
    // the kernels crate's engines for the MLP, the model's passes at f32 for GRU and MA-GAIL).
    let precisions = parse_precisions(precision)?;
    let size = Size::parse(preset).map_err(anyhow::Error::msg)?;
    let kinds: &[LearnerWork] = if mlp_only {
        &[LearnerWork::MlpOnly]
    } else {
        &[
            LearnerWork::MlpOnly,
            LearnerWork::Magail(size),
            LearnerWork::Gru(size),
        ]
    };
    let works: Vec<(LearnerWork, Precision)> = kinds
        .iter()
        .flat_map(|&w| precisions.iter().map(move |&p| (w, p)))
        .collect();
    let mut out = Vec::new();
    for (work, precision) in works {
        let bench = LearnerBench::new(work, samples).with_precision(precision);
        let runs = with_threads(threads, || {
            bench.time_once(); // warm-up: page in, size the allocator's pools
            (0..repeats).map(|_| bench.time_once()).collect::<Vec<_>>()
        })
        .map_err(anyhow::Error::msg)?;
        let fig = |n: &str, u: &str, f: &dyn Fn(&magail_bench::learner::LearnerTiming) -> f64| {
            Figure::from_samples(n, u, runs.iter().map(f).collect())
        };
        let n = bench.samples() as f64;
        out.push(LearnerWorkReport {
            work: work.name().into(),
            precision: precision.name().into(),
            policy_params: bench.policy_params(),
            samples: bench.samples(),
            cg_iters: bench.cfg.trpo.cg_iters,
            value_steps: bench.cfg.gail.value_epochs,
            critic_steps: bench.cfg.gail.n_critic,
            iteration_seconds: fig("one TRPO iteration", "s", &|r| r.iteration_seconds),
            bc_steps_seconds: fig("of which GAIL's BC steps", "s", &|r| r.bc_steps_seconds),
            forward_backward_seconds: fig("one forward+backward pass", "s", &|r| {
                r.forward_backward_seconds
            }),
            samples_per_sec: fig("learner samples/s", "samples/s", &|r| {
                n / r.iteration_seconds
            }),
            ratio: fig("iteration / forward+backward", "ratio", &|r| r.ratio()),
            accepted: runs.iter().filter(|r| r.trpo.accepted).count(),
            kl: runs[0].trpo.kl,
            backtracks: runs[0].trpo.backtracks,
        });
    }
    Ok(LearnerReport {
        machine: machine(),
        threads,
        f32_kernels: magail_kernels::gemm32::kernel_name(),
        works: out,
    })
}

#[derive(Debug, Serialize)]
struct BcBenchReport {
    machine: Machine,
    preset: String,
    algo: String,
    demos: usize,
    batch_episodes: usize,
    episode_frames: usize,
    policy_params: usize,
    global_build_reuse: usize,
    forward_backward_seconds: Figure,
    runs: Vec<BcRun>,
}

#[derive(Debug, Serialize)]
struct BcRun {
    threads: usize,
    shards: usize,
    precision: &'static str,
    epoch_seconds: Figure,
    /// Median epoch time of (1 thread, 1 shard) / this run's, per repeat.
    speedup: Figure,
    /// Epoch / one forward+backward pass, per repeat.
    ratio: Figure,
}

/// `--precision`: f64, f32 or both.
fn parse_precisions(precision: &str) -> Result<Vec<magail_learner::config::Precision>> {
    use magail_learner::config::Precision;
    Ok(match precision {
        "both" => vec![Precision::F64, Precision::F32],
        "f64" => vec![Precision::F64],
        "f32" => vec![Precision::F32],
        other => anyhow::bail!("--precision must be f64, f32 or both (got {other:?})"),
    })
}

fn bench_bc(
    preset: &str,
    algo: &str,
    demos: usize,
    (shards, reuse): (usize, Option<usize>),
    threads: &[usize],
    repeats: usize,
    precision: &str,
) -> Result<BcBenchReport> {
    use magail_bench::learner::{BcBench, with_threads};
    use magail_learner::config::Precision;
    if demos < 2 || repeats == 0 || shards == 0 || threads.contains(&0) {
        anyhow::bail!("--demos must be at least 2 and --repeats, --shards, --threads positive");
    }
    let precisions = parse_precisions(precision)?;
    let algo: magail_learner::config::Algo = algo.parse().map_err(anyhow::Error::msg)?;
    let mut bench = BcBench::new(algo, preset, demos).map_err(anyhow::Error::msg)?;
    if let Some(r) = reuse {
        if r == 0 {
            anyhow::bail!("--global-build-reuse must be at least 1 (minibatches per build)");
        }
        bench.cfg.bc.global_build_reuse = r;
    }
    let bench = bench;
    let one = |threads: usize, f: &(dyn Fn() -> f64 + Sync)| -> Result<Vec<f64>> {
        with_threads(threads, || {
            f(); // warm-up
            (0..repeats).map(|_| f()).collect()
        })
        .map_err(anyhow::Error::msg)
    };
    let unit = one(1, &|| bench.time_forward_backward())?;
    let unit_median = Figure::from_samples("", "s", unit.clone()).median;
    let mut configs = vec![(1, 1, Precision::F64)];
    for &t in threads {
        configs.extend(precisions.iter().map(|&p| (t, shards, p)));
    }
    configs.dedup();
    let mut runs = Vec::new();
    let mut base = f64::NAN;
    for (t, s, p) in configs {
        let secs = one(t, &|| bench.time_epoch(s, p))?;
        let median = Figure::from_samples("", "s", secs.clone()).median;
        if runs.is_empty() {
            base = median;
        }
        runs.push(BcRun {
            threads: t,
            shards: s,
            precision: p.name(),
            speedup: Figure::from_samples(
                "speed-up over 1 thread, 1 shard",
                "×",
                secs.iter().map(|x| base / x).collect(),
            ),
            ratio: Figure::from_samples(
                "epoch / forward+backward",
                "ratio",
                secs.iter().map(|x| x / unit_median).collect(),
            ),
            epoch_seconds: Figure::from_samples("one BC epoch", "s", secs),
        });
    }
    Ok(BcBenchReport {
        machine: machine(),
        preset: preset.into(),
        algo: algo.name().into(),
        demos,
        batch_episodes: bench.cfg.bc.batch_episodes,
        episode_frames: bench.cfg.sim.episode_frames,
        policy_params: magail_model::params::ModuleExt::num_params(&bench.policy),
        global_build_reuse: bench.cfg.bc.global_build_reuse,
        forward_backward_seconds: Figure::from_samples("one forward+backward pass", "s", unit),
        runs,
    })
}

fn print_bc(r: &BcBenchReport) {
    println!(
        "machine: {} cores, {}\nBC epoch, {} at the {} preset ({} policy parameters): {} synthetic demos of {} frames, minibatches of {} episodes (90 % train, 10 % validation), {} minibatch(es) per global-memory build",
        r.machine.cores,
        r.machine.cpu,
        r.algo,
        r.preset,
        r.policy_params,
        r.demos,
        r.episode_frames,
        r.batch_episodes,
        r.global_build_reuse
    );
    let f = &r.forward_backward_seconds;
    println!(
        "  {:<36} {:>10.3} {} (min {:.3}, max {:.3}, {} repeats)",
        "forward+backward, 1 thread", f.median, f.unit, f.min, f.max, f.repeats
    );
    for run in &r.runs {
        let label = format!(
            "{} thread(s), {} shard(s), {}",
            run.threads, run.shards, run.precision
        );
        println!(
            "  {:<36} {:>10.3} s (min {:.3}, max {:.3}); speed-up {:.2}× (min {:.2}, max {:.2}); epoch / fwd+bwd {:.2}",
            label,
            run.epoch_seconds.median,
            run.epoch_seconds.min,
            run.epoch_seconds.max,
            run.speedup.median,
            run.speedup.min,
            run.speedup.max,
            run.ratio.median
        );
    }
}

fn read_reports(files: &[PathBuf]) -> Result<Vec<serde_json::Value>> {
    files
        .iter()
        .map(|f| {
            let text = std::fs::read_to_string(f)
                .with_context(|| format!("cannot read {}", f.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{} is not JSON", f.display()))
        })
        .collect()
}

/// (x, median, min, max) of a `Figure` in JSON.
fn point(x: f64, fig: &serde_json::Value) -> Result<(f64, f64, f64, f64)> {
    let g = |k: &str| {
        fig[k]
            .as_f64()
            .ok_or_else(|| anyhow::anyhow!("a figure lacks {k:?}"))
    };
    Ok((x, g("median")?, g("min")?, g("max")?))
}

/// Draws the scaling curves the given report sets make; returns the files written.
fn plot_reports(
    out: &std::path::Path,
    sim: &[PathBuf],
    batch: &[PathBuf],
    slots: &[PathBuf],
    learner: &[PathBuf],
) -> Result<Vec<PathBuf>> {
    use crate::figures::{ScalingSeries, scaling_plot};
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut written = Vec::new();
    // One series per figure name (or work label), points sorted by x.
    let add = |series: &mut Vec<ScalingSeries>, name: String, p: (f64, f64, f64, f64)| match series
        .iter_mut()
        .find(|(n, _)| *n == name)
    {
        Some((_, v)) => v.push(p),
        None => series.push((name, vec![p])),
    };
    let mut plot = |file: &str, title: &str, x: &str, y: &str, mut series: Vec<ScalingSeries>| {
        for (_, v) in &mut series {
            v.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        let path = out.join(file);
        scaling_plot(&path, title, x, y, &series)?;
        written.push(path);
        anyhow::Ok(())
    };
    if !sim.is_empty() {
        let mut series = Vec::new();
        for r in read_reports(sim)? {
            let cars = r["traffic_cars"].as_f64().unwrap_or(f64::NAN);
            for f in r["figures"].as_array().into_iter().flatten() {
                let name = f["name"].as_str().unwrap_or("?").to_string();
                add(&mut series, name, point(cars, f)?);
            }
        }
        plot(
            "sim_vs_traffic_cars.png",
            "Simulator frames/s vs traffic cars (one core)",
            "traffic cars",
            "frames/s",
            series,
        )?;
    }
    for (files, key, file, title, x) in [
        (
            batch,
            "batch",
            "policy_steps_vs_lockstep_batch.png",
            "Policy steps/s vs lockstep batch (f32, one core)",
            "lockstep batch",
        ),
        (
            slots,
            "global_slots",
            "policy_steps_vs_global_slots.png",
            "Policy steps/s vs global memory slots (f32, one core)",
            "global memory slots k_G",
        ),
    ] {
        if files.is_empty() {
            continue;
        }
        let mut series = Vec::new();
        for r in read_reports(files)? {
            for p in r["presets"].as_array().into_iter().flatten() {
                let xv = if key == "batch" {
                    r["batch"].as_f64()
                } else {
                    p["global_slots"].as_f64()
                };
                let name = format!("preset {}", p["preset"].as_str().unwrap_or("?"));
                add(
                    &mut series,
                    name,
                    point(xv.unwrap_or(f64::NAN), &p["policy_steps_per_sec"])?,
                );
            }
        }
        plot(file, title, x, "policy steps/s", series)?;
    }
    if !learner.is_empty() {
        let mut series = Vec::new();
        for r in read_reports(learner)? {
            for w in r["works"].as_array().into_iter().flatten() {
                let episodes = w["samples"].as_f64().unwrap_or(f64::NAN) / 500.0;
                let name = format!(
                    "{} [{}]",
                    w["work"].as_str().unwrap_or("?"),
                    w["precision"].as_str().unwrap_or("?")
                );
                add(&mut series, name, point(episodes, &w["iteration_seconds"])?);
            }
        }
        plot(
            "learner_iteration_vs_batch_episodes.png",
            "Learner iteration time vs batch episodes (one thread)",
            "batch episodes (500 frames each)",
            "iteration seconds",
            series,
        )?;
    }
    Ok(written)
}

pub(crate) fn write_json<T: Serialize>(path: Option<PathBuf>, report: &T) -> Result<()> {
    if let Some(path) = path {
        std::fs::write(&path, serde_json::to_string_pretty(report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn print_learner(report: &LearnerReport) {
    println!(
        "machine: {} cores, {}\nlearner, {} thread(s), one iteration on a fixed synthetic batch (f32 path: {}):",
        report.machine.cores, report.machine.cpu, report.threads, report.f32_kernels
    );
    for w in &report.works {
        println!(
            "  {} [{}] ({} policy parameters, {} samples, {} critic steps, {} value steps, {} CG iterations; TRPO step accepted in {}/{} repeats, KL {:.4}, {} backtracks):",
            w.work,
            w.precision,
            w.policy_params,
            w.samples,
            w.critic_steps,
            w.value_steps,
            w.cg_iters,
            w.accepted,
            w.ratio.repeats,
            w.kl,
            w.backtracks
        );
        let bc_steps = (w.bc_steps_seconds.median > 0.0).then_some(&w.bc_steps_seconds);
        for f in [&w.iteration_seconds].into_iter().chain(bc_steps).chain([
            &w.forward_backward_seconds,
            &w.samples_per_sec,
            &w.ratio,
        ]) {
            println!(
                "    {:<30} {:>12.4} {} (min {:.4}, max {:.4}, {} repeats)",
                f.name, f.median, f.unit, f.min, f.max, f.repeats
            );
        }
    }
    let rate = |work: &str, p: &str| {
        report
            .works
            .iter()
            .find(|w| w.work == work && w.precision == p)
            .map(|w| w.samples_per_sec.median)
    };
    for work in ["mlp-only", "ma-gail-quick", "gail-gru-quick"] {
        if let (Some(a), Some(b)) = (rate(work, "f32"), rate(work, "f64")) {
            println!("  {work} samples/s f32 / f64 (same run): {:.2}", a / b);
        }
    }
}

fn print_model(report: &ModelReport) {
    println!(
        "machine: {} cores, {}\npolicy acting (f32, one thread), lockstep batch {}:",
        report.machine.cores, report.machine.cpu, report.batch
    );
    for p in &report.presets {
        println!(
            "  {} (l = {}, k_L = {}, k_G = {}, {} parameters):",
            p.preset, p.embed_dim, p.local_slots, p.global_slots, p.params
        );
        for f in [
            &p.policy_steps_per_sec,
            &p.global_read_gflops,
            &p.plain_gemm_gflops,
            &p.global_read_ratio,
        ] {
            println!(
                "    {:<28} {:>10.2} {} (min {:.2}, max {:.2}, {} repeats)",
                f.name, f.median, f.unit, f.min, f.max, f.repeats
            );
        }
    }
}

fn print_sim(report: &SimReport) {
    println!(
        "machine: {} cores, {}\nsimulator, {} traffic cars, layout {}, {} frames per repeat, one thread:",
        report.machine.cores,
        report.machine.cpu,
        report.traffic_cars,
        report.layout,
        report.frames_per_repeat
    );
    for f in &report.figures {
        println!(
            "  {:<40} {:>12.0} {} (min {:.0}, max {:.0}, {} repeats)",
            f.name, f.median, f.unit, f.min, f.max, f.repeats
        );
    }
    let base = report.figures[0].median;
    for f in &report.figures[1..] {
        println!(
            "  ratio {} / {}: {:.3}",
            f.name,
            report.figures[0].name,
            f.median / base
        );
    }
}

#[derive(Debug, Serialize)]
struct AllReport {
    sim: SimReport,
    model: ModelReport,
    learner: LearnerReport,
    pipeline: crate::pipeline::PipelineReport,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Load(args) => crate::load::run(args),
        BenchCommand::Plot {
            out,
            sim,
            batch,
            slots,
            learner,
        } => {
            for f in plot_reports(&out, &sim, &batch, &slots, &learner)? {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
        BenchCommand::Pipeline(args) => {
            let report = crate::pipeline::bench(&args)?;
            crate::pipeline::print(&report);
            write_json(args.json.clone(), &report)
        }
        BenchCommand::All { json } => {
            let sim = bench_sim(20, 5, 40, "circuit")?;
            print_sim(&sim);
            let model = bench_model(&["quick".into(), "paper".into()], 16, 200, 3, None)?;
            print_model(&model);
            let learner = bench_learner(false, 8_000, 3, 1, "both", "quick")?;
            print_learner(&learner);
            let pipeline = crate::pipeline::bench(&PipelineArgs::default())?;
            crate::pipeline::print(&pipeline);
            write_json(
                json,
                &AllReport {
                    sim,
                    model,
                    learner,
                    pipeline,
                },
            )
        }
        BenchCommand::Learner {
            mlp_only,
            samples,
            repeats,
            threads,
            precision,
            preset,
            json,
        } => {
            let report = bench_learner(mlp_only, samples, repeats, threads, &precision, &preset)?;
            print_learner(&report);
            write_json(json, &report)
        }
        BenchCommand::Bc {
            preset,
            algo,
            demos,
            shards,
            global_build_reuse,
            threads,
            repeats,
            precision,
            json,
        } => {
            let report = bench_bc(
                &preset,
                &algo,
                demos,
                (shards, global_build_reuse),
                &threads,
                repeats,
                &precision,
            )?;
            print_bc(&report);
            write_json(json, &report)
        }
        BenchCommand::Model {
            presets,
            batch,
            iters,
            repeats,
            global_slots,
            json,
        } => {
            let report = bench_model(&presets, batch, iters, repeats, global_slots)?;
            print_model(&report);
            write_json(json, &report)
        }
        BenchCommand::Sim {
            cars,
            repeats,
            episodes,
            layout,
            json,
        } => {
            let report = bench_sim(cars, repeats.max(1), episodes.max(1), &layout)?;
            print_sim(&report);
            write_json(json, &report)
        }
    }
}

/// Drives one episode with a scripted expert and returns the actions it executed.
fn executed_actions(
    cfg: &SimConfig,
    track: &Arc<magail_sim::Tracks>,
    style: Style,
    seed: u64,
) -> Result<Vec<Action>> {
    let mut env = Env::with_tracks(cfg.clone(), Arc::clone(track), seed)?;
    let mut expert = Expert::new(style, &env, seed);
    let mut actions = Vec::with_capacity(cfg.episode_frames);
    while !env.done() {
        let a = expert.act(&env);
        env.step(a)?;
        actions.push(a);
    }
    Ok(actions)
}

fn bench_sim(cars: usize, repeats: usize, episodes: usize, layout: &str) -> Result<SimReport> {
    let cfg = SimConfig {
        traffic_cars: cars,
        ramp_cars: 3.min(cars),
        layout: layout.into(),
        ..SimConfig::default()
    };
    let track = Arc::new(cfg.build_tracks()?);
    // The actions the experts executed (their commands plus the perturbations they drive
    // with), replayed so the timing measures the simulator alone: replaying the executed
    // actions from the same seed reproduces the same states.
    let mut scripts = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let seed = 1_000 + i as u64;
        scripts.push((
            seed,
            executed_actions(&cfg, &track, Style::ALL[i % 3], seed)?,
        ));
    }
    let frames: usize = scripts.iter().map(|s| s.1.len()).sum();
    let mut env = Env::with_tracks(cfg.clone(), Arc::clone(&track), 0)?;
    let mut features = [0.0f32; N_FEATURES];
    let mut camera = vec![0.0f32; env.camera_len()];
    let mut sink = 0.0f32;
    // The camera observation as actors compute it: raster, then the quick preset's frozen
    // trunk (f32, one frame at a time) over it plus the auxiliary features.
    let trunk_spec = magail_model::trunk::TrunkSpec {
        channels: 3,
        height: cfg.camera.height,
        width: cfg.camera.width,
        conv: magail_learner::config::CameraConfig::preset("quick").conv,
        aux: magail_model::trunk::AUX_FEATURES.to_vec(),
    };
    let trunk = magail_model::trunk::Trunk::<f32>::new(&trunk_spec, 1);

    let mut time = |mode: u8, env: &mut Env| -> Result<f64> {
        let mut elapsed = 0.0;
        for (seed, actions) in &scripts {
            env.reset(*seed);
            let t = Instant::now();
            for &a in actions {
                match mode {
                    0 => {
                        env.features(&mut features);
                        sink += features[10];
                    }
                    1 => {
                        env.render_camera(&mut camera)?;
                        sink += camera[100];
                    }
                    3 => {
                        env.render_camera(&mut camera)?;
                        env.features(&mut features);
                        sink += trunk.policy_input_one(&camera, &features)[7];
                    }
                    _ => {}
                }
                env.step(a)?;
            }
            elapsed += t.elapsed().as_secs_f64();
        }
        Ok(frames as f64 / elapsed)
    };
    let mut figures = Vec::new();
    for (mode, name) in [
        (0u8, "features observation + step"),
        (1, "camera raster + step"),
        (3, "camera raster + trunk encoding (quick, f32) + step"),
        (2, "step only (physics, traffic, events)"),
    ] {
        time(mode, &mut env)?; // warm-up
        let samples = (0..repeats)
            .map(|_| time(mode, &mut env))
            .collect::<Result<Vec<_>>>()?;
        figures.push(Figure::from_samples(name, "frames/s", samples));
    }
    // Expert driving as used by demo generation (expert decision + features + step).
    let mut gen_samples = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        let mut n = 0;
        for i in 0..episodes.min(12) {
            let ep = record_episode(&cfg, &track, Style::ALL[i % 3], 5_000 + i as u64)?;
            n += ep.frames();
        }
        gen_samples.push(n as f64 / t.elapsed().as_secs_f64());
    }
    figures.push(Figure::from_samples(
        "expert demo recording",
        "frames/s",
        gen_samples,
    ));
    std::hint::black_box(sink);
    Ok(SimReport {
        machine: machine(),
        traffic_cars: cars,
        layout: layout.into(),
        frames_per_repeat: frames,
        figures,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Args {
        #[command(subcommand)]
        command: BenchCommand,
    }

    fn parse(args: &[&str]) -> Result<BenchCommand, clap::Error> {
        Args::try_parse_from(std::iter::once("bench").chain(args.iter().copied()))
            .map(|a| a.command)
    }

    /// `bench bc` times f64 and f32 at every thread count after the unsharded f64 base run,
    /// and refuses a precision it does not know.
    #[test]
    fn bc_bench_runs_both_precisions_per_thread_count() {
        match parse(&["bc"]).unwrap() {
            BenchCommand::Bc { precision, .. } => assert_eq!(precision, "both"),
            other => panic!("parsed as {other:?}"),
        }
        let r = bench_bc("tiny", "ma-gail", 4, (2, None), &[1, 2], 1, "both").unwrap();
        assert_eq!(r.global_build_reuse, 1, "the preset's value");
        let runs: Vec<(usize, usize, &str)> = r
            .runs
            .iter()
            .map(|x| (x.threads, x.shards, x.precision))
            .collect();
        assert_eq!(
            runs,
            [
                (1, 1, "f64"),
                (1, 2, "f64"),
                (1, 2, "f32"),
                (2, 2, "f64"),
                (2, 2, "f32")
            ]
        );
        assert!(r.runs.iter().all(|x| x.epoch_seconds.median > 0.0));
        assert!(bench_bc("tiny", "ma-gail", 4, (2, None), &[1], 1, "f16").is_err());
        let r = bench_bc("tiny", "ma-gail", 4, (2, Some(3)), &[1], 1, "f64").unwrap();
        assert_eq!(r.global_build_reuse, 3);
        let err = bench_bc("tiny", "ma-gail", 4, (2, Some(0)), &[1], 1, "f64").unwrap_err();
        assert!(err.to_string().contains("--global-build-reuse"), "{err}");
    }

    #[test]
    fn replaying_the_executed_expert_actions_reproduces_the_episode() {
        let cfg = SimConfig::default();
        let track = Arc::new(cfg.build_tracks().unwrap());
        let actions = executed_actions(&cfg, &track, Style::Aggressive, 1_001).unwrap();
        let recorded = record_episode(&cfg, &track, Style::Aggressive, 1_001).unwrap();
        assert_eq!(actions.len(), recorded.frames());
        let mut env = Env::with_tracks(cfg.clone(), Arc::clone(&track), 0).unwrap();
        env.reset(1_001);
        let replayed: Vec<_> = actions.iter().map(|&a| *env.step(a).unwrap()).collect();
        assert!(env.done());
        assert_eq!(replayed, recorded.info);
    }

    #[test]
    fn learner_arguments_parse_with_defaults_and_overrides() {
        match parse(&["learner"]).unwrap() {
            BenchCommand::Learner {
                mlp_only,
                samples,
                repeats,
                threads,
                precision,
                preset,
                json,
            } => {
                assert!(!mlp_only);
                assert_eq!((samples, repeats, threads), (8_000, 3, 1));
                assert_eq!((precision.as_str(), preset.as_str()), ("both", "quick"));
                assert_eq!(json, None);
            }
            other => panic!("parsed as {other:?}"),
        }
        match parse(&[
            "learner",
            "--mlp-only",
            "--samples",
            "600",
            "--repeats",
            "2",
            "--threads",
            "2",
            "--precision",
            "f32",
            "--preset",
            "paper",
            "--json",
            "l.json",
        ])
        .unwrap()
        {
            BenchCommand::Learner {
                mlp_only,
                samples,
                repeats,
                threads,
                precision,
                preset,
                json,
            } => {
                assert!(mlp_only);
                assert_eq!(preset, "paper");
                assert_eq!((samples, repeats, threads), (600, 2, 2));
                assert_eq!(precision, "f32");
                assert_eq!(json, Some(PathBuf::from("l.json")));
            }
            other => panic!("parsed as {other:?}"),
        }
        assert!(parse(&["learner", "--samples", "many"]).is_err());
        match parse(&["all", "--json", "all.json"]).unwrap() {
            BenchCommand::All { json } => assert_eq!(json, Some(PathBuf::from("all.json"))),
            other => panic!("parsed as {other:?}"),
        }
        assert!(matches!(
            parse(&["all"]).unwrap(),
            BenchCommand::All { json: None }
        ));
        assert!(parse(&["learner", "--bogus"]).is_err());
    }

    #[test]
    fn plots_are_drawn_from_saved_reports() {
        let dir = tempfile::tempdir().expect("tmp");
        let fig = |m: f64| serde_json::json!({"name": "x", "unit": "u", "median": m, "min": m * 0.9, "max": m * 1.1, "repeats": 3});
        let mut learner = Vec::new();
        for (k, s) in [2_000.0, 4_000.0, 8_000.0].into_iter().enumerate() {
            let path = dir.path().join(format!("l{k}.json"));
            let r = serde_json::json!({"works": [
                {"work": "mlp-only", "precision": "f64", "samples": s, "iteration_seconds": fig(s / 1e4)},
                {"work": "mlp-only", "precision": "f32", "samples": s, "iteration_seconds": fig(s / 4e4)}
            ]});
            std::fs::write(&path, r.to_string()).expect("write");
            learner.push(path);
        }
        let out = dir.path().join("png");
        let files = plot_reports(&out, &[], &[], &[], &learner).expect("plot");
        assert_eq!(files.len(), 1);
        let bytes = std::fs::read(&files[0]).expect("png");
        assert!(bytes.len() > 1_000 && bytes.starts_with(b"\x89PNG"));
        let bad = dir.path().join("bad.json");
        std::fs::write(
            &bad,
            "{\"works\": [{\"samples\": 1, \"iteration_seconds\": {}}]}",
        )
        .expect("write");
        assert!(plot_reports(&out, &[], &[], &[], &[bad]).is_err());
    }

    #[test]
    fn learner_bench_reports_the_mlp_only_work_and_rejects_zero_sizes() {
        let r = bench_learner(true, 600, 1, 1, "both", "quick").unwrap();
        assert_eq!(r.works.len(), 2);
        for (w, p) in r.works.iter().zip(["f64", "f32"]) {
            assert_eq!((w.work.as_str(), w.samples), ("mlp-only", 600));
            assert_eq!(w.precision, p);
            assert_eq!((w.cg_iters, w.value_steps, w.critic_steps), (10, 10, 0));
            assert!(w.samples_per_sec.median > 0.0 && w.ratio.median.is_finite());
            assert_eq!(w.accepted, 1);
        }
        let json: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert!(json["works"][1]["samples_per_sec"]["median"].is_number());
        assert_eq!(json["works"][1]["precision"], "f32");
        let r = bench_learner(true, 600, 1, 1, "f32", "quick").unwrap();
        assert_eq!(r.works.len(), 1);
        assert!(bench_learner(true, 600, 1, 1, "f16", "quick").is_err());
        assert!(bench_learner(true, 0, 1, 1, "both", "quick").is_err());
        assert!(bench_learner(true, 10, 0, 1, "both", "quick").is_err());
        assert!(bench_learner(true, 10, 1, 1, "both", "huge").is_err());
    }
}

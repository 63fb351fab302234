//! `magail bench`: throughput figures, each the median of repeated runs with min and max.

use anyhow::{Context, Result};
use magail_sim::demo::record_episode;
use magail_sim::{Action, Env, N_FEATURES, SimConfig, Style};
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
        /// Timed repeats per figure (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// One measured figure.
#[derive(Debug, Serialize)]
pub struct Figure {
    pub name: String,
    pub unit: String,
    pub median: f64,
    pub min: f64,
    pub max: f64,
    pub repeats: usize,
}

impl Figure {
    fn from_samples(name: &str, unit: &str, mut samples: Vec<f64>) -> Figure {
        samples.sort_by(f64::total_cmp);
        let n = samples.len();
        let median = if n % 2 == 1 {
            samples[n / 2]
        } else {
            0.5 * (samples[n / 2 - 1] + samples[n / 2])
        };
        Figure {
            name: name.into(),
            unit: unit.into(),
            median,
            min: samples[0],
            max: samples[n - 1],
            repeats: n,
        }
    }
}

/// The machine a benchmark ran on.
#[derive(Debug, Serialize)]
pub struct Machine {
    pub cores: usize,
    pub cpu: String,
}

pub fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    Machine {
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        cpu,
    }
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
) -> Result<ModelReport> {
    let mut out = Vec::new();
    for name in presets {
        let cfg = magail_model::config::ModelConfig::preset(name).ok_or_else(|| {
            anyhow::anyhow!("unknown model preset {name:?}; expected tiny, quick or paper")
        })?;
        let runs: Vec<_> = (0..repeats.max(1))
            .map(|_| magail_model::bench::bench_policy_step(&cfg, batch.max(1), iters.max(1)))
            .collect();
        let fig = |n: &str, u: &str, f: &dyn Fn(&magail_model::bench::BenchReport) -> f64| {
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

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Load(args) => crate::load::run(args),
        BenchCommand::Model {
            presets,
            batch,
            iters,
            repeats,
            json,
        } => {
            let report = bench_model(&presets, batch, iters, repeats)?;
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
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            Ok(())
        }
        BenchCommand::Sim {
            cars,
            repeats,
            episodes,
            layout,
            json,
        } => {
            let report = bench_sim(cars, repeats.max(1), episodes.max(1), &layout)?;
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
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            Ok(())
        }
    }
}

fn bench_sim(cars: usize, repeats: usize, episodes: usize, layout: &str) -> Result<SimReport> {
    let cfg = SimConfig {
        traffic_cars: cars,
        ramp_cars: 3.min(cars),
        layout: layout.into(),
        ..SimConfig::default()
    };
    let track = Arc::new(cfg.build_track()?);
    // Actions recorded from the normal expert, replayed so the timing measures the simulator
    // alone (replaying the same actions from the same seed reproduces the same states).
    let mut scripts = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let seed = 1_000 + i as u64;
        let ep = record_episode(&cfg, &track, Style::ALL[i % 3], seed)?;
        let actions: Vec<Action> = ep
            .actions
            .chunks_exact(3)
            .map(Action::clamped)
            .collect::<Result<_, _>>()?;
        scripts.push((seed, actions));
    }
    let frames: usize = scripts.iter().map(|s| s.1.len()).sum();
    let mut env = Env::with_track(cfg.clone(), Arc::clone(&track), 0)?;
    let mut features = [0.0f32; N_FEATURES];
    let mut camera = vec![0.0f32; env.camera_len()];
    let mut sink = 0.0f32;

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

//! `magail bench pipeline`: learner-ingested frames/s under `magail launch` (a learner process
//! and 1, 2, … actor processes on loopback) against the in-process rollout rate of `magail
//! train`, on the same preset and config, in one run.
//!
//! Every setup is this binary run as a child process, exactly as a user would run it, with
//! `[bc] epochs = 1` (so the policy drives before the GAIL iterations start) and a fresh run
//! directory under the system temp dir. The figure of one iteration is the environment
//! frames of its batch divided by its collection time (`rollout_seconds` in the learner's
//! `metrics.jsonl`: in-process, the rollout on the rayon pool; under `launch`, from
//! publishing snapshot v to holding the full batch of v); the first iteration of every setup
//! is a warm-up (actors connecting, pages faulting in) and is left out.
//!
//! Beyond the actor processes the machine has room for, `magail bench load` with N clients
//! (valid episodes only) stands in for N actors: its figure is episodes acknowledged by the
//! learner per second × frames per episode, i.e. how fast the learner's ingest path decodes,
//! validates and answers episodes (most are answered QUEUE_FULL once the batch is full).

use crate::measure::{Figure, Machine, machine};
use crate::service::ActingPrecisionArg;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Debug, Clone, clap::Args)]
pub struct PipelineArgs {
    /// Configuration preset of every setup.
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// GAIL iterations per setup; the first is a warm-up, each later one gives one
    /// collection time.
    #[arg(long, default_value_t = 5)]
    pub iterations: usize,
    /// Actor process counts to launch (one `magail launch` each).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub actors: Vec<usize>,
    /// Arithmetic the launched actors act in (`magail launch --actor-precision`).
    #[arg(long, value_enum, default_value_t = ActingPrecisionArg::F64)]
    pub actor_precision: ActingPrecisionArg,
    /// Load-generator client counts standing in for more actors (`magail bench load`, valid
    /// episodes only); none by default.
    #[arg(long, value_delimiter = ',')]
    pub load_clients: Vec<usize>,
    /// Seconds each load-generator run streams.
    #[arg(long, default_value_t = 20)]
    pub load_seconds: u64,
    /// Also write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl Default for PipelineArgs {
    fn default() -> Self {
        PipelineArgs {
            preset: "quick".into(),
            iterations: 5,
            actors: vec![1, 2],
            actor_precision: ActingPrecisionArg::F64,
            load_clients: Vec::new(),
            load_seconds: 20,
            json: None,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct PipelineSetup {
    /// `in-process`, `launch --actors N`, or `load --clients N`.
    pub setup: String,
    pub frames_per_iteration: f64,
    pub frames_per_sec: Figure,
    /// frames/s (median) / the in-process median of the same run.
    pub ratio_to_in_process: f64,
}

#[derive(Debug, Serialize)]
pub struct PipelineReport {
    pub machine: Machine,
    pub preset: String,
    pub iterations: usize,
    /// What the launched actors act in.
    pub actor_precision: &'static str,
    pub loadavg_before: String,
    pub loadavg_after: String,
    pub setups: Vec<PipelineSetup>,
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn run_child(exe: &Path, args: &[String], what: &str) -> Result<()> {
    eprintln!("bench pipeline: {what}: magail {}", args.join(" "));
    let out = Command::new(exe)
        .args(args)
        .output()
        .with_context(|| format!("cannot start {what}"))?;
    if !out.status.success() {
        bail!(
            "{what} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .rev()
                .take(5)
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
    Ok(())
}

/// (frames, collection seconds) of every iteration after the first, from `metrics.jsonl`.
fn collection_times(run_dir: &Path) -> Result<Vec<(f64, f64)>> {
    let path = run_dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for (k, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}: line {} is not JSON", path.display(), k + 1))?;
        let num = |key: &str| v.get(key).and_then(serde_json::Value::as_f64);
        let (Some(eps), Some(mean), Some(secs)) = (
            num("episodes"),
            num("mean_episode_frames"),
            num("rollout_seconds"),
        ) else {
            bail!(
                "{}: line {} lacks the iteration figures",
                path.display(),
                k + 1
            );
        };
        if k > 0 && secs > 0.0 {
            out.push((eps * mean, secs));
        }
    }
    if out.is_empty() {
        bail!(
            "{} has no timed iteration (need at least 2)",
            path.display()
        );
    }
    Ok(out)
}

fn setup_of(name: String, times: &[(f64, f64)]) -> PipelineSetup {
    let frames = times.iter().map(|t| t.0).sum::<f64>() / times.len() as f64;
    PipelineSetup {
        setup: name,
        frames_per_iteration: frames,
        frames_per_sec: Figure::from_samples(
            "frames/s",
            "frames/s",
            times.iter().map(|(f, s)| f / s).collect(),
        ),
        ratio_to_in_process: f64::NAN,
    }
}

pub fn bench(args: &PipelineArgs) -> Result<PipelineReport> {
    if args.iterations < 2 {
        bail!("--iterations must be at least 2 (the first one is a warm-up)");
    }
    if args.actors.iter().any(|&a| a == 0 || a > 16) {
        bail!("--actors must be within 1..=16");
    }
    let cfg = crate::config::load(&args.preset, None)?;
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let dir = std::env::temp_dir().join(format!("magail-bench-pipeline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let result = run_setups(args, &exe, &dir, cfg.sim.episode_frames);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_setups(
    args: &PipelineArgs,
    exe: &Path,
    dir: &Path,
    episode_frames: usize,
) -> Result<PipelineReport> {
    let config = dir.join("pipeline.toml");
    std::fs::write(&config, "[bc]\nepochs = 1\n")
        .with_context(|| format!("cannot write {}", config.display()))?;
    let common = |run_dir: &PathBuf| -> Vec<String> {
        vec![
            "--preset".into(),
            args.preset.clone(),
            "--config".into(),
            config.display().to_string(),
            "--iterations".into(),
            args.iterations.to_string(),
            "--run-dir".into(),
            run_dir.display().to_string(),
        ]
    };
    let loadavg_before = loadavg();
    let mut setups = Vec::new();
    let run_dir = dir.join("in-process");
    let mut a = vec!["--log".into(), "warn".into(), "train".into()];
    a.extend(common(&run_dir));
    run_child(exe, &a, "in-process training")?;
    setups.push(setup_of("in-process".into(), &collection_times(&run_dir)?));
    for &k in &args.actors {
        let run_dir = dir.join(format!("launch-{k}"));
        let mut a = vec![
            "--log".into(),
            "warn".into(),
            "launch".into(),
            "--actors".into(),
            k.to_string(),
            "--actor-precision".into(),
            magail_actor::client::ActingPrecision::from(args.actor_precision)
                .name()
                .into(),
        ];
        a.extend(common(&run_dir));
        run_child(exe, &a, &format!("launch with {k} actor(s)"))?;
        setups.push(setup_of(
            format!("launch --actors {k}"),
            &collection_times(&run_dir)?,
        ));
    }
    for &c in &args.load_clients {
        let json = dir.join(format!("load-{c}.json"));
        let a: Vec<String> = vec![
            "--log".into(),
            "warn".into(),
            "bench".into(),
            "load".into(),
            "--clients".into(),
            c.to_string(),
            "--seconds".into(),
            args.load_seconds.to_string(),
            "--invalid-every".into(),
            "0".into(),
            "--preset".into(),
            args.preset.clone(),
            "--config".into(),
            config.display().to_string(),
            "--json".into(),
            json.display().to_string(),
        ];
        run_child(exe, &a, &format!("load generator with {c} clients"))?;
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&json)
                .with_context(|| format!("cannot read {}", json.display()))?,
        )?;
        let acked = v["accepted"].as_f64().unwrap_or(0.0)
            + v["rejected"]
                .as_object()
                .map_or(0.0, |m| m.values().filter_map(|x| x.as_f64()).sum());
        let secs = v["seconds"].as_f64().unwrap_or(0.0).max(1e-9);
        let fps = acked * episode_frames as f64 / secs;
        setups.push(PipelineSetup {
            setup: format!("load --clients {c}"),
            frames_per_iteration: f64::NAN,
            frames_per_sec: Figure::from_samples("frames/s", "frames/s", vec![fps]),
            ratio_to_in_process: f64::NAN,
        });
    }
    let base = setups[0].frames_per_sec.median;
    for s in &mut setups {
        s.ratio_to_in_process = s.frames_per_sec.median / base;
    }
    Ok(PipelineReport {
        machine: machine(),
        preset: args.preset.clone(),
        iterations: args.iterations,
        actor_precision: magail_actor::client::ActingPrecision::from(args.actor_precision).name(),
        loadavg_before,
        loadavg_after: loadavg(),
        setups,
    })
}

pub fn print(r: &PipelineReport) {
    println!(
        "machine: {} cores, {}\npipeline, preset {}, [bc] epochs = 1, {} iterations (first left out), actors acting in {}; load average before {} / after {}:",
        r.machine.cores,
        r.machine.cpu,
        r.preset,
        r.iterations,
        r.actor_precision,
        r.loadavg_before,
        r.loadavg_after
    );
    for s in &r.setups {
        let f = &s.frames_per_sec;
        println!(
            "  {:<22} {:>10.0} frames/s (min {:.0}, max {:.0}, {} samples); ratio to in-process {:.2}",
            s.setup, f.median, f.min, f.max, f.repeats, s.ratio_to_in_process
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collection_times_skip_the_warm_up_and_need_the_figures() {
        let dir = tempfile::tempdir().expect("tmp");
        let line = |secs: f64| {
            format!("{{\"episodes\":4,\"mean_episode_frames\":100.0,\"rollout_seconds\":{secs}}}\n")
        };
        std::fs::write(
            dir.path().join("metrics.jsonl"),
            format!("{}{}{}", line(9.0), line(0.5), line(0.25)),
        )
        .expect("write");
        let t = collection_times(dir.path()).expect("times");
        assert_eq!(t, vec![(400.0, 0.5), (400.0, 0.25)]);
        let s = setup_of("x".into(), &t);
        assert_eq!(
            (s.frames_per_sec.median, s.frames_per_sec.min),
            (1200.0, 800.0)
        );
        std::fs::write(dir.path().join("metrics.jsonl"), line(1.0)).expect("write");
        assert!(
            collection_times(dir.path()).is_err(),
            "one iteration is only the warm-up"
        );
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"episodes\":4}\n{}\n").expect("write");
        assert!(collection_times(dir.path()).is_err());
    }
}

//! `magail demos generate | inspect`.

use crate::config::RunConfig;
use crate::term::Bar;
use anyhow::{Context, Result};
use magail_sim::Style;
use magail_sim::demo::{DemoSet, generate, style_stats};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Subcommand)]
pub enum DemosCommand {
    /// Record demonstrations of the three scripted experts into a demo file.
    Generate {
        /// Output file.
        #[arg(long, short, default_value = "runs/demos.bin")]
        out: PathBuf,
        /// Configuration preset (`tiny`, `quick`, `paper`).
        #[arg(long, default_value = "quick")]
        preset: String,
        /// TOML file overriding preset values.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Demos per expert style (overrides the config).
        #[arg(long)]
        per_style: Option<usize>,
        /// Frames per demo (overrides the config).
        #[arg(long)]
        frames: Option<usize>,
        /// Track layout (overrides the config): circuit, oval, technical, generated:SEED, tight:SEED.
        #[arg(long)]
        layout: Option<String>,
        /// Base seed; demo seeds are derived from it and never collide with evaluation seeds.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print per-expert statistics of a demo file.
    Inspect {
        file: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: DemosCommand) -> Result<()> {
    match cmd {
        DemosCommand::Generate {
            out,
            preset,
            config,
            per_style,
            frames,
            layout,
            seed,
        } => {
            let mut cfg = crate::config::load(&preset, config.as_deref())?;
            if let Some(n) = per_style {
                cfg.demos_per_style = n;
            }
            if let Some(n) = frames {
                cfg.sim.episode_frames = n;
            }
            if let Some(l) = layout {
                cfg.sim.set_layout(&l);
            }
            cfg.sim.validate()?;
            generate_to(&cfg, seed, &out)
        }
        DemosCommand::Inspect { file, json } => {
            let set = DemoSet::load(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&style_stats(&set))?);
            } else {
                print_stats(&set, &file);
            }
            Ok(())
        }
    }
}

/// Generates the configured demo set and writes it atomically to `out`.
pub fn generate_to(cfg: &RunConfig, seed: u64, out: &Path) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let total = cfg.demos_per_style * Style::ALL.len();
    let bar = Bar::new();
    bar.stage("recording expert demos", total as u64);
    let started = std::time::Instant::now();
    let set = generate(&cfg.sim, &Style::ALL, cfg.demos_per_style, seed, |n| {
        bar.handle().set_position(n as u64)
    })?;
    drop(bar);
    set.save(out)?;
    let frames: usize = set.episodes.iter().map(|e| e.frames()).sum();
    tracing::info!(
        file = %out.display(),
        demos = set.episodes.len(),
        frames,
        seconds = started.elapsed().as_secs_f64(),
        "wrote {} demos ({} frames) to {}",
        set.episodes.len(),
        frames,
        out.display()
    );
    Ok(())
}

/// Prints the per-style statistics table.
pub fn print_stats(set: &DemoSet, file: &Path) {
    let sim = &set.meta.sim;
    println!(
        "{}: {} demos, layout {}, {} lanes, {} traffic cars, {} frames per demo at 10 Hz",
        file.display(),
        set.episodes.len(),
        sim.all_layouts().collect::<Vec<_>>().join(" + "),
        sim.lanes,
        sim.traffic_cars,
        sim.episode_frames
    );
    println!(
        "{:<11} {:>5} {:>7} {:>10} {:>9} {:>8} {:>9} {:>6} {:>5} {:>8} {:>7} {:>22}",
        "expert",
        "demos",
        "frames",
        "mean km/h",
        "p95 km/h",
        "lc/demo",
        "ovt/demo",
        "hardbr",
        "coll",
        "offroad",
        "yields",
        "with lc/ovt/turn/merge"
    );
    for s in style_stats(set) {
        println!(
            "{:<11} {:>5} {:>7} {:>10.1} {:>9.1} {:>8.2} {:>9.2} {:>6} {:>5} {:>8} {:>7} {:>22}",
            s.style,
            s.demos,
            s.frames,
            s.mean_speed * 3.6,
            s.p95_speed * 3.6,
            s.lane_changes_per_demo,
            s.overtakes_per_demo,
            s.hard_brakes,
            s.collisions,
            s.offroad_frames,
            s.merge_yields,
            format!(
                "{}/{}/{}/{}",
                s.demos_with_lane_change,
                s.demos_with_overtake,
                s.demos_with_turn,
                s.demos_with_merge
            ),
        );
    }
    println!(
        "(lc = lane changes, ovt = overtakes, hardbr = frames braking harder than 3 m/s², yields = ramp cars let in ahead in lane 0)"
    );
}

//! Does acting in f32 drive differently from acting in f64 with the *same* weights? Loads a
//! run's checkpoint (default: its last iteration), rounds the policy to f32 the way an
//! `magail actor --precision f32` loads a snapshot, and evaluates both on the run's held-out
//! seeds with the run's action mode, then rolls both out on the same seeds with sampled
//! actions (as training rollouts do) and reports where their actions first part.
//!
//!     cargo run --release -p magail-bench --example acting_precision RUN_DIR [ITERATION]

use magail_actor::{Agent, RolloutOptions, rollout_parallel};
use magail_learner::checkpoint::{checkpoint_path, decode};
use magail_learner::config::TrainConfig;
use magail_learner::eval::{eval_seeds, evaluate, expert_frames};
use magail_model::Policy;
use magail_model::snapshot::Snapshot;
use std::path::PathBuf;
use std::sync::Arc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .ok_or("usage: acting_precision RUN_DIR [ITERATION]")?,
    );
    let cfg: TrainConfig = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)?;
    let iteration = match args.next() {
        Some(s) => s.parse()?,
        None => cfg.gail.iterations,
    };
    let state = decode(&std::fs::read(checkpoint_path(&dir, iteration))?, &cfg)?;
    let p64 = &state.policy;
    let p32: Policy<f32> = Snapshot::from_bytes(
        &Snapshot::from_policy(p64, state.version)
            .into_f32()
            .to_bytes()?,
    )?
    .load_policy()?;
    let tracks = Arc::new(cfg.sim.build_tracks()?);
    let seeds = eval_seeds(cfg.seed, cfg.eval_episodes);
    let reference = expert_frames(&cfg.sim, &tracks, &seeds)?;
    println!(
        "{} iteration {iteration}, {} held-out seeds, actions {:?}",
        dir.display(),
        seeds.len(),
        cfg.eval_actions
    );
    let e64 = evaluate(
        "f64",
        Agent::Policy(p64),
        cfg.eval_actions,
        &cfg.sim,
        &tracks,
        &seeds,
        &reference,
    )?;
    let e32 = evaluate(
        "f32",
        Agent::Policy(&p32),
        cfg.eval_actions,
        &cfg.sim,
        &tracks,
        &seeds,
        &reference,
    )?;
    for e in [&e64, &e32] {
        let m = &e.emergent;
        println!(
            "  {}: {:.3} km, off-road {:.2}, collisions {:.2}, lane changes {:.2}, hard brakes {:.2}",
            e.agent, m.distance_km, m.offroad_frames, m.collisions, m.lane_changes, m.hard_brakes
        );
    }
    // Training-style rollouts (sampled, one noise seed) of both, frame by frame.
    let opts = RolloutOptions {
        lockstep: 4,
        stochastic: true,
        noise_seed: cfg.seed ^ 0x5EED,
        version: state.version,
        codes: 0,
    };
    let r64 = rollout_parallel(Agent::Policy(p64), &cfg.sim, &tracks, &seeds, &opts)?;
    let r32 = rollout_parallel(Agent::Policy(&p32), &cfg.sim, &tracks, &seeds, &opts)?;
    let (mut first, mut same_len, mut max_early) = (Vec::new(), 0, 0.0_f32);
    for (a, b) in r64.iter().zip(&r32) {
        let n = a.frames().min(b.frames());
        let part = (0..n)
            .find(|&t| (0..3).any(|i| (a.actions[t * 3 + i] - b.actions[t * 3 + i]).abs() > 1e-3));
        for t in 0..n.min(20) {
            for i in 0..3 {
                max_early = max_early.max((a.actions[t * 3 + i] - b.actions[t * 3 + i]).abs());
            }
        }
        first.push(part.map_or(n, |t| t));
        same_len += usize::from(a.frames() == b.frames());
    }
    first.sort_unstable();
    let offroad = |r: &[magail_actor::Trajectory]| {
        r.iter()
            .map(|t| t.info.iter().map(|f| f.offroad as f64).sum::<f64>())
            .sum::<f64>()
            / r.len().max(1) as f64
    };
    println!(
        "  sampled rollouts: actions part (> 1e-3) at frame {:?} (median {}); largest difference in the first 20 frames {:.2e}; {} of {} episodes equally long; off-road frames f64 {:.2}, f32 {:.2}",
        first,
        first[first.len() / 2],
        max_early,
        same_len,
        seeds.len(),
        offroad(&r64),
        offroad(&r32)
    );
    Ok(())
}

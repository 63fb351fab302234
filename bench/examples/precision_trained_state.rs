//! Does f32 change what one GAIL iteration does to a *trained* policy? Loads a run's BC
//! checkpoint (`ckpt-000000`, with the run's config and demos), rolls out the iteration's
//! batch once, then runs the same `gail_update` from the same state in f64 and in f32 — with
//! the configured BC steps and without — and compares the parameter steps (cosine, norm
//! ratio, largest difference), the TRPO decisions and the policy's log σ. The critic and the
//! rewards are f64 in both, so every difference comes from the f32 value fit, TRPO passes and
//! BC steps.
//!
//!     cargo run --release -p magail-bench --example precision_trained_state RUN_DIR

use magail_actor::{Agent, rollout_parallel};
use magail_learner::checkpoint::{checkpoint_path, decode};
use magail_learner::config::{Precision, TrainConfig};
use magail_learner::data::ExpertData;
use magail_learner::gail::{GailState, gail_update, rollout_options, train_seeds};
use magail_model::params::ModuleExt;
use magail_model::policy::GaussianPolicy;
use magail_sim::demo::DemoSet;
use std::path::PathBuf;
use std::sync::Arc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or("usage: precision_trained_state RUN_DIR")?,
    );
    let cfg: TrainConfig = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)?;
    let state = decode(&std::fs::read(checkpoint_path(&dir, 0))?, &cfg)?;
    let data = ExpertData::from_demos(&DemoSet::load(&dir.join("demos.bin"))?);
    let tracks = Arc::new(cfg.sim.build_tracks()?);
    let seeds = train_seeds(cfg.seed, state.iteration, cfg.gail.batch_episodes);
    let trajs = rollout_parallel(
        Agent::Policy(&state.policy),
        &cfg.sim,
        &tracks,
        &seeds,
        &rollout_options(&state, &cfg),
    )?;
    let theta0 = state.policy.flat_params();
    println!(
        "{}: {} parameters, log σ {:?}, {} episodes ({} frames)",
        dir.display(),
        theta0.len(),
        state
            .policy
            .log_std()
            .iter()
            .map(|v| (v * 1e3).round() / 1e3)
            .collect::<Vec<_>>(),
        trajs.len(),
        trajs.iter().map(|t| t.frames()).sum::<usize>()
    );
    for bc_steps in [Some(0), cfg.gail.bc_steps] {
        let run = |precision: Precision| {
            let mut c = cfg.clone();
            c.learner.precision = Some(precision);
            c.gail.bc_steps = bc_steps;
            let mut s: GailState = state.clone();
            let stats = gail_update(&mut s, &data, &c, &trajs);
            (s.policy.flat_params(), stats)
        };
        let (t64, s64) = run(Precision::F64);
        let (t32, s32) = run(Precision::F32);
        let (mut dot, mut n64, mut n32, mut diff) = (0.0, 0.0, 0.0, 0.0_f64);
        for ((a, b), o) in t64.iter().zip(&t32).zip(&theta0) {
            dot += (a - o) * (b - o);
            n64 += (a - o) * (a - o);
            n32 += (b - o) * (b - o);
            diff = diff.max((a - b).abs());
        }
        println!(
            "bc_steps {:?}: step cosine {:.4}, |step f32| / |step f64| {:.4}, max |θ32 − θ64| {:.2e}",
            bc_steps.unwrap_or(0),
            dot / (n64 * n32).sqrt(),
            (n32 / n64).sqrt(),
            diff
        );
        for (name, s) in [("f64", &s64), ("f32", &s32)] {
            println!(
                "  {name}: TRPO accepted {} KL {:.5} backtracks {} CG {} surrogate gain {:.5}; value loss {:.3}; BC NLL {:?}",
                s.trpo.accepted,
                s.trpo.kl,
                s.trpo.backtracks,
                s.trpo.cg_iterations,
                s.trpo.surrogate_gain,
                s.value_loss,
                s.bc_nll.map(|v| (v * 1e4).round() / 1e4)
            );
        }
    }
    Ok(())
}

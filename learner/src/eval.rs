//! Evaluation on held-out seeds: KL divergences of the emergent distributions against the
//! experts driving the same seeds, and emergent behaviour metrics (DESIGN.md §7).

use magail_actor::{Agent, RolloutError, RolloutOptions, rollout_parallel};
use magail_model::Real;
use magail_sim::demo::{eval_seed, record_episode};
use magail_sim::metrics::{Emergent, Quantity, Series, emergent_kl};
use magail_sim::{FrameInfo, SimConfig, Style, Track};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;

/// The evaluation of one agent.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub agent: String,
    pub episodes: usize,
    /// KL(expert ‖ agent) per quantity (speed, accel, turn_rate, jerk, ittc).
    pub kl: BTreeMap<String, f64>,
    /// Mean emergent metrics per trajectory.
    pub emergent: Emergent,
}

/// The experts' own trajectories on the evaluation seeds (all three styles on every seed).
pub fn expert_frames(
    sim: &SimConfig,
    track: &Arc<Track>,
    seeds: &[u64],
) -> Result<Vec<Vec<FrameInfo>>, magail_sim::SimError> {
    let mut out = Vec::with_capacity(seeds.len() * 3);
    for &seed in seeds {
        for style in Style::ALL {
            out.push(record_episode(sim, track, style, seed)?.info);
        }
    }
    Ok(out)
}

/// Evaluation seeds: disjoint from every demo seed by construction.
pub fn eval_seeds(base: u64, n: usize) -> Vec<u64> {
    (0..n).map(|i| eval_seed(base, i)).collect()
}

/// Scores trajectories against the expert reference.
pub fn score(agent: &str, frames: &[Vec<FrameInfo>], expert: &[Vec<FrameInfo>]) -> EvalReport {
    let model_series: Vec<Series> = frames.iter().map(|f| Series::of(f)).collect();
    let expert_series: Vec<Series> = expert.iter().map(|f| Series::of(f)).collect();
    let kl = Quantity::ALL
        .iter()
        .map(|q| {
            (
                q.name().to_string(),
                emergent_kl(*q, &expert_series, &model_series).unwrap_or(f64::NAN),
            )
        })
        .collect();
    let emergent = Emergent::mean(&frames.iter().map(|f| Emergent::of(f)).collect::<Vec<_>>());
    EvalReport {
        agent: agent.to_string(),
        episodes: frames.len(),
        kl,
        emergent,
    }
}

/// Rolls `agent` out on `seeds` and scores it. Neural policies act with their mean action (the
/// learned behaviour, without the exploration noise TRPO needs); the SG and MR baselines are
/// generative models of the action and are sampled, with a fixed noise seed.
pub fn evaluate<T: Real>(
    name: &str,
    agent: Agent<'_, T>,
    sim: &SimConfig,
    track: &Arc<Track>,
    seeds: &[u64],
    expert: &[Vec<FrameInfo>],
) -> Result<EvalReport, RolloutError> {
    evaluate_counted(name, agent, sim, track, seeds, expert).map(|(r, _)| r)
}

/// [`evaluate`], also returning the number of frames simulated.
pub fn evaluate_counted<T: Real>(
    name: &str,
    agent: Agent<'_, T>,
    sim: &SimConfig,
    track: &Arc<Track>,
    seeds: &[u64],
    expert: &[Vec<FrameInfo>],
) -> Result<(EvalReport, u64), RolloutError> {
    // Neural policies act with their mean action (the learned behaviour without TRPO's
    // exploration noise); SG and MR are generative models of the action and are sampled.
    let stochastic = !matches!(agent, Agent::Policy(_));
    let opts = RolloutOptions {
        lockstep: 4,
        stochastic,
        noise_seed: 0xE7A1,
        version: 0,
        codes: 0,
    };
    let trajs = rollout_parallel(agent, sim, track, seeds, &opts)?;
    let frames: Vec<Vec<FrameInfo>> = trajs.into_iter().map(|t| t.info).collect();
    let n = frames.iter().map(|f| f.len() as u64).sum();
    Ok((score(name, &frames, expert), n))
}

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

/// Named evaluation scenarios: the default world and held-out variants, so generalisation
/// can be measured with the same seeds.
pub const SCENARIOS: [(&str, &str); 5] = [
    (
        "default",
        "the training world: circuit layout, 20 traffic cars",
    ),
    ("oval", "another layout (oval), same traffic"),
    ("technical", "another layout with tighter corners"),
    ("dense", "the circuit with 40 traffic cars"),
    (
        "fast-traffic",
        "the circuit with traffic at 80-100% of the limit",
    ),
];

/// The simulator config of scenario `name`, derived from the training world `base`.
pub fn scenario(base: &SimConfig, name: &str) -> Result<SimConfig, String> {
    let mut s = base.clone();
    match name {
        "default" => {}
        "oval" | "technical" => s.layout = name.to_string(),
        "dense" => s.traffic_cars = 40,
        "fast-traffic" => {
            s.traffic_speed_min = 0.8;
            s.traffic_speed_max = 1.0;
        }
        _ => {
            return Err(format!(
                "unknown scenario {name:?}; known scenarios: {}",
                SCENARIOS.map(|s| s.0).join(", ")
            ));
        }
    }
    s.validate().map_err(|e| e.to_string())?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_sim::env::FrameInfo as F;

    #[test]
    fn scenarios_change_only_what_they_name() {
        let base = SimConfig::default();
        assert_eq!(scenario(&base, "default").expect("default"), base);
        assert_eq!(scenario(&base, "dense").expect("dense").traffic_cars, 40);
        assert_eq!(scenario(&base, "oval").expect("oval").layout, "oval");
        let e = scenario(&base, "mars").expect_err("unknown");
        assert!(e.contains("mars") && e.contains("dense"), "{e}");
    }

    #[test]
    fn kl_grows_when_the_distribution_moves_and_metrics_are_per_trajectory() {
        let frames: Vec<Vec<F>> = (0..3)
            .map(|k| {
                (0..50)
                    .map(|t| F {
                        speed: 20.0 + (t % 7) as f32 * 0.3 + k as f32,
                        distance: t as f32 * 2.0,
                        leader_gap: 200.0,
                        ..F::default()
                    })
                    .collect()
            })
            .collect();
        let r = score("x", &frames, &frames);
        let faster: Vec<Vec<F>> = frames
            .iter()
            .map(|ep| {
                ep.iter()
                    .map(|f| F {
                        speed: f.speed + 15.0,
                        ..*f
                    })
                    .collect()
            })
            .collect();
        let other = score("y", &faster, &frames);
        for (q, v) in &r.kl {
            assert!(v.is_finite() && *v >= 0.0, "{q}: {v}");
        }
        // Same samples: only the add-one prior separates the histograms; shifted speeds
        // land in bins the reference never visits.
        assert!(
            other.kl["speed"] > r.kl["speed"] + 2.0,
            "{:?} vs {:?}",
            other.kl,
            r.kl
        );
        assert!((r.emergent.distance_km - 0.098).abs() < 1e-9);
        assert_eq!(r.episodes, 3);
    }
}

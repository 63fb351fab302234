//! Evaluation on held-out seeds: KL divergences of the emergent distributions against the
//! experts driving the same seeds, and emergent behaviour metrics (docs/design.md §7).

pub use crate::config::EvalActions;
use magail_actor::{Agent, RolloutError, RolloutOptions, rollout_parallel};
use magail_model::Real;
use magail_sim::metrics::Emergent;
use magail_sim::{FrameInfo, SimConfig, Tracks};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Whatever a snapshot holds, ready to act: a neural policy, or one of the registered
/// baselines.
#[derive(Debug)]
pub enum LoadedAgent {
    Policy(Box<magail_model::Policy<f64>>),
    Baseline(Box<dyn magail_model::baselines::FrameBaseline>),
}

impl LoadedAgent {
    /// Loads the model a snapshot describes, by its kind.
    pub fn from_snapshot(
        snap: &magail_model::snapshot::Snapshot,
    ) -> Result<LoadedAgent, magail_model::snapshot::SnapshotError> {
        Ok(match magail_model::baselines::load(snap) {
            Some(baseline) => LoadedAgent::Baseline(baseline?),
            None => LoadedAgent::Policy(Box::new(snap.load_policy()?)),
        })
    }

    pub fn agent(&self) -> Agent<'_, f64> {
        match self {
            LoadedAgent::Policy(p) => Agent::Policy(p),
            LoadedAgent::Baseline(b) => Agent::Baseline(&**b),
        }
    }
}

/// The evaluation of one agent.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub agent: String,
    pub episodes: usize,
    /// KL(expert ‖ agent) per quantity (speed, accel, turn_rate, jerk, ittc).
    pub kl: BTreeMap<String, f64>,
    /// Mean emergent metrics per trajectory.
    pub emergent: Emergent,
}

// The evaluation protocol itself lives in the simulator crate, so the Python package scores
// by the same code without the learner's dependencies.
pub use magail_sim::demo::{eval_seeds, expert_frames};

/// Scores trajectories against the expert reference.
pub fn score<F: AsRef<[FrameInfo]>>(
    agent: &str,
    frames: &[F],
    expert: &[Vec<FrameInfo>],
) -> EvalReport {
    let s = magail_sim::metrics::score(frames, expert);
    EvalReport {
        agent: agent.to_string(),
        episodes: frames.len(),
        kl: s.kl,
        emergent: s.emergent,
    }
}

/// Rolls `agent` out on `seeds`, acting as `actions` says (the same mode for every kind of
/// agent), and scores it.
pub fn evaluate<T: Real>(
    name: &str,
    agent: Agent<'_, T>,
    actions: EvalActions,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
    expert: &[Vec<FrameInfo>],
) -> Result<EvalReport, RolloutError> {
    evaluate_counted(name, agent, actions, sim, track, seeds, expert).map(|(r, _)| r)
}

/// [`evaluate`], also returning the number of frames simulated.
pub fn evaluate_counted<T: Real>(
    name: &str,
    agent: Agent<'_, T>,
    actions: EvalActions,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
    expert: &[Vec<FrameInfo>],
) -> Result<(EvalReport, u64), RolloutError> {
    let (report, episodes) = evaluate_episodes(name, agent, actions, sim, track, seeds, expert)?;
    let n = episodes.iter().map(|e| e.info.len() as u64).sum();
    Ok((report, n))
}

/// [`evaluate`], also returning what happened in every frame of every episode (for figures and
/// for `RUN_DIR/eval-frames.csv`).
pub fn evaluate_episodes<T: Real>(
    name: &str,
    agent: Agent<'_, T>,
    actions: EvalActions,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
    expert: &[Vec<FrameInfo>],
) -> Result<(EvalReport, Vec<EvalEpisode>), RolloutError> {
    let opts = RolloutOptions {
        lockstep: 4,
        stochastic: actions == EvalActions::Sampled,
        noise_seed: 0xE7A1,
        version: 0,
        codes: 0,
    };
    let trajs = rollout_parallel(agent, sim, track, seeds, &opts)?;
    let episodes: Vec<EvalEpisode> = trajs
        .into_iter()
        .map(|t| EvalEpisode {
            seed: t.seed,
            actions: t
                .actions
                .chunks_exact(3)
                .map(|a| [a[0], a[1], a[2]])
                .collect(),
            info: t.info,
        })
        .collect();
    Ok((score(name, &episodes, expert), episodes))
}

/// One evaluated episode: the action chosen in every frame (before clamping into the
/// simulator's ranges) and what it led to.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalEpisode {
    pub seed: u64,
    pub actions: Vec<[f32; 3]>,
    pub info: Vec<FrameInfo>,
}

impl AsRef<[FrameInfo]> for EvalEpisode {
    fn as_ref(&self) -> &[FrameInfo] {
        &self.info
    }
}

/// The header of an evaluation-frames CSV file.
fn frames_csv_header() -> String {
    let mut h = vec!["episode", "seed", "frame", "steer", "accel", "brake"];
    h.extend(FrameInfo::NAMES);
    h.join(",")
}

/// Writes episodes as CSV, one row per frame; `f32` values are printed in their shortest
/// form that reads back exactly.
pub fn write_frames_csv(episodes: &[EvalEpisode]) -> String {
    use std::fmt::Write as _;
    let mut out = frames_csv_header();
    out.push('\n');
    for (e, ep) in episodes.iter().enumerate() {
        for (t, (a, info)) in ep.actions.iter().zip(&ep.info).enumerate() {
            let _ = write!(out, "{e},{},{t}", ep.seed);
            for v in a.iter().chain(info.to_array().iter()) {
                let _ = write!(out, ",{v}");
            }
            out.push('\n');
        }
    }
    out
}

/// Reads what [`write_frames_csv`] wrote; a malformed file is an error naming the line.
pub fn read_frames_csv(text: &str) -> Result<Vec<EvalEpisode>, String> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h == frames_csv_header() => {}
        _ => return Err("line 1: not an evaluation-frames header".into()),
    }
    let width = 6 + magail_sim::env::N_INFO;
    let mut out: Vec<EvalEpisode> = Vec::new();
    for (i, line) in lines {
        let cols: Vec<&str> = line.split(',').collect();
        if cols.len() != width {
            return Err(format!(
                "line {}: {} columns, expected {width}",
                i + 1,
                cols.len()
            ));
        }
        let bad = |what: &str| format!("line {}: bad {what}", i + 1);
        let episode: usize = cols[0].parse().map_err(|_| bad("episode"))?;
        let seed: u64 = cols[1].parse().map_err(|_| bad("seed"))?;
        let frame: usize = cols[2].parse().map_err(|_| bad("frame"))?;
        let mut vals = [0f32; 3 + magail_sim::env::N_INFO];
        for (v, c) in vals.iter_mut().zip(&cols[3..]) {
            *v = c.parse().map_err(|_| bad("number"))?;
        }
        if episode == out.len() {
            out.push(EvalEpisode {
                seed,
                actions: Vec::new(),
                info: Vec::new(),
            });
        }
        let last = out.len().checked_sub(1);
        let ep = match out.get_mut(episode) {
            Some(ep) if Some(episode) == last && ep.seed == seed && ep.info.len() == frame => ep,
            _ => return Err(format!("line {}: episodes or frames out of order", i + 1)),
        };
        ep.actions.push([vals[0], vals[1], vals[2]]);
        let mut info = [0f32; magail_sim::env::N_INFO];
        info.copy_from_slice(&vals[3..]);
        ep.info.push(FrameInfo::from_array(&info));
    }
    Ok(out)
}

/// Named evaluation scenarios: the default world and held-out variants, so generalisation
/// can be measured with the same seeds.
pub use magail_sim::scenario::{SCENARIOS, World, describe as describe_world, scenario};

#[cfg(test)]
mod tests {
    use super::*;
    use magail_sim::env::FrameInfo as F;

    #[test]
    fn frames_csv_round_trips_exactly_and_names_bad_lines() {
        let ep = |seed: u64, n: usize| EvalEpisode {
            seed,
            actions: (0..n).map(|t| [0.1 * t as f32, 1.0 / 3.0, -0.0]).collect(),
            info: (0..n)
                .map(|t| F {
                    speed: 17.123_457 + t as f32,
                    x: -1e-7,
                    distance: 3.0e5,
                    ..F::default()
                })
                .collect(),
        };
        let eps = vec![ep(7, 3), ep(u64::MAX, 2)];
        let text = write_frames_csv(&eps);
        assert_eq!(read_frames_csv(&text).expect("read"), eps);
        let broken = text.replacen("17.123457", "fast", 1);
        let e = read_frames_csv(&broken).expect_err("bad number");
        assert!(e.contains("line 2"), "{e}");
        let short: String = text
            .lines()
            .take(3)
            .map(|l| format!("{l}\n"))
            .collect::<String>()
            + "1,2,3\n";
        assert!(
            read_frames_csv(&short)
                .expect_err("short")
                .contains("line 4")
        );
        assert!(read_frames_csv("a,b\n").is_err());
    }

    /// One action mode for every kind of agent: with `Mean` the static Gaussian drives its
    /// constant mean action and a neural policy its μ; with `Sampled` both vary around them.
    #[test]
    fn every_agent_acts_in_the_one_action_mode() {
        use magail_model::baselines::StaticGaussian;
        use magail_model::config::ModelConfig;
        use magail_model::nets::Policy;
        use nalgebra::DMatrix;
        let sim = SimConfig {
            episode_frames: 40,
            ..SimConfig::default()
        };
        let track = Arc::new(sim.build_tracks().expect("track"));
        let seeds = eval_seeds(1, 2);
        let reference = expert_frames(&sim, &track, &seeds).expect("reference");
        let actions_of = |agent: Agent<'_, f64>, mode: EvalActions| {
            let (_, eps) = evaluate_episodes("a", agent, mode, &sim, &track, &seeds, &reference)
                .expect("evaluate");
            eps.into_iter()
                .flat_map(|e| e.actions)
                .collect::<Vec<[f32; 3]>>()
        };
        let acts = DMatrix::from_fn(3, 50, |i, j| 0.1 * ((i * 7 + j * 3) % 11) as f64);
        let sg = StaticGaussian::fit(&acts, 1e-6).expect("fit");
        let policy = Policy::<f64>::new(&ModelConfig::tiny());
        let varies = |a: &[[f32; 3]]| a.iter().any(|x| x != &a[0]);
        let sg_mean = actions_of(Agent::Baseline(&sg), EvalActions::Mean);
        assert!(!varies(&sg_mean), "SG's mean action is one constant action");
        assert!(varies(&actions_of(
            Agent::Baseline(&sg),
            EvalActions::Sampled
        )));
        let mean = actions_of(Agent::Policy(&policy), EvalActions::Mean);
        let sampled = actions_of(Agent::Policy(&policy), EvalActions::Sampled);
        assert_ne!(mean, sampled, "a sampled policy does not drive its means");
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

//! Whole-episode rollouts of an agent in lockstep batches of simulated worlds.
//!
//! Invariants:
//! - An episode's result depends only on the agent, the sim config, the episode seed and the
//!   noise seed — not on the lockstep batch size or on how episodes are split across threads
//!   (each episode draws its action noise from its own generator).
//! - Policies never see simulator internals: only the observation they were trained on.

use magail_model::baselines::FrameBaseline;
use magail_model::config::ObsSpec;
use magail_model::nets::Policy;
use magail_model::{Real, Rng};
use magail_sim::{Action, Env, FrameInfo, N_FEATURES, SimConfig, SimError, Tracks};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::sync::Arc;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum RolloutError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("policy observation width is {policy}, but the simulator produces {sim} ({what})")]
    ObsMismatch {
        policy: usize,
        sim: usize,
        what: &'static str,
    },
    #[error("policy produced a non-finite action in episode seed {seed} at frame {frame}")]
    NonFiniteAction { seed: u64, frame: usize },
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    pub seed: u64,
    /// Policy version that acted (0 for agents without versions).
    pub version: u64,
    /// frames × obs_dim observations (before each action), row-major.
    pub obs: Vec<f32>,
    pub obs_dim: usize,
    /// frames × 3 actions as sampled (before clamping into the simulator's ranges).
    pub actions: Vec<f32>,
    /// log π(a_t | ·) of each sampled action (0 for deterministic agents).
    pub logp: Vec<f32>,
    /// What each action led to.
    pub info: Vec<FrameInfo>,
    /// InfoGAIL latent code of the episode.
    pub code: Option<usize>,
}

impl Trajectory {
    pub fn frames(&self) -> usize {
        self.info.len()
    }
}

/// Something that drives: a neural policy or a non-neural baseline.
#[derive(Clone, Copy, Debug)]
pub enum Agent<'a, T: Real> {
    Policy(&'a Policy<T>),
    /// A fitted non-neural baseline (SG, MR, …), acting on the current frame's features.
    Baseline(&'a dyn FrameBaseline),
}

/// How to roll out.
#[derive(Clone, Copy, Debug)]
pub struct RolloutOptions {
    /// Environments stepped in lockstep by one thread.
    pub lockstep: usize,
    /// Sample actions (true) or act with the mean (false).
    pub stochastic: bool,
    /// Seed of the action noise (combined with each episode seed).
    pub noise_seed: u64,
    /// Policy version stamped on the trajectories.
    pub version: u64,
    /// Number of InfoGAIL codes (0 = none); episode codes are drawn from the noise stream.
    pub codes: usize,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        RolloutOptions {
            lockstep: 8,
            stochastic: true,
            noise_seed: 0,
            version: 0,
            codes: 0,
        }
    }
}

fn obs_width<T: Real>(agent: &Agent<'_, T>, env: &Env) -> Result<(usize, bool), RolloutError> {
    if let Agent::Policy(p) = agent
        && let Some(t) = p.trunk()
    {
        // The camera observation: the frozen trunk's output of the raster, then aux features.
        let spec = &t.spec;
        if spec.camera_len() != env.camera_len() {
            return Err(RolloutError::ObsMismatch {
                policy: spec.camera_len(),
                sim: env.camera_len(),
                what: "camera trunk input",
            });
        }
        if p.config().obs_dim() != spec.out_dim() || spec.aux.iter().any(|&i| i >= N_FEATURES) {
            return Err(RolloutError::ObsMismatch {
                policy: p.config().obs_dim(),
                sim: spec.out_dim(),
                what: "camera trunk output",
            });
        }
        return Ok((spec.out_dim(), false));
    }
    match agent {
        Agent::Policy(p) => match p.config().obs {
            ObsSpec::Features { dim } if dim == N_FEATURES => Ok((dim, false)),
            ObsSpec::Features { dim } => Err(RolloutError::ObsMismatch {
                policy: dim,
                sim: N_FEATURES,
                what: "features",
            }),
            ObsSpec::Camera { .. } => {
                let dim = p.config().obs.dim();
                if dim == env.camera_len() {
                    Ok((dim, true))
                } else {
                    Err(RolloutError::ObsMismatch {
                        policy: dim,
                        sim: env.camera_len(),
                        what: "camera",
                    })
                }
            }
        },
        _ => Ok((N_FEATURES, false)),
    }
}

struct Slot {
    env: Env,
    rng: Rng,
    traj: Trajectory,
    active: bool,
}

/// Rolls out one episode per seed on the calling thread, `opts.lockstep` at a time.
pub fn rollout<T: Real>(
    agent: Agent<'_, T>,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
    opts: &RolloutOptions,
) -> Result<Vec<Trajectory>, RolloutError> {
    if seeds.is_empty() {
        return Ok(Vec::new());
    }
    let lanes = opts.lockstep.clamp(1, seeds.len());
    let probe = Env::with_tracks(sim.clone(), Arc::clone(track), seeds[0])?;
    let (dim, camera) = obs_width(&agent, &probe)?;
    let mut act_state = match agent {
        Agent::Policy(p) => Some(p.act_state(lanes)),
        _ => None,
    };
    let code_dim = match agent {
        Agent::Policy(p) => p.config().code_dim,
        _ => 0,
    };
    let mut slots: Vec<Slot> = Vec::with_capacity(lanes);
    let mut next = 0;
    let mut done: Vec<(usize, Trajectory)> = Vec::with_capacity(seeds.len());
    let codes = opts.codes.max(code_dim);
    let start_slot = |seed: u64| -> Result<Slot, RolloutError> {
        let mut rng = Rng::new(opts.noise_seed ^ seed.rotate_left(17) ^ 0xAC70_5EED);
        let code = (codes > 0).then(|| rng.below(codes));
        let frames = sim.episode_frames;
        Ok(Slot {
            env: Env::with_tracks(sim.clone(), Arc::clone(track), seed)?,
            rng,
            traj: Trajectory {
                seed,
                version: opts.version,
                obs: Vec::with_capacity(frames * dim),
                obs_dim: dim,
                actions: Vec::with_capacity(frames * 3),
                logp: Vec::with_capacity(frames),
                info: Vec::with_capacity(frames),
                code,
            },
            active: true,
        })
    };
    let mut order = Vec::with_capacity(lanes);
    for b in 0..lanes {
        slots.push(start_slot(seeds[next])?);
        order.push(next);
        next += 1;
        if let (Some(st), Agent::Policy(p)) = (act_state.as_mut(), agent) {
            st.reset(p, b);
            set_code(st, b, slots[b].traj.code, code_dim);
        }
    }
    let mut obs = DMatrix::<T>::zeros(dim, lanes);
    let mut features = [0.0f32; N_FEATURES];
    let mut camera_buf = if camera {
        vec![0.0f32; dim]
    } else {
        Vec::new()
    };
    let mut frame_obs = vec![0.0f32; dim];
    let trunk = match agent {
        Agent::Policy(p) => p.trunk(),
        _ => None,
    };
    // Camera-trunk batches: raster and features of every lane, encoded together.
    let (mut cam_batch, mut feat_batch) = match trunk {
        Some(t) => (
            DMatrix::<T>::zeros(t.spec.camera_len(), lanes),
            DMatrix::<T>::zeros(N_FEATURES, lanes),
        ),
        None => (DMatrix::zeros(0, 0), DMatrix::zeros(0, 0)),
    };
    if trunk.is_some() {
        camera_buf = vec![0.0f32; cam_batch.nrows()];
    }
    loop {
        if slots.iter().all(|s| !s.active) {
            break;
        }
        if let Some(t) = trunk {
            for (b, slot) in slots.iter_mut().enumerate() {
                if !slot.active {
                    continue;
                }
                slot.env.render_camera(&mut camera_buf)?;
                slot.env.features(&mut features);
                for (d, v) in cam_batch.column_mut(b).iter_mut().zip(&camera_buf) {
                    *d = T::c(*v as f64);
                }
                for (d, v) in feat_batch.column_mut(b).iter_mut().zip(&features) {
                    *d = T::c(*v as f64);
                }
            }
            let x = t.policy_input(&cam_batch, &feat_batch);
            for (b, slot) in slots.iter_mut().enumerate() {
                if !slot.active {
                    continue;
                }
                for (i, v) in frame_obs.iter_mut().enumerate() {
                    *v = x[(i, b)].f() as f32;
                    obs[(i, b)] = T::c(*v as f64);
                }
                slot.traj.obs.extend_from_slice(&frame_obs);
            }
        }
        for (b, slot) in slots.iter_mut().enumerate() {
            if !slot.active || trunk.is_some() {
                continue;
            }
            if camera {
                slot.env.render_camera(&mut camera_buf)?;
                frame_obs.copy_from_slice(&camera_buf);
            } else {
                slot.env.features(&mut features);
                frame_obs.copy_from_slice(&features);
            }
            for (i, v) in frame_obs.iter().enumerate() {
                obs[(i, b)] = T::c(*v as f64);
            }
            slot.traj.obs.extend_from_slice(&frame_obs);
        }
        let means: Option<(DMatrix<T>, Vec<f64>)> = match (agent, act_state.as_mut()) {
            (Agent::Policy(p), Some(st)) => {
                let m = p.act(st, &obs).clone();
                let log_std: Vec<f64> = magail_model::policy::GaussianPolicy::log_std(p)
                    .iter()
                    .map(|v| v.f())
                    .collect();
                Some((m, log_std))
            }
            _ => None,
        };
        for b in 0..slots.len() {
            let slot = &mut slots[b];
            if !slot.active {
                continue;
            }
            let frame = slot.env.frame();
            let (raw, logp) = match (&agent, &means) {
                (Agent::Policy(_), Some((m, log_std))) => {
                    let mut a = [0.0f64; 3];
                    let mut lp = 0.0;
                    for k in 0..3 {
                        let mu = m[(k, b)].f();
                        let z = if opts.stochastic {
                            slot.rng.normal()
                        } else {
                            0.0
                        };
                        a[k] = mu + log_std[k].exp() * z;
                        lp += -0.5 * z * z - log_std[k] - 0.5 * (2.0 * std::f64::consts::PI).ln();
                    }
                    (a, lp)
                }
                (Agent::Baseline(b), _) => {
                    let features = &slot.traj.obs[slot.traj.obs.len() - dim..];
                    let rng = opts.stochastic.then_some(&mut slot.rng);
                    (b.act(features, rng), 0.0)
                }
                _ => ([0.0; 3], 0.0),
            };
            let raw32 = [raw[0] as f32, raw[1] as f32, raw[2] as f32];
            let action = Action::clamped(&raw32).map_err(|_| RolloutError::NonFiniteAction {
                seed: slot.traj.seed,
                frame,
            })?;
            let info = *slot.env.step(action)?;
            slot.traj.actions.extend_from_slice(&raw32);
            slot.traj.logp.push(logp as f32);
            slot.traj.info.push(info);
            if slot.env.done() {
                let finished = std::mem::replace(
                    &mut slot.traj,
                    Trajectory {
                        seed: 0,
                        version: 0,
                        obs: Vec::new(),
                        obs_dim: dim,
                        actions: Vec::new(),
                        logp: Vec::new(),
                        info: Vec::new(),
                        code: None,
                    },
                );
                done.push((order[b], finished));
                if next < seeds.len() {
                    *slot = start_slot(seeds[next])?;
                    order[b] = next;
                    next += 1;
                    if let (Some(st), Agent::Policy(p)) = (act_state.as_mut(), agent) {
                        st.reset(p, b);
                        set_code(st, b, slot.traj.code, code_dim);
                    }
                } else {
                    slot.active = false;
                }
            }
        }
    }
    done.sort_by_key(|(i, _)| *i);
    Ok(done.into_iter().map(|(_, t)| t).collect())
}

fn set_code<T: Real>(
    st: &mut magail_model::act::ActState<T>,
    b: usize,
    code: Option<usize>,
    code_dim: usize,
) {
    if code_dim == 0 || b >= st.code.ncols() {
        return;
    }
    for k in 0..code_dim {
        st.code[(k, b)] = T::c(if code == Some(k) { 1.0 } else { 0.0 });
    }
}

/// Like [`rollout`], spread over the rayon pool in chunks of `opts.lockstep` episodes.
pub fn rollout_parallel<T: Real>(
    agent: Agent<'_, T>,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
    opts: &RolloutOptions,
) -> Result<Vec<Trajectory>, RolloutError> {
    let chunk = opts.lockstep.max(1);
    let parts: Vec<Result<Vec<Trajectory>, RolloutError>> = seeds
        .par_chunks(chunk)
        .map(|s| rollout(agent, sim, track, s, opts))
        .collect();
    let mut out = Vec::with_capacity(seeds.len());
    for p in parts {
        out.extend(p?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::config::{ModelConfig, PolicyKind};
    use magail_model::policy::{GaussianPolicy, SeqBatch};

    fn setup(kind: PolicyKind) -> (Policy<f64>, SimConfig, Arc<Tracks>) {
        let mut cfg = ModelConfig::tiny();
        cfg.kind = kind;
        let sim = SimConfig {
            episode_frames: cfg.local_slots,
            ..SimConfig::default()
        };
        let track = Arc::new(sim.build_tracks().expect("track"));
        (Policy::new(&cfg), sim, track)
    }

    #[test]
    fn results_do_not_depend_on_lockstep_size_or_threads() {
        let (policy, sim, track) = setup(PolicyKind::Magail);
        let seeds = [3, 1, 4, 1_000, 5];
        let run = |lockstep| {
            let opts = RolloutOptions {
                lockstep,
                noise_seed: 9,
                ..RolloutOptions::default()
            };
            rollout(Agent::Policy(&policy), &sim, &track, &seeds, &opts).expect("rollout")
        };
        let one = run(1);
        assert_eq!(one.len(), 5);
        assert_eq!(one, run(3));
        assert_eq!(one, run(8));
        let opts = RolloutOptions {
            lockstep: 2,
            noise_seed: 9,
            ..RolloutOptions::default()
        };
        let par = rollout_parallel(Agent::Policy(&policy), &sim, &track, &seeds, &opts)
            .expect("parallel");
        assert_eq!(one, par);
        assert_eq!(
            one.iter().map(|t| t.seed).collect::<Vec<_>>(),
            seeds.to_vec()
        );
        let other = rollout(
            Agent::Policy(&policy),
            &sim,
            &track,
            &seeds,
            &RolloutOptions {
                noise_seed: 10,
                ..RolloutOptions::default()
            },
        )
        .expect("rollout");
        assert_ne!(
            one[0].actions, other[0].actions,
            "noise seed changes the samples"
        );
    }

    /// The incremental acting path and the learner's whole-sequence forward pass agree, so
    /// the log-probabilities an actor reports are the ones TRPO's ratio starts from.
    #[test]
    fn acting_matches_the_training_forward_pass() {
        for kind in [PolicyKind::Magail, PolicyKind::Gru, PolicyKind::Mlp] {
            let (policy, sim, track) = setup(kind);
            let opts = RolloutOptions {
                lockstep: 2,
                ..RolloutOptions::default()
            };
            let trajs =
                rollout(Agent::Policy(&policy), &sim, &track, &[7, 8], &opts).expect("rollout");
            for t in &trajs {
                let n = t.frames();
                let obs = DMatrix::from_iterator(t.obs_dim, n, t.obs.iter().map(|v| *v as f64));
                let acts = DMatrix::from_iterator(3, n, t.actions.iter().map(|v| *v as f64));
                let batch = SeqBatch::episode(obs);
                let (means, _) = policy.forward(&batch);
                let lp = magail_model::gaussian::log_prob(&means, policy.log_std(), &acts);
                for (i, (a, b)) in lp.iter().zip(&t.logp).enumerate() {
                    assert!(
                        (a - *b as f64).abs() < 1e-3,
                        "{kind:?} frame {i}: forward {a} vs acting {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn deterministic_mode_uses_the_mean_and_baselines_drive() {
        let (policy, sim, track) = setup(PolicyKind::Mlp);
        let opts = RolloutOptions {
            stochastic: false,
            ..RolloutOptions::default()
        };
        let a = rollout(Agent::Policy(&policy), &sim, &track, &[1], &opts).expect("rollout");
        let b = rollout(
            Agent::Policy(&policy),
            &sim,
            &track,
            &[1],
            &RolloutOptions {
                noise_seed: 5,
                ..opts
            },
        )
        .expect("rollout");
        assert_eq!(a, b, "no noise in deterministic mode");
        let actions = DMatrix::from_row_slice(
            3,
            4,
            &[0.0, 0.1, -0.1, 0.0, 0.3, 0.3, 0.4, 0.2, 0.0, 0.0, 0.1, 0.0],
        );
        let sg = magail_model::baselines::StaticGaussian::fit(&actions, 1e-6).expect("fit");
        let t = rollout(
            Agent::<f64>::Baseline(&sg),
            &sim,
            &track,
            &[2, 3],
            &RolloutOptions::default(),
        )
        .expect("sg");
        assert_eq!(t.len(), 2);
        assert!(t.iter().all(|t| t.frames() == sim.episode_frames));
    }
}

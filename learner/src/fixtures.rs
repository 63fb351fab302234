//! Seeded made-up data and the two reference configurations, shared by the learner's tests and
//! the benchmarks (`magail bench`): nothing here is used by training itself.

use crate::config::{Algo, TrainConfig};
use crate::data::{ExpertData, ExpertEpisode};
use magail_actor::Trajectory;
use magail_model::Rng;
use magail_model::config::{FEATURES_DIM, ModelConfig, ObsSpec, PolicyKind};
use magail_model::layers::Act;
use magail_sim::FrameInfo;
use nalgebra::DMatrix;

/// The MLP-only configuration: sb3-contrib TRPO's `train()` on one batch (a 64×64 tanh MLP
/// Gaussian policy and a 64×64 tanh value net on 73-dim observations, 10 full-batch value
/// steps, 10 CG iterations at damping 0.1 over the whole batch, max KL 0.01, no critic).
pub fn mlp_only_config() -> TrainConfig {
    let mut cfg =
        TrainConfig::preset("quick")
            .unwrap_or_default()
            .for_algo(Algo::Bc, false, false, false);
    cfg.model = ModelConfig {
        name: "mlp-64x64".into(),
        kind: PolicyKind::Mlp,
        obs: ObsSpec::Features { dim: FEATURES_DIM },
        enc_hidden: vec![64],
        head_hidden: vec![64],
        value_hidden: vec![64, 64],
        act: Act::Tanh,
        code_dim: 0,
        ..ModelConfig::quick()
    };
    cfg.gail.value_epochs = 10;
    // sb3's batch_size = n_steps: each of the 10 value updates is one full-batch step.
    cfg.gail.value_batch = 0;
    cfg.gail.fvp_fraction = 1.0;
    cfg.gail.n_critic = 0;
    cfg.trpo.cg_iters = 10;
    cfg.trpo.damping = 0.1;
    cfg.trpo.max_kl = 0.01;
    cfg
}

/// The configuration of the MA-GAIL work: the `quick` preset as `magail train` uses it.
pub fn magail_quick_config() -> TrainConfig {
    TrainConfig::preset("quick")
        .unwrap_or_default()
        .for_algo(Algo::MaGail, false, false, false)
}

/// `samples` frames of made-up on-policy data as episodes of `episode_frames` frames (the
/// last one shorter if needed): standard-normal observations, actions N(0, 0.6²), seeded.
pub fn synthetic_trajectories(
    obs_dim: usize,
    samples: usize,
    episode_frames: usize,
    seed: u64,
) -> Vec<Trajectory> {
    let mut rng = Rng::new(seed);
    let len = episode_frames.max(1);
    let mut out = Vec::new();
    let mut left = samples;
    while left > 0 {
        let frames = left.min(len);
        left -= frames;
        out.push(Trajectory {
            seed: out.len() as u64,
            version: 1,
            obs: (0..frames * obs_dim).map(|_| rng.normal() as f32).collect(),
            obs_dim,
            actions: (0..frames * 3).map(|_| 0.6 * rng.normal() as f32).collect(),
            logp: vec![0.0; frames],
            info: vec![FrameInfo::default(); frames],
            code: None,
        });
    }
    out
}

/// `episodes` made-up expert episodes of `frames` frames (standard-normal observations,
/// actions in the simulator's ranges), seeded.
pub fn synthetic_expert_data(
    obs_dim: usize,
    episodes: usize,
    frames: usize,
    seed: u64,
) -> ExpertData {
    let mut rng = Rng::new(seed);
    let episodes = (0..episodes)
        .map(|i| ExpertEpisode {
            obs: DMatrix::from_fn(obs_dim, frames, |_, _| rng.normal()),
            actions: DMatrix::from_fn(3, frames, |k, _| {
                let u = rng.uniform();
                if k == 0 { 2.0 * u - 1.0 } else { u }
            }),
            style: i % 3,
        })
        .collect();
    ExpertData {
        episodes,
        memory: Vec::new(),
    }
}

/// Runs `f` on a rayon pool of `threads` threads (the learner's parallel work follows it).
pub fn with_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> Result<R, String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map(|pool| pool.install(f))
        .map_err(|e| format!("cannot start a pool of {threads} threads: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::nets::Policy;
    use magail_model::params::ModuleExt;

    #[test]
    fn synthetic_batches_have_the_requested_sizes_and_are_seeded() {
        let t = synthetic_trajectories(5, 23, 10, 1);
        assert_eq!(
            t.iter().map(|x| x.frames()).collect::<Vec<_>>(),
            [10, 10, 3]
        );
        assert!(t.iter().all(|x| x.obs.len() == 5 * x.frames()));
        assert!(t.iter().all(|x| x.actions.len() == 3 * x.frames()));
        assert_eq!(t, synthetic_trajectories(5, 23, 10, 1));
        assert_ne!(t[0].obs, synthetic_trajectories(5, 23, 10, 2)[0].obs);
        let d = synthetic_expert_data(5, 4, 7, 1);
        assert_eq!(d.episodes.len(), 4);
        assert!(d.episodes.iter().all(|e| e.obs.shape() == (5, 7)));
        assert!(d.episodes.iter().all(|e| {
            e.actions.row(0).iter().all(|a| (-1.0..=1.0).contains(a))
                && e.actions.rows(1, 2).iter().all(|a| (0.0..=1.0).contains(a))
        }));
    }

    #[test]
    fn mlp_only_work_matches_the_peer_configuration() {
        let cfg = mlp_only_config();
        let p = Policy::<f64>::new(&cfg.model);
        // 73·64 + 64 + 64·64 + 64 + 64·3 + 3 weights and biases, + 3 log-std.
        assert_eq!(p.num_params(), 73 * 64 + 64 + 64 * 64 + 64 + 64 * 3 + 3 + 3);
        assert_eq!(cfg.model.value_hidden, [64, 64]);
        assert_eq!(cfg.model.act, Act::Tanh);
        assert_eq!((cfg.trpo.cg_iters, cfg.gail.value_epochs), (10, 10));
        assert_eq!(
            cfg.gail.value_batch, 0,
            "full-batch value steps, as sb3 with batch_size = n_steps"
        );
        assert_eq!((cfg.trpo.damping, cfg.trpo.max_kl), (0.1, 0.01));
        assert_eq!(cfg.gail.fvp_fraction, 1.0);
    }
}

//! `magail bench learner` and `magail bench bc`: one learner iteration, or one BC epoch, on a
//! fixed seeded batch, timed in the same run as one forward+backward pass of the policy over
//! the same batch. The iteration runs the training code itself ([`gail_update`], or
//! [`PolicyBatch::new`] + [`policy_update`] for the MLP-only work); only the data is made up.

use magail_actor::Trajectory;
use magail_learner::batch::PolicyBatch;
use magail_learner::bc::behavioural_cloning;
use magail_learner::config::{Algo, Precision, TrainConfig};
use magail_learner::data::ExpertData;
use magail_learner::fixtures::{
    magail_quick_config, mlp_only_config, synthetic_expert_data, synthetic_trajectories,
};
use magail_learner::gail::{GailState, gail_update};
use magail_learner::trpo::TrpoStats;
use magail_learner::update::policy_update;
use magail_model::Rng;
use magail_model::config::PolicyKind;
use magail_model::nets::Policy;
use magail_model::params::ModuleExt;
use std::time::Instant;

pub use magail_learner::fixtures::with_threads;

/// Which iteration to time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LearnerWork {
    /// The work of sb3-contrib's TRPO `train()` on one batch: a 64×64 tanh MLP Gaussian
    /// policy and a 64×64 tanh value net on 73-dim observations and 3-dim actions; 10 value
    /// steps (full batch), surrogate gradient, 10 CG iterations on Fisher-vector products of
    /// the whole batch (damping 0.1), line search at max KL 0.01. No critic.
    MlpOnly,
    /// A whole MA-GAIL iteration at a size preset (`gail_update`): WGAN critic steps,
    /// rewards with the memory-smoothness term, value fit, CG and line search.
    Magail(Size),
    /// The same for GAIL-GRU (no smoothness term).
    Gru(Size),
}

/// The size preset of a memory-policy work.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    Quick,
    Paper,
}

impl Size {
    pub fn preset(self) -> &'static str {
        match self {
            Size::Quick => "quick",
            Size::Paper => "paper",
        }
    }

    /// `quick` or `paper` (the sizes the benchmarks report; `tiny` is for tests).
    pub fn parse(name: &str) -> Result<Size, String> {
        match name {
            "quick" => Ok(Size::Quick),
            "paper" => Ok(Size::Paper),
            other => Err(format!(
                "unknown size preset {other:?}; expected quick or paper"
            )),
        }
    }
}

impl LearnerWork {
    pub fn name(self) -> &'static str {
        match self {
            LearnerWork::MlpOnly => "mlp-only",
            LearnerWork::Magail(Size::Quick) => "ma-gail-quick",
            LearnerWork::Magail(Size::Paper) => "ma-gail-paper",
            LearnerWork::Gru(Size::Quick) => "gail-gru-quick",
            LearnerWork::Gru(Size::Paper) => "gail-gru-paper",
        }
    }
}

/// Everything one timed iteration starts from; cloned afresh for every repeat so that every
/// repeat does the same work.
#[derive(Clone, Debug)]
pub struct LearnerBench {
    pub work: LearnerWork,
    pub cfg: TrainConfig,
    pub state: GailState,
    pub trajs: Vec<Trajectory>,
    pub data: ExpertData,
    /// Per-frame rewards of the MLP-only work (batch order).
    pub rewards: Vec<f64>,
}

impl LearnerBench {
    /// Builds the policy, value net (and critic), and a seeded synthetic batch of `samples`
    /// frames in episodes of the configured length.
    pub fn new(work: LearnerWork, samples: usize) -> LearnerBench {
        let cfg = match work {
            LearnerWork::MlpOnly => mlp_only_config(),
            LearnerWork::Magail(Size::Quick) => magail_quick_config(),
            LearnerWork::Magail(size) => preset_config(size, Algo::MaGail),
            LearnerWork::Gru(size) => preset_config(size, Algo::GailGru),
        };
        let frames = cfg.sim.episode_frames;
        let obs_dim = cfg.model.obs_dim();
        let trajs = synthetic_trajectories(obs_dim, samples, frames, 0xBE0C);
        let data = synthetic_expert_data(obs_dim, cfg.gail.expert_episodes.max(8), frames, 0xE4);
        let mut policy = Policy::<f64>::new(&cfg.model);
        let (gobs, n) = data.global_batch(&cfg.model, &mut Rng::new(3));
        policy.rebuild_global(&gobs, n);
        let state = GailState::new(policy, &cfg);
        let mut rng = Rng::new(0x5E7A);
        let rewards = (0..trajs.iter().map(|t| t.frames()).sum::<usize>())
            .map(|_| rng.normal())
            .collect();
        LearnerBench {
            work,
            cfg,
            state,
            trajs,
            data,
            rewards,
        }
    }

    /// The same work at another `[learner] precision` (f32 runs the MLP-only work through
    /// [`magail_learner::mlp32`], the memory policies through [`magail_learner::shards32`]).
    pub fn with_precision(mut self, precision: Precision) -> LearnerBench {
        self.cfg.learner.precision = Some(precision);
        self
    }

    /// Frames in the batch.
    pub fn samples(&self) -> usize {
        self.rewards.len()
    }

    /// Parameters of the policy.
    pub fn policy_params(&self) -> usize {
        self.state.policy.num_params()
    }

    /// Times one forward+backward pass over the batch, then one iteration, from a fresh copy
    /// of the starting state.
    pub fn time_once(&self) -> LearnerTiming {
        let mut state = self.state.clone();
        let batch = PolicyBatch::new(&state.policy, &self.trajs, self.cfg.gail.shard_episodes);
        // The unit of the ratio, in the precision of the iteration.
        let t = Instant::now();
        let loglik = match self.cfg.learner.precision() {
            Precision::F32 => magail_learner::mlp32::forward_backward(&state.policy, &batch)
                .or_else(|| magail_learner::shards32::forward_backward(&state.policy, &batch))
                .unwrap_or_else(|| batch.forward_backward(&state.policy)),
            Precision::F64 => batch.forward_backward(&state.policy),
        };
        let forward_backward_seconds = t.elapsed().as_secs_f64();
        drop(batch);
        let t = Instant::now();
        let (trpo, bc_steps_seconds) = match self.work {
            LearnerWork::MlpOnly => {
                let batch = PolicyBatch::for_update(&state.policy, &self.trajs, &self.cfg);
                (
                    policy_update(&mut state, &self.cfg, &batch, &self.rewards).trpo,
                    0.0,
                )
            }
            LearnerWork::Magail(_) | LearnerWork::Gru(_) => {
                let stats = gail_update(&mut state, &self.data, &self.cfg, &self.trajs);
                (stats.trpo, stats.bc_steps_seconds.unwrap_or(0.0))
            }
        };
        let iteration_seconds = t.elapsed().as_secs_f64();
        std::hint::black_box(loglik);
        LearnerTiming {
            iteration_seconds,
            forward_backward_seconds,
            bc_steps_seconds,
            trpo,
        }
    }
}

/// `algo` at the size preset's defaults.
fn preset_config(size: Size, algo: Algo) -> TrainConfig {
    TrainConfig::preset(size.preset())
        .unwrap_or_default()
        .for_algo(algo, false, false, false)
}

/// One timed repeat.
#[derive(Clone, Copy, Debug)]
pub struct LearnerTiming {
    /// Wall time of the whole iteration.
    pub iteration_seconds: f64,
    /// Wall time of one forward+backward pass of the policy over the same batch.
    pub forward_backward_seconds: f64,
    /// The part of the iteration spent in GAIL's BC steps after the TRPO step (0 without them).
    pub bc_steps_seconds: f64,
    /// What the TRPO step did (accepted, KL, CG iterations, backtracks).
    pub trpo: TrpoStats,
}

impl LearnerTiming {
    /// Iteration time / forward+backward time.
    pub fn ratio(&self) -> f64 {
        self.iteration_seconds / self.forward_backward_seconds.max(1e-12)
    }
}

/// One behavioural-cloning epoch at a preset's sizes on seeded synthetic demonstrations
/// (`magail bench bc`): the training code itself ([`behavioural_cloning`] with one epoch:
/// minibatch steps, MA-GAIL's builds, the log σ refit and the validation pass).
#[derive(Clone, Debug)]
pub struct BcBench {
    pub cfg: TrainConfig,
    pub policy: Policy<f64>,
    pub data: ExpertData,
}

impl BcBench {
    /// `demos` synthetic episodes of the preset's length for `algo`'s policy.
    pub fn new(algo: Algo, preset: &str, demos: usize) -> Result<BcBench, String> {
        let mut cfg = TrainConfig::preset(preset)
            .ok_or_else(|| format!("unknown preset {preset:?}; expected tiny, quick or paper"))?
            .for_algo(algo, false, false, false);
        cfg.bc.epochs = 1;
        let frames = cfg.sim.episode_frames;
        let data = synthetic_expert_data(cfg.model.obs_dim(), demos.max(2), frames, 0xBC);
        let mut policy = Policy::<f64>::new(&cfg.model);
        if cfg.model.use_global && cfg.model.kind == PolicyKind::Magail {
            let (gobs, n) = data.global_batch(&cfg.model, &mut Rng::new(3));
            policy.rebuild_global(&gobs, n);
        }
        Ok(BcBench { cfg, policy, data })
    }

    /// Seconds of one epoch with each minibatch split into `shards` parts at `precision`, on
    /// the current rayon pool.
    pub fn time_epoch(&self, shards: usize, precision: Precision) -> f64 {
        let mut policy = self.policy.clone();
        let bc = magail_learner::config::BcConfig {
            shards,
            ..self.cfg.bc.clone()
        };
        let t = Instant::now();
        let report = behavioural_cloning(&mut policy, &self.data, &bc, precision, 1, |_| {});
        std::hint::black_box(report);
        t.elapsed().as_secs_f64()
    }

    /// Seconds of one forward+backward pass of the BC loss over every demonstration, in the
    /// epoch's minibatches, unsharded (the unit of the ratio; no global build).
    pub fn time_forward_backward(&self) -> f64 {
        let mut policy = self.policy.clone();
        let idx: Vec<usize> = (0..self.data.episodes.len()).collect();
        let code_dim = self.cfg.model.code_dim;
        let t = Instant::now();
        for chunk in idx.chunks(self.cfg.bc.batch_episodes.max(1)) {
            let codes = vec![0; chunk.len()];
            let (sb, act) = magail_learner::bc::episode_batch(&self.data, chunk, code_dim, &codes);
            std::hint::black_box(magail_model::policy::bc_nll(&mut policy, &sb, &act));
        }
        t.elapsed().as_secs_f64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_policy_works_come_in_both_sizes_with_their_presets_models() {
        assert_eq!(Size::parse("paper"), Ok(Size::Paper));
        assert!(Size::parse("tiny").is_err());
        let names: std::collections::BTreeSet<_> = [
            LearnerWork::MlpOnly,
            LearnerWork::Magail(Size::Quick),
            LearnerWork::Magail(Size::Paper),
            LearnerWork::Gru(Size::Quick),
            LearnerWork::Gru(Size::Paper),
        ]
        .map(LearnerWork::name)
        .into();
        assert_eq!(names.len(), 5);
        let paper = preset_config(Size::Paper, Algo::GailGru);
        assert_eq!(paper.model.gru_hidden, 256);
        assert_eq!(paper.model.kind, PolicyKind::Gru);
    }

    #[test]
    fn the_bc_epoch_bench_runs_the_real_epoch_at_the_presets_sizes() {
        let bench = BcBench::new(Algo::MaGail, "tiny", 6).expect("tiny");
        assert_eq!(bench.data.episodes.len(), 6);
        assert_eq!(bench.cfg.bc.epochs, 1);
        let frames = bench.cfg.sim.episode_frames;
        assert!(bench.data.episodes.iter().all(|e| e.obs.ncols() == frames));
        assert!(bench.time_epoch(2, Precision::F32) > 0.0 && bench.time_forward_backward() > 0.0);
        assert!(BcBench::new(Algo::MaGail, "huge", 6).is_err());
    }

    #[test]
    fn a_timed_repeat_runs_the_real_update_and_leaves_the_start_untouched() {
        let bench = LearnerBench::new(LearnerWork::MlpOnly, 1_200);
        assert_eq!(bench.samples(), 1_200);
        let before = bench.state.policy.flat_params();
        let a = bench.time_once();
        let b = bench.time_once();
        assert!(a.iteration_seconds > 0.0 && a.forward_backward_seconds > 0.0);
        assert_eq!(a.bc_steps_seconds, 0.0, "the MLP-only work has no BC steps");
        assert_eq!(a.trpo.cg_iterations, 10);
        assert!(a.trpo.accepted && a.trpo.kl <= 1.5 * 0.01);
        // Every repeat starts from the same state, so it does the same work.
        assert_eq!(a.trpo, b.trpo);
        assert_eq!(bench.state.policy.flat_params(), before);
        assert_eq!(with_threads(1, rayon::current_num_threads), Ok(1));
    }
}

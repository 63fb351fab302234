//! One iteration of (MA-/Info-)GAIL on a batch of on-policy trajectories (docs/design.md
//! §5.2–§5.7), in the order it runs: the batch's forward pass at θ_old ([`PolicyBatch`]), the
//! WGAN critic (RMSprop, weight clipping), the rewards ([`crate::rewards`]), the policy update
//! ([`crate::update::policy_update`]: GAE, value fit, TRPO) and the global-memory refresh.
//! Where the trajectories come from is the training loop's business ([`crate::train`]).

use crate::batch::{PolicyBatch, critic_states};
use crate::bc::select_columns;
use crate::config::{CriticActions, GailConfig, TrainConfig};
use crate::data::{ExpertData, shuffle};
use crate::rewards;
pub use crate::state::{GailState, critic_state_dim};
use crate::trpo::TrpoStats;
use crate::update::policy_update;
use magail_actor::{RolloutOptions, Trajectory};
use magail_model::Rng;
use magail_model::config::PolicyKind;
use magail_model::nets::{Critic, Policy};
use magail_model::optim::{Adam, RmsProp, clip_weights};
use magail_model::params::ModuleExt;
use magail_model::policy::GaussianPolicy;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Figures of one iteration, logged as one JSON line.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct IterationStats {
    pub iteration: usize,
    pub version: u64,
    pub critic_loss: f64,
    pub expert_score: f64,
    pub policy_score: f64,
    pub mean_reward: f64,
    pub smoothness_reward: f64,
    pub info_reward: f64,
    pub value_loss: f64,
    pub trpo: TrpoStats,
    pub episodes: usize,
    pub mean_episode_frames: f64,
    pub mean_speed: f64,
    pub distance_km: f64,
    pub collisions: f64,
    pub offroad_frames: f64,
    pub rollout_seconds: f64,
    pub critic_seconds: f64,
    pub policy_seconds: f64,
    pub global_refresh_seconds: f64,
    /// The part of `policy_seconds` spent in the BC steps after the TRPO step (`gail.bc_steps`;
    /// absent without them): for MA-GAIL at quick size most of an update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bc_steps_seconds: Option<f64>,
    /// Mean expert NLL over the iteration's BC steps (`gail.bc_steps`; absent without them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bc_nll: Option<f64>,
    /// The score of the policy this iteration produced on the validation episodes, when it is
    /// a model-selection candidate (`[selection]`; absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<crate::selection::ValidationScore>,
}

/// Seeds of the training rollouts of `iteration`: top bit clear, so never an evaluation seed.
pub fn train_seeds(base: u64, iteration: usize, n: usize) -> Vec<u64> {
    (0..n)
        .map(|k| {
            let mut z = base ^ ((iteration as u64) << 24) ^ (k as u64) ^ 0x7EA1_0000_0000;
            z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            (z ^ (z >> 29)) & !(1 << 63)
        })
        .collect()
}

/// The rollout options of the current iteration (in-process actors and remote actors alike).
pub fn rollout_options(state: &GailState, cfg: &TrainConfig) -> RolloutOptions {
    RolloutOptions {
        lockstep: cfg.gail.lockstep,
        stochastic: true,
        noise_seed: cfg.seed ^ (state.iteration as u64).wrapping_mul(0x9E37),
        version: state.version,
        codes: state.policy.config().code_dim,
    }
}

/// The learner's half of an iteration: critic, rewards, GAE, TRPO and the global-memory
/// refresh, from on-policy trajectories of the current version (however they were collected).
pub fn gail_update(
    state: &mut GailState,
    data: &ExpertData,
    cfg: &TrainConfig,
    trajs: &[Trajectory],
) -> IterationStats {
    let g = &cfg.gail;
    let mut stats = IterationStats {
        iteration: state.iteration,
        version: state.version,
        ..IterationStats::default()
    };
    if trajs.iter().all(|t| t.frames() == 0) {
        return stats;
    }
    stats.episodes = trajs.len();
    let n_frames: usize = trajs.iter().map(|t| t.frames()).sum();
    stats.mean_episode_frames = n_frames as f64 / trajs.len().max(1) as f64;
    let all_info = trajs.iter().flat_map(|t| t.info.iter());
    stats.mean_speed =
        all_info.clone().map(|f| f.speed as f64).sum::<f64>() / n_frames.max(1) as f64;
    stats.collisions =
        all_info.clone().map(|f| f.collisions as f64).sum::<f64>() / trajs.len().max(1) as f64;
    stats.offroad_frames =
        all_info.map(|f| f.offroad as f64).sum::<f64>() / trajs.len().max(1) as f64;
    stats.distance_km = trajs
        .iter()
        .map(|t| t.info.last().map_or(0.0, |f| f.distance as f64))
        .sum::<f64>()
        / 1000.0
        / trajs.len().max(1) as f64;

    // 2. Forward passes at the old θ.
    let t1 = Instant::now();
    let code_dim = state.policy.config().code_dim;
    let batch = PolicyBatch::for_update(&state.policy, trajs, cfg);
    let mut expert_idx: Vec<usize> = (0..data.episodes.len()).collect();
    shuffle(&mut expert_idx, &mut state.rng);
    expert_idx.truncate(g.expert_episodes.max(1));
    let (esb, eact) =
        crate::bc::episode_batch(data, &expert_idx, code_dim, &vec![0; expert_idx.len()]);
    let (_, ecache) = state.policy.forward(&esb);
    let expert_states = critic_states(&state.policy, &esb, &ecache);
    let policy_states = &batch.states;
    let policy_actions = match g.critic_actions {
        CriticActions::Executed => &batch.executed,
        CriticActions::Sampled => &batch.sampled,
    };

    // 3. WGAN critic.
    let warmup = if state.iteration == 0 {
        g.critic_warmup
    } else {
        0
    };
    let last_loss = train_critic(
        &mut state.critic,
        &mut state.critic_opt,
        &mut state.rng,
        (policy_states, policy_actions),
        (&expert_states, &eact),
        g.n_critic + warmup,
        g,
    );
    stats.critic_loss = last_loss;
    stats.expert_score = state.critic.score(&expert_states, &eact).0.mean();
    stats.critic_seconds = t1.elapsed().as_secs_f64();

    // 4. Rewards (crate::rewards): standardised critic score + memory smoothness + InfoGAIL
    // term, added frame by frame in batch order.
    let t2 = Instant::now();
    let (mut rewards, policy_score) =
        rewards::critic_score(&state.critic, policy_states, policy_actions, g.reward_form);
    stats.policy_score = policy_score;
    let (mut ra_total, mut info_total) = (0.0, 0.0);
    let mut offset = 0;
    for gr in &batch.groups {
        let (steps, nb) = (gr.batch.steps, gr.batch.batch);
        let smoothness = match (&gr.local_reads, g.lambda_ra > 0.0) {
            (Some(m), true) => Some(rewards::memory_smoothness(m, nb, g.lambda_ra)),
            _ => None,
        };
        let info = match (&state.posterior, g.lambda_info > 0.0) {
            (Some((q, _)), true) => Some(rewards::information_term(
                q,
                state.policy.normalizer(),
                &gr.batch.obs,
                &gr.executed,
                &gr.codes,
                g.lambda_info,
            )),
            _ => None,
        };
        for b in 0..nb {
            let mut episode_reward = 0.0;
            for t in 0..steps {
                let col = t * nb + b;
                let r = &mut rewards[offset + col];
                if let (Some(ra), true) = (&smoothness, t > 0) {
                    *r += ra[col];
                    ra_total += ra[col];
                }
                if let Some(info) = &info {
                    *r += info[col];
                    info_total += info[col];
                }
                episode_reward += *r;
            }
            stats.mean_reward += episode_reward;
        }
        offset += steps * nb;
    }
    let nf = rewards.len().max(1) as f64;
    stats.mean_reward /= nf;
    stats.smoothness_reward = ra_total / nf;
    stats.info_reward = info_total / nf;
    if let Some((q, opt)) = &mut state.posterior {
        for gr in &batch.groups {
            rewards::fit_posterior(
                q,
                opt,
                state.policy.normalizer(),
                &gr.batch.obs,
                &gr.executed,
                &gr.codes,
            );
        }
    }

    // 5. Values, advantages, value fit and the TRPO step.
    let update = policy_update(state, cfg, &batch, &rewards);
    stats.value_loss = update.value_loss;
    stats.trpo = update.trpo;
    if g.bc_steps() > 0 {
        let t = Instant::now();
        stats.bc_nll = Some(bc_regularisation(state, data, cfg));
        stats.bc_steps_seconds = Some(t.elapsed().as_secs_f64());
    }
    stats.policy_seconds = t2.elapsed().as_secs_f64();

    // 6. Refresh the global memory, bump the version.
    state.iteration += 1;
    state.version += 1;
    if state.policy.config().kind == PolicyKind::Magail
        && state.policy.config().use_global
        && g.global_refresh > 0
        && state.iteration.is_multiple_of(g.global_refresh)
    {
        let t3 = Instant::now();
        let (gobs, n) = data.global_batch(state.policy.config(), &mut state.rng);
        state.policy.rebuild_global(&gobs, n);
        stats.global_refresh_seconds = t3.elapsed().as_secs_f64();
    }
    stats
}

/// `gail.bc_steps` Adam steps of the BC loss on random minibatches of `gail.bc_batch_episodes`
/// expert episodes (Adam at `gail.bc_lr`: a fresh one, or the run's under `gail.bc_adam =
/// "carried"`); log σ is left as TRPO set it. Returns the mean NLL of the steps.
fn bc_regularisation(state: &mut GailState, data: &ExpertData, cfg: &TrainConfig) -> f64 {
    let mut theta = state.policy.flat_params();
    // f64 under either precision, by results: f32 passes land within 2e-5 of the f64 steps
    // from the same θ (bench/examples/bc_steps_precision.rs) and make a default MA-GAIL
    // iteration 1.4× faster, but over 12 paired quick seeds the chosen policies left the road
    // more (+5.6 frames per trajectory [+1.3, +10.1], 2 seeds above 15 against 1) and drove
    // 2.3 points less far (RESULTS.md, sessions 22–23).
    let mut fresh;
    let opt = match &mut state.bc_opt {
        Some(carried) => carried,
        None => {
            fresh = Adam::new(theta.len(), cfg.gail.bc_lr());
            &mut fresh
        }
    };
    let nll = bc_steps(
        &mut state.policy,
        &mut theta,
        opt,
        &mut state.rng,
        data,
        cfg,
    );
    let _ = state.policy.set_flat_params(&theta);
    nll
}

/// `gail.bc_steps` steps of `opt` on the BC loss at `theta`, each gradient computed by
/// `policy` at the current θ; log σ is left alone.
fn bc_steps(
    policy: &mut Policy<f64>,
    theta: &mut [f64],
    opt: &mut Adam,
    rng: &mut Rng,
    data: &ExpertData,
    cfg: &TrainConfig,
) -> f64 {
    let code_dim = policy.config().code_dim;
    let act_dim = policy.act_dim();
    let reads_global = policy.config().kind == magail_model::config::PolicyKind::Magail
        && policy.config().use_global;
    let dropout = if reads_global {
        cfg.bc.global_read_dropout
    } else {
        0.0
    };
    let per = cfg
        .gail
        .bc_batch_episodes(cfg.bc.batch_episodes)
        .clamp(1, data.episodes.len().max(1));
    let mut total = 0.0;
    for _ in 0..cfg.gail.bc_steps() {
        let mut idx: Vec<usize> = (0..data.episodes.len()).collect();
        shuffle(&mut idx, rng);
        idx.truncate(per);
        let codes = crate::bc::random_codes(idx.len(), code_dim, rng);
        let shards = crate::bc::sharded(&idx, &codes, cfg.bc.shards, |e, c| {
            crate::bc::episode_batch(data, e, code_dim, c)
        });
        let shards = crate::bc::drop_global_reads(shards, dropout, rng);
        let (nll, mut grad) = magail_model::policy::bc_nll_sharded(policy, &shards);
        if !nll.is_finite() {
            continue;
        }
        let tail = grad.len() - act_dim;
        grad[tail..].iter_mut().for_each(|v| *v = 0.0);
        magail_model::optim::clip_grad_norm(&mut grad, cfg.bc.grad_clip);
        opt.step(theta, &grad);
        let _ = policy.set_flat_params(theta);
        total += nll;
    }
    total / cfg.gail.bc_steps().max(1) as f64
}

/// `steps` RMSprop steps of the WGAN critic on random minibatches of policy and expert
/// (state, action) columns; returns the last minibatch's loss. With `grad_penalty` λ > 0 each
/// step adds WGAN-GP's `λ · mean (‖∇D‖ − 1)²` at random interpolates of the minibatch's
/// policy and expert pairs (Gulrajani et al. 2017); `weight_clip` > 0 clips after each step.
pub fn train_critic(
    critic: &mut Critic<f64>,
    opt: &mut RmsProp,
    rng: &mut Rng,
    (policy_states, policy_actions): (&DMatrix<f64>, &DMatrix<f64>),
    (expert_states, expert_actions): (&DMatrix<f64>, &DMatrix<f64>),
    steps: usize,
    g: &GailConfig,
) -> f64 {
    let mut last_loss = 0.0;
    for _ in 0..steps {
        let pi: Vec<usize> = (0..g.critic_batch)
            .map(|_| rng.below(policy_states.ncols()))
            .collect();
        let ei: Vec<usize> = (0..g.critic_batch)
            .map(|_| rng.below(expert_states.ncols()))
            .collect();
        let (ps, pa) = (
            select_columns(policy_states, &pi),
            select_columns(policy_actions, &pi),
        );
        let (es, ea) = (
            select_columns(expert_states, &ei),
            select_columns(expert_actions, &ei),
        );
        last_loss = critic.wgan_loss_grad(&ps, &pa, &es, &ea);
        if g.grad_penalty > 0.0 {
            let eps: Vec<f64> = (0..g.critic_batch).map(|_| rng.uniform()).collect();
            let mix = |p: &DMatrix<f64>, e: &DMatrix<f64>| {
                DMatrix::from_fn(p.nrows(), p.ncols(), |i, j| {
                    eps[j] * e[(i, j)] + (1.0 - eps[j]) * p[(i, j)]
                })
            };
            last_loss +=
                critic.gradient_penalty_grad(&mix(&ps, &es), &mix(&pa, &ea), g.grad_penalty);
        }
        opt.step_module(critic);
        if g.weight_clip > 0.0 {
            clip_weights(critic, g.weight_clip);
        }
    }
    last_loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::layers::Act;
    use magail_model::nets::Policy;

    /// The WGAN critic, trained with RMSprop and weight clipping, scores samples of the
    /// "expert" distribution above those of a shifted "policy" distribution.
    #[test]
    fn critic_separates_two_distributions() {
        let mut rng = Rng::new(5);
        let mut critic = Critic::<f64>::new(4, 3, &[32, 32], Act::Tanh, 7);
        let mut opt = RmsProp::new(critic.num_params(), 5e-3);
        let sample = |shift: f64, rng: &mut Rng| {
            (
                DMatrix::from_fn(4, 256, |_, _| rng.normal() + shift),
                DMatrix::from_fn(3, 256, |_, _| rng.normal() * 0.5 + shift),
            )
        };
        for _ in 0..300 {
            let (ps, pa) = sample(0.0, &mut rng);
            let (es, ea) = sample(1.0, &mut rng);
            critic.wgan_loss_grad(&ps, &pa, &es, &ea);
            opt.step_module(&mut critic);
            clip_weights(&mut critic, 0.05);
        }
        let (ps, pa) = sample(0.0, &mut rng);
        let (es, ea) = sample(1.0, &mut rng);
        let (dp, de) = (
            critic.score(&ps, &pa).0.mean(),
            critic.score(&es, &ea).0.mean(),
        );
        assert!(de > dp, "expert {de} vs policy {dp}");
        // Clipping held: every weight within ±0.05.
        assert!(critic.flat_params().iter().all(|w| w.abs() <= 0.05 + 1e-15));
    }

    /// WGAN-GP: with the penalty on (and no clipping) the critic's gradient norm at
    /// interpolates of the two distributions is pulled to 1; without it, it drifts far away.
    /// The penalty is measured by the model's own double-backward (λ = 1, gradients cleared).
    #[test]
    fn the_gradient_penalty_option_holds_the_critics_gradient_norm_near_one() {
        let sample = |shift: f64, rng: &mut Rng| {
            (
                DMatrix::from_fn(4, 2_000, |_, _| rng.normal() + shift),
                DMatrix::from_fn(3, 2_000, |_, _| rng.normal() * 0.5 + shift),
            )
        };
        let mut data_rng = Rng::new(3);
        let (ps, pa) = sample(0.0, &mut data_rng);
        let (es, ea) = sample(2.0, &mut data_rng);
        let penalty_after = |grad_penalty: f64| {
            let g = GailConfig {
                grad_penalty,
                weight_clip: 0.0,
                critic_batch: 256,
                critic_lr: 5e-3,
                ..GailConfig::default()
            };
            let mut critic = Critic::<f64>::new(4, 3, &[32, 32], Act::Tanh, 7);
            let mut opt = RmsProp::new(critic.num_params(), g.critic_lr);
            let mut rng = Rng::new(9);
            train_critic(
                &mut critic,
                &mut opt,
                &mut rng,
                (&ps, &pa),
                (&es, &ea),
                400,
                &g,
            );
            let mid = |p: &DMatrix<f64>, e: &DMatrix<f64>| (p + e) * 0.5;
            critic.zero_grad();
            let penalty = critic.gradient_penalty_grad(&mid(&ps, &es), &mid(&pa, &ea), 1.0);
            let (dp, de) = (
                critic.score(&ps, &pa).0.mean(),
                critic.score(&es, &ea).0.mean(),
            );
            (penalty, de - dp)
        };
        let (with_gp, gap_gp) = penalty_after(10.0);
        let (without, _) = penalty_after(0.0);
        assert!(
            with_gp < 0.05,
            "mean (‖∇D‖ − 1)² with the penalty: {with_gp}"
        );
        assert!(
            without > 10.0 * with_gp,
            "without the penalty: {without} (with: {with_gp})"
        );
        assert!(
            gap_gp > 0.5,
            "the penalised critic still separates them: {gap_gp}"
        );
    }

    /// `gail.bc_steps` pulls the policy towards the demonstrations after the TRPO step: the
    /// expert NLL ends lower than without them, from the same state and batch; the TRPO step
    /// itself and log σ are the same in both, and the NLL is logged only when the steps run.
    #[test]
    fn bc_steps_after_the_trpo_step_lower_the_expert_nll_and_leave_log_std_alone() {
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg = cfg.for_algo(crate::config::Algo::GailGru, false, false, false);
        let frames = cfg.sim.episode_frames;
        let dim = cfg.model.obs_dim();
        let data = crate::fixtures::synthetic_expert_data(dim, 8, frames, 3);
        let trajs = crate::fixtures::synthetic_trajectories(dim, 4 * frames, frames, 4);
        let policy = Policy::<f64>::new(&cfg.model);
        let start = GailState::new(policy, &cfg);
        let nll = |p: &mut Policy<f64>| {
            let idx: Vec<usize> = (0..data.episodes.len()).collect();
            let (sb, act) = crate::bc::episode_batch(&data, &idx, 0, &vec![0; idx.len()]);
            magail_model::policy::bc_nll(p, &sb, &act).0
        };
        let (mut plain, mut with_bc) = (start.clone(), start.clone());
        cfg.gail.bc_steps = Some(0);
        let a = gail_update(&mut plain, &data, &cfg, &trajs);
        cfg.gail.bc_steps = Some(10);
        cfg.gail.bc_lr = Some(3e-3);
        let b = gail_update(&mut with_bc, &data, &cfg, &trajs);
        assert_eq!(a.trpo, b.trpo, "the same TRPO step");
        assert!(a.bc_nll.is_none() && b.bc_nll.is_some_and(f64::is_finite));
        // Their time is reported as a part of the policy update's, only when they run.
        assert!(a.bc_steps_seconds.is_none());
        assert!(
            b.bc_steps_seconds
                .is_some_and(|t| t > 0.0 && t <= b.policy_seconds)
        );
        let (na, nb) = (nll(&mut plain.policy), nll(&mut with_bc.policy));
        assert!(
            nb < na - 1e-3,
            "expert NLL with BC steps {nb} vs without {na}"
        );
        assert_eq!(plain.policy.log_std(), with_bc.policy.log_std());
        let line = serde_json::to_string(&a).expect("json");
        assert!(
            !line.contains("bc_nll") && !line.contains("bc_steps_seconds"),
            "no new key without the option: {line}"
        );
        assert!(
            serde_json::to_string(&b)
                .expect("json")
                .contains("\"bc_nll\"")
        );
    }

    /// A tiny GAIL-GRU run's config with `steps` BC steps at 3e-3, 8 synthetic expert demos and
    /// the state the steps start from.
    fn gru_bc_steps_fixture(steps: usize) -> (TrainConfig, ExpertData, GailState) {
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg = cfg.for_algo(crate::config::Algo::GailGru, false, false, false);
        cfg.gail.bc_steps = Some(steps);
        cfg.gail.bc_lr = Some(3e-3);
        let frames = cfg.sim.episode_frames;
        let data = crate::fixtures::synthetic_expert_data(cfg.model.obs_dim(), 8, frames, 3);
        let start = GailState::new(Policy::<f64>::new(&cfg.model), &cfg);
        (cfg, data, start)
    }

    /// `bc.global_read_dropout` reaches GAIL's BC steps for MA-GAIL (another θ, the same for
    /// the same state) and changes nothing for a policy without a global memory.
    #[test]
    fn gail_bc_steps_drop_global_reads_only_for_ma_gail() {
        let (mut cfg, data, start) = gru_bc_steps_fixture(3);
        let run = |cfg: &TrainConfig, start: &GailState| {
            let mut s = start.clone();
            bc_regularisation(&mut s, &data, cfg);
            s.policy.flat_params()
        };
        let gru = run(&cfg, &start);
        cfg.bc.global_read_dropout = 0.5;
        assert_eq!(
            run(&cfg, &start),
            gru,
            "a GRU policy has no global read to drop"
        );
        let mut ma = TrainConfig::preset("tiny").expect("tiny").for_algo(
            crate::config::Algo::MaGail,
            false,
            false,
            false,
        );
        ma.gail.bc_steps = Some(3);
        let mut policy = Policy::<f64>::new(&ma.model);
        if let Some(g) = policy.global_memory_mut() {
            let mut rng = Rng::new(2);
            g.iter_mut().for_each(|v| *v = rng.normal());
        }
        let ma_start = GailState::new(policy, &ma);
        let reading = run(&ma, &ma_start);
        ma.bc.global_read_dropout = 0.5;
        let dropping = run(&ma, &ma_start);
        assert_ne!(dropping, reading);
        assert_eq!(run(&ma, &ma_start), dropping);
    }

    /// GAIL's BC steps run at f64 under either precision (chosen over seeds;
    /// `bc_regularisation`): the same NLL and the same θ bit for
    /// bit under `precision = "f32"`, for a recurrent policy, and log σ stays untouched.
    #[test]
    fn gail_bc_steps_stay_f64_under_f32_precision() {
        let (mut cfg, data, start) = gru_bc_steps_fixture(5);
        let run = |cfg: &TrainConfig| {
            let mut s = start.clone();
            let nll = bc_regularisation(&mut s, &data, cfg);
            (s, nll)
        };
        let (s64, n64) = run(&cfg);
        cfg.learner.precision = Some(crate::config::Precision::F32);
        let (s32, n32) = run(&cfg);
        assert_eq!(n32, n64);
        assert_eq!(s32.policy.flat_params(), s64.policy.flat_params());
        assert_ne!(
            s64.policy.flat_params(),
            start.policy.flat_params(),
            "BC steps ran"
        );
        assert_eq!(s32.policy.log_std(), start.policy.log_std());
    }

    /// `gail.bc_adam = "carried"`: one Adam across iterations, so two iterations of 3 BC steps
    /// are one run of 6 steps from the same state (the BC steps draw only from the state's
    /// RNG); a fresh Adam per iteration restarts its moments, and the first iteration is the
    /// same either way.
    #[test]
    fn a_carried_bc_adam_makes_two_iterations_one_adam_run() {
        let (cfg, data, start) = gru_bc_steps_fixture(3);
        let mut carried = cfg.clone();
        carried.gail.bc_adam = crate::config::BcAdam::Carried;
        let carried_start = GailState::new(start.policy.clone(), &carried);
        assert!(start.bc_opt.is_none());
        let iterate = |cfg: &TrainConfig, s: &mut GailState| {
            bc_regularisation(s, &data, cfg);
            s.policy.flat_params()
        };
        let (mut f, mut c) = (start.clone(), carried_start.clone());
        let (f1, c1) = (iterate(&cfg, &mut f), iterate(&carried, &mut c));
        assert_eq!(
            f1, c1,
            "the first iteration starts from a fresh Adam either way"
        );
        let (f2, c2) = (iterate(&cfg, &mut f), iterate(&carried, &mut c));
        assert_eq!(c.bc_opt.as_ref().map(|o| o.t), Some(6));
        let mut six = cfg.clone();
        six.gail.bc_steps = Some(6);
        let mut one = start.clone();
        assert_eq!(
            iterate(&six, &mut one),
            c2,
            "carried: one Adam over both iterations"
        );
        assert_ne!(f2, c2, "fresh: the second iteration restarts the moments");
    }

    /// `gail.bc_batch_episodes` sets the BC steps' minibatch and nothing else: set to k it
    /// gives the steps of `bc.batch_episodes = k` bit for bit, unset it is `bc.batch_episodes`,
    /// and another size moves θ elsewhere.
    #[test]
    fn bc_steps_take_their_minibatch_from_gail_bc_batch_episodes() {
        let (cfg, data, start) = gru_bc_steps_fixture(3);
        let theta_after = |bc_stage: usize, gail: Option<usize>| {
            let mut c = cfg.clone();
            c.bc.batch_episodes = bc_stage;
            c.gail.bc_batch_episodes = gail;
            let mut s = start.clone();
            bc_regularisation(&mut s, &data, &c);
            s.policy.flat_params()
        };
        let two = theta_after(2, None);
        assert_eq!(theta_after(4, Some(2)), two, "the GAIL option wins");
        assert_eq!(theta_after(4, None), theta_after(6, Some(4)));
        assert_ne!(
            theta_after(4, None),
            two,
            "4 episodes per step are other steps"
        );
        assert_ne!(two, start.policy.flat_params(), "the steps ran");
    }

    #[test]
    fn training_seeds_never_collide_with_evaluation_seeds() {
        for it in 0..50 {
            for s in train_seeds(3, it, 16) {
                assert_eq!(s >> 63, 0);
            }
        }
        assert!(crate::eval::eval_seeds(3, 100).iter().all(|s| s >> 63 == 1));
        assert_ne!(train_seeds(3, 0, 4), train_seeds(3, 1, 4));
    }
}

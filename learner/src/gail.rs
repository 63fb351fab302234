//! One iteration of (MA-/Info-)GAIL: on-policy rollouts, WGAN critic (RMSprop, weight
//! clipping), rewards (critic score + memory smoothness + InfoGAIL term), GAE with a fitted
//! value net, and a TRPO step (docs/design.md §5.2–§5.7).

use crate::bc::select_columns;
use crate::config::{CriticActions, Precision, TrainConfig};
use crate::data::{ExpertData, shuffle};
use crate::gae::{gae, standardise};
use crate::trpo::{TrpoStats, trpo_step};
use magail_actor::{Agent, RolloutError, RolloutOptions, Trajectory, rollout_parallel};
use magail_model::Rng;
use magail_model::config::PolicyKind;
use magail_model::gaussian;
use magail_model::layers::MlpCache;
use magail_model::nets::{Critic, Policy, PolicyCache, Posterior, ValueNet};
use magail_model::optim::{Adam, RmsProp, clip_weights};
use magail_model::params::ModuleExt;
use magail_model::policy::{
    GaussianPolicy, SeqBatch, fisher_vector_product, surrogate, weighted_log_prob_grad,
};
use magail_sim::Track;
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

/// Everything the adversarial stage trains, plus its counters.
#[derive(Clone, Debug)]
pub struct GailState {
    pub policy: Policy<f64>,
    pub critic: Critic<f64>,
    pub critic_opt: RmsProp,
    pub value: ValueNet<f64>,
    pub value_opt: Adam,
    pub posterior: Option<(Posterior<f64>, Adam)>,
    /// Policy version: bumped by every TRPO iteration.
    pub version: u64,
    pub iteration: usize,
    pub rng: Rng,
}

impl GailState {
    pub fn new(policy: Policy<f64>, cfg: &TrainConfig) -> GailState {
        let m = policy.config().clone();
        let state_dim = critic_state_dim(&policy);
        let critic = Critic::new(state_dim, m.act_dim, &m.critic_hidden, m.act, m.seed ^ 0xC1);
        let value = ValueNet::new(state_dim, &m.value_hidden, m.act, m.seed ^ 0xA1);
        let posterior = (m.code_dim > 0).then(|| {
            let q = Posterior::new(
                m.obs_dim(),
                m.act_dim,
                m.code_dim,
                &m.posterior_hidden,
                m.act,
                m.seed ^ 0x90,
            );
            let opt = Adam::new(q.num_params(), 1e-3);
            (q, opt)
        });
        GailState {
            critic_opt: RmsProp::new(critic.num_params(), cfg.gail.critic_lr),
            value_opt: Adam::new(value.num_params(), cfg.gail.value_lr),
            critic,
            value,
            posterior,
            policy,
            version: 1,
            iteration: 0,
            rng: Rng::new(cfg.seed ^ 0x6A11),
        }
    }
}

/// Width of what the critic and the value net see: s̀ for MA-GAIL, the normalised
/// observation for the other policies.
pub fn critic_state_dim(policy: &Policy<f64>) -> usize {
    let c = policy.config();
    if c.kind == PolicyKind::Magail {
        c.aug_dim
    } else {
        c.obs_dim()
    }
}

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

/// Episodes of equal length batched in lockstep, with everything TRPO needs at the old θ.
#[derive(Debug)]
struct Group {
    batch: SeqBatch<f64>,
    /// Actions as sampled (the log-probabilities refer to these).
    actions: DMatrix<f64>,
    /// Actions as executed (clamped into range): what the critic sees.
    executed: DMatrix<f64>,
    codes: Vec<usize>,
    old_means: DMatrix<f64>,
    old_logp: Vec<f64>,
    cache: PolicyCache<f64>,
    critic_states: DMatrix<f64>,
    local_reads: Option<DMatrix<f64>>,
}

/// Trajectory indices grouped by episode length, with the length.
fn group_trajectories(trajs: &[Trajectory]) -> Vec<(Vec<usize>, usize)> {
    let mut by_len: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, t) in trajs.iter().enumerate() {
        match by_len.iter_mut().find(|(l, _)| *l == t.frames()) {
            Some((_, v)) => v.push(i),
            None => by_len.push((t.frames(), vec![i])),
        }
    }
    by_len
        .into_iter()
        .filter(|(l, _)| *l > 0)
        .map(|(l, v)| (v, l))
        .collect()
}

fn build_group(
    policy: &Policy<f64>,
    trajs: &[Trajectory],
    members: Vec<usize>,
    steps: usize,
    inputs_only: bool,
) -> Group {
    let batch = members.len();
    let dim = trajs[members[0]].obs_dim;
    let code_dim = policy.config().code_dim;
    let mut obs = DMatrix::zeros(dim, steps * batch);
    let mut actions = DMatrix::zeros(3, steps * batch);
    let mut executed = DMatrix::zeros(3, steps * batch);
    let ranges = [(-1.0, 1.0), (0.0, 1.0), (0.0, 1.0)];
    // Column slices rather than element indexing: this copy is on every iteration's path.
    let (o, a_s, e_s) = (
        obs.as_mut_slice(),
        actions.as_mut_slice(),
        executed.as_mut_slice(),
    );
    for (b, &i) in members.iter().enumerate() {
        let t = &trajs[i];
        for f in 0..steps {
            let col = f * batch + b;
            for (d, s) in o[col * dim..(col + 1) * dim]
                .iter_mut()
                .zip(&t.obs[f * dim..(f + 1) * dim])
            {
                *d = *s as f64;
            }
            for k in 0..3 {
                let a = t.actions[f * 3 + k] as f64;
                a_s[col * 3 + k] = a;
                e_s[col * 3 + k] = a.clamp(ranges[k].0, ranges[k].1);
            }
        }
    }
    let codes: Vec<usize> = members
        .iter()
        .map(|&i| trajs[i].code.unwrap_or(0))
        .collect();
    let mut sb = SeqBatch::new(obs, steps, batch);
    if code_dim > 0 {
        sb = sb.with_code(DMatrix::from_fn(code_dim, batch, |k, b| {
            if codes[b] == k { 1.0 } else { 0.0 }
        }));
    }
    let (old_means, old_logp, cache) = match (inputs_only, policy) {
        // The f32 path runs its own forward at θ_old: keep the network input only.
        (true, Policy::Mlp(p)) => (
            DMatrix::zeros(p.cfg.act_dim, 0),
            Vec::new(),
            PolicyCache::Mlp(Box::new(MlpCache {
                xs: vec![p.input(&sb)],
            })),
        ),
        _ => {
            let (old_means, cache) = policy.forward(&sb);
            let old_logp = gaussian::log_prob(&old_means, policy.log_std(), &actions);
            (old_means, old_logp, cache)
        }
    };
    let critic_states = critic_states(policy, &sb, &cache);
    let local_reads = cache.local_reads();
    Group {
        batch: sb,
        actions,
        executed,
        codes,
        old_means,
        old_logp,
        cache,
        critic_states,
        local_reads,
    }
}

fn critic_states(
    policy: &Policy<f64>,
    sb: &SeqBatch<f64>,
    cache: &PolicyCache<f64>,
) -> DMatrix<f64> {
    match cache.augmented() {
        Some(aug) => aug.clone(),
        // An MLP's input is the normalised observation (then the code, if any): the same
        // numbers, without normalising again.
        None if let PolicyCache::Mlp(c) = cache
            && policy.normalizer().dim() == sb.obs.nrows()
            && c.xs.first().is_some_and(|x| x.nrows() >= sb.obs.nrows()) =>
        {
            c.xs[0].rows(0, sb.obs.nrows()).into_owned()
        }
        None => {
            let mut x = sb.obs.clone();
            if policy.normalizer().dim() == x.nrows() {
                policy.normalizer().apply(&mut x);
            }
            x
        }
    }
}

fn cosine(a: nalgebra::DVectorView<'_, f64>, b: nalgebra::DVectorView<'_, f64>) -> f64 {
    let (na, nb) = (a.norm(), b.norm());
    if na < 1e-12 || nb < 1e-12 {
        1.0
    } else {
        a.dot(&b) / (na * nb)
    }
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

/// Runs one GAIL iteration with in-process actors (rayon), updating `state` in place.
pub fn gail_iteration(
    state: &mut GailState,
    data: &ExpertData,
    cfg: &TrainConfig,
    track: &Arc<Track>,
) -> Result<IterationStats, RolloutError> {
    let t0 = Instant::now();
    let seeds = train_seeds(cfg.seed, state.iteration, cfg.gail.batch_episodes);
    let opts = rollout_options(state, cfg);
    let trajs = rollout_parallel(Agent::Policy(&state.policy), &cfg.sim, track, &seeds, &opts)?;
    let rollout_seconds = t0.elapsed().as_secs_f64();
    let mut stats = gail_update(state, data, cfg, &trajs);
    stats.rollout_seconds = rollout_seconds;
    Ok(stats)
}

/// On-policy trajectories batched for the learner: shards of a few equal-length episodes in
/// lockstep (the unit of parallel work on the rayon pool), each with the policy's forward pass
/// at the old θ, plus the states and executed actions the critic and the value net see. Every
/// per-frame vector of the update (rewards, values, advantages) runs in *batch order*: shard
/// after shard, column `t·batch + b` within a shard.
#[derive(Debug)]
pub struct PolicyBatch {
    groups: Vec<Group>,
    /// Critic and value-net inputs (s̀ or the normalised observation), batch order.
    pub states: DMatrix<f64>,
    /// Actions as executed (clamped into range), batch order.
    pub executed: DMatrix<f64>,
    /// Actions as sampled from the policy (before the simulator's clamp), batch order.
    pub sampled: DMatrix<f64>,
    /// Built by [`PolicyBatch::for_update`] for the f32 path: no f64 forward at θ_old.
    inputs_only: bool,
}

impl PolicyBatch {
    /// Groups `trajs` by length into shards of at most `shard_episodes` episodes and runs the
    /// policy forward on every shard (in parallel). Empty trajectories are skipped.
    pub fn new(policy: &Policy<f64>, trajs: &[Trajectory], shard_episodes: usize) -> PolicyBatch {
        PolicyBatch::build(policy, trajs, shard_episodes, false)
    }

    /// The batch [`policy_update`] needs under `cfg`: [`PolicyBatch::new`], except that on the
    /// f32 path (`[learner] precision = "f32"`, MLP policy) the f64 forward at θ_old is
    /// skipped — that path runs its own — and each shard keeps only the network input.
    pub fn for_update(
        policy: &Policy<f64>,
        trajs: &[Trajectory],
        cfg: &TrainConfig,
    ) -> PolicyBatch {
        let inputs_only =
            cfg.learner.precision == Precision::F32 && matches!(policy, Policy::Mlp(_));
        PolicyBatch::build(policy, trajs, cfg.gail.shard_episodes, inputs_only)
    }

    fn build(
        policy: &Policy<f64>,
        trajs: &[Trajectory],
        shard_episodes: usize,
        inputs_only: bool,
    ) -> PolicyBatch {
        let shards: Vec<(Vec<usize>, usize)> = group_trajectories(trajs)
            .into_iter()
            .flat_map(|(members, steps)| {
                members
                    .chunks(shard_episodes.max(1))
                    .map(|c| (c.to_vec(), steps))
                    .collect::<Vec<_>>()
            })
            .collect();
        let groups: Vec<Group> = shards
            .into_par_iter()
            .map(|(members, steps)| build_group(policy, trajs, members, steps, inputs_only))
            .collect();
        let states = crate::data::hcat(groups.iter().map(|gr| &gr.critic_states));
        let executed = crate::data::hcat(groups.iter().map(|gr| &gr.executed));
        let sampled = crate::data::hcat(groups.iter().map(|gr| &gr.actions));
        PolicyBatch {
            groups,
            states,
            executed,
            sampled,
            inputs_only,
        }
    }

    /// Frames in the batch.
    pub fn frames(&self) -> usize {
        self.groups.iter().map(|gr| gr.batch.len()).sum()
    }

    /// Shards (lockstep groups of equal-length episodes).
    pub fn shards(&self) -> usize {
        self.groups.len()
    }

    /// Per shard, in batch order: the forward cache at the old θ and the sampled actions
    /// (what the f32 path of [`policy_update`] starts from).
    pub(crate) fn mlp_inputs(&self) -> impl Iterator<Item = (&PolicyCache<f64>, &DMatrix<f64>)> {
        self.groups.iter().map(|gr| (&gr.cache, &gr.actions))
    }

    /// One forward and one backward pass of the policy's log-likelihood over every shard (in
    /// parallel, like the update), returning the mean log-likelihood of the sampled actions.
    /// This is the unit `magail bench learner` measures a whole iteration against.
    pub fn forward_backward(&self, policy: &Policy<f64>) -> f64 {
        let n = self.frames().max(1) as f64;
        self.groups
            .par_iter()
            .map(|gr| {
                let mut p = policy.clone();
                let w = vec![1.0 / n; gr.batch.len()];
                let (lp, _) = weighted_log_prob_grad(&mut p, &gr.batch, &gr.actions, &w);
                lp.iter().sum::<f64>() / n
            })
            .sum()
    }
}

/// GAE with the value net's predictions `values_all` (episodes cut at the configured
/// episode length are bootstrapped), advantages standardised; returns (advantages, returns),
/// both in batch order.
pub(crate) fn advantages_and_returns(
    batch: &PolicyBatch,
    rewards: &[f64],
    values_all: &[f64],
    cfg: &TrainConfig,
) -> (Vec<f64>, Vec<f64>) {
    let g = &cfg.gail;
    let mut advantages = vec![0.0; rewards.len()];
    let mut returns = vec![0.0; rewards.len()];
    let lost_value = absorbing_value(rewards, g);
    let mut offset = 0;
    for gr in &batch.groups {
        let (steps, nb) = (gr.batch.steps, gr.batch.batch);
        for b in 0..nb {
            let r: Vec<f64> = (0..steps).map(|t| rewards[offset + t * nb + b]).collect();
            let v: Vec<f64> = (0..steps)
                .map(|t| values_all[offset + t * nb + b])
                .collect();
            let truncated = steps >= cfg.sim.episode_frames;
            let bootstrap = if truncated { v[steps - 1] } else { lost_value };
            let (a, ret) = gae(&r, &v, bootstrap, g.gamma, g.gae_lambda);
            for t in 0..steps {
                advantages[offset + t * nb + b] = a[t];
                returns[offset + t * nb + b] = ret[t];
            }
        }
        offset += steps * nb;
    }
    standardise(&mut advantages);
    (advantages, returns)
}

/// The value of the state after an episode that ended before the time limit (the car was
/// lost off the road). With `absorbing` off (the default), 0 — but rewards are standardised
/// to mean 0, so wherever the policy scores below average, ending the episode raises the
/// return: GAIL is not told that giving up is bad. With it on, the lost car sits in an
/// absorbing state forever (as in Kostrikov et al.'s Discriminator-Actor-Critic): the experts
/// never reach it, so an ideal critic would score it no higher than anything the policy did,
/// and it is given the batch's lowest per-frame reward for every remaining step,
/// r_min / (1 − γ). Off by default because in two quick MA-GAIL runs it did not help (seed 0:
/// 49.0 off-road frames against 6.7 without; seed 1: 66.1 against 56.3).
pub(crate) fn absorbing_value(rewards: &[f64], g: &crate::config::GailConfig) -> f64 {
    let worst = rewards.iter().copied().fold(f64::INFINITY, f64::min);
    if !g.absorbing || !worst.is_finite() {
        return 0.0;
    }
    worst / (1.0 - g.gamma).max(1e-6)
}

/// The Adam steps of one value fit over `frames` frames: `value_epochs` passes, each either
/// one full-batch step (`None`; `value_batch` = 0 or ≥ `frames`) or the frames shuffled and
/// cut into minibatches of `value_batch` columns (a short last one is kept).
pub(crate) fn value_minibatches(
    frames: usize,
    g: &crate::config::GailConfig,
    rng: &mut Rng,
) -> Vec<Option<Vec<usize>>> {
    if g.value_batch == 0 || g.value_batch >= frames {
        return vec![None; g.value_epochs];
    }
    let mut steps = Vec::new();
    let mut order: Vec<usize> = (0..frames).collect();
    for _ in 0..g.value_epochs {
        shuffle(&mut order, rng);
        steps.extend(order.chunks(g.value_batch).map(|c| Some(c.to_vec())));
    }
    steps
}

/// The value-fit loss reported for an iteration: the frame-weighted mean over the steps of
/// the last pass (one minibatch alone would be a noisy figure).
pub(crate) struct LastPassLoss {
    from: usize,
    sum: f64,
    frames: f64,
}

impl LastPassLoss {
    pub(crate) fn new(steps: &[Option<Vec<usize>>], value_epochs: usize) -> LastPassLoss {
        let per_pass = steps.len() / value_epochs.max(1);
        LastPassLoss {
            from: steps.len().saturating_sub(per_pass),
            sum: 0.0,
            frames: 0.0,
        }
    }

    /// Records step `k`'s loss over `frames` frames.
    pub(crate) fn add(&mut self, k: usize, loss: f64, frames: usize) {
        if k >= self.from {
            self.sum += loss * frames as f64;
            self.frames += frames as f64;
        }
    }

    pub(crate) fn mean(&self) -> f64 {
        if self.frames > 0.0 {
            self.sum / self.frames
        } else {
            0.0
        }
    }
}

/// What the policy half of an iteration did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PolicyUpdate {
    /// Value-net loss: the frame-weighted mean over the last pass of the fit.
    pub value_loss: f64,
    pub trpo: TrpoStats,
}

/// The policy half of an iteration, the same for every GAIL variant: GAE with the value net's
/// predictions (episodes cut at the configured episode length are bootstrapped), standardised
/// advantages, the value fit on the returns ([`value_minibatches`]), and the
/// TRPO step (surrogate gradient, CG on Fisher-vector products of every k-th shard, KL line
/// search) on the rayon pool. `rewards` holds one reward per frame in batch order.
///
/// Panics if `rewards.len()` differs from `batch.frames()` (a programming error).
pub fn policy_update(
    state: &mut GailState,
    cfg: &TrainConfig,
    batch: &PolicyBatch,
    rewards: &[f64],
) -> PolicyUpdate {
    assert_eq!(
        rewards.len(),
        batch.frames(),
        "policy_update: one reward per frame of the batch"
    );
    if cfg.learner.precision == Precision::F32
        && let Some(out) = crate::mlp32::policy_update_f32(state, cfg, batch, rewards)
    {
        return out;
    }
    assert!(
        !batch.inputs_only,
        "policy_update: the f64 path needs a batch with the forward at θ_old (PolicyBatch::new)"
    );
    let g = &cfg.gail;
    let groups = &batch.groups;
    let policy_states = &batch.states;
    let values_all = state.value.predict(policy_states);
    let (advantages, returns) = advantages_and_returns(batch, rewards, &values_all, cfg);
    let mut out = PolicyUpdate::default();
    let steps = value_minibatches(returns.len(), g, &mut state.rng);
    let mut last_pass = LastPassLoss::new(&steps, g.value_epochs);
    for (k, step) in steps.into_iter().enumerate() {
        let (loss, frames) = match step {
            None => (state.value.mse_grad(policy_states, &returns), returns.len()),
            Some(idx) => {
                let targets: Vec<f64> = idx.iter().map(|&j| returns[j]).collect();
                let x = select_columns(policy_states, &idx);
                (state.value.mse_grad(&x, &targets), idx.len())
            }
        };
        last_pass.add(k, loss, frames);
        state.value_opt.step_module(&mut state.value);
    }
    out.value_loss = last_pass.mean();

    // TRPO on the surrogate, summed over the shards with frame weights; Fisher-vector
    // products on every k-th shard (k = 1 / fvp_fraction), all on the rayon pool.
    let nf = rewards.len().max(1) as f64;
    let theta = state.policy.flat_params();
    let weights: Vec<f64> = groups.iter().map(|gr| gr.batch.len() as f64 / nf).collect();
    let mut offsets = Vec::with_capacity(groups.len());
    let mut acc = 0;
    for gr in groups {
        offsets.push(acc);
        acc += gr.batch.len();
    }
    let base = &state.policy;
    let parts: Vec<(f64, Vec<f64>)> = groups
        .par_iter()
        .zip(offsets.par_iter())
        .map(|(gr, &off)| {
            let mut p = base.clone();
            surrogate(
                &mut p,
                &gr.batch,
                &gr.actions,
                &advantages[off..off + gr.batch.len()],
                &gr.old_logp,
            )
        })
        .collect();
    let mut grad = vec![0.0; theta.len()];
    let mut surr_before = 0.0;
    for ((s, gs), w) in parts.into_iter().zip(&weights) {
        surr_before += w * s;
        for (a, b) in grad.iter_mut().zip(gs) {
            *a += w * b;
        }
    }
    let stride = (1.0 / g.fvp_fraction.clamp(1e-3, 1.0)).round().max(1.0) as usize;
    let fvp_groups: Vec<&Group> = groups.iter().step_by(stride).collect();
    let fvp_frames: f64 = fvp_groups.iter().map(|gr| gr.batch.len() as f64).sum();
    let fvp = |v: &[f64]| {
        let parts: Vec<Vec<f64>> = fvp_groups
            .par_iter()
            .map(|gr| {
                let mut p = base.clone();
                let w = gr.batch.len() as f64 / fvp_frames;
                fisher_vector_product(&mut p, &gr.batch, &gr.cache, v, 0.0)
                    .into_iter()
                    .map(|x| w * x)
                    .collect()
            })
            .collect();
        let mut out = vec![0.0; v.len()];
        for part in parts {
            for (o, x) in out.iter_mut().zip(part) {
                *o += x;
            }
        }
        out
    };
    let old_log_std = state.policy.log_std().clone();
    let eval = |t: &[f64]| {
        let parts: Vec<(f64, f64)> = groups
            .par_iter()
            .zip(offsets.par_iter())
            .zip(weights.par_iter())
            .map(|((gr, &off), &w)| {
                let mut candidate = base.clone();
                if candidate.set_flat_params(t).is_err() {
                    return (f64::NAN, f64::NAN);
                }
                let (means, _) = candidate.forward(&gr.batch);
                let lp = gaussian::log_prob(&means, candidate.log_std(), &gr.actions);
                let adv = &advantages[off..off + gr.batch.len()];
                let n = lp.len().max(1) as f64;
                let s = lp
                    .iter()
                    .zip(&gr.old_logp)
                    .zip(adv)
                    .map(|((l, o), a)| (l - o).exp() * a)
                    .sum::<f64>()
                    / n;
                let k = gaussian::kl(&gr.old_means, &old_log_std, &means, candidate.log_std());
                let kl = k.iter().sum::<f64>() / k.len().max(1) as f64;
                (w * s, w * kl)
            })
            .collect();
        parts
            .into_iter()
            .fold((0.0, 0.0), |(a, b), (s, k)| (a + s, b + k))
    };
    let (next, trpo) = trpo_step(&theta, &grad, fvp, eval, surr_before, &cfg.trpo);
    if trpo.accepted {
        let _ = state.policy.set_flat_params(&next);
    }
    out.trpo = trpo;
    out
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
    let mut last_loss = 0.0;
    let warmup = if state.iteration == 0 {
        g.critic_warmup
    } else {
        0
    };
    for _ in 0..g.n_critic + warmup {
        let pi: Vec<usize> = (0..g.critic_batch)
            .map(|_| state.rng.below(policy_states.ncols()))
            .collect();
        let ei: Vec<usize> = (0..g.critic_batch)
            .map(|_| state.rng.below(expert_states.ncols()))
            .collect();
        last_loss = state.critic.wgan_loss_grad(
            &select_columns(policy_states, &pi),
            &select_columns(policy_actions, &pi),
            &select_columns(&expert_states, &ei),
            &select_columns(&eact, &ei),
        );
        state.critic_opt.step_module(&mut state.critic);
        if g.weight_clip > 0.0 {
            clip_weights(&mut state.critic, g.weight_clip);
        }
    }
    stats.critic_loss = last_loss;
    stats.expert_score = state.critic.score(&expert_states, &eact).0.mean();
    stats.critic_seconds = t1.elapsed().as_secs_f64();

    // 4. Rewards: standardised critic scores + memory smoothness + InfoGAIL term.
    let t2 = Instant::now();
    let mut rewards: Vec<f64> = state
        .critic
        .score(policy_states, policy_actions)
        .0
        .iter()
        .copied()
        .collect();
    stats.policy_score = rewards.iter().sum::<f64>() / rewards.len().max(1) as f64;
    standardise(&mut rewards);
    let (mut ra_total, mut info_total) = (0.0, 0.0);
    let mut offset = 0;
    for gr in &batch.groups {
        let (steps, nb) = (gr.batch.steps, gr.batch.batch);
        let info_logq = match (&state.posterior, g.lambda_info > 0.0) {
            (Some((q, _)), true) => {
                let mut x = gr.batch.obs.clone();
                if state.policy.normalizer().dim() == x.nrows() {
                    state.policy.normalizer().apply(&mut x);
                }
                Some(q.log_probs(&x, &gr.executed))
            }
            _ => None,
        };
        for b in 0..nb {
            let mut episode_reward = 0.0;
            for t in 0..steps {
                let col = t * nb + b;
                let r = &mut rewards[offset + col];
                if let (Some(m), true, true) = (&gr.local_reads, g.lambda_ra > 0.0, t > 0) {
                    let ra = -g.lambda_ra * (1.0 - cosine(m.column(col), m.column(col - nb)));
                    *r += ra;
                    ra_total += ra;
                }
                if let Some(lq) = &info_logq {
                    let term = g.lambda_info * lq[(gr.codes[b], col)];
                    *r += term;
                    info_total += term;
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
            let mut x = gr.batch.obs.clone();
            if state.policy.normalizer().dim() == x.nrows() {
                state.policy.normalizer().apply(&mut x);
            }
            let codes: Vec<usize> = (0..gr.batch.len())
                .map(|col| gr.codes[col % gr.batch.batch])
                .collect();
            for _ in 0..5 {
                q.nll_grad(&x, &gr.executed, &codes);
                opt.step_module(q);
            }
        }
    }

    // 5. Values, advantages, value fit and the TRPO step.
    let update = policy_update(state, cfg, &batch, &rewards);
    stats.value_loss = update.value_loss;
    stats.trpo = update.trpo;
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
        let (gobs, n) = data.global_batch(state.policy.config().global_slots, &mut state.rng);
        state.policy.rebuild_global(&gobs, n);
        stats.global_refresh_seconds = t3.elapsed().as_secs_f64();
    }
    stats
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Precision;
    use crate::mlp32::{PolicyEngine, ValueEngine};
    use magail_model::layers::Act;
    use magail_model::policy::surrogate_and_kl;

    #[test]
    fn a_lost_car_is_worth_the_worst_reward_forever() {
        let mut g = crate::config::GailConfig {
            gamma: 0.9,
            absorbing: true,
            ..Default::default()
        };
        let r = [0.5, -2.0, 1.0];
        assert!((absorbing_value(&r, &g) - (-2.0 / 0.1)).abs() < 1e-12);
        // Ending early is then worse than going on at the worst per-frame reward: the
        // discounted sum of r_min over any finite horizon is above r_min / (1 − γ).
        let horizon: f64 = (0..50).map(|k| -2.0 * 0.9f64.powi(k)).sum();
        assert!(absorbing_value(&r, &g) < horizon);
        g.absorbing = false;
        assert_eq!(absorbing_value(&r, &g), 0.0);
        assert_eq!(absorbing_value(&[], &g), 0.0);
    }

    #[test]
    fn the_reported_value_loss_is_the_last_pass_mean() {
        let g = crate::config::GailConfig {
            value_epochs: 2,
            value_batch: 4,
            ..Default::default()
        };
        // 10 frames: passes of 4 + 4 + 2; only the second pass counts, weighted by frames.
        let steps = value_minibatches(10, &g, &mut Rng::new(1));
        let mut l = LastPassLoss::new(&steps, g.value_epochs);
        for (k, (loss, n)) in [(9.0, 4), (9.0, 4), (9.0, 2), (1.0, 4), (2.0, 4), (4.0, 2)]
            .into_iter()
            .enumerate()
        {
            l.add(k, loss, n);
        }
        assert!((l.mean() - (4.0 + 8.0 + 8.0) / 10.0).abs() < 1e-12);
        // Full batch: the last step alone, as before.
        let full = vec![None; 3];
        let mut l = LastPassLoss::new(&full, 3);
        [5.0, 3.0, 2.0]
            .into_iter()
            .enumerate()
            .for_each(|(k, v)| l.add(k, v, 10));
        assert_eq!(l.mean(), 2.0);
    }

    #[test]
    fn value_minibatches_cover_every_frame_once_per_epoch() {
        let mut g = crate::config::GailConfig {
            value_epochs: 3,
            value_batch: 4,
            ..Default::default()
        };
        let mut rng = Rng::new(5);
        let steps = value_minibatches(10, &g, &mut rng);
        // 10 frames in minibatches of 4: 4 + 4 + 2 per epoch.
        assert_eq!(steps.len(), 9);
        for epoch in steps.chunks(3) {
            let mut seen: Vec<usize> = epoch.iter().flat_map(|s| s.clone().expect("mb")).collect();
            assert_eq!(epoch[0].as_ref().map(Vec::len), Some(4));
            seen.sort_unstable();
            assert_eq!(seen, (0..10).collect::<Vec<_>>());
        }
        assert_ne!(steps[0], steps[3], "reshuffled every epoch");
        // Same seed, same minibatches.
        assert_eq!(steps, value_minibatches(10, &g, &mut Rng::new(5)));
        // Full batch: one step per epoch, no minibatch bigger than the batch.
        for b in [0, 10, 64] {
            g.value_batch = b;
            assert_eq!(value_minibatches(10, &g, &mut rng), vec![None; 3]);
        }
    }

    fn rel(a: &[f64], b: &[f64]) -> f64 {
        let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
        let n: f64 = b.iter().map(|y| y * y).sum();
        (d / n.max(1e-300)).sqrt()
    }

    /// The MLP-only work on a small batch: 250-frame episodes, so shards of 2 episodes.
    fn mlp_case(samples: usize) -> (TrainConfig, GailState, Vec<Trajectory>) {
        let cfg = crate::bench::mlp_only_config();
        let trajs = crate::bench::synthetic_trajectories(cfg.model.obs_dim(), samples, 250, 11);
        let state = GailState::new(Policy::new(&cfg.model), &cfg);
        (cfg, state, trajs)
    }

    /// The critic's policy side: executed actions are the sampled ones clamped into the
    /// simulator's ranges; `critic_actions = "sampled"` hands the critic the raw samples.
    #[test]
    fn the_critic_sees_executed_or_sampled_actions() {
        let (_, state, trajs) = mlp_case(600);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        let (ex, sa) = (&batch.executed, &batch.sampled);
        assert_eq!(ex.shape(), sa.shape());
        let ranges = [(-1.0, 1.0), (0.0, 1.0), (0.0, 1.0)];
        let mut clamped = 0;
        for (e, s) in ex.column_iter().zip(sa.column_iter()) {
            for k in 0..3 {
                assert_eq!(e[k], s[k].clamp(ranges[k].0, ranges[k].1));
                clamped += usize::from(e[k] != s[k]);
            }
        }
        assert!(
            clamped > 100,
            "the synthetic pedals leave their range: {clamped}"
        );
    }

    /// Every f32 pass against the f64 code on the same shards: surrogate and its gradient,
    /// Fisher-vector products on a subset of the shards, the line search's surrogate and KL,
    /// the value net's predictions, loss and gradient.
    #[test]
    fn f32_passes_match_the_f64_passes() {
        let (_, state, trajs) = mlp_case(1_250);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        assert_eq!(batch.shards(), 3);
        let mut rng = Rng::new(8);
        let adv: Vec<f64> = (0..batch.frames()).map(|_| rng.normal()).collect();
        let fvp_shards = [true, false, true];
        let mut eng =
            PolicyEngine::new(&state.policy, &batch, &adv, &fvp_shards).expect("an MLP policy");
        let nf = batch.frames() as f64;
        let (mut s64, mut g64) = (0.0, vec![0.0; state.policy.num_params()]);
        let mut off = 0;
        for gr in &batch.groups {
            let n = gr.batch.len();
            let mut p = state.policy.clone();
            let adv_g = &adv[off..off + n];
            let (s, g) = surrogate(&mut p, &gr.batch, &gr.actions, adv_g, &gr.old_logp);
            s64 += s * n as f64 / nf;
            g64.iter_mut()
                .zip(g)
                .for_each(|(a, b)| *a += b * n as f64 / nf);
            off += n;
        }
        let (s32, g32) = eng.surrogate_grad();
        assert!(
            (s32 - s64).abs() < 1e-6 * (1.0 + s64.abs()),
            "{s32} vs {s64}"
        );
        assert!(
            rel(&g32, &g64) < 1e-4,
            "gradient rel. error {}",
            rel(&g32, &g64)
        );

        let v: Vec<f64> = (0..g64.len()).map(|_| rng.normal()).collect();
        let fvp_frames = (batch.groups[0].batch.len() + batch.groups[2].batch.len()) as f64;
        let mut f64v = vec![0.0; v.len()];
        for gr in [&batch.groups[0], &batch.groups[2]] {
            let mut p = state.policy.clone();
            let w = gr.batch.len() as f64 / fvp_frames;
            let fv = fisher_vector_product(&mut p, &gr.batch, &gr.cache, &v, 0.0);
            f64v.iter_mut().zip(fv).for_each(|(a, b)| *a += w * b);
        }
        let f32v = eng.fvp(&v);
        assert!(
            rel(&f32v, &f64v) < 1e-4,
            "FVP rel. error {}",
            rel(&f32v, &f64v)
        );

        let theta: Vec<f64> = state
            .policy
            .flat_params()
            .iter()
            .zip(&v)
            .map(|(t, d)| t + 0.01 * d)
            .collect();
        let mut cand = state.policy.clone();
        cand.set_flat_params(&theta).expect("θ length");
        let (mut sr, mut kr, mut off) = (0.0, 0.0, 0);
        for gr in &batch.groups {
            let n = gr.batch.len();
            let (a, b) = surrogate_and_kl(
                &cand,
                &gr.batch,
                &gr.actions,
                &adv[off..off + n],
                &gr.old_logp,
                &gr.old_means,
                state.policy.log_std(),
            );
            sr += a * n as f64 / nf;
            kr += b * n as f64 / nf;
            off += n;
        }
        let (s, k) = eng.eval(&theta);
        assert!(
            (s - sr).abs() < 1e-5 * (1.0 + sr.abs()),
            "surrogate {s} vs {sr}"
        );
        assert!(kr > 0.0 && (k - kr).abs() < 1e-4 * kr, "KL {k} vs {kr}");
        let (s0, k0) = eng.eval(&state.policy.flat_params());
        assert!(
            (s0 - s32).abs() < 1e-12 && k0.abs() < 1e-9,
            "at θ_old: {s0}, KL {k0}"
        );
        assert!(
            eng.eval(&theta[1..]).0.is_nan(),
            "a θ of the wrong length is rejected"
        );

        let targets: Vec<f64> = (0..batch.frames()).map(|_| rng.normal()).collect();
        let mut ve = ValueEngine::new(&state.value.net, &batch.states);
        let p64 = state.value.predict(&batch.states);
        assert!(rel(&ve.predict(), &p64) < 1e-5);
        let (l32, vg32) = ve.mse_grad(&targets);
        let mut value = state.value.clone();
        let l64 = value.mse_grad(&batch.states, &targets);
        assert!((l32 - l64).abs() < 1e-5 * l64, "value loss {l32} vs {l64}");
        assert!(rel(&vg32, &value.flat_grad()) < 1e-4);
    }

    /// `[learner] precision = "f32"` gives the same update as the f64 path within f32
    /// tolerance, and the same result twice at a given thread count.
    #[test]
    fn the_f32_update_matches_the_f64_update() {
        let (mut cfg, start, trajs) = mlp_case(1_500);
        cfg.gail.fvp_fraction = 0.5;
        let mut rng = Rng::new(21);
        let rewards: Vec<f64> = (0..1_500).map(|_| rng.normal()).collect();
        let run = |cfg: &TrainConfig| {
            let mut s = start.clone();
            let batch = PolicyBatch::for_update(&s.policy, &trajs, cfg);
            let u = policy_update(&mut s, cfg, &batch, &rewards);
            (s, u, batch.inputs_only)
        };
        let (s64, u64, io64) = run(&cfg);
        cfg.learner.precision = Precision::F32;
        let (s32, u32, io32) = run(&cfg);
        assert!(!io64 && io32, "only the f32 path skips the f64 forward");
        assert!(u64.trpo.accepted && u32.trpo.accepted);
        assert_eq!(u32.trpo.cg_iterations, u64.trpo.cg_iterations);
        assert_eq!(u32.trpo.backtracks, u64.trpo.backtracks);
        assert!((u32.trpo.kl - u64.trpo.kl).abs() < 1e-3 * u64.trpo.kl);
        assert!((u32.value_loss - u64.value_loss).abs() < 1e-4 * u64.value_loss);
        let delta = |s: &GailState, f: &dyn Fn(&GailState) -> Vec<f64>| {
            f(s).iter()
                .zip(f(&start))
                .map(|(a, b)| a - b)
                .collect::<Vec<_>>()
        };
        let policy = |s: &GailState| s.policy.flat_params();
        let value = |s: &GailState| s.value.flat_params();
        let (d32, d64) = (delta(&s32, &policy), delta(&s64, &policy));
        assert!(
            rel(&d32, &d64) < 1e-3,
            "policy step rel. error {}",
            rel(&d32, &d64)
        );
        let (v32, v64) = (delta(&s32, &value), delta(&s64, &value));
        assert!(
            rel(&v32, &v64) < 1e-3,
            "value step rel. error {}",
            rel(&v32, &v64)
        );
        let (again, _, _) = run(&cfg);
        assert_eq!(again.policy.flat_params(), s32.policy.flat_params());
        let (two, _, _) = crate::bench::with_threads(2, || run(&cfg)).expect("pool");
        assert!(rel(&delta(&two, &policy), &d32) < 1e-4);
    }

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
    /// The policy half on its own: with reward = the sampled steering action and no
    /// discounting, the TRPO step moves the mean steering up, inside the trust region.
    #[test]
    fn policy_update_follows_the_rewards_within_the_trust_region() {
        let mut cfg = crate::bench::mlp_only_config();
        cfg.gail.gamma = 0.0;
        cfg.gail.gae_lambda = 0.0;
        let trajs = crate::bench::synthetic_trajectories(cfg.model.obs_dim(), 1_000, 250, 4);
        let mut state = GailState::new(Policy::new(&cfg.model), &cfg);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        assert_eq!((batch.frames(), batch.shards()), (1_000, 2));
        assert_eq!(batch.states.shape(), (cfg.model.obs_dim(), 1_000));
        // Rewards in batch order: shard after shard, column t·batch + b.
        let mut rewards = Vec::new();
        for shard in trajs.chunks(2) {
            for t in 0..250 {
                for tr in shard {
                    rewards.push(tr.actions[t * 3] as f64);
                }
            }
        }
        let mean_steer = |p: &Policy<f64>| {
            let (m, _) = p.forward(&batch.groups[0].batch);
            m.row(0).mean()
        };
        let loglik = batch.forward_backward(&state.policy);
        let lp = gaussian::log_prob(
            &batch.groups[0].old_means,
            state.policy.log_std(),
            &batch.groups[0].actions,
        );
        let lp1 = gaussian::log_prob(
            &batch.groups[1].old_means,
            state.policy.log_std(),
            &batch.groups[1].actions,
        );
        let expected = (lp.iter().sum::<f64>() + lp1.iter().sum::<f64>()) / 1_000.0;
        assert!((loglik - expected).abs() < 1e-9, "{loglik} vs {expected}");
        let before = mean_steer(&state.policy);
        let out = policy_update(&mut state, &cfg, &batch, &rewards);
        assert!(out.trpo.accepted, "{:?}", out.trpo);
        assert!(out.trpo.kl <= cfg.trpo.kl_slack * cfg.trpo.max_kl);
        assert!(out.value_loss.is_finite());
        let after = mean_steer(&state.policy);
        assert!(after > before, "mean steering {before} -> {after}");
    }

    #[test]
    #[should_panic(expected = "one reward per frame")]
    fn policy_update_rejects_a_reward_vector_of_the_wrong_length() {
        let cfg = crate::bench::mlp_only_config();
        let trajs = crate::bench::synthetic_trajectories(cfg.model.obs_dim(), 20, 10, 4);
        let mut state = GailState::new(Policy::new(&cfg.model), &cfg);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        policy_update(&mut state, &cfg, &batch, &[0.0; 19]);
    }
}

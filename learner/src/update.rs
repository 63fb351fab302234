//! The policy half of a GAIL iteration, written once (docs/design.md §5.5–§5.6): GAE and the
//! value fit, then TRPO's surrogate gradient, conjugate gradient on Fisher-vector products and
//! the KL line search. Where the arithmetic runs — f64 shard passes or the f32 engines — is a
//! [`Kernels`] choice behind two small traits, so a new precision or policy kind adds a
//! backend, never a second update.

use crate::backend::{TrpoObjective, ValueFit};
use crate::batch::{Group, PolicyBatch, f32_update};
use crate::bc::select_columns;
use crate::config::{Precision, TrainConfig};
use crate::data::shuffle;
use crate::gae::{gae, standardise};
use crate::state::GailState;
use crate::trpo::{TrpoStats, trpo_step};
use magail_model::Rng;
use magail_model::gaussian;
use magail_model::nets::{Policy, ValueNet};
use magail_model::params::ModuleExt;
use magail_model::policy::{GaussianPolicy, fisher_vector_product, surrogate};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::cell::RefCell;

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
    let lost_value = crate::rewards::absorbing_value(rewards, g);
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

/// The policy half of an iteration, the same for every GAIL variant and every precision: GAE
/// with the value net's predictions (episodes cut at the configured episode length are
/// bootstrapped), standardised advantages, the value fit on the returns
/// ([`value_minibatches`]), and the TRPO step (surrogate gradient, CG on Fisher-vector products
/// of every k-th shard, KL line search) on the rayon pool. `rewards` holds one reward per frame
/// in batch order. The arithmetic comes from [`Kernels`]: f64 for every policy, or under
/// `[learner] precision = "f32"` the f32 engines of [`crate::mlp32`] for MLP policies and the
/// f32 shard passes of [`crate::shards32`] for the GRU and MA-GAIL policies.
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
    let kernels = Kernels::for_update(cfg, &state.policy);
    let g = &cfg.gail;
    let mut fit = kernels.value_fit(&state.value, batch);
    let values_all = fit.predict(&state.value);
    let (advantages, returns) = advantages_and_returns(batch, rewards, &values_all, cfg);
    let mut out = PolicyUpdate::default();
    let steps = value_minibatches(returns.len(), g, &mut state.rng);
    let mut last_pass = LastPassLoss::new(&steps, g.value_epochs);
    for (k, step) in steps.into_iter().enumerate() {
        let (loss, frames) = match step {
            None => (
                fit.loss_grad(&mut state.value, None, &returns),
                returns.len(),
            ),
            Some(idx) => {
                let targets: Vec<f64> = idx.iter().map(|&j| returns[j]).collect();
                (
                    fit.loss_grad(&mut state.value, Some(&idx), &targets),
                    idx.len(),
                )
            }
        };
        last_pass.add(k, loss, frames);
        state.value_opt.step_module(&mut state.value);
        fit.reload(&state.value);
    }
    out.value_loss = last_pass.mean();

    // Fisher-vector products on every k-th shard (k = 1 / fvp_fraction).
    let stride = (1.0 / g.fvp_fraction.clamp(1e-3, 1.0)).round().max(1.0) as usize;
    let fvp_shards: Vec<bool> = (0..batch.shards()).map(|k| k % stride == 0).collect();
    let theta = state.policy.flat_params();
    let (next, trpo) = {
        let objective =
            RefCell::new(kernels.objective(&state.policy, batch, &advantages, &fvp_shards));
        let (surr_before, grad) = objective.borrow_mut().surrogate_grad();
        trpo_step(
            &theta,
            &grad,
            |v| objective.borrow_mut().fvp(v),
            |t| objective.borrow_mut().eval(t),
            surr_before,
            &cfg.trpo,
        )
    };
    if trpo.accepted {
        let _ = state.policy.set_flat_params(&next);
    }
    out.trpo = trpo;
    out
}

/// The arithmetic an update runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// Every policy: the model crate's f64 passes, shard by shard on the rayon pool.
    F64,
    /// MLP policies: [`crate::mlp32`]'s f32 blocks with f64 accumulations.
    F32,
    /// GRU and MA-GAIL policies: the model's passes at f32, shard by shard
    /// ([`crate::shards32`]), with f64 sums and line search.
    F32Shards,
}

impl Kernels {
    pub fn for_update(cfg: &TrainConfig, policy: &Policy<f64>) -> Kernels {
        if f32_update(cfg, policy) {
            Kernels::F32
        } else if cfg.learner.precision() == Precision::F32 {
            Kernels::F32Shards
        } else {
            Kernels::F64
        }
    }

    fn value_fit<'a>(
        self,
        value: &ValueNet<f64>,
        batch: &'a PolicyBatch,
    ) -> Box<dyn ValueFit + 'a> {
        match self {
            Kernels::F64 => Box::new(F64ValueFit {
                states: &batch.states,
            }),
            // The value net is an MLP over the critic's states whatever the policy.
            Kernels::F32 | Kernels::F32Shards => {
                Box::new(crate::mlp32::F32ValueFit::new(value, &batch.states))
            }
        }
    }

    fn objective<'a>(
        self,
        policy: &'a Policy<f64>,
        batch: &'a PolicyBatch,
        advantages: &'a [f64],
        fvp_shards: &[bool],
    ) -> Box<dyn TrpoObjective + 'a> {
        if self == Kernels::F32
            && let Some(eng) = crate::mlp32::policy_engine(policy, batch, advantages, fvp_shards)
        {
            return Box::new(eng);
        }
        if self == Kernels::F32Shards
            && let Some(obj) = crate::shards32::Shards32::new(policy, batch, advantages, fvp_shards)
        {
            return Box::new(obj);
        }
        assert!(
            !batch.inputs_only,
            "policy_update: the f64 path needs a batch with the forward at θ_old (PolicyBatch::new)"
        );
        Box::new(F64Objective::new(policy, batch, advantages, fvp_shards))
    }
}

struct F64ValueFit<'a> {
    states: &'a DMatrix<f64>,
}

impl ValueFit for F64ValueFit<'_> {
    fn predict(&mut self, value: &ValueNet<f64>) -> Vec<f64> {
        value.predict(self.states)
    }

    fn loss_grad(
        &mut self,
        value: &mut ValueNet<f64>,
        idx: Option<&[usize]>,
        targets: &[f64],
    ) -> f64 {
        match idx {
            None => value.mse_grad(self.states, targets),
            Some(idx) => value.mse_grad(&select_columns(self.states, idx), targets),
        }
    }

    fn reload(&mut self, _: &ValueNet<f64>) {}
}

/// The f64 objective: every pass shard by shard on the rayon pool, each shard weighted by
/// its share of the frames (of the Fisher shards' frames, for F v).
struct F64Objective<'a> {
    base: &'a Policy<f64>,
    groups: &'a [Group],
    advantages: &'a [f64],
    offsets: Vec<usize>,
    weights: Vec<f64>,
    fvp_groups: Vec<&'a Group>,
    fvp_frames: f64,
    old_log_std: DMatrix<f64>,
}

impl<'a> F64Objective<'a> {
    fn new(
        base: &'a Policy<f64>,
        batch: &'a PolicyBatch,
        advantages: &'a [f64],
        fvp_shards: &[bool],
    ) -> F64Objective<'a> {
        let groups = &batch.groups[..];
        let nf = advantages.len().max(1) as f64;
        let weights: Vec<f64> = groups.iter().map(|gr| gr.batch.len() as f64 / nf).collect();
        let mut offsets = Vec::with_capacity(groups.len());
        let mut acc = 0;
        for gr in groups {
            offsets.push(acc);
            acc += gr.batch.len();
        }
        let fvp_groups: Vec<&Group> = groups
            .iter()
            .zip(fvp_shards)
            .filter_map(|(gr, &on)| on.then_some(gr))
            .collect();
        let fvp_frames: f64 = fvp_groups.iter().map(|gr| gr.batch.len() as f64).sum();
        F64Objective {
            base,
            groups,
            advantages,
            offsets,
            weights,
            fvp_groups,
            fvp_frames,
            old_log_std: base.log_std().clone(),
        }
    }
}

impl TrpoObjective for F64Objective<'_> {
    fn surrogate_grad(&mut self) -> (f64, Vec<f64>) {
        let (base, advantages) = (self.base, self.advantages);
        let parts: Vec<(f64, Vec<f64>)> = self
            .groups
            .par_iter()
            .zip(self.offsets.par_iter())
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
        let mut grad = vec![0.0; base.num_params()];
        let mut surr_before = 0.0;
        for ((s, gs), w) in parts.into_iter().zip(&self.weights) {
            surr_before += w * s;
            for (a, b) in grad.iter_mut().zip(gs) {
                *a += w * b;
            }
        }
        (surr_before, grad)
    }

    fn fvp(&mut self, v: &[f64]) -> Vec<f64> {
        let (base, fvp_frames) = (self.base, self.fvp_frames);
        let parts: Vec<Vec<f64>> = self
            .fvp_groups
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
    }

    fn eval(&mut self, t: &[f64]) -> (f64, f64) {
        let (base, advantages, old_log_std) = (self.base, self.advantages, &self.old_log_std);
        let parts: Vec<(f64, f64)> = self
            .groups
            .par_iter()
            .zip(self.offsets.par_iter())
            .zip(self.weights.par_iter())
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
                let k = gaussian::kl(&gr.old_means, old_log_std, &means, candidate.log_std());
                let kl = k.iter().sum::<f64>() / k.len().max(1) as f64;
                (w * s, w * kl)
            })
            .collect();
        parts
            .into_iter()
            .fold((0.0, 0.0), |(a, b), (s, k)| (a + s, b + k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp32::policy_engine;
    use magail_actor::Trajectory;
    use magail_kernels::mlp32::ValueEngine;
    use magail_model::policy::surrogate_and_kl;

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
        let cfg = crate::fixtures::mlp_only_config();
        let trajs = crate::fixtures::synthetic_trajectories(cfg.model.obs_dim(), samples, 250, 11);
        let state = GailState::new(Policy::new(&cfg.model), &cfg);
        (cfg, state, trajs)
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
            policy_engine(&state.policy, &batch, &adv, &fvp_shards).expect("an MLP policy");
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
        cfg.learner.precision = Some(Precision::F32);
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
        let (two, _, _) = crate::fixtures::with_threads(2, || run(&cfg)).expect("pool");
        assert!(rel(&delta(&two, &policy), &d32) < 1e-4);
    }
    /// The recurrent policies' f32 backend (`shards32`) against the f64 path on one seeded
    /// batch: the same TRPO decisions (accepted, CG iterations, backtracks), the KL, the
    /// value loss and both steps to 1e-3 relative, and the same bits on a rerun and with
    /// two threads.
    #[test]
    fn the_recurrent_f32_update_matches_the_f64_update() {
        use crate::config::Algo;
        for algo in [Algo::GailGru, Algo::MaGail] {
            let mut cfg = TrainConfig::preset("tiny")
                .expect("tiny")
                .for_algo(algo, false, false, false);
            cfg.gail.fvp_fraction = 0.5;
            let frames = cfg.sim.episode_frames;
            let obs_dim = cfg.model.obs_dim();
            let samples = 6 * frames;
            let trajs = crate::fixtures::synthetic_trajectories(obs_dim, samples, frames, 5);
            let mut policy = Policy::<f64>::new(&cfg.model);
            if algo == Algo::MaGail && cfg.model.use_global {
                let data = crate::fixtures::synthetic_expert_data(obs_dim, 6, frames, 8);
                let (gobs, n) = data.global_batch(&cfg.model, &mut Rng::new(3));
                policy.rebuild_global(&gobs, n);
            }
            let start = GailState::new(policy, &cfg);
            let mut rng = Rng::new(21);
            let rewards: Vec<f64> = (0..samples).map(|_| rng.normal()).collect();
            let run = |cfg: &TrainConfig| {
                let mut s = start.clone();
                let batch = PolicyBatch::for_update(&s.policy, &trajs, cfg);
                let u = policy_update(&mut s, cfg, &batch, &rewards);
                (s, u)
            };
            let (s64, u64) = run(&cfg);
            cfg.learner.precision = Some(Precision::F32);
            assert_eq!(Kernels::for_update(&cfg, &start.policy), Kernels::F32Shards);
            let (s32, u32) = run(&cfg);
            let name = algo.name();
            assert!(u64.trpo.accepted && u32.trpo.accepted, "{name}");
            assert_eq!(u32.trpo.cg_iterations, u64.trpo.cg_iterations, "{name}");
            assert_eq!(u32.trpo.backtracks, u64.trpo.backtracks, "{name}");
            assert!(
                (u32.trpo.kl - u64.trpo.kl).abs() < 1e-3 * u64.trpo.kl,
                "{name}: KL {} vs {}",
                u32.trpo.kl,
                u64.trpo.kl
            );
            assert!((u32.value_loss - u64.value_loss).abs() < 1e-4 * u64.value_loss);
            let delta = |s: &GailState| {
                s.policy
                    .flat_params()
                    .iter()
                    .zip(start.policy.flat_params())
                    .map(|(a, b)| a - b)
                    .collect::<Vec<_>>()
            };
            let (d32, d64) = (delta(&s32), delta(&s64));
            assert!(
                rel(&d32, &d64) < 1e-3,
                "{name}: policy step rel. error {}",
                rel(&d32, &d64)
            );
            let (again, _) = run(&cfg);
            assert_eq!(
                again.policy.flat_params(),
                s32.policy.flat_params(),
                "{name}"
            );
            let (two, _) = crate::fixtures::with_threads(2, || run(&cfg)).expect("pool");
            assert_eq!(two.policy.flat_params(), s32.policy.flat_params(), "{name}");
        }
    }

    /// The policy half on its own: with reward = the sampled steering action and no
    /// discounting, the TRPO step moves the mean steering up, inside the trust region.
    #[test]
    fn policy_update_follows_the_rewards_within_the_trust_region() {
        let mut cfg = crate::fixtures::mlp_only_config();
        cfg.gail.gamma = 0.0;
        cfg.gail.gae_lambda = 0.0;
        let trajs = crate::fixtures::synthetic_trajectories(cfg.model.obs_dim(), 1_000, 250, 4);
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
        let cfg = crate::fixtures::mlp_only_config();
        let trajs = crate::fixtures::synthetic_trajectories(cfg.model.obs_dim(), 20, 10, 4);
        let mut state = GailState::new(Policy::new(&cfg.model), &cfg);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        policy_update(&mut state, &cfg, &batch, &[0.0; 19]);
    }
}

//! The f32 backend of [`crate::update::policy_update`] for the recurrent policies (GRU and
//! MA-GAIL) under `[learner] precision = "f32"`: the model's own generic passes — forward,
//! backward, forward-mode J·v — instantiated at f32, shard by shard on the rayon pool as the
//! f64 path runs them. Nothing about the networks is written twice; what changes is the scalar.
//!
//! What stays f64: the advantages, every sum across shards (weighted by frames, in a fixed
//! order), and the line search's surrogate and KL, computed in f64 from the f32 means. θ_old's
//! log-probabilities and means come from this backend's own f32 forward, so at θ = θ_old the
//! probability ratio is exactly 1 and the KL exactly 0, as in f64.

use crate::backend::TrpoObjective;
use crate::batch::PolicyBatch;
use magail_model::gaussian;
use magail_model::nets::{Policy, PolicyCache};
use magail_model::params::ModuleExt;
use magail_model::policy::{
    GaussianPolicy, SeqBatch, fisher_vector_product, surrogate, weighted_log_prob_grad,
};
use magail_model::snapshot::Snapshot;
use nalgebra::DMatrix;
use rayon::prelude::*;

/// One shard at θ_old in f32.
struct Shard32 {
    batch: SeqBatch<f32>,
    actions: DMatrix<f32>,
    /// The sampled actions in f64 (the line search's log-likelihoods).
    actions64: DMatrix<f64>,
    cache: PolicyCache<f32>,
    old_logp: Vec<f32>,
    old_logp64: Vec<f64>,
    old_means64: DMatrix<f64>,
    /// Where the shard's frames start in batch order, and its share of the batch's frames.
    offset: usize,
    weight: f64,
    fvp: bool,
}

/// TRPO's objective over a recurrent policy in f32.
pub(crate) struct Shards32<'a> {
    base: Policy<f32>,
    shards: Vec<Shard32>,
    advantages: &'a [f64],
    fvp_frames: f64,
    old_log_std64: DMatrix<f64>,
}

fn to_f32(m: &DMatrix<f64>) -> DMatrix<f32> {
    m.map(|v| v as f32)
}

fn to_f64(m: &DMatrix<f32>) -> DMatrix<f64> {
    m.map(f64::from)
}

/// `policy` in f32: parameters, normaliser and global memory rounded once (the snapshot
/// conversion acting already uses, so learner and actors round alike).
pub(crate) fn policy_f32(policy: &Policy<f64>) -> Option<Policy<f32>> {
    Snapshot::from_policy(policy, 0).load_policy::<f32>().ok()
}

impl<'a> Shards32<'a> {
    /// `None` for an MLP policy (the kernels crate's engines serve those) or if the policy
    /// cannot be expressed in f32.
    pub(crate) fn new(
        policy: &Policy<f64>,
        batch: &'a PolicyBatch,
        advantages: &'a [f64],
        fvp_shards: &[bool],
    ) -> Option<Shards32<'a>> {
        if matches!(policy, Policy::Mlp(_)) {
            return None;
        }
        let base = policy_f32(policy)?;
        let nf = advantages.len().max(1) as f64;
        let mut offset = 0;
        let plan: Vec<(usize, f64, bool)> = batch
            .groups
            .iter()
            .zip(fvp_shards.iter().chain(std::iter::repeat(&false)))
            .map(|(gr, &fvp)| {
                let at = offset;
                offset += gr.batch.len();
                (at, gr.batch.len() as f64 / nf, fvp)
            })
            .collect();
        let log_std64 = to_f64(base.log_std());
        let shards: Vec<Shard32> = batch
            .groups
            .par_iter()
            .zip(plan.par_iter())
            .map(|(gr, &(offset, weight, fvp))| {
                let sb: SeqBatch<f32> = gr.batch.cast();
                let actions = to_f32(&gr.actions);
                let (means, cache) = base.forward(&sb);
                let old_logp = gaussian::log_prob(&means, base.log_std(), &actions);
                let old_means64 = to_f64(&means);
                let old_logp64 = gaussian::log_prob(&old_means64, &log_std64, &gr.actions);
                Shard32 {
                    batch: sb,
                    actions,
                    actions64: gr.actions.clone(),
                    cache,
                    old_logp,
                    old_logp64,
                    old_means64,
                    offset,
                    weight,
                    fvp,
                }
            })
            .collect();
        let fvp_frames = shards
            .iter()
            .filter(|s| s.fvp)
            .map(|s| s.batch.len() as f64)
            .sum();
        Some(Shards32 {
            base,
            shards,
            advantages,
            fvp_frames,
            old_log_std64: log_std64,
        })
    }
}

impl TrpoObjective for Shards32<'_> {
    fn surrogate_grad(&mut self) -> (f64, Vec<f64>) {
        let (base, advantages) = (&self.base, self.advantages);
        let parts: Vec<Vec<f32>> = self
            .shards
            .par_iter()
            .map(|s| {
                let mut p = base.clone();
                let adv: Vec<f32> = advantages[s.offset..s.offset + s.batch.len()]
                    .iter()
                    .map(|&a| a as f32)
                    .collect();
                surrogate(&mut p, &s.batch, &s.actions, &adv, &s.old_logp).1
            })
            .collect();
        let mut grad = vec![0.0; base.num_params()];
        // At θ_old every ratio is 1: the surrogate is the frame-weighted mean advantage.
        let mut surr_before = 0.0;
        for (s, g) in self.shards.iter().zip(parts) {
            let adv = &advantages[s.offset..s.offset + s.batch.len()];
            surr_before += s.weight * adv.iter().sum::<f64>() / adv.len().max(1) as f64;
            for (a, b) in grad.iter_mut().zip(g) {
                *a += s.weight * f64::from(b);
            }
        }
        (surr_before, grad)
    }

    fn fvp(&mut self, v: &[f64]) -> Vec<f64> {
        let (base, fvp_frames) = (&self.base, self.fvp_frames);
        let v32: Vec<f32> = v.iter().map(|&x| x as f32).collect();
        let parts: Vec<(f64, Vec<f32>)> = self
            .shards
            .par_iter()
            .filter(|s| s.fvp)
            .map(|s| {
                let mut p = base.clone();
                let w = s.batch.len() as f64 / fvp_frames;
                (
                    w,
                    fisher_vector_product(&mut p, &s.batch, &s.cache, &v32, 0.0),
                )
            })
            .collect();
        let mut out = vec![0.0; v.len()];
        for (w, part) in parts {
            for (o, x) in out.iter_mut().zip(part) {
                *o += w * f64::from(x);
            }
        }
        out
    }

    fn eval(&mut self, t: &[f64]) -> (f64, f64) {
        let mut candidate = self.base.clone();
        let t32: Vec<f32> = t.iter().map(|&x| x as f32).collect();
        if candidate.set_flat_params(&t32).is_err() {
            return (f64::NAN, f64::NAN);
        }
        let log_std64 = to_f64(candidate.log_std());
        let (advantages, old_log_std64) = (self.advantages, &self.old_log_std64);
        let parts: Vec<(f64, f64)> = self
            .shards
            .par_iter()
            .map(|s| {
                let (means, _) = candidate.forward(&s.batch);
                let means = to_f64(&means);
                let lp = gaussian::log_prob(&means, &log_std64, &s.actions64);
                let adv = &advantages[s.offset..s.offset + s.batch.len()];
                let n = lp.len().max(1) as f64;
                let surr = lp
                    .iter()
                    .zip(&s.old_logp64)
                    .zip(adv)
                    .map(|((l, o), a)| (l - o).exp() * a)
                    .sum::<f64>()
                    / n;
                let k = gaussian::kl(&s.old_means64, old_log_std64, &means, &log_std64);
                let kl = k.iter().sum::<f64>() / k.len().max(1) as f64;
                (s.weight * surr, s.weight * kl)
            })
            .collect();
        parts
            .into_iter()
            .fold((0.0, 0.0), |(a, b), (s, k)| (a + s, b + k))
    }
}

/// One f32 forward and backward pass of the log-likelihood over every shard of `batch` (the
/// unit `magail bench learner` relates the f32 iteration of a recurrent policy to); the mean
/// log-likelihood, or `None` for an MLP policy.
pub fn forward_backward(policy: &Policy<f64>, batch: &PolicyBatch) -> Option<f64> {
    if matches!(policy, Policy::Mlp(_)) {
        return None;
    }
    let base = policy_f32(policy)?;
    let n = batch.frames().max(1) as f64;
    let sum: f64 = batch
        .groups
        .par_iter()
        .map(|gr| {
            let mut p = base.clone();
            let sb: SeqBatch<f32> = gr.batch.cast();
            let w = vec![1.0 / n as f32; sb.len()];
            let (lp, _) = weighted_log_prob_grad(&mut p, &sb, &to_f32(&gr.actions), &w);
            lp.iter().map(|&v| f64::from(v)).sum::<f64>()
        })
        .sum();
    Some(sum / n)
}

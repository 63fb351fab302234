//! The Gaussian-policy interface TRPO and BC work through, and the generic maths on top of it:
//! log-likelihood, surrogate and BC gradients, KL, and the Fisher-vector product.
//!
//! Data layout: a [`SeqBatch`] holds `batch` sequences of `steps` frames in lockstep; column
//! `t·batch + b` is frame t of sequence b. Every sequence starts at an episode start (memories
//! reset, recurrent states zero). Means and actions use the same column layout.

use crate::gaussian;
use crate::params::{Module, ModuleExt};
use crate::real::Real;
use crate::rng::Rng;
use nalgebra::DMatrix;

/// Observations of `batch` sequences × `steps` frames (obs_dim × steps·batch), plus an optional
/// per-sequence latent code (code_dim × batch, one-hot for InfoGAIL).
#[derive(Clone, Debug)]
pub struct SeqBatch<T: Real> {
    /// obs_dim × (steps·batch), column t·batch + b.
    pub obs: DMatrix<T>,
    /// Frames per sequence.
    pub steps: usize,
    /// Sequences.
    pub batch: usize,
    /// Latent code per sequence (code_dim × batch).
    pub code: Option<DMatrix<T>>,
    /// Per column, whether the MA-GAIL policy's global read m^G enters the augmented state
    /// (false: it enters as zeros — BC's global-read dropout). None: every frame reads.
    pub global_keep: Option<Vec<bool>>,
}

impl<T: Real> SeqBatch<T> {
    /// A batch without a code. Panics if `obs.ncols() != steps·batch` (a programming error).
    pub fn new(obs: DMatrix<T>, steps: usize, batch: usize) -> Self {
        assert_eq!(
            obs.ncols(),
            steps * batch,
            "SeqBatch: obs has {} columns, expected steps·batch",
            obs.ncols()
        );
        SeqBatch {
            obs,
            steps,
            batch,
            code: None,
            global_keep: None,
        }
    }
    /// The same batch in another precision (each value through `U::c` of its f64 value).
    pub fn cast<U: Real>(&self) -> SeqBatch<U> {
        let to = |m: &DMatrix<T>| m.map(|v| U::c(v.f()));
        SeqBatch {
            obs: to(&self.obs),
            steps: self.steps,
            batch: self.batch,
            code: self.code.as_ref().map(to),
            global_keep: self.global_keep.clone(),
        }
    }

    /// Attach a per-sequence code.
    pub fn with_code(mut self, code: DMatrix<T>) -> Self {
        self.code = Some(code);
        self
    }
    /// Drop the global read on the columns where `keep` is false. Panics unless `keep` has
    /// one entry per column (a programming error).
    pub fn with_global_keep(mut self, keep: Vec<bool>) -> Self {
        assert_eq!(
            keep.len(),
            self.len(),
            "SeqBatch: one global_keep entry per column"
        );
        self.global_keep = Some(keep);
        self
    }
    /// One episode (batch = 1) from frames in time order.
    pub fn episode(obs: DMatrix<T>) -> Self {
        let steps = obs.ncols();
        Self::new(obs, steps, 1)
    }
    /// Number of frames in total.
    pub fn len(&self) -> usize {
        self.steps * self.batch
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The code repeated for every column (code_dim × steps·batch).
    pub fn code_per_column(&self) -> Option<DMatrix<T>> {
        self.code
            .as_ref()
            .map(|c| DMatrix::from_fn(c.nrows(), self.len(), |i, j| c[(i, j % self.batch)]))
    }
}

/// Split a `d × steps·batch` matrix into per-step `d × batch` matrices.
pub fn split_steps<T: Real>(m: &DMatrix<T>, steps: usize, batch: usize) -> Vec<DMatrix<T>> {
    (0..steps)
        .map(|t| m.columns(t * batch, batch).into_owned())
        .collect()
}

/// Inverse of [`split_steps`].
pub fn join_steps<T: Real>(parts: &[DMatrix<T>]) -> DMatrix<T> {
    let r = parts.first().map_or(0, |p| p.nrows());
    let b = parts.first().map_or(0, |p| p.ncols());
    let mut out = DMatrix::zeros(r, b * parts.len());
    for (t, p) in parts.iter().enumerate() {
        out.columns_mut(t * b, b).copy_from(p);
    }
    out
}

/// A Gaussian policy π(a | ·) = N(μ_θ(·), diag σ²) with state-independent learned log σ.
///
/// Invariant: `log_std` is the last parameter in visit order, so the last `act_dim` entries of
/// the flat θ are the log-std.
pub trait GaussianPolicy<T: Real>: Module<T> + Clone {
    /// Forward cache.
    type Cache;
    /// Action width.
    fn act_dim(&self) -> usize;
    /// log σ (act_dim × 1).
    fn log_std(&self) -> &DMatrix<T>;
    /// Means (act_dim × steps·batch) and a cache for backward.
    fn forward(&self, batch: &SeqBatch<T>) -> (DMatrix<T>, Self::Cache);
    /// Accumulate ∂(Σ ⟨dmeans, μ⟩)/∂θ into the parameter gradients (log-std untouched).
    fn backward(&mut self, cache: &Self::Cache, dmeans: &DMatrix<T>);
    /// J v: tangent of the means for a parameter direction v (flat, full θ length; the
    /// log-std entries of v do not affect the means). The MLP, GRU and MA-GAIL policies
    /// override this with exact forward-mode passes (truncated at the BPTT windows exactly
    /// like `backward`); the default is a central difference.
    fn jvp(&self, batch: &SeqBatch<T>, _cache: &Self::Cache, v: &[T]) -> DMatrix<T> {
        central_difference_jvp(self, batch, v)
    }
}

/// J v by a central difference of the means: (μ(θ+εv) − μ(θ−εv)) / 2ε with ε scaled to the
/// RMS sizes of θ and v (ε ≈ ∛(machine eps), error O(ε²)); use f64 for TRPO.
pub fn central_difference_jvp<T: Real, P: GaussianPolicy<T>>(
    p: &P,
    batch: &SeqBatch<T>,
    v: &[T],
) -> DMatrix<T> {
    let theta = p.flat_params();
    let n = theta.len().max(1) as f64;
    let rms = |x: &[T]| (x.iter().map(|a| a.f() * a.f()).sum::<f64>() / n).sqrt();
    let (rt, rv) = (rms(&theta), rms(v));
    if rv == 0.0 {
        return DMatrix::zeros(p.act_dim(), batch.len());
    }
    let eps_base = if T::BYTES == 8 { 6e-6 } else { 5e-3 };
    let eps = eps_base * (1.0 + rt) / rv;
    let mut q = p.clone();
    let shifted = |s: f64| -> Vec<T> {
        theta
            .iter()
            .zip(v)
            .map(|(a, b)| *a + T::c(s) * *b)
            .collect()
    };
    let _ = q.set_flat_params(&shifted(eps));
    let (mp, _) = q.forward(batch);
    let _ = q.set_flat_params(&shifted(-eps));
    let (mm, _) = q.forward(batch);
    (mp - mm) / T::c(2.0 * eps)
}

/// log π(a_n | ·) for every column.
pub fn log_prob<T: Real, P: GaussianPolicy<T>>(
    p: &P,
    batch: &SeqBatch<T>,
    actions: &DMatrix<T>,
) -> Vec<T> {
    let (means, _) = p.forward(batch);
    gaussian::log_prob(&means, p.log_std(), actions)
}

fn add_log_std_grad<T: Real, P: GaussianPolicy<T>>(p: &mut P, dls: &DMatrix<T>) {
    // log-std is the last parameter (trait invariant).
    let n = p.num_params();
    let a = p.act_dim();
    let mut idx = 0;
    p.visit_mut(&mut |_, prm| {
        let len = prm.value.len();
        if idx + len == n && len == a {
            for (g, d) in prm.grad.iter_mut().zip(dls.iter()) {
                *g += *d;
            }
        }
        idx += len;
    });
}

/// Gradient of Σ_n w_n log π(a_n|·) (clears grads first). Returns (log π per column, flat grad).
pub fn weighted_log_prob_grad<T: Real, P: GaussianPolicy<T>>(
    p: &mut P,
    batch: &SeqBatch<T>,
    actions: &DMatrix<T>,
    w: &[T],
) -> (Vec<T>, Vec<T>) {
    p.zero_grad();
    let (means, cache) = p.forward(batch);
    let lp = gaussian::log_prob(&means, p.log_std(), actions);
    let (dmean, dls) = gaussian::log_prob_backward(&means, p.log_std(), actions, w);
    p.backward(&cache, &dmean);
    add_log_std_grad(p, &dls);
    (lp, p.flat_grad())
}

/// TRPO surrogate L = mean_n exp(log π − log π_old) · A_n and its gradient.
pub fn surrogate<T: Real, P: GaussianPolicy<T>>(
    p: &mut P,
    batch: &SeqBatch<T>,
    actions: &DMatrix<T>,
    adv: &[T],
    old_logp: &[T],
) -> (T, Vec<T>) {
    let (means, _) = p.forward(batch);
    let lp = gaussian::log_prob(&means, p.log_std(), actions);
    let nf = T::c(lp.len().max(1) as f64);
    let w: Vec<T> = lp
        .iter()
        .zip(old_logp)
        .zip(adv)
        .map(|((l, o), a)| (*l - *o).exp() * *a / nf)
        .collect();
    let value = w.iter().fold(T::c(0.0), |s, v| s + *v);
    let (_, g) = weighted_log_prob_grad(p, batch, actions, &w);
    (value, g)
}

/// Surrogate and mean KL(old ‖ current) from one forward pass, without gradients (the TRPO
/// line search evaluates these at candidate θ).
#[allow(clippy::too_many_arguments)]
pub fn surrogate_and_kl<T: Real, P: GaussianPolicy<T>>(
    p: &P,
    batch: &SeqBatch<T>,
    actions: &DMatrix<T>,
    adv: &[T],
    old_logp: &[T],
    old_means: &DMatrix<T>,
    old_log_std: &DMatrix<T>,
) -> (T, T) {
    let (means, _) = p.forward(batch);
    let lp = gaussian::log_prob(&means, p.log_std(), actions);
    let nf = T::c(lp.len().max(1) as f64);
    let surr = lp
        .iter()
        .zip(old_logp)
        .zip(adv)
        .fold(T::c(0.0), |s, ((l, o), a)| s + (*l - *o).exp() * *a)
        / nf;
    let k = gaussian::kl(old_means, old_log_std, &means, p.log_std());
    (surr, k.iter().fold(T::c(0.0), |s, v| s + *v) / nf)
}

/// Run `f` on a clone of `p` for every shard in parallel (rayon; coarse parallelism over
/// episodes / minibatch shards, matrix kernels stay single-threaded). Results keep shard order.
pub fn par_shards<P, S, R, F>(p: &P, shards: &[S], f: F) -> Vec<R>
where
    P: Clone + Send + Sync,
    S: Sync,
    R: Send,
    F: Fn(&mut P, &S) -> R + Sync + Send,
{
    use rayon::prelude::*;
    shards
        .par_iter()
        .map(|s| {
            let mut q = p.clone();
            f(&mut q, s)
        })
        .collect()
}

/// Fisher-vector products over a batch split into shards, evaluated in parallel. Each shard
/// keeps its own policy copy and forward cache, so CG iterations reuse the forward pass.
/// The result is the mean over all samples (shards weighted by their sizes), without damping.
#[derive(Debug)]
pub struct ShardedFisher<T: Real, P: GaussianPolicy<T>> {
    shards: Vec<(P, SeqBatch<T>, P::Cache)>,
    total: usize,
}

impl<T: Real, P> ShardedFisher<T, P>
where
    P: GaussianPolicy<T> + Send + Sync,
    P::Cache: Send,
{
    /// Forward every shard at the current θ of `p`.
    pub fn new(p: &P, batches: Vec<SeqBatch<T>>) -> Self {
        use rayon::prelude::*;
        let total = batches.iter().map(|b| b.len()).sum();
        let shards = batches
            .into_par_iter()
            .map(|b| {
                let q = p.clone();
                let (_, c) = q.forward(&b);
                (q, b, c)
            })
            .collect();
        ShardedFisher { shards, total }
    }
    /// F v (mean over all samples).
    pub fn fvp(&mut self, v: &[T]) -> Vec<T> {
        use rayon::prelude::*;
        let total = T::c(self.total.max(1) as f64);
        let parts: Vec<Vec<T>> = self
            .shards
            .par_iter_mut()
            .map(|(q, b, c)| {
                let w = T::c(b.len() as f64) / total;
                fisher_vector_product(q, b, c, v, T::c(0.0))
                    .into_iter()
                    .map(|x| x * w)
                    .collect()
            })
            .collect();
        let mut out = vec![T::c(0.0); v.len()];
        for part in parts {
            for (o, x) in out.iter_mut().zip(part) {
                *o += x;
            }
        }
        out
    }
}

/// Behavioural cloning loss: mean negative log-likelihood, and its gradient.
pub fn bc_nll<T: Real, P: GaussianPolicy<T>>(
    p: &mut P,
    batch: &SeqBatch<T>,
    actions: &DMatrix<T>,
) -> (T, Vec<T>) {
    let nf = T::c(batch.len().max(1) as f64);
    let w = vec![-T::c(1.0) / nf; batch.len()];
    let (lp, g) = weighted_log_prob_grad(p, batch, actions, &w);
    (-lp.iter().fold(T::c(0.0), |s, v| s + *v) / nf, g)
}

/// [`bc_nll`] of one minibatch given as `shards` (each a sequence batch and its actions),
/// evaluated in parallel on the rayon pool: the mean NLL over every frame of every shard and
/// its gradient, the same quantity as `bc_nll` on the whole minibatch up to rounding. Shards
/// are summed in order, so the result depends on the sharding, never on the thread count;
/// one shard is exactly `bc_nll`.
pub fn bc_nll_sharded<T: Real, P: GaussianPolicy<T> + Send + Sync>(
    p: &mut P,
    shards: &[(SeqBatch<T>, DMatrix<T>)],
) -> (T, Vec<T>) {
    if let [(batch, actions)] = shards {
        return bc_nll(p, batch, actions);
    }
    let frames = shards.iter().map(|(b, _)| b.len()).sum::<usize>();
    let nf = T::c(frames.max(1) as f64);
    let parts = par_shards(p, shards, |q, (batch, actions)| {
        let w = vec![-T::c(1.0) / nf; batch.len()];
        let (lp, g) = weighted_log_prob_grad(q, batch, actions, &w);
        (lp.iter().fold(T::c(0.0), |s, v| s + *v), g)
    });
    sum_shard_grads(parts, p.num_params(), nf)
}

/// (Σ log-likelihood, gradient) per shard → (mean NLL, summed gradient), in shard order.
pub(crate) fn sum_shard_grads<T: Real>(
    parts: Vec<(T, Vec<T>)>,
    params: usize,
    frames: T,
) -> (T, Vec<T>) {
    let mut grad = vec![T::c(0.0); params];
    let mut lp = T::c(0.0);
    for (l, g) in parts {
        lp += l;
        for (o, x) in grad.iter_mut().zip(g) {
            *o += x;
        }
    }
    (-lp / frames, grad)
}

/// Mean KL(old ‖ current) over the batch, given the old means and log-std.
pub fn mean_kl<T: Real, P: GaussianPolicy<T>>(
    p: &P,
    batch: &SeqBatch<T>,
    old_means: &DMatrix<T>,
    old_log_std: &DMatrix<T>,
) -> T {
    let (means, _) = p.forward(batch);
    let k = gaussian::kl(old_means, old_log_std, &means, p.log_std());
    k.iter().fold(T::c(0.0), |s, v| s + *v) / T::c(k.len().max(1) as f64)
}

/// Fisher-vector product of the mean-KL Hessian at the current θ:
/// `F v = (1/N) Σ_n J_nᵀ M J_n v + damping·v`, M = diag(1/σ²) on means and 2 on log-std.
/// `cache` must come from `p.forward(batch)` at the current θ (reuse it across CG iterations).
pub fn fisher_vector_product<T: Real, P: GaussianPolicy<T>>(
    p: &mut P,
    batch: &SeqBatch<T>,
    cache: &P::Cache,
    v: &[T],
    damping: T,
) -> Vec<T> {
    let jv = p.jvp(batch, cache, v);
    let nf = T::c(batch.len().max(1) as f64);
    let ls = p.log_std().clone();
    let mut u = jv;
    for j in 0..u.ncols() {
        for i in 0..u.nrows() {
            u[(i, j)] *= (T::c(-2.0) * ls[(i, 0)]).exp() / nf;
        }
    }
    p.zero_grad();
    p.backward(cache, &u);
    let mut g = p.flat_grad();
    let n = g.len();
    let a = p.act_dim();
    for i in 0..a {
        g[n - a + i] += T::c(2.0) * v[n - a + i];
    }
    for (gi, vi) in g.iter_mut().zip(v) {
        *gi += damping * *vi;
    }
    g
}

/// Sample actions a = μ + σ ⊙ ε into `out` (act_dim × N).
pub fn sample_actions<T: Real>(
    means: &DMatrix<T>,
    log_std: &DMatrix<T>,
    rng: &mut Rng,
    out: &mut DMatrix<T>,
) {
    for j in 0..means.ncols() {
        for i in 0..means.nrows() {
            out[(i, j)] = means[(i, j)] + log_std[(i, 0)].exp() * T::c(rng.normal());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, PolicyKind};
    use crate::nets::Policy;

    #[test]
    fn sharded_fisher_equals_full_batch_fisher_and_line_search_eval_is_consistent() {
        let cfg = ModelConfig::tiny().with_kind(PolicyKind::Gru);
        let mut p = Policy::<f64>::new(&cfg);
        let mut rng = Rng::new(3);
        let obs = DMatrix::from_fn(cfg.obs_dim(), 5 * 4, |_, _| rng.normal());
        let full = SeqBatch::new(obs.clone(), 5, 4);
        // shards: two sequences each (columns t·4 + b → pick b ∈ {0,1} and {2,3})
        let shard = |bs: [usize; 2]| {
            let cols: Vec<usize> = (0..5).flat_map(|t| bs.map(|b| t * 4 + b)).collect();
            SeqBatch::new(obs.select_columns(cols.iter()), 5, 2)
        };
        let v: Vec<f64> = (0..p.num_params()).map(|_| rng.normal()).collect();
        let (_, cache) = p.forward(&full);
        let f_full = fisher_vector_product(&mut p, &full, &cache, &v, 0.0);
        let mut sf = ShardedFisher::new(&p, vec![shard([0, 1]), shard([2, 3])]);
        let f_sh = sf.fvp(&v);
        let err = f_full
            .iter()
            .zip(&f_sh)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let scale = f_full.iter().map(|a| a.abs()).fold(0.0, f64::max);
        assert!(err / scale < 1e-6, "sharded vs full FVP {}", err / scale);
        // surrogate_and_kl at θ_old: surrogate = mean A, KL = 0
        let act = DMatrix::from_fn(3, 20, |_, _| rng.normal());
        let adv: Vec<f64> = (0..20).map(|_| rng.normal()).collect();
        let (means, _) = p.forward(&full);
        let lp = log_prob(&p, &full, &act);
        let (s, k) = surrogate_and_kl(&p, &full, &act, &adv, &lp, &means, &p.log_std().clone());
        assert!((s - adv.iter().sum::<f64>() / 20.0).abs() < 1e-12 && k.abs() < 1e-14);
        let (s2, g) = surrogate(&mut p, &full, &act, &adv, &lp);
        assert!((s - s2).abs() < 1e-12 && g.len() == p.num_params());
        fn send_sync<X: Send + Sync>() {}
        send_sync::<Policy<f32>>();
        send_sync::<crate::nets::PolicyCache<f64>>();
        send_sync::<crate::act::ActState<f32>>();
        let sums = par_shards(&p, &[shard([0, 1]), shard([2, 3])], |q, b| {
            log_prob(q, b, &act.columns(0, 10).into_owned()).len()
        });
        assert_eq!(sums, vec![10, 10]);
    }
}

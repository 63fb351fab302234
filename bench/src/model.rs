//! Benchmark support for `magail bench model`: policy steps per second (one thread = one core)
//! and the global-memory read rate against a plain gemm of the same shape, measured in the
//! same run.

use magail_model::attention::{FusedScratch, attend_shared_fused};
use magail_model::config::ModelConfig;
use magail_model::linalg::{Tr, gemm};
use magail_model::nets::Policy;
use magail_model::params::ModuleExt;
use magail_model::rng::Rng;
use nalgebra::DMatrix;
use std::fmt;
use std::time::Instant;

/// Results of [`bench_policy_step`]. All rates are single-threaded (per core).
#[derive(Clone, Debug)]
pub struct BenchReport {
    /// Preset / config name.
    pub config: String,
    /// Element type used for acting.
    pub dtype: &'static str,
    /// Environments stepped in lockstep.
    pub batch: usize,
    /// Timed lockstep steps.
    pub iters: usize,
    /// Embedding width l.
    pub embed_dim: usize,
    /// Local slots k_L.
    pub local_slots: usize,
    /// Global slots k_G.
    pub global_slots: usize,
    /// Policy parameters.
    pub num_params: usize,
    /// Mean wall time of one lockstep step (µs).
    pub step_us: f64,
    /// Policy steps (environment-steps) per second per core = batch / step time.
    pub policy_steps_per_sec: f64,
    /// Achieved GFLOP/s of the global read as actors run it (scores `M^Gᵀ Q` + softmax +
    /// read `M^G α`, fused in one pass over M^G), counting 4·l·k_G·B flops.
    pub global_read_gflops: f64,
    /// GFLOP/s of the two plain gemms of the same shapes (`(k×l)(l×B)` and `(l×k)(k×B)`,
    /// untransposed contiguous operands, no softmax).
    pub plain_gemm_gflops: f64,
    /// global_read_gflops / plain_gemm_gflops.
    pub global_read_ratio: f64,
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "model bench `{}` ({}, l={}, k_L={}, k_G={}, {} params), lockstep batch {}:",
            self.config,
            self.dtype,
            self.embed_dim,
            self.local_slots,
            self.global_slots,
            self.num_params,
            self.batch
        )?;
        writeln!(
            f,
            "  policy step: {:.1} µs per lockstep step → {:.0} policy steps/s per core",
            self.step_us, self.policy_steps_per_sec
        )?;
        write!(
            f,
            "  global read: {:.1} GFLOP/s vs plain gemm {:.1} GFLOP/s → {:.0}% of gemm",
            self.global_read_gflops,
            self.plain_gemm_gflops,
            100.0 * self.global_read_ratio
        )
    }
}

fn time_it(min_secs: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut n = 0u64;
    let start = Instant::now();
    loop {
        f();
        n += 1;
        let el = start.elapsed().as_secs_f64();
        if el >= min_secs && n >= 3 {
            return el / n as f64;
        }
    }
}

/// Step an f32 policy built from `cfg` over `batch` environments for `iters` lockstep steps
/// (random observations, random global memory), then time the global read and plain gemm.
pub fn bench_policy_step(cfg: &ModelConfig, batch: usize, iters: usize) -> BenchReport {
    let batch = batch.max(1);
    let mut policy = Policy::<f32>::new(cfg);
    let mut rng = Rng::new(cfg.seed ^ 0xBE4C);
    if let Some(g) = policy.global_memory_mut() {
        g.iter_mut().for_each(|v| *v = rng.normal() as f32 * 0.3);
    }
    let obs: Vec<DMatrix<f32>> = (0..16)
        .map(|_| DMatrix::from_fn(cfg.obs_dim(), batch, |_, _| rng.normal() as f32))
        .collect();
    let mut st = policy.act_state(batch);
    for o in obs.iter().take(3) {
        policy.act(&mut st, o);
    }
    let iters = iters.max(1);
    let start = Instant::now();
    for i in 0..iters {
        // episodes roll over like in a rollout: reset the memories every k_L steps
        if i % cfg.local_slots.max(1) == 0 && i > 0 {
            for b in 0..batch {
                st.reset(&policy, b);
            }
        }
        policy.act(&mut st, &obs[i % obs.len()]);
    }
    let step = start.elapsed().as_secs_f64() / iters as f64;

    let (l, k) = (cfg.embed_dim, cfg.global_slots.max(1));
    let mem = DMatrix::<f32>::from_fn(l, k, |_, _| rng.normal() as f32 * 0.3);
    let q = DMatrix::<f32>::from_fn(l, batch, |_, _| rng.normal() as f32 * 0.3);
    let mut alpha = DMatrix::<f32>::zeros(k, batch);
    let mut m = DMatrix::<f32>::zeros(l, batch);
    let mut sc = FusedScratch::new(l, batch);
    let flops = 4.0 * l as f64 * k as f64 * batch as f64;
    let t_read = time_it(0.3, || attend_shared_fused(&mem, &q, &mut m, &mut sc));
    // plain: scores with the memory stored slot-major (k × l, no transpose) + the same read gemm
    let mem_t = mem.transpose();
    let t_plain = time_it(0.3, || {
        gemm(0.0, &mut alpha, 1.0, &mem_t, Tr::N, &q, Tr::N);
        gemm(0.0, &mut m, 1.0, &mem, Tr::N, &alpha, Tr::N);
    });
    let (gr, gp) = (flops / t_read * 1e-9, flops / t_plain * 1e-9);
    BenchReport {
        config: cfg.name.clone(),
        dtype: "f32",
        batch,
        iters,
        embed_dim: l,
        local_slots: cfg.local_slots,
        global_slots: cfg.global_slots,
        num_params: policy.num_params(),
        step_us: step * 1e6,
        policy_steps_per_sec: batch as f64 / step,
        global_read_gflops: gr,
        plain_gemm_gflops: gp,
        global_read_ratio: gr / gp,
    }
}

/// Results of [`bench_train_step`] (f64, single thread).
#[derive(Clone, Debug)]
pub struct TrainBenchReport {
    /// Config name.
    pub config: String,
    /// Episodes × frames in the batch.
    pub samples: usize,
    /// Seconds for one BC forward + backward over the batch.
    pub grad_secs: f64,
    /// Seconds for one Fisher-vector product (reusing the forward cache).
    pub fvp_secs: f64,
}

impl fmt::Display for TrainBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "train bench `{}` (f64, {} samples): gradient {:.3} s ({:.0} samples/s), Fisher-vector product {:.3} s",
            self.config,
            self.samples,
            self.grad_secs,
            self.samples as f64 / self.grad_secs.max(1e-12),
            self.fvp_secs
        )
    }
}

/// Time one BC gradient and one Fisher-vector product of the config's policy in f64 over
/// `episodes` episodes of `steps` frames (random data), single-threaded.
pub fn bench_train_step(cfg: &ModelConfig, episodes: usize, steps: usize) -> TrainBenchReport {
    use magail_model::policy::{GaussianPolicy, SeqBatch, bc_nll, fisher_vector_product};
    let mut p = Policy::<f64>::new(cfg);
    let mut rng = Rng::new(cfg.seed ^ 0x7EA1);
    let n = episodes.max(1) * steps.max(1);
    let batch = SeqBatch::new(
        DMatrix::from_fn(cfg.obs_dim(), n, |_, _| rng.normal()),
        steps.max(1),
        episodes.max(1),
    );
    let act = DMatrix::from_fn(cfg.act_dim, n, |_, _| rng.normal() * 0.3);
    let t0 = Instant::now();
    let _ = bc_nll(&mut p, &batch, &act);
    let grad_secs = t0.elapsed().as_secs_f64();
    let (_, cache) = p.forward(&batch);
    let v: Vec<f64> = (0..p.num_params()).map(|_| rng.normal()).collect();
    let t1 = Instant::now();
    let _ = fisher_vector_product(&mut p, &batch, &cache, &v, 0.0);
    TrainBenchReport {
        config: cfg.name.clone(),
        samples: n,
        grad_secs,
        fvp_secs: t1.elapsed().as_secs_f64(),
    }
}

/// Seconds to rebuild the global memory (f64, as on the learner) from `n_demos` demos filling
/// the config's k_G slots: encoder over all frames + the lockstep streaming build.
pub fn bench_global_build(cfg: &ModelConfig, n_demos: usize) -> f64 {
    let mut p = Policy::<f64>::new(cfg);
    let mut rng = Rng::new(cfg.seed ^ 0x6B);
    let frames = DMatrix::from_fn(cfg.obs_dim(), cfg.global_slots, |_, _| rng.normal());
    let t = Instant::now();
    p.rebuild_global(&frames, n_demos.max(1));
    t.elapsed().as_secs_f64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_on_tiny_and_reports_consistent_numbers() {
        let r = bench_policy_step(&ModelConfig::tiny(), 4, 20);
        assert!(r.policy_steps_per_sec > 0.0 && r.step_us > 0.0);
        assert!(
            (r.policy_steps_per_sec - 4.0 / (r.step_us * 1e-6)).abs() / r.policy_steps_per_sec
                < 1e-9
        );
        assert!(r.global_read_gflops > 0.0 && r.plain_gemm_gflops > 0.0);
        assert!(r.to_string().contains("policy steps/s per core"));
        let t = bench_train_step(&ModelConfig::tiny(), 2, 8);
        assert!(t.grad_secs > 0.0 && t.fvp_secs > 0.0 && t.samples == 16);
        assert!(bench_global_build(&ModelConfig::tiny(), 2) > 0.0);
    }
}

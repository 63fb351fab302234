//! How much could an f32 policy update buy the recurrent policies? Times, in one run, the two
//! passes that dominate a TRPO update — a forward+backward of the log-likelihood and a
//! Fisher-vector product — for the GRU and MA-GAIL policies of the `quick` preset, over the
//! same synthetic batch, in f64 (what the learner runs today) and in f32 (the model's generic
//! passes instantiated at f32). Medians of `REPEATS` runs; one thread unless RAYON_NUM_THREADS
//! says otherwise (the passes themselves are single-threaded).
//!
//!     cargo run --release -p magail-bench --example precision_memory_policy [episodes] [repeats]

use magail_learner::config::{Algo, TrainConfig};
use magail_learner::fixtures::synthetic_expert_data;
use magail_model::nets::Policy;
use magail_model::params::ModuleExt;
use magail_model::policy::{
    GaussianPolicy, SeqBatch, fisher_vector_product, weighted_log_prob_grad,
};
use magail_model::snapshot::Snapshot;
use magail_model::{Real, Rng};
use nalgebra::DMatrix;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// (forward+backward seconds, FVP seconds), medians over `repeats`.
fn time_passes<T: Real>(
    policy: &Policy<T>,
    obs: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    steps: usize,
    episodes: usize,
    repeats: usize,
) -> (f64, f64) {
    let cast = |m: &DMatrix<f64>| m.map(T::c);
    let batch = SeqBatch::new(cast(obs), steps, episodes);
    let actions = cast(actions);
    let w = vec![T::c(1.0 / batch.len() as f64); batch.len()];
    let mut p = policy.clone();
    let n = p.num_params();
    let mut rng = Rng::new(7);
    let v: Vec<T> = (0..n).map(|_| T::c(rng.normal())).collect();
    let (mut fb, mut fvp) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let t = Instant::now();
        std::hint::black_box(weighted_log_prob_grad(&mut p, &batch, &actions, &w));
        fb.push(t.elapsed().as_secs_f64());
        let (_, cache) = p.forward(&batch);
        let t = Instant::now();
        std::hint::black_box(fisher_vector_product(&mut p, &batch, &cache, &v, T::c(0.1)));
        fvp.push(t.elapsed().as_secs_f64());
    }
    (median(fb), median(fvp))
}

fn main() {
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(4);
    let repeats: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(5);
    println!(
        "policy    precision  forward+backward s  FVP s   (quick preset, {episodes} episodes)"
    );
    for algo in [Algo::GailGru, Algo::MaGail] {
        let cfg = TrainConfig::preset("quick")
            .expect("the quick preset")
            .for_algo(algo, false, false, false);
        let steps = cfg.sim.episode_frames;
        let obs_dim = cfg.model.obs_dim();
        let mut p64 = Policy::<f64>::new(&cfg.model);
        if cfg.model.use_global && algo == Algo::MaGail {
            let data = synthetic_expert_data(obs_dim, 16, steps, 0xE4);
            let (gobs, n) = data.global_batch(&cfg.model, &mut Rng::new(3));
            p64.rebuild_global(&gobs, n);
        }
        let p32: Policy<f32> = Snapshot::from_policy(&p64, 0)
            .load_policy()
            .expect("an f64 policy loads as f32");
        let mut rng = Rng::new(11);
        let obs = DMatrix::from_fn(obs_dim, steps * episodes, |_, _| rng.normal());
        let actions = DMatrix::from_fn(3, steps * episodes, |_, _| 0.5 * rng.normal());
        let (fb64, fvp64) = time_passes(&p64, &obs, &actions, steps, episodes, repeats);
        let (fb32, fvp32) = time_passes(&p32, &obs, &actions, steps, episodes, repeats);
        println!(
            "{:<9} f64        {fb64:>8.3}            {fvp64:>6.3}",
            algo.name()
        );
        println!(
            "{:<9} f32        {fb32:>8.3} ({:.2}×)    {fvp32:>6.3} ({:.2}×)",
            algo.name(),
            fb64 / fb32,
            fvp64 / fvp32
        );
    }
}

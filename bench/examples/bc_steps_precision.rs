//! Where do f32 BC steps part from f64 ones? Loads a run's checkpoint (default iteration 0,
//! with the run's config and demos), draws `gail.bc_steps` seeded minibatches of expert
//! episodes, and runs the BC steps' Adam from the same θ twice — gradients from f64 passes
//! and from f32 passes — for several Adam ε. Prints the first minibatch's gradient agreement
//! and, per ε, the cosine and norm ratio of the two displacements and their largest
//! difference, and the NLL each reaches on a held-out minibatch.
//!
//!     cargo run --release -p magail-bench --example bc_steps_precision RUN_DIR [ITERATION]

use magail_learner::bc::episode_batch;
use magail_learner::checkpoint::{checkpoint_path, decode};
use magail_learner::config::TrainConfig;
use magail_learner::data::ExpertData;
use magail_model::nets::Policy;
use magail_model::optim::{Adam, clip_grad_norm};
use magail_model::params::ModuleExt;
use magail_model::policy::SeqBatch;
use magail_model::policy::{GaussianPolicy, bc_nll_sharded};
use magail_model::snapshot::Snapshot;
use magail_rng::Rng;
use magail_sim::demo::DemoSet;
use nalgebra::DMatrix;
use std::path::PathBuf;

type Shard = (SeqBatch<f64>, DMatrix<f64>);

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .ok_or("usage: bc_steps_precision RUN_DIR [ITERATION]")?,
    );
    let iteration: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let cfg: TrainConfig = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)?;
    let state = decode(&std::fs::read(checkpoint_path(&dir, iteration))?, &cfg)?;
    let data = ExpertData::from_demos(&DemoSet::load(&dir.join("demos.bin"))?);
    let steps = cfg.gail.bc_steps();
    let per = cfg.bc.batch_episodes.clamp(1, data.episodes.len());
    let mut rng = Rng::new(7);
    let draw = |rng: &mut Rng| -> Vec<Shard> {
        let idx: Vec<usize> = (0..per).map(|_| rng.below(data.episodes.len())).collect();
        let codes = vec![0; idx.len()];
        let half = idx.len().div_ceil(2);
        idx.chunks(half)
            .zip(codes.chunks(half))
            .map(|(e, c)| episode_batch(&data, e, state.policy.config().code_dim, c))
            .collect()
    };
    let batches: Vec<Vec<Shard>> = (0..steps).map(|_| draw(&mut rng)).collect();
    let held = draw(&mut rng);
    let act_dim = state.policy.act_dim();
    let theta0 = state.policy.flat_params();
    let mut p64 = state.policy.clone();
    let mut p32: Policy<f32> = Snapshot::from_policy(&state.policy, 0).load_policy::<f32>()?;
    let cast = |s: &[Shard]| -> Vec<(SeqBatch<f32>, DMatrix<f32>)> {
        s.iter()
            .map(|(b, a)| (b.cast(), a.map(|v| v as f32)))
            .collect()
    };
    let grad64 = |p: &mut Policy<f64>, th: &[f64], s: &[Shard]| {
        let _ = p.set_flat_params(th);
        bc_nll_sharded(p, s)
    };
    let grad32 = |p: &mut Policy<f32>, th: &[f64], s: &[Shard]| {
        let t: Vec<f32> = th.iter().map(|&v| v as f32).collect();
        let _ = p.set_flat_params(&t);
        let (l, g) = bc_nll_sharded(p, &cast(s));
        (l as f64, g.iter().map(|&v| v as f64).collect::<Vec<f64>>())
    };

    let (l64, g64) = grad64(&mut p64, &theta0, &batches[0]);
    let (l32, g32) = grad32(&mut p32, &theta0, &batches[0]);
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let err: Vec<f64> = g64.iter().zip(&g32).map(|(a, b)| b - a).collect();
    let mut mags: Vec<f64> = g64.iter().map(|v| v.abs()).collect();
    mags.sort_by(f64::total_cmp);
    let q = |p: f64| mags[((mags.len() - 1) as f64 * p) as usize];
    let noisy = g64
        .iter()
        .zip(&err)
        .filter(|(g, e)| e.abs() > 0.5 * g.abs())
        .count();
    let zero = g64.iter().filter(|g| **g == 0.0).count();
    println!(
        "{} iteration {iteration}: {} parameters, minibatches of {per} episodes, {steps} steps, \
         grad_clip {}, lr {}",
        dir.display(),
        theta0.len(),
        cfg.bc.grad_clip,
        cfg.gail.bc_lr()
    );
    println!(
        "first minibatch: NLL f64 {l64:.6} f32 {l32:.6}; |g| {:.3e}, |g32 - g64| / |g| {:.2e}; \
         |g64| quantiles 1% {:.1e} 10% {:.1e} 50% {:.1e} 90% {:.1e}; exactly 0: {zero}; \
         |err| > |g|/2: {noisy}",
        norm(&g64),
        norm(&err) / norm(&g64),
        q(0.01),
        q(0.1),
        q(0.5),
        q(0.9),
    );
    let held_nll = |th: &[f64], p: &mut Policy<f64>| grad64(p, th, &held).0;
    println!(
        "held-out NLL at the start {:.5}",
        held_nll(&theta0, &mut p64)
    );
    for eps in [1e-8, 1e-7, 1e-6, 1e-5, 1e-4] {
        let mut run = |f32_passes: bool| {
            let mut th = theta0.clone();
            let mut opt = Adam::new(th.len(), cfg.gail.bc_lr());
            opt.eps = eps;
            for s in &batches {
                let (_, mut g) = if f32_passes {
                    grad32(&mut p32, &th, s)
                } else {
                    grad64(&mut p64, &th, s)
                };
                let tail = g.len() - act_dim;
                g[tail..].iter_mut().for_each(|v| *v = 0.0);
                clip_grad_norm(&mut g, cfg.bc.grad_clip);
                opt.step(&mut th, &g);
            }
            th
        };
        let (a, b) = (run(false), run(true));
        let (mut dot, mut na, mut nb, mut diff) = (0.0, 0.0, 0.0, 0.0_f64);
        for ((x, y), o) in a.iter().zip(&b).zip(&theta0) {
            dot += (x - o) * (y - o);
            na += (x - o) * (x - o);
            nb += (y - o) * (y - o);
            diff = diff.max((x - y).abs());
        }
        println!(
            "eps {eps:.0e}: step cosine {:.5}, |step32| / |step64| {:.4}, |step64| {:.3e}, \
             max diff {:.2e}; held-out NLL f64 {:.5} f32 {:.5}",
            dot / (na * nb).sqrt(),
            (nb / na).sqrt(),
            na.sqrt(),
            diff,
            held_nll(&a, &mut p64),
            held_nll(&b, &mut p64),
        );
    }
    Ok(())
}

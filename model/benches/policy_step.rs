//! Criterion benchmark of one lockstep MA-GAIL acting step (16 envs) and of the global read.
use criterion::{Criterion, criterion_group, criterion_main};
use magail_model::attention::{FusedScratch, attend_shared_fused};
use magail_model::config::ModelConfig;
use magail_model::nets::Policy;
use nalgebra::DMatrix;
use std::hint::black_box;

fn policy_step(c: &mut Criterion) {
    for cfg in [ModelConfig::tiny(), ModelConfig::quick()] {
        let policy = Policy::<f32>::new(&cfg);
        let mut st = policy.act_state(16);
        let obs = DMatrix::<f32>::from_fn(cfg.obs_dim(), 16, |i, j| {
            ((i * 31 + j * 7) % 13) as f32 * 0.1 - 0.6
        });
        let mut t = 0usize;
        c.bench_function(&format!("magail_act_step_{}_b16", cfg.name), |b| {
            b.iter(|| {
                t += 1;
                if t.is_multiple_of(cfg.local_slots) {
                    for e in 0..16 {
                        st.reset(&policy, e);
                    }
                }
                black_box(policy.act(&mut st, black_box(&obs)).sum())
            })
        });
    }
    let cfg = ModelConfig::quick();
    let mem = DMatrix::<f32>::from_fn(cfg.embed_dim, cfg.global_slots, |i, j| {
        ((i * 7 + j * 3) % 11) as f32 * 0.05
    });
    let q = DMatrix::<f32>::from_fn(cfg.embed_dim, 16, |i, j| ((i + j) % 5) as f32 * 0.1);
    let mut m = DMatrix::<f32>::zeros(cfg.embed_dim, 16);
    let mut sc = FusedScratch::new(cfg.embed_dim, 16);
    c.bench_function("global_read_quick_b16", |b| {
        b.iter(|| attend_shared_fused(black_box(&mem), black_box(&q), &mut m, &mut sc))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = policy_step
}
criterion_main!(benches);

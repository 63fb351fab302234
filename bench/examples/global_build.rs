//! One global-memory build (`memory::build_global_traced`, window 8) timed on a pool of one
//! thread and of two, alternated, at the quick size (l = 64, k_G = 2 000) and with `paper` also
//! at the paper's (l = 256, k_G = 25 000). The demos streamed in lockstep are as training picks
//! them (`ExpertData::global_batch`: k_G / 500 demos of 500 frames: 4 at quick, 50 at paper);
//! `paper4` adds the paper size over 4 demos (6 250 lockstep steps, the slowest shape);
//! `ksweep` keeps the quick width and 4 demos and varies k_G from 500 to 8 000 slots (a step's
//! work grows with k_G, its serial controller steps do not). Both
//! pools give the same bits (`memory` tests), so only the time differs.
//!
//! `cargo run --release -p magail-bench --example global_build [ROUNDS] [paper|paper4|ksweep]`

use magail_model::memory::{MemoryModule, build_global_traced};
use magail_model::rng::Rng;
use nalgebra::DMatrix;
use std::time::Instant;

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let pools: Vec<rayon::ThreadPool> = [1, 2]
        .iter()
        .map(|&n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .expect("thread pool")
        })
        .collect();
    let sizes: &[(usize, usize, usize)] = match std::env::args().nth(2).as_deref() {
        Some("paper") => &[(64, 2000, 4), (256, 25_000, 50)],
        Some("paper4") => &[(64, 2000, 4), (256, 25_000, 50), (256, 25_000, 4)],
        Some("ksweep") => &[
            (64, 500, 4),
            (64, 1000, 4),
            (64, 2000, 4),
            (64, 4000, 4),
            (64, 8000, 4),
        ],
        _ => &[(64, 2000, 4)],
    };
    for &(l, k, n) in sizes {
        let mut rng = Rng::new(7);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let e = DMatrix::from_fn(l, k, |_, _| rng.normal());
        let mut best = [f64::INFINITY; 2];
        for _ in 0..rounds {
            for (i, pool) in pools.iter().enumerate() {
                let t = Instant::now();
                let built = pool.install(|| build_global_traced(&module, &e, n, 8));
                best[i] = best[i].min(t.elapsed().as_secs_f64());
                std::hint::black_box(built);
            }
        }
        println!(
            "build l={l} k_G={k} demos={n}: 1 thread {:.3} s, 2 threads {:.3} s (best of {rounds}); {:.2}x",
            best[0],
            best[1],
            best[0] / best[1]
        );
    }
}

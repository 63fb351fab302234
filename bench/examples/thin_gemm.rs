//! Thin products (a recurrent step over a few sequences) through `linalg::gemm`, timed.
//! Run it twice, the second time with `MAGAIL_THIN_GEMM=matrixmultiply`, to compare the thin
//! path with matrixmultiply's (same bits; see `model/src/thin_gemm.rs`).
//!
//! `cargo run --release -p magail-bench --example thin_gemm [REPEATS]`

use magail_model::linalg::{Tr, gemm};
use magail_model::rng::Rng;
use nalgebra::DMatrix;
use std::time::Instant;

fn main() {
    let repeats: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    let mut rng = Rng::new(1);
    // (m, k, n, op(A)): LSTM recurrent weights at the quick (l = 64) and paper (l = 256)
    // sizes, forward (W h) and backward (Wᵀ dz), over 4 or 2 sequences (a shard) and 1 (acting);
    // then the scores Mᵀ q of a global-memory read at the quick sizes (k_G = 2 000 slots of
    // l = 64) over 4 demos (a build step) and 1 query.
    for &(m, k, n, ta) in &[
        (256, 64, 4, Tr::N),
        (64, 256, 4, Tr::T),
        (256, 64, 2, Tr::N),
        (256, 64, 1, Tr::N),
        (1024, 256, 4, Tr::N),
        (256, 1024, 4, Tr::T),
        (2000, 64, 4, Tr::T),
        (2000, 64, 1, Tr::T),
    ] {
        let a = match ta {
            Tr::N => DMatrix::from_fn(m, k, |_, _| rng.normal()),
            Tr::T => DMatrix::from_fn(k, m, |_, _| rng.normal()),
        };
        let b = DMatrix::from_fn(k, n, |_, _| rng.normal());
        let mut c = DMatrix::<f64>::zeros(m, n);
        let reps = repeats * 64 * 256 / (m * k);
        let t = Instant::now();
        for _ in 0..reps {
            gemm(0.0, &mut c, 1.0, &a, ta, &b, Tr::N);
        }
        let ns = t.elapsed().as_nanos() as f64 / reps as f64;
        println!(
            "{m:>5}x{k:<5} n={n} {ta:?}: {ns:>9.0} ns per product, {:.2} GFLOP/s (checksum {:.6})",
            2.0 * (m * k * n) as f64 / ns,
            c.sum()
        );
    }
}

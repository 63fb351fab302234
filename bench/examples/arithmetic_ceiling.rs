//! This machine's arithmetic ceiling, the number a floor for any pass is divided by: the
//! fused multiply-add throughput of its cores (f32 and f64, one thread and two) and the rate
//! of the product that dominates a paper-size memory policy — a global-memory read, scores
//! `M q` over k_G = 25 000 slots of l = 256 for a lockstep batch of queries — next to a large
//! square product (matrixmultiply's best case). BENCHMARKS.md counts the floating-point work
//! of a paper-size MA-GAIL iteration and divides it by these.
//!
//! `cargo run --release -p magail-bench --example arithmetic_ceiling [SECONDS_PER_FIGURE]`

use magail_model::Real;
use magail_model::linalg::{Tr, gemm};
use magail_model::rng::Rng;
use nalgebra::DMatrix;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Independent accumulator chains per thread, enough to cover an FMA latency of 4–5 cycles on
/// two pipes while every chain stays in a register: 12 of the 16 ymm registers (AVX2), 24 of
/// the 32 zmm registers (AVX-512).
const CHAINS_256: usize = 12;
const CHAINS_512: usize = 24;

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let budget = Duration::from_secs_f64(seconds);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("# FMA throughput, GFLOP/s (an FMA counts 2), independent chains in registers");
    println!("| kernel | precision | 1 thread | {threads} threads |");
    println!("|---|---|---:|---:|");
    for (name, width) in fma_kernels() {
        for precision in ["f32", "f64"] {
            let one = fma_rate(name, precision, 1, budget);
            let all = fma_rate(name, precision, threads, budget);
            if let (Some(one), Some(all)) = (one, all) {
                println!("| {name} ({width}-bit) | {precision} | {one:.1} | {all:.1} |");
            }
        }
    }
    println!();
    println!("# Products, GFLOP/s (2·m·n·k per product), one thread, linalg::gemm");
    println!("| product | f32 | f64 |");
    println!("|---|---:|---:|");
    // (m, n, k, what): the global read's scores M q at paper size for the BC steps' 8
    // episodes and the update's 16-episode lockstep batch, then a square product.
    for &(m, n, k, what) in &[
        (25_000, 8, 256, "paper global read, scores M q, 8 queries"),
        (25_000, 16, 256, "paper global read, scores M q, 16 queries"),
        (1_024, 1_024, 1_024, "square 1024³"),
    ] {
        let f32_rate = product_rate::<f32>(m, n, k, budget);
        let f64_rate = product_rate::<f64>(m, n, k, budget);
        println!("| {what} ({m}×{k} by {k}×{n}) | {f32_rate:.1} | {f64_rate:.1} |");
    }
}

/// The FMA loops this CPU can run: (name, vector width in bits).
fn fma_kernels() -> Vec<(&'static str, u32)> {
    let mut out = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            out.push(("avx2+fma", 256));
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            out.push(("avx512f", 512));
        }
    }
    out
}

/// GFLOP/s of `threads` threads each running the named FMA loop for about `budget`; None if
/// the loop does not exist for this precision or CPU.
fn fma_rate(kernel: &str, precision: &str, threads: usize, budget: Duration) -> Option<f64> {
    let run = |iters: u64| -> Option<f64> {
        let start = Instant::now();
        let flops = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|_| s.spawn(move || fma_loop(kernel, precision, iters)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().ok().flatten())
                .sum::<Option<u64>>()
        })?;
        Some(flops as f64 / start.elapsed().as_secs_f64() / 1e9)
    };
    // Calibrate on a short run, then time one run of about `budget`, best of three.
    let probe_iters = 1_000_000;
    let start = Instant::now();
    run(probe_iters)?;
    let per_iter = start.elapsed().as_secs_f64() / probe_iters as f64;
    let iters = ((budget.as_secs_f64() / 3.0) / per_iter.max(1e-12)) as u64;
    (0..3).filter_map(|_| run(iters.max(1))).reduce(f64::max)
}

/// FLOPs done by `iters` rounds of the kernel's independent vector FMAs.
fn fma_loop(kernel: &str, precision: &str, iters: u64) -> Option<u64> {
    #[cfg(target_arch = "x86_64")]
    {
        let lanes = |bits: u64| {
            if precision == "f32" {
                bits / 32
            } else {
                bits / 64
            }
        };
        let sink = match (kernel, precision) {
            // SAFETY: `fma_kernels` lists a kernel only after checking the CPU has its features.
            #[allow(unsafe_code)]
            ("avx2+fma", "f32") => f64::from(unsafe { x86::fma256_f32(iters) }),
            #[allow(unsafe_code)]
            ("avx2+fma", "f64") => unsafe { x86::fma256_f64(iters) },
            #[allow(unsafe_code)]
            ("avx512f", "f32") => f64::from(unsafe { x86::fma512_f32(iters) }),
            #[allow(unsafe_code)]
            ("avx512f", "f64") => unsafe { x86::fma512_f64(iters) },
            _ => return None,
        };
        black_box(sink);
        let (bits, chains) = if kernel == "avx512f" {
            (512, CHAINS_512)
        } else {
            (256, CHAINS_256)
        };
        Some(iters * chains as u64 * lanes(bits) * 2)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (kernel, precision, iters);
        None
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{CHAINS_256, CHAINS_512};
    use std::arch::x86_64::*;
    use std::hint::black_box;

    // Each loop: acc ← acc·a + b on `chains` registers, a slightly below 1 so nothing
    // overflows or goes subnormal. The inputs are opaque and differ per chain (else the
    // compiler merges the chains, or folds the loop away at the fixed point), and the lanes'
    // sum comes back.
    macro_rules! fma_loop {
        ($name:ident, $features:literal, $elem:ty, $chains:expr,
         $set1:ident, $fmadd:ident, $add:ident, $zero:ident, $lane_sum:path) => {
            #[target_feature(enable = $features)]
            pub fn $name(iters: u64) -> $elem {
                let (a, b) = ($set1(black_box(0.999_999)), $set1(black_box(1e-6)));
                let mut acc: [_; $chains] =
                    std::array::from_fn(|i| $set1(black_box(1.0 + i as $elem * 1e-3)));
                for _ in 0..iters {
                    for x in acc.iter_mut() {
                        *x = $fmadd(*x, a, b);
                    }
                }
                $lane_sum(acc.iter().fold($zero(), |s, x| $add(s, *x)))
            }
        };
    }

    fma_loop!(
        fma256_f32,
        "avx2,fma",
        f32,
        CHAINS_256,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        _mm256_add_ps,
        _mm256_setzero_ps,
        lanes256_ps
    );
    fma_loop!(
        fma256_f64,
        "avx2,fma",
        f64,
        CHAINS_256,
        _mm256_set1_pd,
        _mm256_fmadd_pd,
        _mm256_add_pd,
        _mm256_setzero_pd,
        lanes256_pd
    );
    fma_loop!(
        fma512_f32,
        "avx512f",
        f32,
        CHAINS_512,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        _mm512_add_ps,
        _mm512_setzero_ps,
        _mm512_reduce_add_ps
    );
    fma_loop!(
        fma512_f64,
        "avx512f",
        f64,
        CHAINS_512,
        _mm512_set1_pd,
        _mm512_fmadd_pd,
        _mm512_add_pd,
        _mm512_setzero_pd,
        _mm512_reduce_add_pd
    );

    // The sum of a 256-bit vector's lanes (AVX-512 has its own reduction intrinsics).
    macro_rules! lane_sum {
        ($name:ident, $vector:ty, $elem:ty, $lanes:literal, $store:ident) => {
            #[target_feature(enable = "avx2")]
            fn $name(v: $vector) -> $elem {
                let mut lanes = [0 as $elem; $lanes];
                // SAFETY: `lanes` holds as many elements as the vector, the unaligned store's width.
                #[allow(unsafe_code)]
                unsafe {
                    $store(lanes.as_mut_ptr(), v)
                };
                lanes.iter().sum()
            }
        };
    }

    lane_sum!(lanes256_ps, __m256, f32, 8, _mm256_storeu_ps);
    lane_sum!(lanes256_pd, __m256d, f64, 4, _mm256_storeu_pd);
}

/// GFLOP/s of `C = A B` (A m×k, B k×n) through `linalg::gemm` on one thread, best of the
/// repeats that fit in `budget`.
fn product_rate<T: Real>(m: usize, n: usize, k: usize, budget: Duration) -> f64 {
    let mut rng = Rng::new(7);
    let a = DMatrix::<T>::from_fn(m, k, |_, _| T::c(rng.normal() * 0.1));
    let b = DMatrix::<T>::from_fn(k, n, |_, _| T::c(rng.normal() * 0.1));
    let mut c = DMatrix::<T>::zeros(m, n);
    let flops = 2.0 * (m * n * k) as f64;
    let start = Instant::now();
    let mut best = f64::INFINITY;
    while start.elapsed() < budget || best.is_infinite() {
        let t = Instant::now();
        gemm(T::c(0.0), &mut c, T::c(1.0), &a, Tr::N, &b, Tr::N);
        best = best.min(t.elapsed().as_secs_f64());
        black_box(&c);
    }
    flops / best / 1e9
}

//! `C = βC + α A op(B)` for a thin op(B) (n ≤ 5 columns: a recurrent step over a few
//! sequences, a lockstep acting step), with the same bits as the matrixmultiply product it
//! replaces.
//!
//! Why: each recurrent step multiplies a weight matrix by a handful of columns. Through
//! matrixmultiply that costs a zero-padded copy of B and of C (n padded to 6), a repacking of
//! the whole weight matrix on every call, and 8- or 16-wide tiles of which at most 5 columns
//! are wanted: in an MA-GAIL iteration a quarter of the time went to that path. With A
//! transposed (Wᵀ dz in a backward step) a copy is unavoidable and matrixmultiply's packing
//! measured as fast as ours, so those products stay there.
//!
//! Same bits: with AVX-512 matrixmultiply runs every tile of such a product through its
//! masked kernel (n ≤ 6 is below both kernels' tile width, 8 for f64 and 16 for f32), which
//! computes, per element and per block of `KC` = 256 terms of k, a chain of fused
//! multiply-adds from zero in k order, scales it by α, and adds the blocks in order. This
//! module computes exactly that chain (vectorised over rows instead of columns), and
//! `padded_gemm`'s epilogue after it. Other CPUs keep the matrixmultiply path: its AVX2 and
//! plain-AVX kernels order the epilogue differently. The unit tests compare the two paths
//! bit for bit over shapes that cross the block boundaries.

use crate::real::Real;

/// matrixmultiply's k blocking for f32 and f64 (its `archparam` defaults).
const KC: usize = 256;

/// Whether this CPU takes the thin path (AVX-512F, and not turned off by
/// `MAGAIL_THIN_GEMM=matrixmultiply`, which exists to time the two side by side).
pub(crate) fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let off = std::env::var("MAGAIL_THIN_GEMM").is_ok_and(|v| v == "matrixmultiply");
        !off && cpu_has_avx512f()
    })
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_avx512f() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_avx512f() -> bool {
    false
}

/// Operands as `gemm_slices` receives them: A untransposed (m×k, column-major with leading
/// dimension `ar`); op(B) k×n with n ≤ 5, its element (q, j) at `b[q·b_row_step + j·b_col_step]`
/// (so a transposed B is just other steps).
pub(crate) struct Thin<'a, T> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub alpha: T,
    pub a: &'a [T],
    pub ar: usize,
    pub b: &'a [T],
    pub b_row_step: usize,
    pub b_col_step: usize,
}

/// Runs the product into `c` (m×n, column-major). Callers check [`available`] first.
pub(crate) fn gemm<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    assert!(available(), "thin gemm without AVX-512F");
    assert!(p.n <= 5 && c.len() >= p.m * p.n && p.ar >= p.m);
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    // SAFETY: `available()` checked that the CPU has AVX-512F, the only requirement of the
    // target-feature function; its body is safe code.
    unsafe {
        gemm_avx512(beta, c, p)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn gemm_avx512<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    // Rows per tile: enough vectors per column that a tile has 8 or more independent FMA
    // chains (two FMA units × four cycles of latency) for every column count, and no more
    // than fit in registers. Lanes: 8 (f64) or 16 (f32).
    let f64 = T::BYTES == 8;
    match (p.n, f64) {
        (1, true) => row_tiles::<T, 64, 8, 1>(beta, c, p),
        (2, true) => row_tiles::<T, 32, 8, 2>(beta, c, p),
        (3, true) => row_tiles::<T, 24, 8, 3>(beta, c, p),
        (4, true) => row_tiles::<T, 16, 8, 4>(beta, c, p),
        (5, true) => row_tiles::<T, 16, 8, 5>(beta, c, p),
        (1, false) => row_tiles::<T, 128, 16, 1>(beta, c, p),
        (2, false) => row_tiles::<T, 64, 16, 2>(beta, c, p),
        (3, false) => row_tiles::<T, 48, 16, 3>(beta, c, p),
        (4, false) => row_tiles::<T, 32, 16, 4>(beta, c, p),
        (5, false) => row_tiles::<T, 32, 16, 5>(beta, c, p),
        _ => unreachable!("thin gemm with n = {}", p.n),
    }
}

/// Tiles of R rows, then of one vector (V rows), then single rows.
#[inline(always)]
fn row_tiles<T: Real, const R: usize, const V: usize, const N: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
) {
    let mut r0 = 0;
    while r0 + R <= p.m {
        tile::<T, R, N>(beta, c, p, r0);
        r0 += R;
    }
    while r0 + V <= p.m {
        tile::<T, V, N>(beta, c, p, r0);
        r0 += V;
    }
    while r0 < p.m {
        tile::<T, 1, N>(beta, c, p, r0);
        r0 += 1;
    }
}

/// Rows `r0..r0 + R` of C, all N columns, the whole of k.
#[inline(always)]
fn tile<T: Real, const R: usize, const N: usize>(beta: T, c: &mut [T], p: &Thin<'_, T>, r0: usize) {
    let zero = T::c(0.0);
    let (bq, bj) = (p.b_row_step, p.b_col_step);
    // `padded_gemm`'s scratch C: α·(block sum), the k blocks added in order.
    let mut total = [[zero; R]; N];
    let mut q0 = 0;
    while q0 < p.k {
        let q1 = (q0 + KC).min(p.k);
        let mut acc = [[zero; R]; N];
        for q in q0..q1 {
            // A copy in registers, used for every column of the tile.
            let mut col = [zero; R];
            let start = q * p.ar + r0;
            col.copy_from_slice(&p.a[start..start + R]);
            for (j, acc) in acc.iter_mut().enumerate() {
                let bv = p.b[q * bq + j * bj];
                for r in 0..R {
                    acc[r] = col[r].mul_add(bv, acc[r]);
                }
            }
        }
        for (tot, acc) in total.iter_mut().zip(&acc) {
            for r in 0..R {
                let scaled = p.alpha * acc[r];
                tot[r] = if q0 == 0 { scaled } else { tot[r] + scaled };
            }
        }
        q0 = q1;
    }
    for (j, tot) in total.iter().enumerate() {
        let out = &mut c[r0 + j * p.m..r0 + j * p.m + R];
        for (o, &v) in out.iter_mut().zip(tot) {
            *o = if beta == zero { v } else { beta * *o + v };
        }
    }
}

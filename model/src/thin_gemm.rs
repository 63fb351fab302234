//! `C = βC + α op(A) B` for a thin B (n ≤ 5 columns: a recurrent step over a few sequences),
//! with the same bits as the matrixmultiply product it replaces.
//!
//! Why: each recurrent step multiplies a weight matrix by a handful of columns. Through
//! matrixmultiply that costs a zero-padded copy of B and of C (n padded to 6), a repacking of
//! the whole weight matrix on every call, and 8- or 16-wide tiles of which at most 5 columns
//! are wanted: in an MA-GAIL iteration a quarter of the time went to that path.
//!
//! Same bits: with AVX-512 matrixmultiply runs every tile of such a product through its
//! masked kernel (n ≤ 6 is below both kernels' tile width, 8 for f64 and 16 for f32), which
//! computes, per element and per block of `KC` = 256 terms of k, a chain of fused
//! multiply-adds from zero in k order, scales it by α, and adds the blocks in order. This
//! module computes exactly that chain (vectorised over rows instead of columns), and
//! `padded_gemm`'s epilogue after it. Other CPUs keep the matrixmultiply path: its AVX2 and
//! plain-AVX kernels order the epilogue differently. The unit tests compare the two paths
//! bit for bit over shapes that cross the block boundaries.

use crate::linalg::Tr;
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

/// Operands as `gemm_slices` receives them: op(A) is m×k, B (op(B)) is k×n with n ≤ 5.
pub(crate) struct Thin<'a, T> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub alpha: T,
    pub a: &'a [T],
    pub ar: usize,
    pub ta: Tr,
    pub b: &'a [T],
    pub br: usize,
    pub tb: Tr,
}

/// Runs the product into `c` (m×n, column-major). Callers check [`available`] first.
pub(crate) fn gemm<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    assert!(available(), "thin gemm without AVX-512F");
    assert!(p.n <= 5 && c.len() >= p.m * p.n);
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
    // Rows per tile: two vectors per column, so a tile's chains (and its running total)
    // stay in registers for up to 5 columns.
    if T::BYTES == 8 {
        row_tiles::<T, 16>(beta, c, p);
    } else {
        row_tiles::<T, 32>(beta, c, p);
    }
}

#[inline(always)]
fn row_tiles<T: Real, const R: usize>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    // op(A) = Aᵀ: each tile's rows are copied k-block by k-block into a panel where the R
    // values of one k are contiguous (as matrixmultiply packs A), so the FMA loop is the same.
    let mut panel = match p.ta {
        Tr::N => Vec::new(),
        Tr::T => vec![T::c(0.0); KC * R],
    };
    let mut r0 = 0;
    while r0 + R <= p.m {
        columns::<T, R>(beta, c, p, r0, &mut panel);
        r0 += R;
    }
    while r0 < p.m {
        columns::<T, 1>(beta, c, p, r0, &mut panel);
        r0 += 1;
    }
}

#[inline(always)]
fn columns<T: Real, const R: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    r0: usize,
    panel: &mut [T],
) {
    match (p.n, p.ta) {
        (1, Tr::N) => tile::<T, R, 1, true>(beta, c, p, r0, panel),
        (2, Tr::N) => tile::<T, R, 2, true>(beta, c, p, r0, panel),
        (3, Tr::N) => tile::<T, R, 3, true>(beta, c, p, r0, panel),
        (4, Tr::N) => tile::<T, R, 4, true>(beta, c, p, r0, panel),
        (5, Tr::N) => tile::<T, R, 5, true>(beta, c, p, r0, panel),
        (1, Tr::T) => tile::<T, R, 1, false>(beta, c, p, r0, panel),
        (2, Tr::T) => tile::<T, R, 2, false>(beta, c, p, r0, panel),
        (3, Tr::T) => tile::<T, R, 3, false>(beta, c, p, r0, panel),
        (4, Tr::T) => tile::<T, R, 4, false>(beta, c, p, r0, panel),
        (5, Tr::T) => tile::<T, R, 5, false>(beta, c, p, r0, panel),
        _ => unreachable!("thin gemm with n = {}", p.n),
    }
}

/// Rows `r0..r0 + R` of C, all N columns, the whole of k. `ROWS_CONTIGUOUS`: op(A) = A, so a
/// column of A is contiguous; otherwise op(A) = Aᵀ and the R values of one k are strided.
#[inline(always)]
fn tile<T: Real, const R: usize, const N: usize, const ROWS_CONTIGUOUS: bool>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    r0: usize,
    panel: &mut [T],
) {
    let zero = T::c(0.0);
    let (bq, bj) = match p.tb {
        Tr::N => (1, p.br),
        Tr::T => (p.br, 1),
    };
    // `padded_gemm`'s scratch C: α·(block sum), the k blocks added in order.
    let mut total = [[zero; R]; N];
    let mut q0 = 0;
    while q0 < p.k {
        let q1 = (q0 + KC).min(p.k);
        if !ROWS_CONTIGUOUS {
            for r in 0..R {
                let row = &p.a[(r0 + r) * p.ar + q0..(r0 + r) * p.ar + q1];
                for (dq, &v) in row.iter().enumerate() {
                    panel[dq * R + r] = v;
                }
            }
        }
        let mut acc = [[zero; R]; N];
        for q in q0..q1 {
            let mut col = [zero; R];
            if ROWS_CONTIGUOUS {
                let start = q * p.ar + r0;
                col.copy_from_slice(&p.a[start..start + R]);
            } else {
                let start = (q - q0) * R;
                col.copy_from_slice(&panel[start..start + R]);
            }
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

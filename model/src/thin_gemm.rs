//! `C = βC + α A op(B)` for a thin op(B) (n ≤ 5 columns: a recurrent step over a few
//! sequences, a lockstep acting step), with the same bits as the matrixmultiply product it
//! replaces.
//!
//! Why: each recurrent step multiplies a weight matrix by a handful of columns. Through
//! matrixmultiply that costs a zero-padded copy of B and of C (n padded to 6), a repacking of
//! the whole weight matrix on every call, and 4- to 16-wide tiles of which at most 5 columns
//! are wanted: in an MA-GAIL iteration a quarter of the time went to that path. With A
//! transposed (Wᵀ dz in a backward step, the scores Mᵀ q of a memory read) matrixmultiply
//! also packs all of A on every call; here a row of op(A) is read where it lies instead.
//!
//! Same bits: per element and per block of `KC` = 256 terms of k, every matrixmultiply kernel
//! on these CPUs computes a chain of fused multiply-adds from zero in k order; this module
//! computes the same chains (vectorised over rows instead of columns, or over the columns of
//! op(B) when A is transposed). What differs between
//! its kernels is how a block's chain joins the output, and that is copied per kernel:
//! - AVX-512F: every tile of a 6-column padded product goes through the masked kernel (tiles
//!   are 8 columns wide for f64, 16 for f32): the output is `α·chain`, later blocks added.
//! - AVX2 + FMA, f32 (8×8 tiles): all masked too, with `fma(α, chain, 0)` as the block value.
//! - AVX2 + FMA, f64 (8×4 tiles): columns 0–3 of rows in whole 8-row tiles are unmasked, so a
//!   later block joins as `fma(α, chain, C)` in one rounding; columns 4–5 and the last `m % 8`
//!   rows are masked and join as `C + fma(α, chain, 0)`.
//!
//! `padded_gemm`'s epilogue (β) follows. Other CPUs (no FMA) keep the matrixmultiply path.
//! The unit tests compare the two paths bit for bit over shapes that cross the block and tile
//! boundaries.

use crate::real::Real;

/// matrixmultiply's k blocking for f32 and f64 (its `archparam` defaults).
const KC: usize = 256;

/// The matrixmultiply kernel family whose bits the thin path reproduces on this CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kernel {
    Avx512,
    Avx2Fma,
}

/// The thin path's kernel on this CPU, or `None` where it stays off (no AVX2 + FMA, or
/// `MAGAIL_THIN_GEMM=matrixmultiply`, which exists to time the two side by side).
pub(crate) fn kernel() -> Option<Kernel> {
    static KERNEL: std::sync::OnceLock<Option<Kernel>> = std::sync::OnceLock::new();
    *KERNEL.get_or_init(|| {
        let off = std::env::var("MAGAIL_THIN_GEMM").is_ok_and(|v| v == "matrixmultiply");
        if off { None } else { detect() }
    })
}

/// Whether this CPU takes the thin path.
pub(crate) fn available() -> bool {
    kernel().is_some()
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Option<Kernel> {
    // The order of matrixmultiply's own dispatch: AVX-512F first, then FMA + AVX2.
    if std::arch::is_x86_feature_detected!("avx512f") {
        Some(Kernel::Avx512)
    } else if std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        Some(Kernel::Avx2Fma)
    } else {
        None
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Option<Kernel> {
    None
}

/// Operands as `gemm_slices` receives them: A column-major with leading dimension `ar`, used
/// as stored (m×k) or transposed (stored k×m, so a row of op(A) is contiguous); op(B) k×n with
/// n ≤ 5, its element (q, j) at `b[q·b_row_step + j·b_col_step]` (so a transposed B is just
/// other steps).
pub(crate) struct Thin<'a, T> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub alpha: T,
    pub a: &'a [T],
    pub ar: usize,
    pub a_transposed: bool,
    pub b: &'a [T],
    pub b_row_step: usize,
    pub b_col_step: usize,
}

/// Runs the product into `c` (m×n, column-major). Callers check [`available`] first.
pub(crate) fn gemm<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    let a_rows = if p.a_transposed { p.k } else { p.m };
    assert!(p.n <= 5 && c.len() >= p.m * p.n && p.ar >= a_rows);
    match kernel() {
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        // SAFETY: `kernel()` detected AVX-512F, the only requirement of the target-feature
        // function; its body is safe code.
        Some(Kernel::Avx512) => unsafe { gemm_avx512(beta, c, p) },
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        // SAFETY: `kernel()` detected AVX2 and FMA, the only requirements of the
        // target-feature function; its body is safe code.
        Some(Kernel::Avx2Fma) => unsafe { gemm_avx2(beta, c, p) },
        _ => panic!("thin gemm on a CPU without its kernel"),
    }
}

/// How a k block's chain joins the output (see the module docs).
#[derive(Clone, Copy)]
struct Join {
    /// The block value is `fma(α, chain, 0)` rather than `α·chain`.
    fma_scale: bool,
    /// Columns below this, in rows below `full_rows`, join later blocks as `fma(α, chain, C)`.
    fused_cols: usize,
    full_rows: usize,
}

impl Join {
    /// The running output of element (`row`, `col`) after adding one k block's `chain` to
    /// `total` (ignored for the first block, `q0 == 0`).
    #[inline(always)]
    fn add<T: Real>(self, alpha: T, chain: T, total: T, q0: usize, row: usize, col: usize) -> T {
        let zero = T::c(0.0);
        if q0 == 0 || !(col < self.fused_cols && row < self.full_rows) {
            let scaled = if self.fma_scale {
                alpha.mul_add(chain, zero)
            } else {
                alpha * chain
            };
            if q0 == 0 { scaled } else { total + scaled }
        } else {
            alpha.mul_add(chain, total)
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn gemm_avx512<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    // Rows per tile: enough vectors per column that a tile has 8 or more independent FMA
    // chains (two FMA units × four cycles of latency) for every column count, and no more
    // than fit in registers. Lanes: 8 (f64) or 16 (f32).
    let j = Join {
        fma_scale: false,
        fused_cols: 0,
        full_rows: 0,
    };
    let f64 = T::BYTES == 8;
    match (p.n, f64) {
        (1, true) => row_tiles::<T, 64, 8, 1>(beta, c, p, j),
        (2, true) => row_tiles::<T, 32, 8, 2>(beta, c, p, j),
        (3, true) => row_tiles::<T, 24, 8, 3>(beta, c, p, j),
        (4, true) => row_tiles::<T, 16, 8, 4>(beta, c, p, j),
        (5, true) => row_tiles::<T, 16, 8, 5>(beta, c, p, j),
        (1, false) => row_tiles::<T, 128, 16, 1>(beta, c, p, j),
        (2, false) => row_tiles::<T, 64, 16, 2>(beta, c, p, j),
        (3, false) => row_tiles::<T, 48, 16, 3>(beta, c, p, j),
        (4, false) => row_tiles::<T, 32, 16, 4>(beta, c, p, j),
        (5, false) => row_tiles::<T, 32, 16, 5>(beta, c, p, j),
        _ => unreachable!("thin gemm with n = {}", p.n),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn gemm_avx2<T: Real>(beta: T, c: &mut [T], p: &Thin<'_, T>) {
    // As above with 16 vector registers of 4 (f64) or 8 (f32) lanes.
    let f64 = T::BYTES == 8;
    let j = Join {
        fma_scale: true,
        // matrixmultiply's f64 tile is 8 rows × 4 columns; its f32 tile (8 × 8) is wider
        // than the padded 6 columns, so every f32 tile is masked.
        fused_cols: if f64 { 4 } else { 0 },
        full_rows: p.m - p.m % 8,
    };
    match (p.n, f64) {
        (1, true) => row_tiles::<T, 32, 4, 1>(beta, c, p, j),
        (2, true) => row_tiles::<T, 16, 4, 2>(beta, c, p, j),
        (3, true) => row_tiles::<T, 12, 4, 3>(beta, c, p, j),
        (4, true) => row_tiles::<T, 8, 4, 4>(beta, c, p, j),
        (5, true) => row_tiles::<T, 8, 4, 5>(beta, c, p, j),
        (1, false) => row_tiles::<T, 64, 8, 1>(beta, c, p, j),
        (2, false) => row_tiles::<T, 32, 8, 2>(beta, c, p, j),
        (3, false) => row_tiles::<T, 24, 8, 3>(beta, c, p, j),
        (4, false) => row_tiles::<T, 16, 8, 4>(beta, c, p, j),
        (5, false) => row_tiles::<T, 16, 8, 5>(beta, c, p, j),
        _ => unreachable!("thin gemm with n = {}", p.n),
    }
}

/// Tiles of R rows, then of one vector (V rows), then single rows.
#[inline(always)]
fn row_tiles<T: Real, const R: usize, const V: usize, const N: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    join: Join,
) {
    if p.a_transposed {
        return transposed_row_tiles::<T, N>(beta, c, p, join);
    }
    let mut r0 = 0;
    while r0 + R <= p.m {
        tile::<T, R, N>(beta, c, p, r0, join);
        r0 += R;
    }
    while r0 + V <= p.m {
        tile::<T, V, N>(beta, c, p, r0, join);
        r0 += V;
    }
    while r0 < p.m {
        tile::<T, 1, N>(beta, c, p, r0, join);
        r0 += 1;
    }
}

/// With A transposed a row of op(A) is contiguous and a column is strided, so the tiles
/// vectorise over the N columns instead (one element of op(A) broadcast against a row of
/// op(B)), 8 rows at a time for 8 independent chains. op(B) is first copied row-contiguous.
#[inline(always)]
fn transposed_row_tiles<T: Real, const N: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    join: Join,
) {
    let mut bt = vec![T::c(0.0); p.k * N];
    for (q, row) in bt.chunks_exact_mut(N).enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = p.b[q * p.b_row_step + j * p.b_col_step];
        }
    }
    let mut r0 = 0;
    while r0 + 8 <= p.m {
        tile_t::<T, 8, N>(beta, c, p, &bt, r0, join);
        r0 += 8;
    }
    while r0 < p.m {
        tile_t::<T, 1, N>(beta, c, p, &bt, r0, join);
        r0 += 1;
    }
}

/// Rows `r0..r0 + R` of C, all N columns, the whole of k.
#[inline(always)]
fn tile<T: Real, const R: usize, const N: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    r0: usize,
    join: Join,
) {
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
        for (j, (tot, acc)) in total.iter_mut().zip(&acc).enumerate() {
            for r in 0..R {
                tot[r] = join.add(p.alpha, acc[r], tot[r], q0, r0 + r, j);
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

/// [`tile`] for A transposed: rows `r0..r0 + R` of C, the same chains and joins, with the
/// accumulators laid out row by row (`acc[r]` holds the N columns of row r) so that the
/// inner loop is one N-wide FMA per row; `bt` is op(B) with its rows contiguous.
#[inline(always)]
fn tile_t<T: Real, const R: usize, const N: usize>(
    beta: T,
    c: &mut [T],
    p: &Thin<'_, T>,
    bt: &[T],
    r0: usize,
    join: Join,
) {
    let zero = T::c(0.0);
    let mut total = [[zero; N]; R];
    let rows: [&[T]; R] = std::array::from_fn(|r| &p.a[(r0 + r) * p.ar..(r0 + r) * p.ar + p.k]);
    let mut q0 = 0;
    while q0 < p.k {
        let q1 = (q0 + KC).min(p.k);
        let mut acc = [[zero; N]; R];
        for q in q0..q1 {
            let bq: &[T; N] = bt[q * N..q * N + N]
                .try_into()
                .expect("N-wide row of op(B)");
            for (acc, row) in acc.iter_mut().zip(&rows) {
                let av = row[q];
                for j in 0..N {
                    acc[j] = av.mul_add(bq[j], acc[j]);
                }
            }
        }
        for (r, (tot, acc)) in total.iter_mut().zip(&acc).enumerate() {
            for j in 0..N {
                tot[j] = join.add(p.alpha, acc[j], tot[j], q0, r0 + r, j);
            }
        }
        q0 = q1;
    }
    for (r, tot) in total.iter().enumerate() {
        for (j, &v) in tot.iter().enumerate() {
            let o = &mut c[r0 + r + j * p.m];
            *o = if beta == zero { v } else { beta * *o + v };
        }
    }
}

/// The composed lockstep write of a memory build, `M ← M diag(keep) + H Wᵀ` (M l×k, H l×n,
/// W k×n, all column-major), in one pass over M, with the bits of the column scaling followed
/// by matrixmultiply's `gemm(α = 1, β = 1)` that it replaces: per element the chain
/// `fma(H[i,b], W[j,b], ·)` from zero in b order, joined as `M + chain` — with α = β = 1
/// every kernel's join is that one rounding, and a chain from +0 is never −0, so the
/// padded zero terms change nothing. Callers check [`available`] and that matrixmultiply
/// would have taken the product in one block (`linalg::wide_product_in_one_block`).
pub(crate) fn scale_and_add_outer<T: Real>(
    mem: &mut [T],
    l: usize,
    keep: &[T],
    h: &[T],
    w: &[T],
    n: usize,
) {
    let k = keep.len();
    assert!(mem.len() == l * k && h.len() == l * n && w.len() == k * n && n <= KC);
    match kernel() {
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        // SAFETY: `kernel()` found AVX2 and FMA (an AVX-512F CPU has both), the only
        // requirements of the target-feature function; its body is safe code.
        Some(_) => unsafe { scale_and_add_outer_fma(mem, l, keep, h, w, n) },
        _ => panic!("fused memory write on a CPU without FMA"),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn scale_and_add_outer_fma<T: Real>(
    mem: &mut [T],
    l: usize,
    keep: &[T],
    h: &[T],
    w: &[T],
    n: usize,
) {
    const R: usize = 16;
    let k = keep.len();
    let zero = T::c(0.0);
    for (j, col) in mem.chunks_exact_mut(l).enumerate() {
        let kj = keep[j];
        let mut i0 = 0;
        while i0 < l {
            let rows = R.min(l - i0);
            let mut acc = [zero; R];
            for b in 0..n {
                let wb = w[j + b * k];
                let hb = &h[b * l + i0..b * l + i0 + rows];
                for (a, &hv) in acc.iter_mut().zip(hb) {
                    *a = hv.mul_add(wb, *a);
                }
            }
            for (m, &a) in col[i0..i0 + rows].iter_mut().zip(&acc) {
                *m = *m * kj + a;
            }
            i0 += rows;
        }
    }
}

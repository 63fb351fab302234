//! Packing-free f32 products for the learner's f32 path ([`crate::mlp32`]) on CPUs with
//! AVX-512F; everywhere else the same calls go to matrixmultiply (through
//! [`magail_model::linalg::gemm_slices`]) and to plain loops, as before.
//!
//! Why: the MLP layers are narrow (64 rows), so in every product one operand fits in L1 and
//! matrixmultiply's packing of the other (≈ 15 % of an f32 TRPO iteration in `perf`) buys
//! nothing. Reading both operands in place, with a 64 × 6 register tile (24 zmm accumulators),
//! runs 1.18–1.29× matrixmultiply's AVX-512 rate including its packing on the layer shapes
//! (see BENCHMARKS.md), and the thin products (3-wide action head, 1-wide value output) get
//! register tiles instead of one dependent dot chain per output.
//!
//! Every element of C is one fused multiply-add chain over k in order (blocked by [`KC`], the
//! blocks added in order), whatever the tile it falls in, so the tiling never changes a result;
//! on the layer shapes the results equal matrixmultiply's bit for bit (tested).
//!
//! The `unsafe` blocks here only call the `#[target_feature(enable = "avx512f")]` entry points
//! after `is_x86_feature_detected!` has confirmed the CPU has the feature; the kernels themselves
//! are safe Rust (slices, bounds-checked), which the compiler vectorises for 512-bit registers
//! inside those entry points.

use magail_model::linalg::{Tr, gemm_slices};

/// Depth of one pass over k: a 64 × 128 panel of A (32 KB) stays in L1 across the column tiles
/// (256: ≈ 7 % slower on the gradient products, whose k is a 512-column block).
#[cfg(target_arch = "x86_64")]
const KC: usize = 128;
/// Rows of the register tile (four 16-lane vectors).
#[cfg(target_arch = "x86_64")]
const TILE_ROWS: usize = 64;
/// Columns of the register tile.
#[cfg(target_arch = "x86_64")]
const TILE_COLS: usize = 6;

/// Environment variable that turns the AVX-512 kernels off (`MAGAIL_F32_KERNELS=portable`;
/// `auto`, the default, uses them where the CPU has them): for before/after benchmarks in one
/// binary, or for the results a CPU without AVX-512 gives.
pub const KERNELS_ENV: &str = "MAGAIL_F32_KERNELS";

/// Whether the packing-free AVX-512 kernels run (the CPU has AVX-512F and [`KERNELS_ENV`] is
/// not `portable`); decided once per process.
pub fn fast() -> bool {
    static FAST: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FAST.get_or_init(|| {
        let setting = std::env::var(KERNELS_ENV).unwrap_or_default();
        let portable = setting == "portable";
        if !portable && !setting.is_empty() && setting != "auto" {
            tracing::warn!("{KERNELS_ENV}={setting:?} is not \"portable\" or \"auto\"; using auto");
        }
        cpu_has_avx512() && !portable
    })
}

fn cpu_has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// What [`fast`] means, for benchmark headers.
pub fn kernel_name() -> &'static str {
    if fast() {
        "packing-free AVX-512 f32 kernels"
    } else {
        "matrixmultiply f32 kernels"
    }
}

/// `C ← beta·C + A·op(B)`, all column-major: C is m × n (leading dimension m), A is m × k
/// (leading dimension m); `tb = N`: `b` is k × n; `tb = T`: `b` is n × k, used transposed.
#[allow(clippy::too_many_arguments)]
pub fn gemm(beta: f32, c: &mut [f32], m: usize, n: usize, k: usize, a: &[f32], b: &[f32], tb: Tr) {
    #[cfg(target_arch = "x86_64")]
    if fast() && m > 0 && n > 0 {
        let (bp, bj) = match tb {
            Tr::N => (1, k),
            Tr::T => (n, 1),
        };
        assert!(
            c.len() >= m * n && a.len() >= m * k,
            "gemm32: operand sizes"
        );
        assert!(
            k == 0 || b.len() > (k - 1) * bp + (n - 1) * bj,
            "gemm32: B size"
        );
        #[allow(unsafe_code)]
        // SAFETY: the CPU supports AVX-512F (`fast` is false otherwise), which is the only
        // requirement of the target-feature function; its body is safe code.
        unsafe {
            gemm_avx512(beta, c, m, n, k, a, b, bp, bj);
        }
        return;
    }
    let (br, bc) = match tb {
        Tr::N => (k, n),
        Tr::T => (n, k),
    };
    gemm_slices(beta, c, m, n, 1.0, a, m, k, Tr::N, b, br, bc, tb);
}

/// `y ← beta·y + W x` for a thin layer (`out` ≤ 8 outputs): `wt` is W row-major (out × inp),
/// x is inp × n and y out × n, column-major. Returns false (nothing written) where the fast
/// kernels are not available, so the caller runs its own loops.
#[allow(clippy::too_many_arguments)]
pub fn thin_mul(
    beta: f32,
    y: &mut [f32],
    out: usize,
    n: usize,
    wt: &[f32],
    inp: usize,
    x: &[f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if fast() && (1..=8).contains(&out) {
        assert!(y.len() >= out * n && x.len() >= inp * n && wt.len() >= out * inp);
        #[allow(unsafe_code)]
        // SAFETY: as in `gemm`: AVX-512F is present, the body is safe code.
        unsafe {
            thin_mul_avx512(beta, y, out, n, wt, inp, x);
        }
        return true;
    }
    let _ = (beta, y, out, n, wt, inp, x);
    false
}

/// `y ← tanh(y + b)` column by column (`b` has one entry per row of y), 16 lanes at a time;
/// false (nothing written) where the fast kernels are not available. Element for element the
/// same arithmetic as the 8-lane loop, so the same result.
pub fn bias_tanh(y: &mut [f32], b: &[f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if fast() && !b.is_empty() {
        #[allow(unsafe_code)]
        // SAFETY: as in `gemm`: AVX-512F is present, the body is safe code.
        unsafe {
            bias_tanh_avx512(y, b);
        }
        return true;
    }
    let _ = (y, b);
    false
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn bias_tanh_avx512(y: &mut [f32], b: &[f32]) {
    for col in y.chunks_exact_mut(b.len()) {
        for (v, b) in col.iter_mut().zip(b) {
            *v = tanh32(*v + b);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn thin_mul_avx512(
    beta: f32,
    y: &mut [f32],
    out: usize,
    n: usize,
    wt: &[f32],
    inp: usize,
    x: &[f32],
) {
    // Columns per pass: enough independent chains (out × columns) to hide the FMA latency.
    match out {
        1 => thin_cols::<1, 6>(beta, y, n, wt, inp, x),
        2 => thin_cols::<2, 3>(beta, y, n, wt, inp, x),
        3 => thin_cols::<3, 2>(beta, y, n, wt, inp, x),
        4 => thin_cols::<4, 2>(beta, y, n, wt, inp, x),
        5 => thin_cols::<5, 1>(beta, y, n, wt, inp, x),
        6 => thin_cols::<6, 1>(beta, y, n, wt, inp, x),
        7 => thin_cols::<7, 1>(beta, y, n, wt, inp, x),
        _ => thin_cols::<8, 1>(beta, y, n, wt, inp, x),
    }
}

/// The whole product: k in [`KC`] blocks, rows in 64-, 16- and 1-row tiles (the helpers below
/// are `inline(always)`, so they compile with AVX-512 inside this function).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
fn gemm_avx512(
    beta: f32,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    bp: usize,
    bj: usize,
) {
    if k == 0 {
        scale(beta, &mut c[..m * n]);
        return;
    }
    let mut k0 = 0;
    while k0 < k {
        let kn = KC.min(k - k0);
        // Later k blocks add to what the first one wrote.
        let beta = if k0 == 0 { beta } else { 1.0 };
        let (a, b) = (&a[k0 * m..], &b[k0 * bp..]);
        let mut r0 = 0;
        while r0 + TILE_ROWS <= m {
            row_panel::<TILE_ROWS>(beta, c, m, n, kn, a, r0, b, bp, bj);
            r0 += TILE_ROWS;
        }
        while r0 + 16 <= m {
            row_panel::<16>(beta, c, m, n, kn, a, r0, b, bp, bj);
            r0 += 16;
        }
        while r0 < m {
            row_panel::<1>(beta, c, m, n, kn, a, r0, b, bp, bj);
            r0 += 1;
        }
        k0 += kn;
    }
}

#[cfg(target_arch = "x86_64")]
fn scale(beta: f32, c: &mut [f32]) {
    if beta == 0.0 {
        c.fill(0.0);
    } else {
        c.iter_mut().for_each(|v| *v *= beta);
    }
}

/// Rows `r0..r0 + R` of C, every column: [`TILE_COLS`]-column tiles, then one tile of the rest.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
fn row_panel<const R: usize>(
    beta: f32,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    r0: usize,
    b: &[f32],
    bp: usize,
    bj: usize,
) {
    let mut j0 = 0;
    while j0 + TILE_COLS <= n {
        tile::<R, TILE_COLS>(beta, c, m, k, a, r0, b, bp, bj, j0);
        j0 += TILE_COLS;
    }
    match n - j0 {
        0 => {}
        1 => tile::<R, 1>(beta, c, m, k, a, r0, b, bp, bj, j0),
        2 => tile::<R, 2>(beta, c, m, k, a, r0, b, bp, bj, j0),
        3 => tile::<R, 3>(beta, c, m, k, a, r0, b, bp, bj, j0),
        4 => tile::<R, 4>(beta, c, m, k, a, r0, b, bp, bj, j0),
        _ => tile::<R, 5>(beta, c, m, k, a, r0, b, bp, bj, j0),
    }
}

/// One R × C block of C: R·C accumulators, one FMA chain each over k.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
fn tile<const R: usize, const C: usize>(
    beta: f32,
    c: &mut [f32],
    m: usize,
    k: usize,
    a: &[f32],
    r0: usize,
    b: &[f32],
    bp: usize,
    bj: usize,
    j0: usize,
) {
    let mut acc = [[0.0f32; R]; C];
    for p in 0..k {
        // A copy in registers: the compiler otherwise re-reads the column for every column of
        // the tile (measured: 134 vs 75 GFLOP/s).
        let mut col = [0.0f32; R];
        col.copy_from_slice(&a[r0 + p * m..r0 + p * m + R]);
        for (cc, acc) in acc.iter_mut().enumerate() {
            let bv = b[p * bp + (j0 + cc) * bj];
            for r in 0..R {
                acc[r] = col[r].mul_add(bv, acc[r]);
            }
        }
    }
    for (cc, acc) in acc.iter().enumerate() {
        let dst = &mut c[(j0 + cc) * m + r0..(j0 + cc) * m + r0 + R];
        if beta == 0.0 {
            dst.copy_from_slice(acc);
        } else {
            for (d, v) in dst.iter_mut().zip(acc) {
                *d = beta * *d + v;
            }
        }
    }
}

/// Lanes of the thin kernel's partial sums (one zmm register).
#[cfg(target_arch = "x86_64")]
const LANES: usize = 16;

/// `y ← beta·y + W x` for O outputs, J columns at a time (O·J independent chains).
#[inline(always)]
#[cfg(target_arch = "x86_64")]
fn thin_cols<const O: usize, const J: usize>(
    beta: f32,
    y: &mut [f32],
    n: usize,
    wt: &[f32],
    inp: usize,
    x: &[f32],
) {
    let mut j = 0;
    while j + J <= n {
        let s = thin_dots::<O, J>(wt, inp, &x[j * inp..(j + J) * inp]);
        store_thin(beta, &mut y[j * O..(j + J) * O], &s);
        j += J;
    }
    while j < n {
        let s = thin_dots::<O, 1>(wt, inp, &x[j * inp..(j + 1) * inp]);
        store_thin(beta, &mut y[j * O..(j + 1) * O], &s);
        j += 1;
    }
}

#[inline(always)]
#[cfg(target_arch = "x86_64")]
fn store_thin<const O: usize, const J: usize>(beta: f32, y: &mut [f32], s: &[[f32; O]; J]) {
    for (yj, sj) in y.chunks_exact_mut(O).zip(s) {
        for (d, v) in yj.iter_mut().zip(sj) {
            *d = if beta == 0.0 { *v } else { beta * *d + v };
        }
    }
}

/// `W x_j` for J consecutive columns: lane-wise FMA chains, then a fixed-order tree
/// reduction of the lanes and the scalar tail.
#[inline(always)]
#[cfg(target_arch = "x86_64")]
fn thin_dots<const O: usize, const J: usize>(wt: &[f32], inp: usize, x: &[f32]) -> [[f32; O]; J] {
    let mut acc = [[[0.0f32; LANES]; O]; J];
    let full = inp / LANES * LANES;
    for p0 in (0..full).step_by(LANES) {
        for (jj, acc) in acc.iter_mut().enumerate() {
            let mut xv = [0.0f32; LANES];
            xv.copy_from_slice(&x[jj * inp + p0..jj * inp + p0 + LANES]);
            for (r, acc) in acc.iter_mut().enumerate() {
                let w = &wt[r * inp + p0..r * inp + p0 + LANES];
                for l in 0..LANES {
                    acc[l] = w[l].mul_add(xv[l], acc[l]);
                }
            }
        }
    }
    let mut out = [[0.0f32; O]; J];
    for (jj, (oj, accj)) in out.iter_mut().zip(&acc).enumerate() {
        let xj = &x[jj * inp..(jj + 1) * inp];
        for (r, (o, a)) in oj.iter_mut().zip(accj).enumerate() {
            let mut a = *a;
            let mut half = LANES / 2;
            while half > 0 {
                for l in 0..half {
                    a[l] += a[l + half];
                }
                half /= 2;
            }
            let mut s = a[0];
            for p in full..inp {
                s = wt[r * inp + p].mul_add(xj[p], s);
            }
            *o = s;
        }
    }
    out
}

/// tanh in f32 without a libm call (so the loop vectorises): the [13/6] rational minimax
/// approximation Eigen uses for float tanh, on x clamped to ±7.905 (where it reaches 1 in
/// f32); absolute error < 5e-7, a few f32 ulp (tested); NaN stays NaN.
#[inline(always)]
pub fn tanh32(x: f32) -> f32 {
    let c = x.clamp(-7.905_311, 7.905_311);
    let x2 = c * c;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p - 8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    let y = c * p / q;
    if x.is_nan() { x } else { y }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh32_is_close_to_libm_tanh() {
        let mut worst = 0.0f64;
        let mut x = -12.0f64;
        while x < 12.0 {
            for v in [x, x * 1e-2, x * 1e-6] {
                let e = v.tanh();
                let y = tanh32(v as f32);
                assert!(y.abs() <= 1.0, "tanh32({v}) = {y}");
                worst = worst.max((y as f64 - e).abs());
            }
            x += 0.000_37;
        }
        assert!(worst < 5e-7, "tanh32 max abs error {worst:e}");
        assert_eq!(tanh32(0.0), 0.0);
        assert_eq!(tanh32(f32::INFINITY), 1.0);
        assert_eq!(tanh32(f32::NEG_INFINITY), -1.0);
        assert!(tanh32(f32::NAN).is_nan());
    }

    use magail_model::rng::Rng;

    fn random(n: usize, rng: &mut Rng) -> Vec<f32> {
        (0..n).map(|_| rng.normal() as f32).collect()
    }

    /// The product in f64 by the definition (independent of both kernels).
    #[allow(clippy::too_many_arguments)]
    fn reference(
        beta: f32,
        c: &[f32],
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        b: &[f32],
        tb: Tr,
    ) -> Vec<f64> {
        let mut out = vec![0.0; m * n];
        for j in 0..n {
            for r in 0..m {
                let mut s = 0.0f64;
                for p in 0..k {
                    let bv = match tb {
                        Tr::N => b[p + j * k],
                        Tr::T => b[j + p * n],
                    };
                    s += a[r + p * m] as f64 * bv as f64;
                }
                out[r + j * m] = beta as f64 * c[r + j * m] as f64 + s;
            }
        }
        out
    }

    #[test]
    fn products_match_the_definition_on_remainder_shapes() {
        let mut rng = Rng::new(7);
        // Rows below, at and past a 64-row tile (and not a multiple of 16); columns not a
        // multiple of the 6-column tile; k past one KC block; both B layouts; beta 0 and 1.
        for &(m, n, k) in &[
            (64, 512, 73),
            (73, 7, 300),
            (3, 11, 64),
            (130, 13, 5),
            (1, 1, 1),
            (64, 5, 600),
        ] {
            for tb in [Tr::N, Tr::T] {
                for beta in [0.0f32, 1.0] {
                    let a = random(m * k, &mut rng);
                    let b = random(k * n, &mut rng);
                    let c0 = random(m * n, &mut rng);
                    let mut c = c0.clone();
                    gemm(beta, &mut c, m, n, k, &a, &b, tb);
                    let want = reference(beta, &c0, m, n, k, &a, &b, tb);
                    for (i, (g, w)) in c.iter().zip(&want).enumerate() {
                        let tol = 1e-4 * (k as f64).sqrt() * (1.0 + w.abs());
                        assert!(
                            (*g as f64 - w).abs() < tol,
                            "{m}x{n}x{k} {tb:?} beta {beta}: c[{i}] = {g}, want {w}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn layer_shapes_equal_matrixmultiply_bit_for_bit() {
        // Every element is one FMA chain over k in order (one KC block here), which is what
        // matrixmultiply's kernels compute on these shapes: switching kernels must not move
        // the f32 learner's results.
        let mut rng = Rng::new(11);
        for &(m, n, k, tb) in &[
            (64, 512, 73, Tr::N),
            (64, 512, 64, Tr::N),
            (64, 64, 120, Tr::T),
        ] {
            let a = random(m * k, &mut rng);
            let b = random(k * n, &mut rng);
            let mut ours = vec![0.0f32; m * n];
            gemm(0.0, &mut ours, m, n, k, &a, &b, tb);
            let mut mm = vec![0.0f32; m * n];
            let (br, bc) = if tb == Tr::N { (k, n) } else { (n, k) };
            gemm_slices(0.0, &mut mm, m, n, 1.0, &a, m, k, Tr::N, &b, br, bc, tb);
            // (Without AVX-512, `gemm` is matrixmultiply itself.)
            let differ = ours.iter().zip(&mm).filter(|(x, y)| x != y).count();
            assert_eq!(differ, 0, "{m}x{n}x{k} {tb:?}: {differ} elements differ");
        }
    }

    #[test]
    fn thin_products_match_the_definition() {
        let mut rng = Rng::new(5);
        for &(out, inp, n) in &[(3, 64, 9), (1, 64, 8), (5, 73, 3), (8, 7, 4), (2, 17, 1)] {
            let wt = random(out * inp, &mut rng);
            let x = random(inp * n, &mut rng);
            for beta in [0.0f32, 1.0] {
                let y0 = random(out * n, &mut rng);
                let mut y = y0.clone();
                if !thin_mul(beta, &mut y, out, n, &wt, inp, &x) {
                    assert!(!fast(), "thin_mul declined on a CPU with AVX-512F");
                    assert_eq!(y, y0, "a declined thin_mul wrote to y");
                    continue;
                }
                for j in 0..n {
                    for r in 0..out {
                        let s: f64 = (0..inp)
                            .map(|p| wt[r * inp + p] as f64 * x[p + j * inp] as f64)
                            .sum();
                        let want = beta as f64 * y0[r + j * out] as f64 + s;
                        let got = y[r + j * out] as f64;
                        assert!(
                            (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                            "{got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}

//! Matrix products routed to nalgebra's `gemm` (which calls matrixmultiply for f32/f64).
//!
//! Transposed operands are expressed as strided views (row stride = leading dimension), so
//! matrixmultiply packs them directly: no copy and never nalgebra's slow `tr_mul`/`gemm_tr`.
//! All matrices are column-major; batches are stored one sample per column.

use crate::real::Real;
use nalgebra::{DMatrix, DMatrixViewMut, Dyn, MatrixView};

/// Whether an operand is used as is or transposed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tr {
    /// As stored.
    N,
    /// Transposed.
    T,
}

type StridedView<'a, T> = MatrixView<'a, T, Dyn, Dyn, Dyn, Dyn>;

fn view<T: Real>(data: &[T], rows: usize, cols: usize, t: Tr) -> StridedView<'_, T> {
    let ld = rows.max(1);
    match t {
        Tr::N => StridedView::from_slice_with_strides_generic(
            data,
            Dyn(rows),
            Dyn(cols),
            Dyn(1),
            Dyn(ld),
        ),
        Tr::T => StridedView::from_slice_with_strides_generic(
            data,
            Dyn(cols),
            Dyn(rows),
            Dyn(ld),
            Dyn(1),
        ),
    }
}

/// `C = beta*C + alpha * op(A) op(B)` on raw column-major slices; `(ar, ac)` are A's stored
/// dimensions, likewise for B; C is `m x n`.
#[allow(clippy::too_many_arguments)]
pub fn gemm_slices<T: Real>(
    beta: T,
    c: &mut [T],
    m: usize,
    n: usize,
    alpha: T,
    a: &[T],
    ar: usize,
    ac: usize,
    ta: Tr,
    b: &[T],
    br: usize,
    bc: usize,
    tb: Tr,
) {
    let av = view(a, ar, ac, ta);
    let bv = view(b, br, bc, tb);
    assert_eq!(av.nrows(), m, "gemm: rows of op(A)");
    assert_eq!(bv.ncols(), n, "gemm: cols of op(B)");
    assert_eq!(av.ncols(), bv.nrows(), "gemm: inner dimension");
    if m == 0 || n == 0 {
        return;
    }
    let k = av.ncols();
    // nalgebra only hands shapes with every dimension > 5 to matrixmultiply; its fallback
    // for smaller shapes mis-handles strided (transposed) views, so small shapes use the
    // loops below instead.
    if m > 5 && n > 5 && k > 5 {
        let mut cv = DMatrixViewMut::from_slice(c, m, n);
        cv.gemm(alpha, &av, &bv, beta);
        return;
    }
    // One thin dimension: pad it to 6 with zeros so the product still runs in
    // matrixmultiply's kernel (≈10× the plain loops); only the operands that carry the thin
    // dimension are copied, and C goes through a scratch buffer only when m or n is padded.
    // A thin n (a lockstep batch of ≤ 5 sequences while acting, a recurrent step over a shard,
    // Wᵀ dz in a backward step, the scores Mᵀ q of a memory read) takes `thin_gemm` where that
    // gives the same bits (AVX-512F or AVX2 + FMA); otherwise it pays for the copies;
    // a thin m or k (a 3-wide action head, a 1-wide value output) only on learner-sized
    // batches, because the copies and scratch cost more than the loops on a few columns.
    let thin_n = m > 5 && k > 5 && n <= 5;
    let thin_mk = usize::from(m > 5) + usize::from(n > 5) + usize::from(k > 5) == 2
        && m * n * k >= PADDED_MIN_MACS;
    if thin_n && crate::thin_gemm::available() {
        let thin = crate::thin_gemm::Thin {
            m,
            n,
            k,
            alpha,
            a,
            ar,
            a_transposed: ta == Tr::T,
            b,
            b_row_step: if tb == Tr::N { 1 } else { br },
            b_col_step: if tb == Tr::N { br } else { 1 },
        };
        crate::thin_gemm::gemm(beta, c, &thin);
        return;
    }
    if thin_n || thin_mk {
        padded_gemm(beta, c, m, n, k, alpha, &av, &bv);
        return;
    }
    small_gemm(beta, c, m, n, k, alpha, a, ar, ta, b, br, tb);
}

/// `C = A[i0..i1, :] B` for a column-major A (`rows × cols`) and B (`cols × n`), the rows of A
/// taken in place (a strided view, no copy). For blocks, B and n all wider than 5 this is the
/// product `gemm_slices` hands to matrixmultiply for the whole of A, restricted to those rows:
/// each element has the same reduction, so the same bits (a memory read split by rows).
pub(crate) fn gemm_row_block<T: Real>(
    c: &mut [T],
    a: &[T],
    rows: usize,
    cols: usize,
    (i0, i1): (usize, usize),
    b: &[T],
    n: usize,
) {
    let m = i1 - i0;
    let av = StridedView::from_slice_with_strides_generic(
        &a[i0..],
        Dyn(m),
        Dyn(cols),
        Dyn(1),
        Dyn(rows.max(1)),
    );
    let bv = view(b, cols, n, Tr::N);
    let mut cv = DMatrixViewMut::from_slice(c, m, n);
    if m > 5 && n > 5 && cols > 5 {
        cv.gemm(T::c(1.0), &av, &bv, T::c(0.0));
    } else {
        // Never a shape the memory read splits; kept exact and panic-free all the same.
        cv.copy_from(&(av * bv));
    }
}

/// Whether `gemm_slices` hands an m×n product with inner dimension k, both m and n > 5, to
/// matrixmultiply (as it is, or with k padded to 6) and k fits in one of its 256-term
/// blocks: the shapes for which `thin_gemm::scale_and_add_outer` reproduces its bits.
pub(crate) fn wide_product_in_one_block(m: usize, n: usize, k: usize) -> bool {
    m > 5 && n > 5 && k <= 256 && (k > 5 || m * n * k >= PADDED_MIN_MACS)
}

/// Multiply-adds from which a product with a thin m or k is padded (see `gemm_slices`).
const PADDED_MIN_MACS: usize = 1 << 15;

/// `C = beta*C + alpha * A B` for views whose one thin dimension (≤ 5) is padded to 6.
#[allow(clippy::too_many_arguments)]
fn padded_gemm<T: Real>(
    beta: T,
    c: &mut [T],
    m: usize,
    n: usize,
    k: usize,
    alpha: T,
    av: &StridedView<'_, T>,
    bv: &StridedView<'_, T>,
) {
    const P: usize = 6;
    let (mp, np, kp) = (m.max(P), n.max(P), k.max(P));
    let pad = |v: &StridedView<'_, T>, r: usize, cl: usize| {
        let mut out = DMatrix::zeros(r, cl);
        out.view_mut((0, 0), (v.nrows(), v.ncols())).copy_from(v);
        out
    };
    let ap = (mp != m || kp != k).then(|| pad(av, mp, kp));
    let bp = (kp != k || np != n).then(|| pad(bv, kp, np));
    let a = ap
        .as_ref()
        .map_or_else(|| *av, |x| view(x.as_slice(), mp, kp, Tr::N));
    let b = bp
        .as_ref()
        .map_or_else(|| *bv, |x| view(x.as_slice(), kp, np, Tr::N));
    if mp == m && np == n {
        let mut cv = DMatrixViewMut::from_slice(c, m, n);
        cv.gemm(alpha, &a, &b, beta);
        return;
    }
    let mut cp = DMatrix::<T>::zeros(mp, np);
    cp.gemm(alpha, &a, &b, T::c(0.0));
    for j in 0..n {
        for i in 0..m {
            let v = cp[(i, j)];
            let o = &mut c[i + j * m];
            *o = if beta == T::c(0.0) { v } else { beta * *o + v };
        }
    }
}

/// Loops for shapes with a dimension ≤ 5 (batch-of-few steps, 3-wide action heads), ordered so
/// every inner loop runs over contiguous memory and each column of A is loaded once.
#[allow(clippy::too_many_arguments)]
fn small_gemm<T: Real>(
    beta: T,
    c: &mut [T],
    m: usize,
    n: usize,
    k: usize,
    alpha: T,
    a: &[T],
    ar: usize,
    ta: Tr,
    b: &[T],
    br: usize,
    tb: Tr,
) {
    let zero = T::c(0.0);
    if beta == zero {
        c.fill(zero);
    } else if beta != T::c(1.0) {
        c.iter_mut().for_each(|v| *v *= beta);
    }
    let bval = |p: usize, j: usize| {
        if tb == Tr::N {
            b[p + j * br]
        } else {
            b[j + p * br]
        }
    };
    match ta {
        // C[:, j] += Σ_p A[:, p] B[p, j]: column p of A is contiguous; reuse it for every j.
        Tr::N => {
            for p in 0..k {
                let ap = &a[p * ar..p * ar + m];
                for j in 0..n {
                    let bpj = alpha * bval(p, j);
                    if bpj != zero {
                        axpy(bpj, ap, &mut c[j * m..(j + 1) * m]);
                    }
                }
            }
        }
        // C[i, j] += A[:, i] · B[:, j]: both contiguous when B is untransposed.
        Tr::T => {
            for i in 0..m {
                let ai = &a[i * ar..i * ar + k];
                for j in 0..n {
                    let d = match tb {
                        Tr::N => dot(ai, &b[j * br..j * br + k]),
                        Tr::T => ai
                            .iter()
                            .enumerate()
                            .fold(zero, |s, (p, &x)| s + x * b[j + p * br]),
                    };
                    c[i + j * m] += alpha * d;
                }
            }
        }
    }
}

/// `C = beta*C + alpha * op(A) op(B)` on matrices.
pub fn gemm<T: Real>(
    beta: T,
    c: &mut DMatrix<T>,
    alpha: T,
    a: &DMatrix<T>,
    ta: Tr,
    b: &DMatrix<T>,
    tb: Tr,
) {
    let (m, n) = c.shape();
    let (ar, ac) = a.shape();
    let (br, bc) = b.shape();
    gemm_slices(
        beta,
        c.as_mut_slice(),
        m,
        n,
        alpha,
        a.as_slice(),
        ar,
        ac,
        ta,
        b.as_slice(),
        br,
        bc,
        tb,
    );
}

/// Allocating product `op(A) op(B)`.
pub fn matmul<T: Real>(a: &DMatrix<T>, ta: Tr, b: &DMatrix<T>, tb: Tr) -> DMatrix<T> {
    let m = if ta == Tr::N { a.nrows() } else { a.ncols() };
    let n = if tb == Tr::N { b.ncols() } else { b.nrows() };
    let mut c = DMatrix::zeros(m, n);
    gemm(T::c(0.0), &mut c, T::c(1.0), a, ta, b, tb);
    c
}

/// Dot product with 8 independent accumulators so the compiler can vectorise the reduction.
#[inline]
pub fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    let n = a.len().min(b.len());
    let mut acc = [T::c(0.0); 8];
    let chunks = n / 8;
    for i in 0..chunks {
        let (x, y) = (&a[i * 8..i * 8 + 8], &b[i * 8..i * 8 + 8]);
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = T::c(0.0);
    for v in acc {
        s += v;
    }
    for i in chunks * 8..n {
        s += a[i] * b[i];
    }
    s
}

/// `y += alpha * x`.
#[inline]
pub fn axpy<T: Real>(alpha: T, x: &[T], y: &mut [T]) {
    for (yi, &xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

/// Sum of each row (`rows x 1`), accumulated into `out`.
pub fn add_row_sums<T: Real>(m: &DMatrix<T>, out: &mut DMatrix<T>) {
    let r = m.nrows();
    let o = out.as_mut_slice();
    for col in m.as_slice().chunks_exact(r.max(1)) {
        for (oi, &v) in o.iter_mut().zip(col) {
            *oi += v;
        }
    }
}

/// Add a column vector (`rows x 1`) to every column of `m`.
pub fn add_col_bias<T: Real>(m: &mut DMatrix<T>, b: &DMatrix<T>) {
    let r = m.nrows();
    let bs = b.as_slice();
    for col in m.as_mut_slice().chunks_exact_mut(r.max(1)) {
        for (ci, &v) in col.iter_mut().zip(bs) {
            *ci += v;
        }
    }
}

/// Stack matrices with equal column counts vertically.
pub fn vstack<T: Real>(parts: &[&DMatrix<T>]) -> DMatrix<T> {
    let n = parts.first().map_or(0, |p| p.ncols());
    let rows: usize = parts.iter().map(|p| p.nrows()).sum();
    let mut out = DMatrix::zeros(rows, n);
    vstack_into(parts, &mut out);
    out
}

/// Vertical stack into a preallocated matrix.
pub fn vstack_into<T: Real>(parts: &[&DMatrix<T>], out: &mut DMatrix<T>) {
    let mut r0 = 0;
    for p in parts {
        out.view_mut((r0, 0), (p.nrows(), p.ncols())).copy_from(*p);
        r0 += p.nrows();
    }
}

/// Split rows `[r0, r0+n)` out of `m`.
pub fn rows<T: Real>(m: &DMatrix<T>, r0: usize, n: usize) -> DMatrix<T> {
    m.rows(r0, n).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn rand(r: usize, c: usize, rng: &mut Rng) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.normal())
    }

    #[test]
    fn gemm_all_transpose_combinations_match_naive() {
        let mut rng = Rng::new(1);
        for &(m, k, n) in &[
            (7, 9, 11),
            (3, 2, 1),
            (16, 33, 8),
            (1, 6, 6),
            (9, 7, 3),
            (12, 40, 1),
            (3, 64, 40),
            (3, 64, 400),
            (40, 3, 50),
            (400, 3, 50),
            (40, 64, 3),
            (1, 500, 64),
            (64, 2, 7),
        ] {
            for (ta, tb) in [
                (Tr::N, Tr::N),
                (Tr::T, Tr::N),
                (Tr::N, Tr::T),
                (Tr::T, Tr::T),
            ] {
                let a = if ta == Tr::N {
                    rand(m, k, &mut rng)
                } else {
                    rand(k, m, &mut rng)
                };
                let b = if tb == Tr::N {
                    rand(k, n, &mut rng)
                } else {
                    rand(n, k, &mut rng)
                };
                let c0 = rand(m, n, &mut rng);
                let mut c = c0.clone();
                gemm(0.5, &mut c, 2.0, &a, ta, &b, tb);
                let ea = if ta == Tr::N {
                    a.clone()
                } else {
                    a.transpose()
                };
                let eb = if tb == Tr::N {
                    b.clone()
                } else {
                    b.transpose()
                };
                let expect = &c0 * 0.5 + (&ea * &eb) * 2.0;
                let err = (&c - &expect).abs().max();
                assert!(err < 1e-12, "{m}x{k}x{n} {ta:?}{tb:?}: err {err}");
            }
        }
        let a: Vec<f64> = (0..37).map(|i| i as f64 * 0.1).collect();
        let b: Vec<f64> = (0..37).map(|i| 1.0 - i as f64 * 0.05).collect();
        let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - naive).abs() < 1e-12);
    }

    /// The thin path gives matrixmultiply's bits exactly (f64 and f32; every transpose; k
    /// across the 256-term block boundaries; m across the 8-row tiles; α and β that are and
    /// are not 1 or 0; signed zeros).
    #[test]
    fn the_thin_path_has_the_bits_of_the_padded_matrixmultiply_path() {
        fn check<T: Real>(rng: &mut Rng) -> usize {
            let mut compared = 0;
            for &m in &[6, 7, 31, 32, 33, 70, 257] {
                for n in 1..=5 {
                    for &k in &[6, 9, 255, 256, 257, 513, 700] {
                        for (ta, tb) in [
                            (Tr::N, Tr::N),
                            (Tr::T, Tr::N),
                            (Tr::N, Tr::T),
                            (Tr::T, Tr::T),
                        ] {
                            for &(alpha, beta) in
                                &[(1.0, 0.0), (1.0, 1.0), (-0.7, 0.3), (2.5, 1.0), (-0.7, 0.0)]
                            {
                                let (ar, ac) = if ta == Tr::N { (m, k) } else { (k, m) };
                                let (br, bc) = if tb == Tr::N { (k, n) } else { (n, k) };
                                let mut a: Vec<T> =
                                    (0..ar * ac).map(|_| T::c(rng.normal())).collect();
                                // A zero row of op(A): with a negative α its outputs are −0 or
                                // +0 depending on whether α is applied by a product or an FMA.
                                for q in 0..k {
                                    let at = if ta == Tr::N { 2 + q * ar } else { q + 2 * ar };
                                    a[at] = T::c(0.0);
                                }
                                let b: Vec<T> = (0..br * bc).map(|_| T::c(rng.normal())).collect();
                                let c0: Vec<T> = (0..m * n).map(|_| T::c(rng.normal())).collect();
                                let (alpha, beta) = (T::c(alpha), T::c(beta));
                                let mut padded = c0.clone();
                                let (av, bv) = (view(&a, ar, ac, ta), view(&b, br, bc, tb));
                                padded_gemm(beta, &mut padded, m, n, k, alpha, &av, &bv);
                                let mut through = c0.clone();
                                gemm_slices(
                                    beta,
                                    &mut through,
                                    m,
                                    n,
                                    alpha,
                                    &a,
                                    ar,
                                    ac,
                                    ta,
                                    &b,
                                    br,
                                    bc,
                                    tb,
                                );
                                let same = padded
                                    .iter()
                                    .zip(&through)
                                    .all(|(x, y)| x.f().to_bits() == y.f().to_bits());
                                assert!(
                                    same,
                                    "{} {m}x{k}x{n} {ta:?}{tb:?} α {alpha:?} β {beta:?}",
                                    T::NAME
                                );
                                compared += 1;
                            }
                        }
                    }
                }
            }
            compared
        }
        let mut rng = Rng::new(11);
        let compared = check::<f64>(&mut rng) + check::<f32>(&mut rng);
        assert_eq!(compared, 2 * 7 * 5 * 7 * 4 * 5);
        if !crate::thin_gemm::available() {
            eprintln!("NOTE: no AVX2 + FMA here: both sides took matrixmultiply's path");
        }
    }

    /// The fused memory write of a build (`thin_gemm::scale_and_add_outer`) against what it
    /// replaces — the column scaling, then `gemm(β = 1, α = 1, H, Wᵀ)` — bit for bit, over
    /// the shapes it is used for: thin and wide write counts, row counts across its 16-row
    /// chunks, zero keeps and weights (a slot nobody writes), negative contents.
    #[test]
    fn the_fused_memory_write_has_the_bits_of_scale_then_gemm() {
        fn check<T: Real>(rng: &mut Rng) -> usize {
            let mut compared = 0;
            for &l in &[6, 7, 16, 17, 64, 70] {
                for &k in &[6, 9, 100, 600] {
                    for &n in &[1, 2, 4, 5, 6, 9, 40] {
                        if !wide_product_in_one_block(l, k, n) {
                            continue;
                        }
                        let mut mem: Vec<T> = (0..l * k).map(|_| T::c(rng.normal())).collect();
                        let h: Vec<T> = (0..l * n).map(|_| T::c(rng.normal())).collect();
                        let mut w: Vec<T> = (0..k * n)
                            .map(|_| T::c(rng.uniform() * rng.uniform()))
                            .collect();
                        let mut keep: Vec<T> = (0..k).map(|_| T::c(rng.uniform())).collect();
                        keep[1] = T::c(0.0);
                        keep[3] = T::c(1.0);
                        for b in 0..n {
                            w[2 + b * k] = T::c(0.0);
                        }
                        mem[0] = T::c(-0.0);
                        let mut reference = DMatrix::from_column_slice(l, k, &mem);
                        for (j, &c) in keep.iter().enumerate() {
                            reference.column_mut(j).scale_mut(c);
                        }
                        let hm = DMatrix::from_column_slice(l, n, &h);
                        let wm = DMatrix::from_column_slice(k, n, &w);
                        gemm(T::c(1.0), &mut reference, T::c(1.0), &hm, Tr::N, &wm, Tr::T);
                        if !crate::thin_gemm::available() {
                            continue;
                        }
                        crate::thin_gemm::scale_and_add_outer(&mut mem, l, &keep, &h, &w, n);
                        let same = reference
                            .iter()
                            .zip(&mem)
                            .all(|(x, y)| x.f().to_bits() == y.f().to_bits());
                        assert!(same, "{} l {l} k {k} n {n}", T::NAME);
                        compared += 1;
                    }
                }
            }
            compared
        }
        let mut rng = Rng::new(12);
        let compared = check::<f64>(&mut rng) + check::<f32>(&mut rng);
        if crate::thin_gemm::available() {
            // Every (l, k, n) above but l·k·n < 2¹⁵ with n ≤ 5 (those stay in the small loops).
            assert_eq!(compared, 2 * 85);
        } else {
            eprintln!("NOTE: no AVX2 + FMA here: the fused write is not used on this CPU");
        }
    }
}

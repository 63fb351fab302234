//! Softmax dot-product attention over memory slots (paper Eqs. 5–7).
//!
//! A memory is `l × k` (one slot per column, so a slot is contiguous). For queries `Q` (l × B):
//! scores `A = Mᵀ Q` (k × B), `α = softmax` per column, read `m = M α` (l × B). With a memory
//! shared by the batch (the global memory) both products are single gemms.

use crate::linalg::{Tr, gemm};
use crate::real::Real;
use nalgebra::DMatrix;

/// Column-wise softmax in place (max-subtracted).
pub fn softmax_cols<T: Real>(a: &mut DMatrix<T>) {
    let k = a.nrows();
    if k == 0 {
        return;
    }
    for col in a.as_mut_slice().chunks_exact_mut(k) {
        softmax_slice(col);
    }
}

/// Max of a slice with 8 independent lanes (a plain running max is a serial dependency).
pub fn max_slice<T: Real>(xs: &[T]) -> T {
    let first = xs.first().copied().unwrap_or(T::c(f64::NEG_INFINITY));
    let mut acc = [first; 8];
    let mut chunks = xs.chunks_exact(8);
    for ch in &mut chunks {
        for k in 0..8 {
            if ch[k] > acc[k] {
                acc[k] = ch[k];
            }
        }
    }
    let mut m = first;
    for &v in acc.iter().chain(chunks.remainder()) {
        if v > m {
            m = v;
        }
    }
    m
}

/// Sum of a slice with 8 independent lanes.
pub fn sum_slice<T: Real>(xs: &[T]) -> T {
    let mut acc = [T::c(0.0); 8];
    let mut chunks = xs.chunks_exact(8);
    for ch in &mut chunks {
        for k in 0..8 {
            acc[k] += ch[k];
        }
    }
    let mut s = chunks.remainder().iter().fold(T::c(0.0), |a, b| a + *b);
    for a in acc {
        s += a;
    }
    s
}

/// Softmax of one vector in place.
pub fn softmax_slice<T: Real>(col: &mut [T]) {
    if col.is_empty() {
        return;
    }
    let mx = max_slice(col);
    for v in col.iter_mut() {
        *v -= mx;
    }
    T::exp_inplace(col);
    let inv = T::c(1.0) / sum_slice(col);
    for v in col.iter_mut() {
        *v *= inv;
    }
}

/// Softmax backward in place: `d ← α ⊙ (d − ⟨α, d⟩)` per column.
pub fn softmax_backward_cols<T: Real>(alpha: &DMatrix<T>, d: &mut DMatrix<T>) {
    let k = alpha.nrows();
    if k == 0 {
        return;
    }
    for (dc, ac) in d
        .as_mut_slice()
        .chunks_exact_mut(k)
        .zip(alpha.as_slice().chunks_exact(k))
    {
        let dot = crate::linalg::dot(ac, dc);
        for (dv, &av) in dc.iter_mut().zip(ac) {
            *dv = av * (*dv - dot);
        }
    }
}

/// The attention weights alone, `α = softmax(Mᵀ Q)` (the first half of [`attend_into`]): what
/// a backward or tangent pass recomputes, without the read it does not use.
fn attention_weights<T: Real>(mem: &DMatrix<T>, q: &DMatrix<T>) -> DMatrix<T> {
    let mut alpha = DMatrix::zeros(mem.ncols(), q.ncols());
    gemm(T::c(0.0), &mut alpha, T::c(1.0), mem, Tr::T, q, Tr::N);
    softmax_cols(&mut alpha);
    alpha
}

/// Read: returns (α, m). `alpha` and `m` are written into the given buffers.
pub fn attend_into<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    alpha: &mut DMatrix<T>,
    m: &mut DMatrix<T>,
) {
    gemm(T::c(0.0), alpha, T::c(1.0), mem, Tr::T, q, Tr::N);
    softmax_cols(alpha);
    gemm(T::c(0.0), m, T::c(1.0), mem, Tr::N, alpha, Tr::N);
}

/// Scratch for [`attend_shared_fused`].
#[derive(Clone, Debug)]
pub struct FusedScratch<T: Real> {
    scores: DMatrix<T>,
    mx: Vec<T>,
    sum: Vec<T>,
    chunk: usize,
}

impl<T: Real> FusedScratch<T> {
    /// Scratch for embedding width `l` and `batch` queries; chunks of slots sized to stay in
    /// L2 (≈256 KB of memory per chunk).
    pub fn new(l: usize, batch: usize) -> Self {
        let chunk = ((256 * 1024) / (l.max(1) * T::BYTES)).clamp(64, 4096);
        FusedScratch {
            scores: DMatrix::zeros(chunk, batch),
            mx: vec![T::c(0.0); batch],
            sum: vec![T::c(0.0); batch],
            chunk,
        }
    }
}

/// Read-only attention `m = M softmax(Mᵀ Q)` in one pass over M (acting path: α itself is not
/// needed). Slots are processed in cache-sized chunks with an online softmax (running max
/// and sum, rescaling the partial read), so each chunk of the memory is loaded from DRAM once
/// and used by both gemms while in L2. Exact up to rounding.
pub fn attend_shared_fused<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    m: &mut DMatrix<T>,
    sc: &mut FusedScratch<T>,
) {
    let (l, k) = mem.shape();
    let bsz = q.ncols();
    let one = T::c(1.0);
    m.fill(T::c(0.0));
    if k == 0 {
        return;
    }
    sc.mx.iter_mut().for_each(|v| *v = T::c(f64::NEG_INFINITY));
    sc.sum.iter_mut().for_each(|v| *v = T::c(0.0));
    let data = mem.as_slice();
    let mut c0 = 0;
    while c0 < k {
        let c = sc.chunk.min(k - c0);
        let block = &data[c0 * l..(c0 + c) * l];
        let s = &mut sc.scores.as_mut_slice()[..c * bsz];
        crate::linalg::gemm_slices(
            T::c(0.0),
            s,
            c,
            bsz,
            one,
            block,
            l,
            c,
            Tr::T,
            q.as_slice(),
            l,
            bsz,
            Tr::N,
        );
        for b in 0..bsz {
            let col = &mut s[b * c..(b + 1) * c];
            let cmx = max_slice(col);
            let new_mx = if cmx > sc.mx[b] { cmx } else { sc.mx[b] };
            let scale = (sc.mx[b] - new_mx).exp();
            sc.sum[b] *= scale;
            m.column_mut(b).scale_mut(scale);
            for v in col.iter_mut() {
                *v -= new_mx;
            }
            T::exp_inplace(col);
            sc.sum[b] += sum_slice(col);
            sc.mx[b] = new_mx;
        }
        crate::linalg::gemm_slices(
            one,
            m.as_mut_slice(),
            l,
            bsz,
            one,
            block,
            l,
            c,
            Tr::N,
            s,
            c,
            bsz,
            Tr::N,
        );
        c0 += c;
    }
    for b in 0..bsz {
        let inv = one / sc.sum[b];
        m.column_mut(b).scale_mut(inv);
    }
}

/// Columns per block for the many-query helpers: keeps one block's α (k × cols) near 4M values.
fn block_cols(k: usize) -> usize {
    ((1usize << 22) / k.max(1)).clamp(1, 4096)
}

/// The most attention weights (slots × queries) a shared-memory read keeps for its backward and
/// tangent passes: 2²¹ entries, 16 MB in f64 — a quick training shard (2 episodes × 500 frames
/// × 2 000 slots) fits; a paper-size one (25 000 slots) and the wider forward-only batches
/// (validation NLL over 4 episodes) do not, and their weights are recomputed if ever needed.
pub const KEPT_WEIGHTS_MAX: usize = 1 << 21;

/// `m = M softmax(Mᵀ Q)` for many queries at once (all steps of a sequence batch), in column
/// blocks: each block is two large gemms, so the memory is packed once per block instead of
/// once per step.
pub fn attend_many<T: Real>(mem: &DMatrix<T>, q: &DMatrix<T>) -> DMatrix<T> {
    attend_many_blocks(mem, q, false).0
}

/// [`attend_many`] that also returns each column block's weights α when all of them fit in
/// [`KEPT_WEIGHTS_MAX`] (else none): the backward and tangent passes then reuse them instead
/// of recomputing `softmax(Mᵀ Q)`, with the same bits, since it is the same computation on
/// the same blocks.
pub fn attend_many_keeping<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
) -> (DMatrix<T>, Vec<DMatrix<T>>) {
    attend_many_blocks(mem, q, mem.ncols() * q.ncols() <= KEPT_WEIGHTS_MAX)
}

fn attend_many_blocks<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    keep: bool,
) -> (DMatrix<T>, Vec<DMatrix<T>>) {
    let (l, n) = (mem.nrows(), q.ncols());
    let mut out = DMatrix::zeros(l, n);
    let mut kept = Vec::new();
    let cb = block_cols(mem.ncols());
    let mut c0 = 0;
    while c0 < n {
        let c = cb.min(n - c0);
        let (alpha, m) = attend(mem, &q.columns(c0, c).into_owned());
        out.columns_mut(c0, c).copy_from(&m);
        if keep {
            kept.push(alpha);
        }
        c0 += c;
    }
    (out, kept)
}

/// Block `i`'s weights: the kept ones if [`attend_many_keeping`] kept them, else recomputed.
fn block_weights<'a, T: Real>(
    kept: &'a [DMatrix<T>],
    i: usize,
    mem: &DMatrix<T>,
    qb: &DMatrix<T>,
) -> std::borrow::Cow<'a, DMatrix<T>> {
    match kept.get(i) {
        Some(a) => std::borrow::Cow::Borrowed(a),
        None => std::borrow::Cow::Owned(attention_weights(mem, qb)),
    }
}

/// Backward of [`attend_many`]: returns dQ and accumulates dL/dM into `dmem` when given.
/// `kept` are the forward's weights from [`attend_many_keeping`] (empty: recompute them).
pub fn attend_many_backward<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    dm: &DMatrix<T>,
    mut dmem: Option<&mut DMatrix<T>>,
    kept: &[DMatrix<T>],
) -> DMatrix<T> {
    let n = q.ncols();
    let mut dq = DMatrix::zeros(q.nrows(), n);
    let cb = block_cols(mem.ncols());
    let mut c0 = 0;
    while c0 < n {
        let c = cb.min(n - c0);
        let qb = q.columns(c0, c).into_owned();
        let alpha = block_weights(kept, c0 / cb, mem, &qb);
        let d = attend_backward(
            mem,
            &qb,
            &alpha,
            &dm.columns(c0, c).into_owned(),
            None,
            dmem.as_deref_mut(),
        );
        dq.columns_mut(c0, c).copy_from(&d);
        c0 += c;
    }
    dq
}

/// Forward-mode tangent of [`attend_many`] for query tangents dQ (the memory is constant):
/// `ȧ = Mᵀ q̇`, `α̇ = α ⊙ (ȧ − ⟨α, ȧ⟩)`, `ṁ = M α̇`. `kept` as for [`attend_many_backward`].
pub fn attend_many_jvp<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    dq: &DMatrix<T>,
    kept: &[DMatrix<T>],
) -> DMatrix<T> {
    let (l, k, n) = (mem.nrows(), mem.ncols(), q.ncols());
    let mut out = DMatrix::zeros(l, n);
    let cb = block_cols(k);
    let mut c0 = 0;
    while c0 < n {
        let c = cb.min(n - c0);
        let alpha = block_weights(kept, c0 / cb, mem, &q.columns(c0, c).into_owned());
        let mut da = DMatrix::zeros(k, c);
        gemm(
            T::c(0.0),
            &mut da,
            T::c(1.0),
            mem,
            Tr::T,
            &dq.columns(c0, c).into_owned(),
            Tr::N,
        );
        // α̇ = α ⊙ (ȧ − ⟨α, ȧ⟩) is the same map as the softmax backward
        softmax_backward_cols(&alpha, &mut da);
        let mut dm = DMatrix::zeros(l, c);
        gemm(T::c(0.0), &mut dm, T::c(1.0), mem, Tr::N, &da, Tr::N);
        out.columns_mut(c0, c).copy_from(&dm);
        c0 += c;
    }
    out
}

/// Allocating read.
pub fn attend<T: Real>(mem: &DMatrix<T>, q: &DMatrix<T>) -> (DMatrix<T>, DMatrix<T>) {
    let mut alpha = DMatrix::zeros(mem.ncols(), q.ncols());
    let mut m = DMatrix::zeros(mem.nrows(), q.ncols());
    attend_into(mem, q, &mut alpha, &mut m);
    (alpha, m)
}

/// Backward of [`attend`]. `dm` is dL/dm, `dalpha` an optional extra dL/dα (from a write that
/// used α). Returns dq and, when `dmem` is given, accumulates dL/dM into it.
pub fn attend_backward<T: Real>(
    mem: &DMatrix<T>,
    q: &DMatrix<T>,
    alpha: &DMatrix<T>,
    dm: &DMatrix<T>,
    dalpha: Option<&DMatrix<T>>,
    dmem: Option<&mut DMatrix<T>>,
) -> DMatrix<T> {
    let one = T::c(1.0);
    let mut da = match dalpha {
        Some(d) => d.clone(),
        None => DMatrix::zeros(alpha.nrows(), alpha.ncols()),
    };
    gemm(one, &mut da, one, mem, Tr::T, dm, Tr::N);
    softmax_backward_cols(alpha, &mut da);
    let mut dq = DMatrix::zeros(q.nrows(), q.ncols());
    gemm(T::c(0.0), &mut dq, one, mem, Tr::N, &da, Tr::N);
    if let Some(dmem) = dmem {
        gemm(one, dmem, one, q, Tr::N, &da, Tr::T);
        gemm(one, dmem, one, dm, Tr::N, alpha, Tr::T);
    }
    dq
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;
    use crate::rng::Rng;

    #[test]
    fn fused_shared_read_equals_two_pass_read() {
        let mut rng = Rng::new(30);
        for &(l, k, b) in &[(8usize, 1000usize, 3usize), (64, 5000, 16), (5, 7, 1)] {
            let mem = DMatrix::from_fn(l, k, |_, _| rng.normal());
            let q = DMatrix::from_fn(l, b, |_, _| rng.normal());
            let (_, m2) = attend(&mem, &q);
            let mut m = DMatrix::zeros(l, b);
            let mut sc = FusedScratch::new(l, b);
            attend_shared_fused(&mem, &q, &mut m, &mut sc);
            let err = (&m - &m2).abs().max();
            assert!(err < 1e-12, "fused read l={l} k={k}: {err}");
            // and in f32 (fast exp) against the f64 reference
            let (mf, qf) = (mem.map(|v| v as f32), q.map(|v| v as f32));
            let mut m32 = DMatrix::<f32>::zeros(l, b);
            let mut sc32 = FusedScratch::new(l, b);
            attend_shared_fused(&mf, &qf, &mut m32, &mut sc32);
            let err = (m32.map(|v| v as f64) - &m2).abs().max();
            assert!(err < 1e-4, "f32 fused read: {err}");
        }
    }

    #[test]
    fn attention_gradients_wrt_query_and_memory() {
        let mut rng = Rng::new(31);
        let (l, k, b) = (5, 9, 3);
        let mem = DMatrix::from_fn(l, k, |_, _| rng.normal());
        let q = DMatrix::from_fn(l, b, |_, _| rng.normal());
        let rm = DMatrix::from_fn(l, b, |_, _| rng.normal());
        let ra = DMatrix::from_fn(k, b, |_, _| rng.normal());
        let loss = |mem: &DMatrix<f64>, q: &DMatrix<f64>| {
            let (a, m) = attend(mem, q);
            m.component_mul(&rm).sum() + a.component_mul(&ra).sum()
        };
        let (alpha, _) = attend(&mem, &q);
        let s: f64 = alpha.column(0).sum();
        assert!((s - 1.0).abs() < 1e-12);
        let mut dmem = DMatrix::zeros(l, k);
        let dq = attend_backward(&mem, &q, &alpha, &rm, Some(&ra), Some(&mut dmem));
        let nq = numeric(q.as_slice(), 1e-5, |v| {
            loss(&mem, &DMatrix::from_column_slice(l, b, v))
        });
        let nm = numeric(mem.as_slice(), 1e-5, |v| {
            loss(&DMatrix::from_column_slice(l, k, v), &q)
        });
        let eq = rel_err(dq.as_slice(), &nq);
        let em = rel_err(dmem.as_slice(), &nm);
        eprintln!("GRADCHECK attention dq: {eq:e} dM: {em:e}");
        assert!(
            eq < 1e-6 && em < 1e-6,
            "attention rel err dq {eq:e} dM {em:e}"
        );
    }

    /// The backward and tangent passes give the same bits with the forward's kept weights as
    /// with recomputed ones — over several column blocks (a wrong block index fails it), in
    /// f64 and f32 — and a read beyond [`KEPT_WEIGHTS_MAX`] keeps nothing.
    #[test]
    fn kept_weights_give_the_bits_of_recomputed_ones() {
        fn check<T: Real>(mem: &DMatrix<T>, q: &DMatrix<T>, dm: &DMatrix<T>, dq: &DMatrix<T>) {
            let (m, kept) = attend_many_keeping(mem, q);
            assert_eq!(kept.len(), q.ncols().div_ceil(block_cols(mem.ncols())));
            assert_eq!(m, attend_many(mem, q));
            let mut dmem_kept = DMatrix::zeros(mem.nrows(), mem.ncols());
            let mut dmem_again = dmem_kept.clone();
            assert_eq!(
                attend_many_backward(mem, q, dm, Some(&mut dmem_kept), &kept),
                attend_many_backward(mem, q, dm, Some(&mut dmem_again), &[])
            );
            assert_eq!(dmem_kept, dmem_again);
            assert_eq!(
                attend_many_jvp(mem, q, dq, &kept),
                attend_many_jvp(mem, q, dq, &[])
            );
        }
        let mut rng = Rng::new(32);
        // 37 slots: blocks of 4 096 queries, so 5 000 queries are two blocks.
        let (l, k, n) = (4, 37, 5_000);
        let mut normal = |r: usize, c: usize| DMatrix::from_fn(r, c, |_, _| rng.normal());
        let (mem, q, dm, dq) = (normal(l, k), normal(l, n), normal(l, n), normal(l, n));
        assert_eq!(block_cols(k), 4_096);
        check(&mem, &q, &dm, &dq);
        let f32s = |m: &DMatrix<f64>| m.map(|v| v as f32);
        check(&f32s(&mem), &f32s(&q), &f32s(&dm), &f32s(&dq));
        // Paper-size reads (slots × queries above the budget) are recomputed, not kept.
        let big = DMatrix::<f64>::zeros(2, KEPT_WEIGHTS_MAX / 64 + 1);
        assert!(
            attend_many_keeping(&big, &DMatrix::zeros(2, 64))
                .1
                .is_empty()
        );
    }
}

//! The neural memory module (paper §4.1, docs/design.md §4.3–§4.6) with truncated BPTT.
//!
//! A memory is `l × k`, one slot per column. Per step, for a batch of B sequences in lockstep:
//! `q = f_r(s)` (LSTM hidden output), `a_j = q · M_j`, `α = softmax(a)`, `m = Σ_j α_j M_j`,
//! `m̀ = f_w(m)` (LSTM hidden output), `M_j ← (1 − α_j) M_j + α_j m̀`.
//!
//! Two modes: [`MemMode::Write`] (each sequence owns a memory that it reads and writes: the
//! local memory, or the global memory while it is being built) and [`MemMode::Shared`]
//! (one memory read by the whole batch, never written: the global memory in a snapshot).
//!
//! Truncated BPTT: the forward pass is always exact; the backward pass treats the recurrent
//! state (controller h, c and the memory contents) entering each window `[nW, (n+1)W)` as a
//! constant. `W ≥ T` is exact BPTT. Memory contents are checkpointed every
//! `min(W, ⌈√T⌉)` steps and recomputed segment by segment from the stored α and m̀, so the
//! backward pass holds O(T/C + C) memories instead of T (paper sizes: 1 MB each in f64).

use crate::attention::{attend_backward, attend_into, softmax_slice};
use crate::linalg::{Tr, axpy, dot, gemm};
use crate::lstm::{Lstm, LstmCache};
use crate::params::{Module, Param, visit_child, visit_child_mut};
use crate::real::Real;
use crate::rng::Rng;
use crate::spin_pair::{Pair, with_pair};
use nalgebra::DMatrix;

/// Read and write controllers of one memory module.
#[derive(Clone, Debug)]
pub struct MemoryModule<T: Real> {
    /// f_r: s_t → q_t.
    pub read: Lstm<T>,
    /// f_w: m_t → m̀_t.
    pub write: Lstm<T>,
}

/// Recurrent controller state (each `l × B`).
#[derive(Clone, Debug)]
pub struct Ctrl<T: Real> {
    /// Read controller hidden.
    pub h_r: DMatrix<T>,
    /// Read controller cell.
    pub c_r: DMatrix<T>,
    /// Write controller hidden.
    pub h_w: DMatrix<T>,
    /// Write controller cell.
    pub c_w: DMatrix<T>,
}

impl<T: Real> Ctrl<T> {
    /// All-zero state for `batch` sequences (episode start).
    pub fn zeros(l: usize, batch: usize) -> Self {
        let z = DMatrix::zeros(l, batch);
        Ctrl {
            h_r: z.clone(),
            c_r: z.clone(),
            h_w: z.clone(),
            c_w: z,
        }
    }
}

/// How the memory is used over a sequence.
#[derive(Debug)]
pub enum MemMode<'a, T: Real> {
    /// Every sequence reads and writes its own memory, starting from these (one per sequence).
    Write(Vec<DMatrix<T>>),
    /// One memory shared by the batch, read-only.
    Shared(&'a DMatrix<T>),
    /// [`MemMode::Shared`] with the read controller restarted from zero state at every step
    /// (`[model] global_read = "stateless"`): q_t depends on x_t alone. The trace's window is
    /// then 1 whatever the caller asks, so the truncated backward and tangent passes, which
    /// drop the state entering each window, are exact.
    SharedStateless(&'a DMatrix<T>),
}

#[derive(Clone, Debug)]
struct StepCache<T: Real> {
    read: LstmCache<T>,
    q: DMatrix<T>,
    // write mode only
    write: Option<LstmCache<T>>,
    alpha: Option<DMatrix<T>>,
    mw: Option<DMatrix<T>>,
}

/// Everything the backward pass needs from a forward pass over a sequence.
#[derive(Clone, Debug)]
pub struct MemTrace<T: Real> {
    steps: Vec<StepCache<T>>,
    /// (t, memories before step t), write mode only.
    checkpoints: Vec<(usize, Vec<DMatrix<T>>)>,
    window: usize,
    /// Memory outputs m_t (l × B), one per step.
    pub outputs: Vec<DMatrix<T>>,
    /// Controller state after the last step.
    pub ctrl: Ctrl<T>,
    /// Memories after the last step (write mode).
    pub final_mems: Vec<DMatrix<T>>,
    /// Shared mode: the read's attention weights per column block, when they fit
    /// [`crate::attention::KEPT_WEIGHTS_MAX`] (else empty, and the backward and tangent passes
    /// recompute them).
    shared_weights: Vec<DMatrix<T>>,
}

/// Gradients returned by [`MemoryModule::backward_seq`].
#[derive(Clone, Debug)]
pub struct MemGrads<T: Real> {
    /// dL/ds_t for every step (l × B).
    pub dxs: Vec<DMatrix<T>>,
    /// dL/d(initial memory) per sequence (write mode; zero unless step 0 is in a window
    /// that reaches it, which it always is: window 0 starts at t = 0).
    pub dmem0: Vec<DMatrix<T>>,
}

/// `out_j = M_j · q` for every slot.
pub fn slot_scores<T: Real>(mem: &[T], l: usize, q: &[T], out: &mut [T]) {
    for (j, o) in out.iter_mut().enumerate() {
        *o = dot(&mem[j * l..(j + 1) * l], q);
    }
}

/// `out = Σ_j α_j M_j`.
pub fn slot_read<T: Real>(mem: &[T], l: usize, alpha: &[T], out: &mut [T]) {
    out.fill(T::c(0.0));
    for (j, &a) in alpha.iter().enumerate() {
        axpy(a, &mem[j * l..(j + 1) * l], out);
    }
}

/// `M_j ← (1 − α_j) M_j + α_j m̀`.
pub fn slot_write<T: Real>(mem: &mut [T], l: usize, alpha: &[T], mw: &[T]) {
    for (j, &a) in alpha.iter().enumerate() {
        for (x, &w) in mem[j * l..(j + 1) * l].iter_mut().zip(mw) {
            *x += a * (w - *x);
        }
    }
}

/// `M` after [`slot_write`], as a new matrix: one pass instead of a copy and a pass.
fn slot_written<T: Real>(mem: &DMatrix<T>, l: usize, alpha: &[T], mw: &[T]) -> DMatrix<T> {
    let src = mem.as_slice();
    let mut out = Vec::with_capacity(src.len());
    for (j, &a) in alpha.iter().enumerate() {
        out.extend(
            src[j * l..(j + 1) * l]
                .iter()
                .zip(mw)
                .map(|(&x, &w)| x + a * (w - x)),
        );
    }
    DMatrix::from_vec(mem.nrows(), mem.ncols(), out)
}

/// Fused `M_j ← (1 − α_j) M_j + α_j m̀` then `α_j ← M_j · q` (the pending write of the
/// previous step and the scores of this one in one pass over the slots). `alpha` holds the
/// old weights on entry and the new scores on return.
pub fn slot_write_then_scores<T: Real>(
    mem: &mut [T],
    l: usize,
    alpha: &mut [T],
    mw: &[T],
    q: &[T],
) {
    for (j, a) in alpha.iter_mut().enumerate() {
        let slot = &mut mem[j * l..(j + 1) * l];
        let w = *a;
        for (x, &m) in slot.iter_mut().zip(mw) {
            *x += w * (m - *x);
        }
        *a = dot(slot, q);
    }
}

fn col<T: Real>(m: &DMatrix<T>, b: usize) -> &[T] {
    let r = m.nrows();
    &m.as_slice()[b * r..(b + 1) * r]
}

fn col_mut<T: Real>(m: &mut DMatrix<T>, b: usize) -> &mut [T] {
    let r = m.nrows();
    &mut m.as_mut_slice()[b * r..(b + 1) * r]
}

impl<T: Real> MemoryModule<T> {
    /// Seeded controllers for embedding width `l`.
    pub fn new(l: usize, rng: &mut Rng) -> Self {
        MemoryModule {
            read: Lstm::new(l, l, rng),
            write: Lstm::new(l, l, rng),
        }
    }
    /// Embedding width l.
    pub fn dim(&self) -> usize {
        self.read.hidden()
    }

    /// Exact forward over `xs` (T steps of l × B); caches for a backward with window `window`.
    pub fn forward_seq(
        &self,
        xs: &[DMatrix<T>],
        ctrl0: &Ctrl<T>,
        mode: MemMode<'_, T>,
        window: usize,
    ) -> MemTrace<T> {
        let l = self.dim();
        let n = xs.len();
        let stateless = matches!(mode, MemMode::SharedStateless(_));
        let window = if stateless { 1 } else { window.max(1) };
        let ck = window.min(((n as f64).sqrt().ceil() as usize).max(1));
        let Ctrl {
            mut h_r,
            mut c_r,
            mut h_w,
            mut c_w,
        } = ctrl0.clone();
        let (mut mems, shared) = match mode {
            MemMode::Write(m) => (m, None),
            MemMode::Shared(m) | MemMode::SharedStateless(m) => (Vec::new(), Some(m)),
        };
        let mut steps = Vec::with_capacity(n);
        let mut outputs = Vec::with_capacity(n);
        let mut checkpoints = Vec::new();
        // The read controller's inputs are known up front: one input-projection gemm.
        let bcols = xs.first().map_or(0, |x| x.ncols());
        let zx_all = if xs.is_empty() {
            DMatrix::zeros(0, 0)
        } else {
            self.read
                .input_proj(&crate::lstm::hcat(&xs.iter().collect::<Vec<_>>()))
        };
        for (t, x) in xs.iter().enumerate() {
            let bsz = x.ncols();
            let zx = zx_all.columns(t * bcols, bsz).into_owned();
            if stateless {
                h_r.fill(T::c(0.0));
                c_r.fill(T::c(0.0));
            }
            let (hn, cn, rc) = self.read.step_pre(zx, x, &h_r, &c_r);
            h_r = hn;
            c_r = cn;
            let q = h_r.clone();
            let mut m = DMatrix::zeros(l, bsz);
            if shared.is_some() {
                // reads are done for all steps at once after the loop (no feedback into f_r)
                steps.push(StepCache {
                    read: rc,
                    q,
                    write: None,
                    alpha: None,
                    mw: None,
                });
                continue;
            }
            // The previous step's write is applied here, in the same pass over the slots as
            // this step's scores (same arithmetic, one sweep fewer); a checkpoint needs the
            // written memory first.
            let pending = steps
                .last()
                .and_then(|p: &StepCache<T>| p.alpha.as_ref().zip(p.mw.as_ref()));
            let mut pending = pending;
            if t % ck == 0 {
                if let Some((a, mw)) = pending.take() {
                    for (b, mem) in mems.iter_mut().enumerate() {
                        slot_write(mem.as_mut_slice(), l, col(a, b), col(mw, b));
                    }
                }
                checkpoints.push((t, mems.clone()));
            }
            let k = mems.first().map_or(0, |mm| mm.ncols());
            let mut alpha = match pending {
                Some((a, _)) => a.clone(),
                None => DMatrix::zeros(k, bsz),
            };
            for (b, mem) in mems.iter_mut().enumerate() {
                let ab = col_mut(&mut alpha, b);
                match pending {
                    Some((_, mw)) => {
                        slot_write_then_scores(mem.as_mut_slice(), l, ab, col(mw, b), col(&q, b))
                    }
                    None => slot_scores(mem.as_slice(), l, col(&q, b), ab),
                }
                softmax_slice(ab);
                slot_read(mem.as_slice(), l, col(&alpha, b), col_mut(&mut m, b));
            }
            let (hn, cn, wc) = self.write.step(&m, &h_w, &c_w);
            h_w = hn;
            c_w = cn;
            let mw = h_w.clone();
            outputs.push(m);
            steps.push(StepCache {
                read: rc,
                q,
                write: Some(wc),
                alpha: Some(alpha),
                mw: Some(mw),
            });
        }
        // The last step's write.
        if let Some((a, mw)) = steps
            .last()
            .and_then(|p| p.alpha.as_ref().zip(p.mw.as_ref()))
        {
            for (b, mem) in mems.iter_mut().enumerate() {
                slot_write(mem.as_mut_slice(), l, col(a, b), col(mw, b));
            }
        }
        let mut shared_weights = Vec::new();
        if let (Some(sm), false) = (shared, steps.is_empty()) {
            let q_all = crate::lstm::hcat(&steps.iter().map(|st| &st.q).collect::<Vec<_>>());
            let bcols = steps[0].q.ncols();
            let (m_all, kept) = crate::attention::attend_many_keeping(sm, &q_all);
            outputs = crate::policy::split_steps(&m_all, steps.len(), bcols);
            shared_weights = kept;
        }
        MemTrace {
            steps,
            checkpoints,
            window,
            outputs,
            ctrl: Ctrl { h_r, c_r, h_w, c_w },
            final_mems: mems,
            shared_weights,
        }
    }

    /// Backward over a trace. `dms[t]` = dL/dm_t. `shared` must be the memory used in shared
    /// mode (α comes from the trace when the forward kept it, else it is recomputed from the
    /// memory: k_G × B per step is too big to keep at paper size).
    /// `d_final_mem` = dL/d(memory after the last step) (write mode, e.g. a built global
    /// memory), `dshared` accumulates dL/d(shared memory) when given.
    pub fn backward_seq(
        &mut self,
        trace: &MemTrace<T>,
        shared: Option<&DMatrix<T>>,
        dms: &[DMatrix<T>],
        d_final_mem: Option<&[DMatrix<T>]>,
        dshared: Option<&mut DMatrix<T>>,
    ) -> MemGrads<T> {
        let l = self.dim();
        let n = trace.steps.len();
        let w = trace.window;
        let bsz = trace.steps.first().map_or(0, |s| s.q.ncols());
        let zero = || DMatrix::<T>::zeros(l, bsz);
        let (mut dh_r, mut dc_r, mut dh_w, mut dc_w) = (zero(), zero(), zero(), zero());
        let write_mode = !trace.checkpoints.is_empty();
        let k = trace.final_mems.first().map_or(0, |m| m.ncols());
        let mut dmem: Vec<DMatrix<T>> = match d_final_mem {
            Some(d) if write_mode => d.to_vec(),
            _ => (0..if write_mode { bsz } else { 0 })
                .map(|_| DMatrix::zeros(l, k))
                .collect(),
        };
        let mut dxs = vec![DMatrix::zeros(0, 0); n];
        let mut dzs_r: Vec<(usize, DMatrix<T>)> = Vec::with_capacity(n);
        // Shared (read-only) memory: the attention has no recurrence, so dL/dq for every step is
        // computed up front with blocked gemms; only the read controller's BPTT is sequential.
        let dq_shared: Vec<DMatrix<T>> = match shared {
            Some(sm) if !write_mode && n > 0 => {
                let q_all =
                    crate::lstm::hcat(&trace.steps.iter().map(|st| &st.q).collect::<Vec<_>>());
                let dm_all = crate::lstm::hcat(&dms.iter().collect::<Vec<_>>());
                let dq = crate::attention::attend_many_backward(
                    sm,
                    &q_all,
                    &dm_all,
                    dshared,
                    &trace.shared_weights,
                );
                crate::policy::split_steps(&dq, n, bsz)
            }
            _ => Vec::new(),
        };
        let mut dzs_w: Vec<(usize, DMatrix<T>)> = Vec::new();
        // Segments [s0, s1) between checkpoints (one segment in shared mode).
        let mut bounds: Vec<usize> = if write_mode {
            trace.checkpoints.iter().map(|c| c.0).collect()
        } else {
            vec![0]
        };
        bounds.push(n);
        for si in (0..bounds.len() - 1).rev() {
            let (s0, s1) = (bounds[si], bounds[si + 1]);
            // Recompute memories before each step of the segment.
            let mut seg_mems: Vec<Vec<DMatrix<T>>> = Vec::new();
            if write_mode {
                let mut cur = trace.checkpoints[si].1.clone();
                for t in s0..s1 {
                    let next = if t + 1 < s1 {
                        let st = &trace.steps[t];
                        Some(match (&st.alpha, &st.mw) {
                            (Some(a), Some(mw)) => cur
                                .iter()
                                .enumerate()
                                .map(|(b, mem)| slot_written(mem, l, col(a, b), col(mw, b)))
                                .collect(),
                            _ => cur.clone(),
                        })
                    } else {
                        None
                    };
                    seg_mems.push(cur);
                    match next {
                        Some(nx) => cur = nx,
                        None => break,
                    }
                }
            }
            for t in (s0..s1).rev() {
                // Window boundary: the state entering window [t+1, …) is a constant.
                if t + 1 < n && (t + 1) % w == 0 {
                    for d in [&mut dh_r, &mut dc_r, &mut dh_w, &mut dc_w] {
                        d.fill(T::c(0.0));
                    }
                    for d in dmem.iter_mut() {
                        d.fill(T::c(0.0));
                    }
                }
                let st = &trace.steps[t];
                let dq = if let (Some(alpha), Some(mw), Some(wc)) = (&st.alpha, &st.mw, &st.write) {
                    let mems = &seg_mems[t - s0];
                    // Backward of the slot update, per sequence.
                    let mut dalpha = DMatrix::zeros(k, bsz);
                    let mut dmw = DMatrix::zeros(l, bsz);
                    for b in 0..bsz {
                        let (ab, mwb) = (col(alpha, b), col(mw, b));
                        let mem = mems[b].as_slice();
                        let dm = dmem[b].as_mut_slice();
                        let dmwb = col_mut(&mut dmw, b);
                        let dab = col_mut(&mut dalpha, b);
                        for j in 0..k {
                            let dmj = &mut dm[j * l..(j + 1) * l];
                            dab[j] = dot(mwb, dmj) - dot(&mem[j * l..(j + 1) * l], dmj);
                            axpy(ab[j], dmj, dmwb);
                            let s = T::c(1.0) - ab[j];
                            dmj.iter_mut().for_each(|v| *v *= s);
                        }
                    }
                    dh_w += &dmw;
                    let (dzw, dhw, dcw) = self.write.step_backward_gates(wc, &dh_w, &dc_w);
                    let dm_in = self.write.input_grad(&dzw);
                    dzs_w.push((t, dzw));
                    dh_w = dhw;
                    dc_w = dcw;
                    let dm_tot = &dms[t] + dm_in;
                    // Backward of the read (attention), per sequence.
                    let mut dq = DMatrix::zeros(l, bsz);
                    for b in 0..bsz {
                        let (ab, qb, dmb) = (col(alpha, b), col(&st.q, b), col(&dm_tot, b));
                        let mem = mems[b].as_slice();
                        let dab = col_mut(&mut dalpha, b);
                        for j in 0..k {
                            dab[j] += dot(&mem[j * l..(j + 1) * l], dmb);
                        }
                        let s = dot(ab, dab);
                        for j in 0..k {
                            dab[j] = ab[j] * (dab[j] - s);
                        }
                        let dqb = col_mut(&mut dq, b);
                        let dm = dmem[b].as_mut_slice();
                        for j in 0..k {
                            axpy(dab[j], &mem[j * l..(j + 1) * l], dqb);
                            let dmj = &mut dm[j * l..(j + 1) * l];
                            axpy(dab[j], qb, dmj);
                            axpy(ab[j], dmb, dmj);
                        }
                    }
                    dq
                } else {
                    dq_shared
                        .get(t)
                        .cloned()
                        .unwrap_or_else(|| DMatrix::zeros(l, bsz))
                };
                dh_r += &dq;
                let (dzr, dhr, dcr) = self.read.step_backward_gates(&st.read, &dh_r, &dc_r);
                dzs_r.push((t, dzr));
                dh_r = dhr;
                dc_r = dcr;
            }
        }
        // Weight and input gradients of the controllers, batched over all steps.
        if !dzs_w.is_empty() {
            let caches: Vec<&LstmCache<T>> = dzs_w
                .iter()
                .filter_map(|(t, _)| trace.steps[*t].write.as_ref())
                .collect();
            let dz: Vec<&DMatrix<T>> = dzs_w.iter().map(|(_, d)| d).collect();
            self.write.accumulate_grads(&caches, &dz);
        }
        if !dzs_r.is_empty() {
            let caches: Vec<&LstmCache<T>> =
                dzs_r.iter().map(|(t, _)| &trace.steps[*t].read).collect();
            let dz: Vec<&DMatrix<T>> = dzs_r.iter().map(|(_, d)| d).collect();
            self.read.accumulate_grads(&caches, &dz);
            let dx_all = self.read.input_grad(&crate::lstm::hcat(&dz));
            for (i, (t, d)) in dzs_r.iter().enumerate() {
                let c = d.ncols();
                dxs[*t] = dx_all.columns(i * c, c).into_owned();
            }
        }
        MemGrads { dxs, dmem0: dmem }
    }
}

impl<T: Real> MemoryModule<T> {
    /// Forward-mode tangents ṁ_t of the memory outputs for input tangents `dxs` (ṡ_t),
    /// controller parameter tangents `tp` (read [Ẇx, Ẇh, ḃ] then write [Ẇx, Ẇh, ḃ], i.e. this
    /// module's visit order) and, in write mode, a tangent of the initial memory content.
    ///
    /// Truncated like the backward pass: the state tangents (controllers and memory) entering
    /// each window are zero, so `J̃ v` here and `J̃ᵀ u` from [`MemoryModule::backward_seq`] are
    /// transposes of the same truncated Jacobian and `J̃ᵀ M J̃` is symmetric for CG.
    pub fn jvp_seq(
        &self,
        trace: &MemTrace<T>,
        shared: Option<&DMatrix<T>>,
        dxs: &[DMatrix<T>],
        tp: &[DMatrix<T>],
        dmem0: Option<&DMatrix<T>>,
    ) -> Vec<DMatrix<T>> {
        let l = self.dim();
        let n = trace.steps.len();
        let w = trace.window;
        let bsz = trace.steps.first().map_or(0, |s| s.q.ncols());
        let zero = || DMatrix::<T>::zeros(l, bsz);
        let (mut dh_r, mut dc_r, mut dh_w, mut dc_w) = (zero(), zero(), zero(), zero());
        let write_mode = !trace.checkpoints.is_empty();
        let mut mems: Vec<DMatrix<T>> = if write_mode {
            trace.checkpoints[0].1.clone()
        } else {
            Vec::new()
        };
        let k = mems.first().map_or(0, |m| m.ncols());
        let mut dmem: Vec<DMatrix<T>> = mems
            .iter()
            .map(|_| dmem0.cloned().unwrap_or_else(|| DMatrix::zeros(l, k)))
            .collect();
        let mut out = Vec::with_capacity(n);
        let mut dq_shared: Vec<DMatrix<T>> = Vec::new();
        for (t, (st, dx)) in trace.steps.iter().zip(dxs).enumerate() {
            if t > 0 && t % w == 0 {
                for d in [&mut dh_r, &mut dc_r, &mut dh_w, &mut dc_w] {
                    d.fill(T::c(0.0));
                }
                for d in dmem.iter_mut() {
                    d.fill(T::c(0.0));
                }
            }
            let (a, b) = self
                .read
                .step_jvp(&st.read, Some(dx), &dh_r, &dc_r, &tp[0..3]);
            dh_r = a;
            dc_r = b;
            let dq = &dh_r;
            let mut dm = DMatrix::zeros(l, bsz);
            if let (Some(alpha), Some(mw), Some(wc)) = (&st.alpha, &st.mw, &st.write) {
                let mut dalpha = DMatrix::zeros(k, bsz);
                for bi in 0..bsz {
                    let (mem, dme) = (mems[bi].as_slice(), dmem[bi].as_slice());
                    let (qb, dqb, ab) = (col(&st.q, bi), col(dq, bi), col(alpha, bi));
                    let dab = col_mut(&mut dalpha, bi);
                    for j in 0..k {
                        dab[j] =
                            dot(dqb, &mem[j * l..(j + 1) * l]) + dot(qb, &dme[j * l..(j + 1) * l]);
                    }
                    let s = dot(ab, dab);
                    for j in 0..k {
                        dab[j] = ab[j] * (dab[j] - s);
                    }
                    let dmb = col_mut(&mut dm, bi);
                    for j in 0..k {
                        axpy(dab[j], &mem[j * l..(j + 1) * l], dmb);
                        axpy(ab[j], &dme[j * l..(j + 1) * l], dmb);
                    }
                }
                let (a, b) = self.write.step_jvp(wc, Some(&dm), &dh_w, &dc_w, &tp[3..6]);
                dh_w = a;
                dc_w = b;
                for bi in 0..bsz {
                    let (ab, dab, mwb, dmwb) = (
                        col(alpha, bi),
                        col(&dalpha, bi),
                        col(mw, bi),
                        col(&dh_w, bi),
                    );
                    let mem = mems[bi].as_mut_slice();
                    let dme = dmem[bi].as_mut_slice();
                    for j in 0..k {
                        let (aj, daj) = (ab[j], dab[j]);
                        for i in 0..l {
                            let x = &mut mem[j * l + i];
                            let dx = &mut dme[j * l + i];
                            *dx += daj * (mwb[i] - *x) + aj * (dmwb[i] - *dx);
                            *x += aj * (mwb[i] - *x);
                        }
                    }
                }
            } else {
                dq_shared.push(dq.clone());
            }
            out.push(dm);
        }
        if let (Some(sm), false) = (shared, write_mode || n == 0) {
            let q_all = crate::lstm::hcat(&trace.steps.iter().map(|st| &st.q).collect::<Vec<_>>());
            let dm = crate::attention::attend_many_jvp(
                sm,
                &q_all,
                &crate::lstm::hcat(&dq_shared.iter().collect::<Vec<_>>()),
                &trace.shared_weights,
            );
            out = crate::policy::split_steps(&dm, n, bsz);
        }
        out
    }
}

impl<T: Real> Module<T> for MemoryModule<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.read, "read", f);
        visit_child(&self.write, "write", f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.read, "read", f);
        visit_child_mut(&mut self.write, "write", f);
    }
}

/// Local memory: a memory module plus a learned initial content (l × k_L).
///
/// Choice: a *learned* seeded-random initial content rather than zeros. With identical slots
/// (zeros) every score is equal, α is uniform and every slot receives the same write, so the
/// slots would stay identical forever; a non-symmetric start is needed for slots to specialise.
#[derive(Clone, Debug)]
pub struct LocalMemory<T: Real> {
    /// Controllers.
    pub module: MemoryModule<T>,
    /// Initial memory content at every episode start (l × k_L).
    pub init: Param<T>,
}

impl<T: Real> LocalMemory<T> {
    /// Seeded init; initial slots N(0, 0.1²).
    pub fn new(l: usize, slots: usize, rng: &mut Rng) -> Self {
        let module = MemoryModule::new(l, rng);
        LocalMemory {
            module,
            init: Param::new(crate::params::randn(l, slots, 0.1, rng)),
        }
    }
    /// Number of slots k_L.
    pub fn slots(&self) -> usize {
        self.init.value.ncols()
    }
}

impl<T: Real> Module<T> for LocalMemory<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        self.module.visit(f);
        f("init", &self.init);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        self.module.visit_mut(f);
        f("init", &mut self.init);
    }
}

/// Build a global memory from expert embeddings (docs/design.md §4.4): the slots start as the
/// embeddings `e` (l × k_G, frames of n_demos demos laid out demo-major, each `len` frames),
/// then every frame is streamed through the module (read with its query, write its m̀).
///
/// The demos are streamed in lockstep (frame t of every demo at step t, a batch of n_demos),
/// so the reads are gemms; within a step all reads see the memory before the step and the
/// writes are applied in demo order, composed exactly:
/// `M_j ← c_j M_j + Σ_b w_bj m̀_b`, `c_j = Π_b (1 − α_bj)`, `w_bj = α_bj Π_{b'>b} (1 − α_b'j)`.
pub fn build_global<T: Real>(
    module: &MemoryModule<T>,
    e: &DMatrix<T>,
    n_demos: usize,
) -> DMatrix<T> {
    build_global_traced(module, e, n_demos, 0).0
}

/// What [`build_backward`] needs: caches of the last `window` lockstep steps of a build.
#[derive(Clone, Debug)]
pub struct BuildTrace<T: Real> {
    /// Memory before each traced step (W × l × k_G scalars: keep W small at paper sizes).
    mems: Vec<DMatrix<T>>,
    reads: Vec<LstmCache<T>>,
    writes: Vec<LstmCache<T>>,
    qs: Vec<DMatrix<T>>,
    alphas: Vec<DMatrix<T>>,
    mws: Vec<DMatrix<T>>,
    /// Step index of the first traced step; demo `b`'s step `t` maps its input gradient to
    /// the embedding column `b·stride + t − offset` of a dL/dE `width` columns wide (the whole
    /// build's embeddings: stride = len, offset 0; a continuation's window only: stride = the
    /// window, offset = its first step).
    first: usize,
    stride: usize,
    offset: usize,
    width: usize,
}

impl<T: Real> BuildTrace<T> {
    fn empty(first: usize, stride: usize, offset: usize, width: usize) -> Self {
        BuildTrace {
            mems: Vec::new(),
            reads: Vec::new(),
            writes: Vec::new(),
            qs: Vec::new(),
            alphas: Vec::new(),
            mws: Vec::new(),
            first,
            stride,
            offset,
            width,
        }
    }

    /// Number of traced (differentiable) steps.
    pub fn window(&self) -> usize {
        self.mems.len()
    }
}

/// A lockstep build step shared by two threads, with the bits of the serial step: the slots
/// split at a multiple of 8 (the thin kernels' row tiles) for the scores, the softmax's
/// exponentials and the write; the read's rows split likewise; the softmax's max and sum stay
/// whole-column operations. Why: the build is one recurrent pass that the shards of a BC step
/// wait for, and on two cores it was a third of a BC epoch on one of them. The halves run on a
/// [`Pair`] that stays for the whole build ([`crate::spin_pair`]).
struct BuildHalves<T: Real> {
    /// First slot of the second half; `None` runs every step serially (one thread, no thin
    /// kernels, or too few slots to be worth a fork).
    split: Option<usize>,
    /// First row of the read's second half (`None`: the read is not split).
    read_split: Option<usize>,
    scores: [Vec<T>; 2],
    reads: [Vec<T>; 2],
    weights: [Vec<T>; 2],
    max: [Vec<T>; 2],
}

/// Slots below which a build step is not shared between threads.
const HALVES_MIN_SLOTS: usize = 512;

impl<T: Real> BuildHalves<T> {
    fn new(l: usize, k: usize, n: usize) -> Self {
        // n ≤ 5 (quick: 4 demos) takes the thin kernels, a wider lockstep batch (paper: 50
        // demos) matrixmultiply; either way a half is the whole product's rows with the same
        // reductions, so the bits do not move.
        let shared = rayon::current_num_threads() > 1
            && crate::thin_gemm::available()
            && k >= HALVES_MIN_SLOTS
            && l > 5
            && n >= 1;
        let split = shared.then(|| (k / 2).next_multiple_of(8));
        let read_split = (shared && l >= 16).then(|| (l / 2) / 8 * 8);
        let (s, r) = (split.unwrap_or(0), read_split.unwrap_or(0));
        let zeros = |len: usize| vec![T::c(0.0); len];
        BuildHalves {
            split,
            read_split,
            scores: [zeros(s * n), zeros((k - s) * n)],
            reads: [zeros(r * n), zeros((l - r) * n)],
            weights: [zeros(s * n), zeros((k - s) * n)],
            max: [zeros(n), zeros(n)],
        }
    }

    /// [`attend_into`] with the work of each phase in two halves.
    fn attend(
        &mut self,
        mem: &DMatrix<T>,
        q: &DMatrix<T>,
        alpha: &mut DMatrix<T>,
        m: &mut DMatrix<T>,
        pair: &Pair<'_>,
    ) {
        let Some(split) = self.split else {
            attend_into(mem, q, alpha, m);
            return;
        };
        let (l, k) = mem.shape();
        let n = q.ncols();
        let (zero, one) = (T::c(0.0), T::c(1.0));
        let data = mem.as_slice();
        let bounds = [(0, split), (split, k)];
        // scores of each half, and each column's max within it
        let [s0, s1] = &mut self.scores;
        let [m0, m1] = &mut self.max;
        let score_half = |(r0, r1): (usize, usize), s: &mut Vec<T>, mx: &mut Vec<T>| {
            let rows = r1 - r0;
            crate::linalg::gemm_slices(
                zero,
                s,
                rows,
                n,
                one,
                &data[r0 * l..r1 * l],
                l,
                rows,
                Tr::T,
                q.as_slice(),
                l,
                n,
                Tr::N,
            );
            for (v, col) in mx.iter_mut().zip(s.chunks_exact(rows)) {
                *v = crate::attention::max_slice(col);
            }
        };
        pair.join(
            || score_half(bounds[0], s0, m0),
            || score_half(bounds[1], s1, m1),
        );
        for b in 0..n {
            if m1[b] > m0[b] {
                m0[b] = m1[b];
            }
        }
        let mx = &*m0;
        let exp_half = |(r0, r1): (usize, usize), s: &mut Vec<T>| {
            for (col, &x) in s.chunks_exact_mut(r1 - r0).zip(mx) {
                for v in col.iter_mut() {
                    *v -= x;
                }
                T::exp_inplace(col);
            }
        };
        pair.join(|| exp_half(bounds[0], s0), || exp_half(bounds[1], s1));
        for (b, col) in alpha.as_mut_slice().chunks_exact_mut(k).enumerate() {
            col[..split].copy_from_slice(&s0[b * split..(b + 1) * split]);
            col[split..].copy_from_slice(&s1[b * (k - split)..(b + 1) * (k - split)]);
            let inv = one / crate::attention::sum_slice(col);
            for v in col.iter_mut() {
                *v *= inv;
            }
        }
        let Some(rsplit) = self.read_split else {
            gemm(zero, m, one, mem, Tr::N, alpha, Tr::N);
            return;
        };
        let a = alpha.as_slice();
        let read_half = |(i0, i1): (usize, usize), out: &mut Vec<T>| {
            if n > 5 {
                crate::linalg::gemm_row_block(out, data, l, k, (i0, i1), a, n);
                return;
            }
            let thin = crate::thin_gemm::Thin {
                m: i1 - i0,
                n,
                k,
                alpha: one,
                a: &data[i0..],
                ar: l,
                a_transposed: false,
                b: a,
                b_row_step: 1,
                b_col_step: k,
            };
            crate::thin_gemm::gemm(zero, out, &thin);
        };
        let [r0, r1] = &mut self.reads;
        pair.join(|| read_half((0, rsplit), r0), || read_half((rsplit, l), r1));
        for (b, col) in m.as_mut_slice().chunks_exact_mut(l).enumerate() {
            col[..rsplit].copy_from_slice(&r0[b * rsplit..(b + 1) * rsplit]);
            col[rsplit..].copy_from_slice(&r1[b * (l - rsplit)..(b + 1) * (l - rsplit)]);
        }
    }

    /// The composed lockstep write ([`write_weights`], then the fused scaled update) in two
    /// halves of the slots; false (nothing done) where the serial step must run instead.
    fn write(
        &mut self,
        mem: &mut DMatrix<T>,
        alpha: &DMatrix<T>,
        h: &DMatrix<T>,
        keep: &mut [T],
        pair: &Pair<'_>,
    ) -> bool {
        let (l, k) = mem.shape();
        let n = alpha.ncols();
        let Some(split) = self.split else {
            return false;
        };
        if !crate::linalg::wide_product_in_one_block(l, k, n) {
            return false;
        }
        let (mem0, mem1) = mem.as_mut_slice().split_at_mut(split * l);
        let (keep0, keep1) = keep.split_at_mut(split);
        let [w0, w1] = &mut self.weights;
        let write_half = |first: usize, mem: &mut [T], keep: &mut [T], w: &mut Vec<T>| {
            write_weights_of_slots(alpha, first, w, keep);
            crate::thin_gemm::scale_and_add_outer(mem, l, keep, h.as_slice(), w, n);
        };
        pair.join(
            || write_half(0, mem0, keep0, w0),
            || write_half(split, mem1, keep1, w1),
        );
        true
    }
}

/// Column scale `c` and write weights `W` (k × n) of the composed lockstep write.
fn write_weights<T: Real>(alpha: &DMatrix<T>, wgt: &mut DMatrix<T>, keep: &mut [T]) {
    write_weights_of_slots(alpha, 0, wgt.as_mut_slice(), keep);
}

/// [`write_weights`] of the slots `first..first + keep.len()`: their scales into `keep` and
/// their weights into `w` (`keep.len()` × n, column-major).
fn write_weights_of_slots<T: Real>(alpha: &DMatrix<T>, first: usize, w: &mut [T], keep: &mut [T]) {
    let (k, n) = alpha.shape();
    let rows = keep.len();
    let a = alpha.as_slice();
    keep.fill(T::c(1.0));
    for b in (0..n).rev() {
        for (j, kj) in keep.iter_mut().enumerate() {
            let x = a[b * k + first + j];
            w[b * rows + j] = x * *kj;
            *kj *= T::c(1.0) - x;
        }
    }
}

/// [`build_global`] that also records the last `window` steps for [`build_backward`]
/// (the state entering that window is a constant, as in truncated BPTT; `window = 0` traces
/// nothing). Expert embeddings are constants.
pub fn build_global_traced<T: Real>(
    module: &MemoryModule<T>,
    e: &DMatrix<T>,
    n_demos: usize,
    window: usize,
) -> (DMatrix<T>, BuildTrace<T>) {
    let (mem, tr, _) = build_traced(module, e, n_demos, window, false);
    (mem, tr)
}

/// The untraced head of a build: the memory and controller states entering its traced window
/// (lockstep step `first` of `len`), for [`build_from_prefix_traced`] to continue from with
/// other controllers. Why: the head is almost all of a build's work, and the controllers a
/// BC minibatch trains move little between a few consecutive minibatches.
#[derive(Clone, Debug)]
pub struct BuildPrefix<T: Real> {
    mem: DMatrix<T>,
    ctrl: Ctrl<T>,
    first: usize,
    len: usize,
}

impl<T: Real> BuildPrefix<T> {
    /// Lockstep steps the prefix has run (the first traced step of a continuation).
    pub fn first(&self) -> usize {
        self.first
    }

    /// Frames per demo of the whole build.
    pub fn frames_per_demo(&self) -> usize {
        self.len
    }

    /// Demos built in lockstep.
    pub fn demos(&self) -> usize {
        self.ctrl.h_r.ncols()
    }
}

/// [`build_global_traced`] that also returns its [`BuildPrefix`] (`None` when the window covers
/// the whole build, which then has no untraced head). Same bits as [`build_global_traced`].
pub fn build_global_traced_with_prefix<T: Real>(
    module: &MemoryModule<T>,
    e: &DMatrix<T>,
    n_demos: usize,
    window: usize,
) -> (DMatrix<T>, BuildTrace<T>, Option<BuildPrefix<T>>) {
    build_traced(module, e, n_demos, window, true)
}

/// The traced tail of a build continued from `prefix` (made by possibly other controllers):
/// `e_window` holds only the embeddings the tail writes, demo `b`'s step `prefix.first() + t`
/// in column `b · w + t` (w = `len − first`). Returns the built memory and a trace whose
/// [`build_backward`] gives dL/dE in that same compact layout (l × n·w).
pub fn build_from_prefix_traced<T: Real>(
    module: &MemoryModule<T>,
    prefix: &BuildPrefix<T>,
    e_window: &DMatrix<T>,
) -> (DMatrix<T>, BuildTrace<T>) {
    let l = module.dim();
    let k = prefix.mem.ncols();
    let n_demos = prefix.demos();
    let w = prefix.len - prefix.first;
    assert_eq!(
        e_window.shape(),
        (l, n_demos * w),
        "build_from_prefix_traced: the window's embeddings are l × demos·(len − first)"
    );
    let mut mem = prefix.mem.clone();
    let mut ctrl = prefix.ctrl.clone();
    let mut scratch = BuildScratch::new(l, k, n_demos);
    let mut tr = BuildTrace::empty(prefix.first, w, prefix.first, n_demos * w);
    with_pair(scratch.halves.split.is_some(), |pair| {
        for t in 0..w {
            for b in 0..n_demos {
                scratch
                    .x
                    .column_mut(b)
                    .copy_from(&e_window.column(b * w + t));
            }
            scratch.traced_step(module, &mem, &mut ctrl, &mut tr, pair);
            scratch.write(&mut mem, &ctrl, pair);
        }
    });
    (mem, tr)
}

/// Working buffers of one build's lockstep steps.
struct BuildScratch<T: Real> {
    x: DMatrix<T>,
    /// The next frame's inputs, for its read controller step run beside this one's write
    /// controller step (untraced steps).
    x_next: DMatrix<T>,
    z: DMatrix<T>,
    tc: DMatrix<T>,
    z_next: DMatrix<T>,
    tc_next: DMatrix<T>,
    alpha: DMatrix<T>,
    m: DMatrix<T>,
    wgt: DMatrix<T>,
    keep: Vec<T>,
    halves: BuildHalves<T>,
}

impl<T: Real> BuildScratch<T> {
    fn new(l: usize, k: usize, n_demos: usize) -> Self {
        BuildScratch {
            x: DMatrix::zeros(l, n_demos),
            x_next: DMatrix::zeros(l, n_demos),
            z: DMatrix::zeros(4 * l, n_demos),
            tc: DMatrix::zeros(l, n_demos),
            z_next: DMatrix::zeros(4 * l, n_demos),
            tc_next: DMatrix::zeros(l, n_demos),
            alpha: DMatrix::zeros(k, n_demos),
            m: DMatrix::zeros(l, n_demos),
            wgt: DMatrix::zeros(k, n_demos),
            keep: vec![T::c(1.0); k],
            halves: BuildHalves::new(l, k, n_demos),
        }
    }

    /// The controllers' step on `self.x` (read, attend, write controller), recorded in `tr`.
    fn traced_step(
        &mut self,
        module: &MemoryModule<T>,
        mem: &DMatrix<T>,
        ctrl: &mut Ctrl<T>,
        tr: &mut BuildTrace<T>,
        pair: &Pair<'_>,
    ) {
        tr.mems.push(mem.clone());
        let (h, c, rc) = module.read.step(&self.x, &ctrl.h_r, &ctrl.c_r);
        ctrl.h_r = h;
        ctrl.c_r = c;
        self.halves
            .attend(mem, &ctrl.h_r, &mut self.alpha, &mut self.m, pair);
        let (h, c, wc) = module.write.step(&self.m, &ctrl.h_w, &ctrl.c_w);
        ctrl.h_w = h;
        ctrl.c_w = c;
        tr.reads.push(rc);
        tr.writes.push(wc);
        tr.qs.push(ctrl.h_r.clone());
        tr.alphas.push(self.alpha.clone());
        tr.mws.push(ctrl.h_w.clone());
    }

    /// The read controller's step on `self.x`, in place and unrecorded.
    fn untraced_read(&mut self, module: &MemoryModule<T>, ctrl: &mut Ctrl<T>) {
        module.read.step_inplace(
            &self.x,
            &mut ctrl.h_r,
            &mut ctrl.c_r,
            &mut self.z,
            &mut self.tc,
        );
    }

    /// The rest of an untraced step whose read controller has run: attend, then the write
    /// controller's step — beside the next frame's read controller step on `self.x_next` when
    /// `read_next` (the read chain never looks at the memory, so the two are independent and
    /// each keeps its serial bits).
    fn untraced_attend_and_write_ctrl(
        &mut self,
        module: &MemoryModule<T>,
        mem: &DMatrix<T>,
        ctrl: &mut Ctrl<T>,
        read_next: bool,
        pair: &Pair<'_>,
    ) {
        self.halves
            .attend(mem, &ctrl.h_r, &mut self.alpha, &mut self.m, pair);
        let Ctrl { h_r, c_r, h_w, c_w } = ctrl;
        let (m, z, tc) = (&self.m, &mut self.z, &mut self.tc);
        let (x_next, z_next, tc_next) = (&self.x_next, &mut self.z_next, &mut self.tc_next);
        pair.join(
            || module.write.step_inplace(m, h_w, c_w, z, tc),
            || {
                if read_next {
                    module.read.step_inplace(x_next, h_r, c_r, z_next, tc_next);
                }
            },
        );
    }

    /// The step's composed write of the write controller's output into `mem`.
    fn write(&mut self, mem: &mut DMatrix<T>, ctrl: &Ctrl<T>, pair: &Pair<'_>) {
        let (l, k) = mem.shape();
        let n_demos = self.alpha.ncols();
        if self
            .halves
            .write(mem, &self.alpha, &ctrl.h_w, &mut self.keep, pair)
        {
            return;
        }
        // Sequential composition of the n_demos writes, last writer first.
        write_weights(&self.alpha, &mut self.wgt, &mut self.keep);
        if crate::thin_gemm::available() && crate::linalg::wide_product_in_one_block(l, k, n_demos)
        {
            crate::thin_gemm::scale_and_add_outer(
                mem.as_mut_slice(),
                l,
                &self.keep,
                ctrl.h_w.as_slice(),
                self.wgt.as_slice(),
                n_demos,
            );
            return;
        }
        for (j, &c) in self.keep.iter().enumerate() {
            mem.column_mut(j).scale_mut(c);
        }
        gemm(
            T::c(1.0),
            mem,
            T::c(1.0),
            &ctrl.h_w,
            Tr::N,
            &self.wgt,
            Tr::T,
        );
    }
}

fn build_traced<T: Real>(
    module: &MemoryModule<T>,
    e: &DMatrix<T>,
    n_demos: usize,
    window: usize,
    keep_prefix: bool,
) -> (DMatrix<T>, BuildTrace<T>, Option<BuildPrefix<T>>) {
    let l = module.dim();
    let k = e.ncols();
    let n_demos = n_demos.clamp(1, k.max(1));
    let len = k / n_demos;
    let first_traced = len.saturating_sub(window);
    let mut mem = e.clone();
    let mut ctrl = Ctrl::zeros(l, n_demos);
    let mut scratch = BuildScratch::new(l, k, n_demos);
    let mut tr = BuildTrace::empty(first_traced, len, 0, k);
    let mut prefix = None;
    // Whether the read controller has already stepped on frame t (run beside frame t − 1's
    // write controller).
    let mut read_done = false;
    with_pair(scratch.halves.split.is_some(), |pair| {
        for t in 0..len {
            for b in 0..n_demos {
                scratch.x.column_mut(b).copy_from(&e.column(b * len + t));
            }
            if t >= first_traced {
                if keep_prefix && t == first_traced && t > 0 {
                    prefix = Some(BuildPrefix {
                        mem: mem.clone(),
                        ctrl: ctrl.clone(),
                        first: first_traced,
                        len,
                    });
                }
                scratch.traced_step(module, &mem, &mut ctrl, &mut tr, pair);
            } else {
                if !read_done {
                    scratch.untraced_read(module, &mut ctrl);
                }
                // The next frame's read runs here too unless that frame is traced (its step
                // records its own read) — the prefix then holds the state entering it.
                let read_next = t + 1 < first_traced;
                if read_next {
                    for b in 0..n_demos {
                        scratch
                            .x_next
                            .column_mut(b)
                            .copy_from(&e.column(b * len + t + 1));
                    }
                }
                scratch.untraced_attend_and_write_ctrl(module, &mem, &mut ctrl, read_next, pair);
                read_done = read_next;
            }
            scratch.write(&mut mem, &ctrl, pair);
        }
    });
    (mem, tr, prefix)
}

/// Back-propagate dL/d(built memory) through the traced steps of a build into the global
/// module's read and write controllers (accumulated into their gradients). Returns dL/dE for
/// the expert embeddings (l × k_G): the inputs of the traced steps and, when the window covers
/// the whole build, the initial slot contents — for the caller to push into the encoder.
pub fn build_backward<T: Real>(
    module: &mut MemoryModule<T>,
    tr: &BuildTrace<T>,
    d_mem: &DMatrix<T>,
) -> DMatrix<T> {
    let Some(first) = tr.mems.first() else {
        return DMatrix::zeros(d_mem.nrows(), tr.width);
    };
    let (l, k) = first.shape();
    let mut de = DMatrix::zeros(l, tr.width);
    let n = tr.qs.first().map_or(0, |q| q.ncols());
    let one = T::c(1.0);
    let zero = T::c(0.0);
    let mut dm = d_mem.clone();
    let (mut dh_r, mut dc_r, mut dh_w, mut dc_w) = (
        DMatrix::zeros(l, n),
        DMatrix::zeros(l, n),
        DMatrix::zeros(l, n),
        DMatrix::zeros(l, n),
    );
    let mut wgt = DMatrix::zeros(k, n);
    let mut keep = vec![one; k];
    for t in (0..tr.mems.len()).rev() {
        let (mem, alpha, mw) = (&tr.mems[t], &tr.alphas[t], &tr.mws[t]);
        write_weights(alpha, &mut wgt, &mut keep);
        // M' = M diag(c) + m̀ Wᵀ
        let mut dmw = DMatrix::zeros(l, n);
        gemm(zero, &mut dmw, one, &dm, Tr::N, &wgt, Tr::N);
        let mut dw = DMatrix::zeros(k, n);
        gemm(zero, &mut dw, one, &dm, Tr::T, mw, Tr::N);
        let mut dalpha = DMatrix::zeros(k, n);
        let mut dm_prev = dm.clone();
        for j in 0..k {
            let dcj = dot(dm.column(j).as_slice(), mem.column(j).as_slice());
            dm_prev.column_mut(j).scale_mut(keep[j]);
            // dα_b = S_b (dW_b − G_b − dc·P_b): S suffix products of (1−α), P prefix
            // products, G_b = Σ_{b'<b} dW_b' α_b' Π_{b'<b''<b} (1−α_b'').
            let mut suffix = vec![one; n];
            for b in (0..n.saturating_sub(1)).rev() {
                suffix[b] = suffix[b + 1] * (one - alpha[(j, b + 1)]);
            }
            let (mut g, mut prefix) = (zero, one);
            for b in 0..n {
                let a = alpha[(j, b)];
                dalpha[(j, b)] = suffix[b] * (dw[(j, b)] - g - dcj * prefix);
                g = g * (one - a) + dw[(j, b)] * a;
                prefix *= one - a;
            }
        }
        dh_w += &dmw;
        let (dm_in, dhw, dcw) = module.write.step_backward(&tr.writes[t], &dh_w, &dc_w);
        dh_w = dhw;
        dc_w = dcw;
        let dq = attend_backward(
            mem,
            &tr.qs[t],
            alpha,
            &dm_in,
            Some(&dalpha),
            Some(&mut dm_prev),
        );
        dh_r += &dq;
        let (dx, dhr, dcr) = module.read.step_backward(&tr.reads[t], &dh_r, &dc_r);
        dh_r = dhr;
        dc_r = dcr;
        dm = dm_prev;
        let step = tr.first + t;
        for b in 0..n {
            let mut c = de.column_mut(b * tr.stride + step - tr.offset);
            c += dx.column(b);
        }
    }
    // A window over the whole build reaches its initial memory: the embeddings themselves.
    if tr.first == 0 && tr.offset == 0 && tr.width == k {
        de += &dm;
    }
    de
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;
    use crate::params::ModuleExt;

    fn rand(r: usize, c: usize, rng: &mut Rng) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.normal())
    }

    struct Setup {
        xs: Vec<DMatrix<f64>>,
        rs: Vec<DMatrix<f64>>,
        mems: Vec<DMatrix<f64>>,
        rfin: Vec<DMatrix<f64>>,
    }

    fn setup(l: usize, k: usize, b: usize, n: usize, rng: &mut Rng) -> Setup {
        Setup {
            xs: (0..n).map(|_| rand(l, b, rng)).collect(),
            rs: (0..n).map(|_| rand(l, b, rng)).collect(),
            mems: (0..b).map(|_| rand(l, k, rng)).collect(),
            rfin: (0..b).map(|_| rand(l, k, rng) * 0.3).collect(),
        }
    }

    fn loss_write(
        m: &MemoryModule<f64>,
        s: &Setup,
        xs: &[DMatrix<f64>],
        mems: Vec<DMatrix<f64>>,
    ) -> f64 {
        let (l, b) = (m.dim(), xs[0].ncols());
        let tr = m.forward_seq(xs, &Ctrl::zeros(l, b), MemMode::Write(mems), 1000);
        let mut loss: f64 = tr
            .outputs
            .iter()
            .zip(&s.rs)
            .map(|(o, r)| o.component_mul(r).sum())
            .sum();
        loss += tr
            .final_mems
            .iter()
            .zip(&s.rfin)
            .map(|(o, r)| o.component_mul(r).sum())
            .sum::<f64>();
        loss
    }

    #[test]
    fn write_mode_exact_bptt_matches_finite_differences() {
        let mut rng = Rng::new(51);
        let (l, k, b, n) = (4, 6, 2, 7);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let s = setup(l, k, b, n, &mut rng);
        let grad = |m: &mut MemoryModule<f64>| {
            let tr = m.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Write(s.mems.clone()), n);
            m.backward_seq(&tr, None, &s.rs, Some(&s.rfin), None)
        };
        let err = check_params(
            &module,
            |m| loss_write(m, &s, &s.xs, s.mems.clone()),
            |m| {
                grad(m);
            },
        );
        eprintln!("GRADCHECK memory (write mode, exact BPTT) params: {err:e}");
        assert!(err < 1e-6, "memory param grad rel err {err:e}");
        let mut m2 = module.clone();
        let g = grad(&mut m2);
        // inputs
        let flat: Vec<f64> = s.xs.iter().flat_map(|x| x.iter().copied()).collect();
        let num = numeric(&flat, 1e-5, |v| {
            let xs: Vec<_> = (0..n)
                .map(|t| DMatrix::from_column_slice(l, b, &v[t * l * b..(t + 1) * l * b]))
                .collect();
            loss_write(&module, &s, &xs, s.mems.clone())
        });
        let an: Vec<f64> = g.dxs.iter().flat_map(|x| x.iter().copied()).collect();
        let e_in = rel_err(&an, &num);
        // initial memory
        let flat: Vec<f64> = s.mems.iter().flat_map(|x| x.iter().copied()).collect();
        let num = numeric(&flat, 1e-5, |v| {
            let mems: Vec<_> = (0..b)
                .map(|i| DMatrix::from_column_slice(l, k, &v[i * l * k..(i + 1) * l * k]))
                .collect();
            loss_write(&module, &s, &s.xs, mems)
        });
        let an: Vec<f64> = g.dmem0.iter().flat_map(|x| x.iter().copied()).collect();
        let e_m0 = rel_err(&an, &num);
        eprintln!("GRADCHECK memory inputs: {e_in:e} initial memory: {e_m0:e}");
        assert!(
            e_in < 1e-6 && e_m0 < 1e-6,
            "memory input {e_in:e} init {e_m0:e}"
        );
    }

    /// Σ_t ⟨outputs_t, rs_t⟩: a loss whose gradient w.r.t. output t is rs_t.
    fn weighted_sum(outputs: &[DMatrix<f64>], rs: &[DMatrix<f64>]) -> f64 {
        outputs
            .iter()
            .zip(rs)
            .map(|(o, r)| o.component_mul(r).sum())
            .sum()
    }

    /// A module, inputs and a shared memory of 9 slots for 3 sequences of 6 steps (l = 4).
    fn shared_fixture(seed: u64) -> (MemoryModule<f64>, Setup, DMatrix<f64>) {
        let mut rng = Rng::new(seed);
        let (l, k, b, n) = (4, 9, 3, 6);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let s = setup(l, k, b, n, &mut rng);
        let gm = rand(l, k, &mut rng);
        (module, s, gm)
    }

    #[test]
    fn shared_mode_gradients_including_memory_content() {
        let (module, s, gm) = shared_fixture(52);
        let (l, k, b, n) = (4, 9, 3, 6);
        let loss = |m: &MemoryModule<f64>, gm: &DMatrix<f64>| {
            let tr = m.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Shared(gm), n);
            weighted_sum(&tr.outputs, &s.rs)
        };
        let err = check_params(
            &module,
            |m| loss(m, &gm),
            |m| {
                let tr = m.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Shared(&gm), n);
                m.backward_seq(&tr, Some(&gm), &s.rs, None, None);
            },
        );
        let mut m2 = module.clone();
        let tr = m2.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Shared(&gm), n);
        let mut dgm = DMatrix::zeros(l, k);
        m2.backward_seq(&tr, Some(&gm), &s.rs, None, Some(&mut dgm));
        let num = numeric(gm.as_slice(), 1e-5, |v| {
            loss(&module, &DMatrix::from_column_slice(l, k, v))
        });
        let e_gm = rel_err(dgm.as_slice(), &num);
        eprintln!("GRADCHECK memory (shared mode) params: {err:e} memory content: {e_gm:e}");
        assert!(
            err < 1e-6 && e_gm < 1e-6,
            "shared params {err:e} memory {e_gm:e}"
        );
    }

    /// A stateless read: step t's output is the one-step read of x_t alone (earlier inputs
    /// change nothing), unlike the recurrent read; its gradients (controllers, memory content,
    /// inputs) match finite differences although the caller asks for a window of n steps.
    #[test]
    fn stateless_shared_reads_depend_on_the_current_input_only() {
        let (module, s, gm) = shared_fixture(54);
        let (l, k, b, n) = (4, 9, 3, 6);
        let stateless = |m: &MemoryModule<f64>, xs: &[DMatrix<f64>], gm: &DMatrix<f64>| {
            m.forward_seq(xs, &Ctrl::zeros(l, b), MemMode::SharedStateless(gm), n)
        };
        let tr = stateless(&module, &s.xs, &gm);
        assert_eq!(tr.window, 1);
        let recurrent = module.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Shared(&gm), n);
        for t in 0..n {
            let alone =
                module.forward_seq(&s.xs[t..t + 1], &Ctrl::zeros(l, b), MemMode::Shared(&gm), 1);
            let err = (&tr.outputs[t] - &alone.outputs[0]).abs().max();
            assert!(err < 1e-14, "step {t}: {err:e}");
            let apart = (&tr.outputs[t] - &recurrent.outputs[t]).abs().max();
            assert_eq!(
                apart == 0.0,
                t == 0,
                "step {t}: recurrent and stateless {apart:e}"
            );
        }
        let loss = |m: &MemoryModule<f64>, xs: &[DMatrix<f64>], gm: &DMatrix<f64>| {
            weighted_sum(&stateless(m, xs, gm).outputs, &s.rs)
        };
        let err = check_params(
            &module,
            |m| loss(m, &s.xs, &gm),
            |m| {
                let tr = stateless(m, &s.xs, &gm);
                m.backward_seq(&tr, Some(&gm), &s.rs, None, None);
            },
        );
        let mut m2 = module.clone();
        let tr = stateless(&m2, &s.xs, &gm);
        let mut dgm = DMatrix::zeros(l, k);
        let g = m2.backward_seq(&tr, Some(&gm), &s.rs, None, Some(&mut dgm));
        let num = numeric(gm.as_slice(), 1e-5, |v| {
            loss(&module, &s.xs, &DMatrix::from_column_slice(l, k, v))
        });
        let e_gm = rel_err(dgm.as_slice(), &num);
        let flat: Vec<f64> = s.xs.iter().flat_map(|x| x.iter().copied()).collect();
        let num = numeric(&flat, 1e-5, |v| {
            let xs: Vec<_> = (0..n)
                .map(|t| DMatrix::from_column_slice(l, b, &v[t * l * b..(t + 1) * l * b]))
                .collect();
            loss(&module, &xs, &gm)
        });
        let an: Vec<f64> = g.dxs.iter().flat_map(|x| x.iter().copied()).collect();
        let e_in = rel_err(&an, &num);
        eprintln!(
            "GRADCHECK memory (stateless shared) params {err:e} memory {e_gm:e} inputs {e_in:e}"
        );
        assert!(
            err < 1e-6 && e_gm < 1e-6 && e_in < 1e-6,
            "stateless params {err:e} memory {e_gm:e} inputs {e_in:e}"
        );
    }

    /// Truncated BPTT equals the gradient of a loss in which the state entering each window is
    /// replaced by a constant: check against finite differences of exactly that surrogate.
    #[test]
    fn truncated_bptt_matches_detached_surrogate() {
        let mut rng = Rng::new(53);
        let (l, k, b, n, w) = (3, 8, 2, 9, 4);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let s = setup(l, k, b, n, &mut rng);
        // States at window starts from an exact forward with the *base* parameters.
        let base = module.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Write(s.mems.clone()), n);
        let surrogate = |m: &MemoryModule<f64>| {
            let mut loss = 0.0;
            let mut start = 0;
            while start < n {
                let end = (start + w).min(n);
                let (ctrl, mems) = if start == 0 {
                    (Ctrl::zeros(l, b), s.mems.clone())
                } else {
                    let pre = base_prefix(&module, &s, start);
                    (pre.ctrl, pre.final_mems)
                };
                let tr = m.forward_seq(&s.xs[start..end], &ctrl, MemMode::Write(mems), n);
                loss += tr
                    .outputs
                    .iter()
                    .zip(&s.rs[start..end])
                    .map(|(o, r)| o.component_mul(r).sum())
                    .sum::<f64>();
                start = end;
            }
            loss
        };
        let err = check_params(&module, surrogate, |m| {
            let tr = m.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Write(s.mems.clone()), w);
            m.backward_seq(&tr, None, &s.rs, None, None);
        });
        eprintln!("GRADCHECK memory truncated BPTT (W=4 of 9) vs detached surrogate: {err:e}");
        assert!(err < 1e-6, "truncated BPTT rel err {err:e}");
        // and it really differs from the exact gradient
        let mut a = module.clone();
        let tr = a.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Write(s.mems.clone()), n);
        a.backward_seq(&tr, None, &s.rs, None, None);
        let mut c = module.clone();
        let tr = c.forward_seq(&s.xs, &Ctrl::zeros(l, b), MemMode::Write(s.mems.clone()), w);
        c.backward_seq(&tr, None, &s.rs, None, None);
        let diff: f64 = a
            .flat_grad()
            .iter()
            .zip(c.flat_grad())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(diff > 1e-6, "truncation had no effect");
        let _ = base;
    }

    fn base_prefix(m: &MemoryModule<f64>, s: &Setup, t: usize) -> MemTrace<f64> {
        let (l, b) = (m.dim(), s.xs[0].ncols());
        m.forward_seq(
            &s.xs[..t],
            &Ctrl::zeros(l, b),
            MemMode::Write(s.mems.clone()),
            t,
        )
    }

    #[test]
    fn lockstep_build_equals_sequential_writes_for_one_demo_and_composes_exactly() {
        let mut rng = Rng::new(54);
        let (l, k) = (4, 12);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let e = rand(l, k, &mut rng);
        // one demo: the build is the plain write-mode forward over the frames, starting at e
        let built = build_global(&module, &e, 1);
        let xs: Vec<_> = (0..k).map(|j| e.columns(j, 1).into_owned()).collect();
        let tr = module.forward_seq(&xs, &Ctrl::zeros(l, 1), MemMode::Write(vec![e.clone()]), k);
        let err = (&built - &tr.final_mems[0]).abs().max();
        assert!(err < 1e-12, "build vs sequential {err}");
        // several demos: compare the composed write with applying writes one by one
        let built3 = build_global(&module, &e, 3);
        assert!(built3.iter().all(|v| v.is_finite()));
        let mut alpha = DMatrix::zeros(k, 3);
        let mut mm = DMatrix::zeros(l, 3);
        let mut ctrl = Ctrl::zeros(l, 3);
        let mut mem = e.clone();
        for t in 0..4 {
            let x = DMatrix::from_fn(l, 3, |i, bb| e[(i, bb * 4 + t)]);
            let (h, c, _) = module.read.step(&x, &ctrl.h_r, &ctrl.c_r);
            ctrl.h_r = h;
            ctrl.c_r = c;
            attend_into(&mem, &ctrl.h_r, &mut alpha, &mut mm);
            let (h, c, _) = module.write.step(&mm, &ctrl.h_w, &ctrl.c_w);
            ctrl.h_w = h;
            ctrl.c_w = c;
            for bb in 0..3 {
                slot_write(mem.as_mut_slice(), l, col(&alpha, bb), col(&ctrl.h_w, bb));
            }
        }
        let err = (&built3 - &mem).abs().max();
        assert!(err < 1e-12, "composed lockstep writes vs one-by-one {err}");
        assert_eq!(module.num_params(), 2 * (4 * l * l * 2 + 4 * l));
    }

    #[test]
    fn build_gradient_matches_finite_differences() {
        let mut rng = Rng::new(55);
        let (l, n, len) = (3, 2, 4);
        let k = n * len;
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let e = rand(l, k, &mut rng);
        let r = rand(l, k, &mut rng);
        // full window: exact gradient of Σ R ⊙ M_built w.r.t. both controllers
        let err = check_params(
            &module,
            |m| build_global(m, &e, n).component_mul(&r).sum(),
            |m| {
                let (_, tr) = build_global_traced(m, &e, n, len);
                let _ = build_backward(m, &tr, &r);
            },
        );
        eprintln!("GRADCHECK global build (lockstep composed writes, full window): {err:e}");
        assert!(err < 1e-6, "build grad rel err {err:e}");
        let (built, tr) = build_global_traced(&module, &e, n, 2);
        assert_eq!(tr.window(), 2);
        assert!((&built - build_global(&module, &e, n)).abs().max() < 1e-14);
    }

    #[test]
    fn memory_tangents_match_directional_differences() {
        let mut rng = Rng::new(56);
        let (l, k, b, n) = (3, 5, 2, 6);
        let module = MemoryModule::<f64>::new(l, &mut rng);
        let s = setup(l, k, b, n, &mut rng);
        let gm = rand(l, k, &mut rng);
        let dxs: Vec<_> = (0..n).map(|_| rand(l, b, &mut rng)).collect();
        let v: Vec<f64> = (0..module.num_params()).map(|_| rng.normal()).collect();
        let dmem0 = rand(l, k, &mut rng);
        let shapes = module.param_shapes();
        let mut off = 0;
        let tp: Vec<DMatrix<f64>> = shapes
            .iter()
            .map(|(_, (r, c))| {
                let m = DMatrix::from_column_slice(*r, *c, &v[off..off + r * c]);
                off += r * c;
                m
            })
            .collect();
        let eps = 1e-6;
        let theta = module.flat_params();
        let shifted = |sgn: f64, shared: bool| {
            let mut m = module.clone();
            let t: Vec<f64> = theta
                .iter()
                .zip(&v)
                .map(|(a, b)| a + sgn * eps * b)
                .collect();
            m.set_flat_params(&t).expect("len");
            let xs: Vec<_> =
                s.xs.iter()
                    .zip(&dxs)
                    .map(|(x, d)| x + d * (sgn * eps))
                    .collect();
            let mode = if shared {
                MemMode::Shared(&gm)
            } else {
                MemMode::Write(s.mems.iter().map(|mm| mm + &dmem0 * (sgn * eps)).collect())
            };
            m.forward_seq(&xs, &Ctrl::zeros(l, b), mode, n).outputs
        };
        for shared in [false, true] {
            let mode = if shared {
                MemMode::Shared(&gm)
            } else {
                MemMode::Write(s.mems.clone())
            };
            let tr = module.forward_seq(&s.xs, &Ctrl::zeros(l, b), mode, n);
            let jv = module.jvp_seq(
                &tr,
                shared.then_some(&gm),
                &dxs,
                &tp,
                (!shared).then_some(&dmem0),
            );
            let (p, m) = (shifted(1.0, shared), shifted(-1.0, shared));
            let an: Vec<f64> = jv.iter().flat_map(|x| x.iter().copied()).collect();
            let fd: Vec<f64> = p
                .iter()
                .zip(&m)
                .flat_map(|(a, c)| ((a - c) / (2.0 * eps)).iter().copied().collect::<Vec<_>>())
                .collect();
            let err = rel_err(&an, &fd);
            eprintln!("TANGENT memory (shared={shared}): {err:e}");
            assert!(
                err < 1e-7,
                "memory tangent (shared={shared}) rel err {err:e}"
            );
        }
    }

    /// The build step shared by two threads has the serial step's bits: the built memory and
    /// every traced α, in f64 and f32, over slot counts that split at and off a multiple of 8,
    /// widths with and without a split read, and one to five demos.
    #[test]
    fn a_build_shared_by_two_threads_has_the_bits_of_the_serial_build() {
        fn both<T: Real>(l: usize, k: usize, n: usize, seed: u64) {
            let mut rng = Rng::new(seed);
            let module = MemoryModule::<T>::new(l, &mut rng);
            let e = DMatrix::from_fn(l, k, |_, _| T::c(rng.normal()));
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool");
                pool.install(|| build_global_traced(&module, &e, n, 3))
            };
            let ((serial, st), (shared, pt)) = (on(1), on(2));
            let bits = |m: &DMatrix<T>| m.iter().map(|v| v.f().to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&serial), bits(&shared), "memory, l={l} k={k} n={n}");
            assert_eq!(st.alphas.len(), pt.alphas.len());
            for (a, b) in st.alphas.iter().zip(&pt.alphas) {
                assert_eq!(bits(a), bits(b), "alpha, l={l} k={k} n={n}");
            }
        }
        for (i, &(l, k, n)) in [
            (64, 2000, 4),
            (64, 1000, 1),
            (8, 1200, 3),
            (24, 1030, 5),
            (72, 515, 5),
            (13, 777, 2),
            // wider lockstep batches: matrixmultiply's products, split the same way
            (45, 777, 8),
            (64, 1030, 12),
            (72, 1200, 24),
        ]
        .iter()
        .enumerate()
        {
            both::<f64>(l, k, n, 90 + i as u64);
            both::<f32>(l, k, n, 190 + i as u64);
        }
        // the split really runs where the thin kernels exist
        let shared = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("pool")
            .install(|| {
                [(64, 2000, 4), (256, 25_000, 50)]
                    .map(|(l, k, n)| BuildHalves::<f64>::new(l, k, n).split)
            });
        for split in shared {
            assert_eq!(split.is_some(), crate::thin_gemm::available());
        }
    }

    /// A build continued from its own prefix is the build: the same memory bits and the same
    /// dL/dE on the window's columns (in the compact layout), at the quick shape and a small
    /// one, in f64 and f32; continued by other controllers it differs. A wrong window column
    /// or a prefix taken one step late fails it.
    #[test]
    fn a_build_continued_from_its_own_prefix_is_the_build() {
        fn case<T: Real>(l: usize, n: usize, len: usize, window: usize, seed: u64) {
            let mut rng = Rng::new(seed);
            let module = MemoryModule::<T>::new(l, &mut rng);
            let k = n * len;
            let e = DMatrix::from_fn(l, k, |_, _| T::c(rng.normal()));
            let d_mem = DMatrix::from_fn(l, k, |_, _| T::c(rng.normal()));
            let bits = |m: &DMatrix<T>| m.iter().map(|v| v.f().to_bits()).collect::<Vec<_>>();
            let (whole, wt) = build_global_traced(&module, &e, n, window);
            let (kept, kt, prefix) = build_global_traced_with_prefix(&module, &e, n, window);
            assert_eq!(
                bits(&whole),
                bits(&kept),
                "keeping the prefix moves nothing"
            );
            assert_eq!(wt.window(), kt.window());
            let prefix = prefix.expect("a window shorter than the build leaves a prefix");
            assert_eq!(
                (prefix.first(), prefix.frames_per_demo(), prefix.demos()),
                (len - window, len, n)
            );
            let w = window;
            let cols: Vec<usize> = (0..n)
                .flat_map(|b| (len - w..len).map(move |t| b * len + t))
                .collect();
            let e_window = e.select_columns(cols.iter());
            let (cont, ct) = build_from_prefix_traced(&module, &prefix, &e_window);
            assert_eq!(bits(&whole), bits(&cont), "l={l} n={n} len={len} w={w}");
            let mut m1 = module.clone();
            let full_de = build_backward(&mut m1, &wt, &d_mem);
            let mut m2 = module.clone();
            let window_de = build_backward(&mut m2, &ct, &d_mem);
            assert_eq!(window_de.shape(), (l, n * w));
            assert_eq!(
                bits(&full_de.select_columns(cols.iter())),
                bits(&window_de),
                "dL/dE on the window"
            );
            // the untraced columns get nothing in the whole build either
            let rest: f64 = (0..k)
                .filter(|c| !cols.contains(c))
                .map(|c| full_de.column(c).iter().map(|v| v.f().abs()).sum::<f64>())
                .sum();
            assert_eq!(rest, 0.0);
            let g = |m: &MemoryModule<T>| {
                let mut out = Vec::new();
                crate::params::Module::visit(m, &mut |_, p: &crate::params::Param<T>| {
                    out.extend(p.grad.iter().map(|v| v.f().to_bits()))
                });
                out
            };
            assert_eq!(g(&m1), g(&m2), "controller gradients");
            let mut other = MemoryModule::<T>::new(l, &mut Rng::new(seed + 1));
            let (moved, _) = build_from_prefix_traced(&other, &prefix, &e_window);
            assert_ne!(
                bits(&whole),
                bits(&moved),
                "other controllers write otherwise"
            );
            other.zero_grad();
        }
        case::<f64>(64, 4, 500, 8, 11);
        case::<f32>(64, 4, 500, 8, 12);
        case::<f64>(6, 2, 5, 2, 13);
        case::<f64>(9, 3, 7, 6, 14);
        // a window over the whole build leaves no prefix
        let mut rng = Rng::new(15);
        let module = MemoryModule::<f64>::new(6, &mut rng);
        let e = DMatrix::from_fn(6, 6, |_, _| rng.normal());
        assert!(
            build_global_traced_with_prefix(&module, &e, 2, 3)
                .2
                .is_none()
        );
    }
}

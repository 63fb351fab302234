//! LSTM and GRU cells, one time step at a time over a batch (hidden × batch), with step-wise
//! backward so callers can run back-propagation through time over any window.

use crate::linalg::{Tr, add_col_bias, add_row_sums, gemm};
use crate::params::{Module, Param, randn};
use crate::real::{Real, sigmoid};
use crate::rng::Rng;
use nalgebra::DMatrix;

/// LSTM cell (paper Eqs. 10–15). Gate rows are stacked `[i; f; g; o]` in `wx` (4h × in),
/// `wh` (4h × h) and `b` (4h × 1). The forget bias starts at 1 so early memories persist.
#[derive(Clone, Debug)]
pub struct Lstm<T: Real> {
    /// Input weights.
    pub wx: Param<T>,
    /// Recurrent weights.
    pub wh: Param<T>,
    /// Bias.
    pub b: Param<T>,
}

/// What one step needs for its backward pass.
#[derive(Clone, Debug)]
pub struct LstmCache<T: Real> {
    x: DMatrix<T>,
    h_prev: DMatrix<T>,
    c_prev: DMatrix<T>,
    /// Post-activation gates [i; f; g; o].
    gates: DMatrix<T>,
    tanh_c: DMatrix<T>,
}

impl<T: Real> Lstm<T> {
    /// Seeded init: weights N(0, 1/(in+h)), forget bias 1.
    pub fn new(inp: usize, hidden: usize, rng: &mut Rng) -> Self {
        let std = 1.0 / ((inp + hidden).max(1) as f64).sqrt();
        let mut b = Param::zeros(4 * hidden, 1);
        for r in hidden..2 * hidden {
            b.value[(r, 0)] = T::c(1.0);
        }
        Lstm {
            wx: Param::new(randn(4 * hidden, inp, std, rng)),
            wh: Param::new(randn(4 * hidden, hidden, std, rng)),
            b,
        }
    }
    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.wh.value.ncols()
    }
    /// Input width.
    pub fn inp(&self) -> usize {
        self.wx.value.ncols()
    }

    /// Pre-activations into `z` (4h × batch), then gates in place and the new (h, c) in place.
    /// Allocation-free: used for acting and inside the cached step.
    pub fn step_inplace(
        &self,
        x: &DMatrix<T>,
        h: &mut DMatrix<T>,
        c: &mut DMatrix<T>,
        z: &mut DMatrix<T>,
        tanh_c: &mut DMatrix<T>,
    ) {
        gemm(T::c(0.0), z, T::c(1.0), &self.wx.value, Tr::N, x, Tr::N);
        add_col_bias(z, &self.b.value);
        self.finish_step(h, c, z, tanh_c);
    }

    /// `W_x X + b` for many steps at once (4h × N): the input projection of a sequence whose
    /// inputs are known up front, as one gemm instead of one per step.
    pub fn input_proj(&self, x_all: &DMatrix<T>) -> DMatrix<T> {
        let mut z = DMatrix::zeros(4 * self.hidden(), x_all.ncols());
        gemm(
            T::c(0.0),
            &mut z,
            T::c(1.0),
            &self.wx.value,
            Tr::N,
            x_all,
            Tr::N,
        );
        add_col_bias(&mut z, &self.b.value);
        z
    }

    /// A cached step whose input projection `zx = W_x x + b` was precomputed
    /// ([`Lstm::input_proj`]); identical to [`Lstm::step`].
    pub fn step_pre(
        &self,
        zx: DMatrix<T>,
        x: &DMatrix<T>,
        h: &DMatrix<T>,
        c: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, LstmCache<T>) {
        let mut z = zx;
        let mut hn = h.clone();
        let mut cn = c.clone();
        let mut tanh_c = DMatrix::zeros(self.hidden(), h.ncols());
        self.finish_step(&mut hn, &mut cn, &mut z, &mut tanh_c);
        (
            hn,
            cn,
            LstmCache {
                x: x.clone(),
                h_prev: h.clone(),
                c_prev: c.clone(),
                gates: z,
                tanh_c,
            },
        )
    }

    /// z += W_h h, then the gates and the new (h, c) in place.
    fn finish_step(
        &self,
        h: &mut DMatrix<T>,
        c: &mut DMatrix<T>,
        z: &mut DMatrix<T>,
        tanh_c: &mut DMatrix<T>,
    ) {
        let hd = self.hidden();
        gemm(T::c(1.0), z, T::c(1.0), &self.wh.value, Tr::N, h, Tr::N);
        let bsz = h.ncols();
        for col in 0..bsz {
            let zc = &mut z.as_mut_slice()[col * 4 * hd..(col + 1) * 4 * hd];
            let cc = &mut c.as_mut_slice()[col * hd..(col + 1) * hd];
            let hc = &mut h.as_mut_slice()[col * hd..(col + 1) * hd];
            let tc = &mut tanh_c.as_mut_slice()[col * hd..(col + 1) * hd];
            for k in 0..hd {
                let i = sigmoid(zc[k]);
                let f = sigmoid(zc[hd + k]);
                let g = zc[2 * hd + k].tanh();
                let o = sigmoid(zc[3 * hd + k]);
                zc[k] = i;
                zc[hd + k] = f;
                zc[2 * hd + k] = g;
                zc[3 * hd + k] = o;
                cc[k] = f * cc[k] + i * g;
                tc[k] = cc[k].tanh();
                hc[k] = o * tc[k];
            }
        }
    }

    /// One step with a cache; returns (h', c').
    pub fn step(
        &self,
        x: &DMatrix<T>,
        h: &DMatrix<T>,
        c: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, LstmCache<T>) {
        let (hd, bsz) = (self.hidden(), x.ncols());
        let mut hn = h.clone();
        let mut cn = c.clone();
        let mut z = DMatrix::zeros(4 * hd, bsz);
        let mut tanh_c = DMatrix::zeros(hd, bsz);
        self.step_inplace(x, &mut hn, &mut cn, &mut z, &mut tanh_c);
        let cache = LstmCache {
            x: x.clone(),
            h_prev: h.clone(),
            c_prev: c.clone(),
            gates: z,
            tanh_c,
        };
        (hn, cn, cache)
    }

    /// Backward of one step given dL/dh' and dL/dc' (from the output and the future).
    /// Accumulates parameter gradients; returns (dx, dh_prev, dc_prev).
    pub fn step_backward(
        &mut self,
        cache: &LstmCache<T>,
        dh: &DMatrix<T>,
        dc: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, DMatrix<T>) {
        let (dz, dh_prev, dc_prev) = self.step_backward_gates(cache, dh, dc);
        self.accumulate_grads(&[cache], &[&dz]);
        (self.input_grad(&dz), dh_prev, dc_prev)
    }

    /// The sequential part of a step's backward: gate pre-activation gradients dz (4h × B) and
    /// (dh_prev, dc_prev). Weight gradients ([`Lstm::accumulate_grads`]) and the input
    /// gradient ([`Lstm::input_grad`]) can then be batched over all steps of a window, turning
    /// T rank-B updates into one gemm.
    pub fn step_backward_gates(
        &self,
        cache: &LstmCache<T>,
        dh: &DMatrix<T>,
        dc: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, DMatrix<T>) {
        let (hd, bsz) = (self.hidden(), dh.ncols());
        let one = T::c(1.0);
        let mut dz = DMatrix::zeros(4 * hd, bsz);
        let mut dc_prev = DMatrix::zeros(hd, bsz);
        for col in 0..bsz {
            let g = &cache.gates.as_slice()[col * 4 * hd..(col + 1) * 4 * hd];
            let dzc = &mut dz.as_mut_slice()[col * 4 * hd..(col + 1) * 4 * hd];
            for k in 0..hd {
                let idx = k + col * hd;
                let (i, f, gg, o) = (g[k], g[hd + k], g[2 * hd + k], g[3 * hd + k]);
                let tc = cache.tanh_c[idx];
                let dhk = dh[idx];
                let dck = dc[idx] + dhk * o * (one - tc * tc);
                dzc[k] = dck * gg * i * (one - i);
                dzc[hd + k] = dck * cache.c_prev[idx] * f * (one - f);
                dzc[2 * hd + k] = dck * i * (one - gg * gg);
                dzc[3 * hd + k] = dhk * tc * o * (one - o);
                dc_prev[idx] = dck * f;
            }
        }
        let mut dh_prev = DMatrix::zeros(hd, bsz);
        gemm(
            T::c(0.0),
            &mut dh_prev,
            one,
            &self.wh.value,
            Tr::T,
            &dz,
            Tr::N,
        );
        (dz, dh_prev, dc_prev)
    }

    /// dx = W_xᵀ dz (works on one step or on many steps' dz side by side).
    pub fn input_grad(&self, dz: &DMatrix<T>) -> DMatrix<T> {
        let mut dx = DMatrix::zeros(self.inp(), dz.ncols());
        gemm(
            T::c(0.0),
            &mut dx,
            T::c(1.0),
            &self.wx.value,
            Tr::T,
            dz,
            Tr::N,
        );
        dx
    }

    /// dW_x += Σ dz xᵀ, dW_h += Σ dz h_prevᵀ, db += Σ dz over the given steps, as one gemm each.
    pub fn accumulate_grads(&mut self, caches: &[&LstmCache<T>], dzs: &[&DMatrix<T>]) {
        let one = T::c(1.0);
        if caches.len() == 1 {
            gemm(
                one,
                &mut self.wx.grad,
                one,
                dzs[0],
                Tr::N,
                &caches[0].x,
                Tr::T,
            );
            gemm(
                one,
                &mut self.wh.grad,
                one,
                dzs[0],
                Tr::N,
                &caches[0].h_prev,
                Tr::T,
            );
            add_row_sums(dzs[0], &mut self.b.grad);
            return;
        }
        let dz = hcat(dzs);
        let x = hcat(&caches.iter().map(|c| &c.x).collect::<Vec<_>>());
        let h = hcat(&caches.iter().map(|c| &c.h_prev).collect::<Vec<_>>());
        gemm(one, &mut self.wx.grad, one, &dz, Tr::N, &x, Tr::T);
        gemm(one, &mut self.wh.grad, one, &dz, Tr::N, &h, Tr::T);
        add_row_sums(&dz, &mut self.b.grad);
    }
}

impl<T: Real> Lstm<T> {
    /// Forward-mode tangent of a cached step: given tangents of the input (None = constant),
    /// of (h_prev, c_prev) and of the parameters `[Ẇx, Ẇh, ḃ]`, returns (ḣ', ċ').
    pub fn step_jvp(
        &self,
        cache: &LstmCache<T>,
        dx: Option<&DMatrix<T>>,
        dh: &DMatrix<T>,
        dc: &DMatrix<T>,
        tp: &[DMatrix<T>],
    ) -> (DMatrix<T>, DMatrix<T>) {
        let (hd, bsz) = (self.hidden(), dh.ncols());
        let one = T::c(1.0);
        let mut dz = DMatrix::zeros(4 * hd, bsz);
        gemm(T::c(0.0), &mut dz, one, &tp[0], Tr::N, &cache.x, Tr::N);
        if let Some(dx) = dx {
            gemm(one, &mut dz, one, &self.wx.value, Tr::N, dx, Tr::N);
        }
        gemm(one, &mut dz, one, &tp[1], Tr::N, &cache.h_prev, Tr::N);
        gemm(one, &mut dz, one, &self.wh.value, Tr::N, dh, Tr::N);
        add_col_bias(&mut dz, &tp[2]);
        let mut dh_n = DMatrix::zeros(hd, bsz);
        let mut dc_n = DMatrix::zeros(hd, bsz);
        for col in 0..bsz {
            let g = &cache.gates.as_slice()[col * 4 * hd..(col + 1) * 4 * hd];
            let z = &dz.as_slice()[col * 4 * hd..(col + 1) * 4 * hd];
            for k in 0..hd {
                let idx = k + col * hd;
                let (i, f, gg, o) = (g[k], g[hd + k], g[2 * hd + k], g[3 * hd + k]);
                let di = i * (one - i) * z[k];
                let df = f * (one - f) * z[hd + k];
                let dg = (one - gg * gg) * z[2 * hd + k];
                let d_o = o * (one - o) * z[3 * hd + k];
                let tc = cache.tanh_c[idx];
                let dcn = df * cache.c_prev[idx] + f * dc[idx] + di * gg + i * dg;
                dc_n[idx] = dcn;
                dh_n[idx] = d_o * tc + o * (one - tc * tc) * dcn;
            }
        }
        (dh_n, dc_n)
    }
}

impl<T: Real> Gru<T> {
    /// Forward-mode tangent of a cached step (parameter tangents `[Ẇx, Ẇh, ḃx, ḃh]`); returns ḣ'.
    pub fn step_jvp(
        &self,
        cache: &GruCache<T>,
        dx: Option<&DMatrix<T>>,
        dh: &DMatrix<T>,
        tp: &[DMatrix<T>],
    ) -> DMatrix<T> {
        let (hd, bsz) = (self.hidden(), dh.ncols());
        let one = T::c(1.0);
        let mut dax = DMatrix::zeros(3 * hd, bsz);
        gemm(T::c(0.0), &mut dax, one, &tp[0], Tr::N, &cache.x, Tr::N);
        if let Some(dx) = dx {
            gemm(one, &mut dax, one, &self.wx.value, Tr::N, dx, Tr::N);
        }
        add_col_bias(&mut dax, &tp[2]);
        let mut dah = DMatrix::zeros(3 * hd, bsz);
        gemm(
            T::c(0.0),
            &mut dah,
            one,
            &tp[1],
            Tr::N,
            &cache.h_prev,
            Tr::N,
        );
        gemm(one, &mut dah, one, &self.wh.value, Tr::N, dh, Tr::N);
        add_col_bias(&mut dah, &tp[3]);
        let mut out = DMatrix::zeros(hd, bsz);
        for col in 0..bsz {
            let g = &cache.gates.as_slice()[col * 3 * hd..(col + 1) * 3 * hd];
            let o = col * 3 * hd;
            for k in 0..hd {
                let idx = k + col * hd;
                let (z, r, n) = (g[k], g[hd + k], g[2 * hd + k]);
                let dz = z * (one - z) * (dax[o + k] + dah[o + k]);
                let dr = r * (one - r) * (dax[o + hd + k] + dah[o + hd + k]);
                let dn = (one - n * n)
                    * (dax[o + 2 * hd + k] + dr * cache.hn[idx] + r * dah[o + 2 * hd + k]);
                out[idx] = -dz * n + (one - z) * dn + dz * cache.h_prev[idx] + z * dh[idx];
            }
        }
        out
    }
}

/// Concatenate matrices with equal row counts side by side.
pub fn hcat<T: Real>(parts: &[&DMatrix<T>]) -> DMatrix<T> {
    let r = parts.first().map_or(0, |p| p.nrows());
    let n: usize = parts.iter().map(|p| p.ncols()).sum();
    let mut out = DMatrix::zeros(r, n);
    let mut c0 = 0;
    for p in parts {
        out.columns_mut(c0, p.ncols()).copy_from(*p);
        c0 += p.ncols();
    }
    out
}

impl<T: Real> Module<T> for Lstm<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        f("wx", &self.wx);
        f("wh", &self.wh);
        f("b", &self.b);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        f("wx", &mut self.wx);
        f("wh", &mut self.wh);
        f("b", &mut self.b);
    }
}

/// GRU cell (PyTorch convention): z = σ(·), r = σ(·), n = tanh(W_n x + b_n + r ⊙ (U_n h + c_n)),
/// h' = (1 − z) ⊙ n + z ⊙ h. Rows stacked `[z; r; n]`.
#[derive(Clone, Debug)]
pub struct Gru<T: Real> {
    /// Input weights (3h × in).
    pub wx: Param<T>,
    /// Recurrent weights (3h × h).
    pub wh: Param<T>,
    /// Input bias (3h × 1).
    pub bx: Param<T>,
    /// Recurrent bias (3h × 1).
    pub bh: Param<T>,
}

/// Cache of one GRU step.
#[derive(Clone, Debug)]
pub struct GruCache<T: Real> {
    x: DMatrix<T>,
    h_prev: DMatrix<T>,
    /// [z; r; n] post-activation.
    gates: DMatrix<T>,
    /// U_n h + c_n (needed for dr).
    hn: DMatrix<T>,
}

impl<T: Real> Gru<T> {
    /// Seeded init.
    pub fn new(inp: usize, hidden: usize, rng: &mut Rng) -> Self {
        let std = 1.0 / ((inp + hidden).max(1) as f64).sqrt();
        Gru {
            wx: Param::new(randn(3 * hidden, inp, std, rng)),
            wh: Param::new(randn(3 * hidden, hidden, std, rng)),
            bx: Param::zeros(3 * hidden, 1),
            bh: Param::zeros(3 * hidden, 1),
        }
    }
    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.wh.value.ncols()
    }
    /// Allocation-free step: `ax` (3h × B) and `ah` (3h × B) are scratch; h is updated in place.
    /// On return `ax` holds [z; r; n] and `ah` holds the recurrent pre-activations.
    pub fn step_inplace(
        &self,
        x: &DMatrix<T>,
        h: &mut DMatrix<T>,
        ax: &mut DMatrix<T>,
        ah: &mut DMatrix<T>,
    ) {
        gemm(T::c(0.0), ax, T::c(1.0), &self.wx.value, Tr::N, x, Tr::N);
        add_col_bias(ax, &self.bx.value);
        self.finish_step(h, ax, ah);
    }

    /// `W_x X + b_x` for many steps at once (3h × N).
    pub fn input_proj(&self, x_all: &DMatrix<T>) -> DMatrix<T> {
        let mut a = DMatrix::zeros(3 * self.hidden(), x_all.ncols());
        gemm(
            T::c(0.0),
            &mut a,
            T::c(1.0),
            &self.wx.value,
            Tr::N,
            x_all,
            Tr::N,
        );
        add_col_bias(&mut a, &self.bx.value);
        a
    }

    fn finish_step(&self, h: &mut DMatrix<T>, ax: &mut DMatrix<T>, ah: &mut DMatrix<T>) {
        let hd = self.hidden();
        gemm(T::c(0.0), ah, T::c(1.0), &self.wh.value, Tr::N, h, Tr::N);
        add_col_bias(ah, &self.bh.value);
        let one = T::c(1.0);
        for col in 0..h.ncols() {
            let a = &mut ax.as_mut_slice()[col * 3 * hd..(col + 1) * 3 * hd];
            let u = &ah.as_slice()[col * 3 * hd..(col + 1) * 3 * hd];
            let hc = &mut h.as_mut_slice()[col * hd..(col + 1) * hd];
            for k in 0..hd {
                let z = sigmoid(a[k] + u[k]);
                let r = sigmoid(a[hd + k] + u[hd + k]);
                let n = (a[2 * hd + k] + r * u[2 * hd + k]).tanh();
                a[k] = z;
                a[hd + k] = r;
                a[2 * hd + k] = n;
                hc[k] = (one - z) * n + z * hc[k];
            }
        }
    }

    /// One step with a cache.
    pub fn step(&self, x: &DMatrix<T>, h: &DMatrix<T>) -> (DMatrix<T>, GruCache<T>) {
        let mut ax = DMatrix::zeros(3 * self.hidden(), x.ncols());
        gemm(
            T::c(0.0),
            &mut ax,
            T::c(1.0),
            &self.wx.value,
            Tr::N,
            x,
            Tr::N,
        );
        add_col_bias(&mut ax, &self.bx.value);
        self.step_pre(ax, x, h)
    }

    /// A cached step whose input projection `W_x x + b_x` was precomputed ([`Gru::input_proj`]).
    pub fn step_pre(
        &self,
        ax: DMatrix<T>,
        x: &DMatrix<T>,
        h: &DMatrix<T>,
    ) -> (DMatrix<T>, GruCache<T>) {
        let hd = self.hidden();
        let mut ax = ax;
        let mut hn = h.clone();
        let mut ah = DMatrix::zeros(3 * hd, h.ncols());
        self.finish_step(&mut hn, &mut ax, &mut ah);
        let un = ah.rows(2 * hd, hd).into_owned();
        (
            hn,
            GruCache {
                x: x.clone(),
                h_prev: h.clone(),
                gates: ax,
                hn: un,
            },
        )
    }

    /// Backward of one step; returns (dx, dh_prev).
    pub fn step_backward(
        &mut self,
        cache: &GruCache<T>,
        dh: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>) {
        let (dax, dah, dh_prev) = self.step_backward_gates(cache, dh);
        self.accumulate_grads(&[cache], &[&dax], &[&dah]);
        (self.input_grad(&dax), dh_prev)
    }

    /// Sequential part of a step's backward: (dax, dah, dh_prev); weight and input gradients
    /// can be batched over the window with [`Gru::accumulate_grads`] / [`Gru::input_grad`].
    pub fn step_backward_gates(
        &self,
        cache: &GruCache<T>,
        dh: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, DMatrix<T>) {
        let (hd, bsz) = (self.hidden(), dh.ncols());
        let one = T::c(1.0);
        let mut dax = DMatrix::zeros(3 * hd, bsz);
        let mut dah = DMatrix::zeros(3 * hd, bsz);
        let mut dh_prev = DMatrix::zeros(hd, bsz);
        for col in 0..bsz {
            let g = &cache.gates.as_slice()[col * 3 * hd..(col + 1) * 3 * hd];
            for k in 0..hd {
                let idx = k + col * hd;
                let (z, r, n) = (g[k], g[hd + k], g[2 * hd + k]);
                let d = dh[idx];
                let hp = cache.h_prev[idx];
                let dn = d * (one - z) * (one - n * n);
                let dz = d * (hp - n) * z * (one - z);
                let dr = dn * cache.hn[idx] * r * (one - r);
                let o = col * 3 * hd;
                dax[o + k] = dz;
                dax[o + hd + k] = dr;
                dax[o + 2 * hd + k] = dn;
                dah[o + k] = dz;
                dah[o + hd + k] = dr;
                dah[o + 2 * hd + k] = dn * r;
                dh_prev[idx] = d * z;
            }
        }
        gemm(one, &mut dh_prev, one, &self.wh.value, Tr::T, &dah, Tr::N);
        (dax, dah, dh_prev)
    }

    /// dx = W_xᵀ dax (one or many steps side by side).
    pub fn input_grad(&self, dax: &DMatrix<T>) -> DMatrix<T> {
        let mut dx = DMatrix::zeros(self.wx.value.ncols(), dax.ncols());
        gemm(
            T::c(0.0),
            &mut dx,
            T::c(1.0),
            &self.wx.value,
            Tr::T,
            dax,
            Tr::N,
        );
        dx
    }

    /// Weight and bias gradients of many steps as one gemm each.
    pub fn accumulate_grads(
        &mut self,
        caches: &[&GruCache<T>],
        daxs: &[&DMatrix<T>],
        dahs: &[&DMatrix<T>],
    ) {
        let one = T::c(1.0);
        let dax = hcat(daxs);
        let dah = hcat(dahs);
        let x = hcat(&caches.iter().map(|c| &c.x).collect::<Vec<_>>());
        let h = hcat(&caches.iter().map(|c| &c.h_prev).collect::<Vec<_>>());
        gemm(one, &mut self.wx.grad, one, &dax, Tr::N, &x, Tr::T);
        gemm(one, &mut self.wh.grad, one, &dah, Tr::N, &h, Tr::T);
        add_row_sums(&dax, &mut self.bx.grad);
        add_row_sums(&dah, &mut self.bh.grad);
    }
}

impl<T: Real> Module<T> for Gru<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        f("wx", &self.wx);
        f("wh", &self.wh);
        f("bx", &self.bx);
        f("bh", &self.bh);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        f("wx", &mut self.wx);
        f("wh", &mut self.wh);
        f("bx", &mut self.bx);
        f("bh", &mut self.bh);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;

    fn rand(r: usize, c: usize, rng: &mut Rng) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.normal())
    }

    /// Loss = Σ_t <R_t, h_t> (+ <Rc, c_T>) over a 5-step sequence, full BPTT.
    #[test]
    fn lstm_bptt_gradient_matches_finite_differences() {
        let mut rng = Rng::new(11);
        let (inp, hd, b, steps) = (4, 6, 3, 5);
        let cell = Lstm::<f64>::new(inp, hd, &mut rng);
        let xs: Vec<_> = (0..steps).map(|_| rand(inp, b, &mut rng)).collect();
        let rs: Vec<_> = (0..steps).map(|_| rand(hd, b, &mut rng)).collect();
        let h0 = rand(hd, b, &mut rng) * 0.5;
        let c0 = rand(hd, b, &mut rng) * 0.5;
        let run = |m: &Lstm<f64>, x0: &[DMatrix<f64>]| {
            let (mut h, mut c) = (h0.clone(), c0.clone());
            let mut l = 0.0;
            for t in 0..steps {
                let (hn, cn, _) = m.step(&x0[t], &h, &c);
                h = hn;
                c = cn;
                l += h.component_mul(&rs[t]).sum();
            }
            l
        };
        let grad = |m: &mut Lstm<f64>| -> Vec<DMatrix<f64>> {
            let (mut h, mut c) = (h0.clone(), c0.clone());
            let mut caches = Vec::new();
            for x in &xs {
                let (hn, cn, cc) = m.step(x, &h, &c);
                h = hn;
                c = cn;
                caches.push(cc);
            }
            let mut dh = DMatrix::zeros(hd, b);
            let mut dc = DMatrix::zeros(hd, b);
            let mut dxs = vec![DMatrix::zeros(inp, b); steps];
            for t in (0..steps).rev() {
                dh += &rs[t];
                let (dx, dhp, dcp) = m.step_backward(&caches[t], &dh, &dc);
                dxs[t] = dx;
                dh = dhp;
                dc = dcp;
            }
            dxs
        };
        let err = check_params(
            &cell,
            |m| run(m, &xs),
            |m| {
                grad(m);
            },
        );
        eprintln!("GRADCHECK lstm params (5-step BPTT): {err:e}");
        assert!(err < 1e-6, "LSTM param grad rel err {err:e}");
        let mut m = cell.clone();
        let dxs = grad(&mut m);
        let flat: Vec<f64> = xs.iter().flat_map(|x| x.iter().copied()).collect();
        let num = numeric(&flat, 1e-5, |v| {
            let x2: Vec<_> = (0..steps)
                .map(|t| DMatrix::from_column_slice(inp, b, &v[t * inp * b..(t + 1) * inp * b]))
                .collect();
            run(&cell, &x2)
        });
        let an: Vec<f64> = dxs.iter().flat_map(|x| x.iter().copied()).collect();
        let err = rel_err(&an, &num);
        eprintln!("GRADCHECK lstm inputs: {err:e}");
        assert!(err < 1e-6, "LSTM input grad rel err {err:e}");
    }

    #[test]
    fn gru_bptt_gradient_matches_finite_differences() {
        let mut rng = Rng::new(12);
        let (inp, hd, b, steps) = (3, 5, 2, 6);
        let cell = Gru::<f64>::new(inp, hd, &mut rng);
        let mut cell = cell;
        cell.bh.value = rand(3 * hd, 1, &mut rng) * 0.3;
        cell.bx.value = rand(3 * hd, 1, &mut rng) * 0.3;
        let xs: Vec<_> = (0..steps).map(|_| rand(inp, b, &mut rng)).collect();
        let rs: Vec<_> = (0..steps).map(|_| rand(hd, b, &mut rng)).collect();
        let h0 = rand(hd, b, &mut rng) * 0.5;
        let run = |m: &Gru<f64>, x0: &[DMatrix<f64>]| {
            let mut h = h0.clone();
            let mut l = 0.0;
            for t in 0..steps {
                h = m.step(&x0[t], &h).0;
                l += h.component_mul(&rs[t]).sum();
            }
            l
        };
        let grad = |m: &mut Gru<f64>| -> Vec<DMatrix<f64>> {
            let mut h = h0.clone();
            let mut caches = Vec::new();
            for x in &xs {
                let (hn, cc) = m.step(x, &h);
                h = hn;
                caches.push(cc);
            }
            let mut dh = DMatrix::zeros(hd, b);
            let mut dxs = vec![DMatrix::zeros(inp, b); steps];
            for t in (0..steps).rev() {
                dh += &rs[t];
                let (dx, dhp) = m.step_backward(&caches[t], &dh);
                dxs[t] = dx;
                dh = dhp;
            }
            dxs
        };
        let err = check_params(
            &cell,
            |m| run(m, &xs),
            |m| {
                grad(m);
            },
        );
        eprintln!("GRADCHECK gru params (6-step BPTT): {err:e}");
        assert!(err < 1e-6, "GRU param grad rel err {err:e}");
        let mut m = cell.clone();
        let dxs = grad(&mut m);
        let flat: Vec<f64> = xs.iter().flat_map(|x| x.iter().copied()).collect();
        let num = numeric(&flat, 1e-5, |v| {
            let x2: Vec<_> = (0..steps)
                .map(|t| DMatrix::from_column_slice(inp, b, &v[t * inp * b..(t + 1) * inp * b]))
                .collect();
            run(&cell, &x2)
        });
        let an: Vec<f64> = dxs.iter().flat_map(|x| x.iter().copied()).collect();
        let err = rel_err(&an, &num);
        eprintln!("GRADCHECK gru inputs: {err:e}");
        assert!(err < 1e-6, "GRU input grad rel err {err:e}");
    }

    #[test]
    fn lstm_and_gru_step_tangents_match_directional_differences() {
        let mut rng = Rng::new(13);
        let (inp, hd, b) = (3, 4, 2);
        let cell = Lstm::<f64>::new(inp, hd, &mut rng);
        let (x, h, c) = (
            rand(inp, b, &mut rng),
            rand(hd, b, &mut rng) * 0.5,
            rand(hd, b, &mut rng) * 0.5,
        );
        let (dx, dh, dc) = (
            rand(inp, b, &mut rng),
            rand(hd, b, &mut rng),
            rand(hd, b, &mut rng),
        );
        let tp = vec![
            rand(4 * hd, inp, &mut rng),
            rand(4 * hd, hd, &mut rng),
            rand(4 * hd, 1, &mut rng),
        ];
        let (_, _, cache) = cell.step(&x, &h, &c);
        let (th, tc) = cell.step_jvp(&cache, Some(&dx), &dh, &dc, &tp);
        let eps = 1e-6;
        let at = |s: f64| {
            let mut m = cell.clone();
            m.wx.value += &tp[0] * s;
            m.wh.value += &tp[1] * s;
            m.b.value += &tp[2] * s;
            let (hn, cn, _) = m.step(&(&x + &dx * s), &(&h + &dh * s), &(&c + &dc * s));
            (hn, cn)
        };
        let ((hp, cp), (hm, cm)) = (at(eps), at(-eps));
        let e1 = rel_err(th.as_slice(), ((hp - hm) / (2.0 * eps)).as_slice());
        let e2 = rel_err(tc.as_slice(), ((cp - cm) / (2.0 * eps)).as_slice());
        assert!(e1 < 1e-7 && e2 < 1e-7, "lstm tangent {e1:e} {e2:e}");
        let mut gru = Gru::<f64>::new(inp, hd, &mut rng);
        gru.bh.value = rand(3 * hd, 1, &mut rng) * 0.3;
        let tp = vec![
            rand(3 * hd, inp, &mut rng),
            rand(3 * hd, hd, &mut rng),
            rand(3 * hd, 1, &mut rng),
            rand(3 * hd, 1, &mut rng),
        ];
        let (_, cache) = gru.step(&x, &h);
        let t = gru.step_jvp(&cache, Some(&dx), &dh, &tp);
        let at = |s: f64| {
            let mut m = gru.clone();
            m.wx.value += &tp[0] * s;
            m.wh.value += &tp[1] * s;
            m.bx.value += &tp[2] * s;
            m.bh.value += &tp[3] * s;
            m.step(&(&x + &dx * s), &(&h + &dh * s)).0
        };
        let e = rel_err(
            t.as_slice(),
            ((at(eps) - at(-eps)) / (2.0 * eps)).as_slice(),
        );
        assert!(e < 1e-7, "gru tangent {e:e}");
    }
}

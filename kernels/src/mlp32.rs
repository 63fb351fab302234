//! The f32 engines of the learner's policy update for MLP policies (`[learner] precision =
//! "f32"`; the default stays f64): [`ValueEngine`] and [`PolicyEngine`] give the value loss, the
//! surrogate gradient, Fisher-vector products and line-search evaluations, which the learner's
//! update (GAE, the value-fit schedule, CG, the line search — one for every precision) calls
//! through its backend traits. What differs from the f64 path is how the network passes run:
//! - in f32 (f32 kernels do twice the f64 rate and move half the bytes), every product through
//!   [`crate::gemm32`]: packing-free AVX-512 kernels where the CPU has them, matrixmultiply
//!   elsewhere;
//! - over the whole batch as one set of column blocks of at most [`BLOCK`] columns instead of
//!   per-shard clones of the policy (an MLP has no recurrence, so shards only matter for which
//!   frames the Fisher-vector products see), with a block's temporaries small enough for L2;
//! - with the activations at θ_old computed once and reused by the surrogate gradient and
//!   every Fisher-vector product (forward-mode tangent + backward through the cached layers);
//! - with every buffer allocated once per update: nothing per Fisher-vector product, value
//!   step or line-search candidate;
//! - layers at most [`THIN`] wide (the 3-wide action head, the 1-wide value output) use
//!   `gemm32`'s thin kernels, or without AVX-512 the loops below rather than matrixmultiply,
//!   which would pad them to its kernel size.
//!
//! CG, the line-search bookkeeping, Adam, the Gaussian log-likelihoods, KLs and every
//! reduction across blocks stay f64. Blocks are split over the rayon pool in contiguous
//! ranges, one workspace per thread, and summed in a fixed order, so a given thread count
//! always gives the same result.

use crate::gemm32;
pub use crate::gemm32::tanh32;
use magail_model::layers::{Act, Mlp};
use magail_model::linalg::Tr;
use magail_model::nets::{Policy, PolicyCache};
use magail_model::params::ModuleExt;
use magail_model::real::sigmoid;
use nalgebra::DMatrix;
use rayon::prelude::*;

/// Columns per block: a layer's block (64 × 512 f32 = 128 KB) stays in L2 (256, 512, 1024 and
/// 2048 measured: 256–512 fastest, by ≈ 5 %).
pub const BLOCK: usize = 512;
/// Layers with at most this many outputs use the loops below instead of matrixmultiply.
pub const THIN: usize = 5;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

fn act_forward(act: Act, y: &mut [f32]) {
    match act {
        Act::Identity => {}
        Act::Tanh => y.iter_mut().for_each(|v| *v = tanh32(*v)),
        Act::Relu => y.iter_mut().for_each(|v| {
            if *v < 0.0 {
                *v = 0.0
            }
        }),
        Act::Elu => y.iter_mut().for_each(|v| {
            if *v <= 0.0 {
                *v = v.exp() - 1.0
            }
        }),
        Act::Sigmoid => y.iter_mut().for_each(|v| *v = sigmoid(*v)),
    }
}

/// `d ← d ⊙ f'(y)` with f' expressed through the output y (as [`Act::deriv`]).
fn act_backward(act: Act, y: &[f32], d: &mut [f32]) {
    match act {
        Act::Identity => {}
        Act::Tanh => d.iter_mut().zip(y).for_each(|(d, &y)| *d *= 1.0 - y * y),
        _ => d.iter_mut().zip(y).for_each(|(d, &y)| *d *= act.deriv(y)),
    }
}

/// Σ a_i b_i with eight lane-wise partial sums (which the compiler keeps in vector registers).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

#[inline(always)]
fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// One dense layer in f32.
#[derive(Clone, Debug)]
struct Dense {
    inp: usize,
    out: usize,
    /// out × inp, column-major (the f64 parameter's layout).
    w: Vec<f32>,
    /// The same, transposed (row r of W contiguous): thin layers' loops and `Wᵀ dy` read it.
    wt: Vec<f32>,
    b: Vec<f32>,
}

impl Dense {
    fn new(inp: usize, out: usize) -> Dense {
        Dense {
            inp,
            out,
            w: vec![0.0; out * inp],
            wt: vec![0.0; out * inp],
            b: vec![0.0; out],
        }
    }

    fn thin(&self) -> bool {
        self.out <= THIN
    }

    fn set(&mut self, w: &[f64], b: &[f64]) {
        for (d, s) in self.w.iter_mut().zip(w) {
            *d = *s as f32;
        }
        for (d, s) in self.b.iter_mut().zip(b) {
            *d = *s as f32;
        }
        for r in 0..self.out {
            for p in 0..self.inp {
                self.wt[r * self.inp + p] = self.w[r + p * self.out];
            }
        }
    }

    /// `y = beta·y + W x` (x: inp × n, y: out × n).
    fn mul(&self, x: &[f32], n: usize, y: &mut [f32], beta: f32) {
        let (inp, out) = (self.inp, self.out);
        if self.thin() {
            if gemm32::thin_mul(beta, y, out, n, &self.wt, inp, x) {
                return;
            }
            for j in 0..n {
                let xj = &x[j * inp..(j + 1) * inp];
                let yj = &mut y[j * out..(j + 1) * out];
                for (r, yr) in yj.iter_mut().enumerate() {
                    let d = dot(&self.wt[r * inp..(r + 1) * inp], xj);
                    *yr = if beta == 0.0 { d } else { beta * *yr + d };
                }
            }
        } else {
            gemm32::gemm(
                beta,
                &mut y[..out * n],
                out,
                n,
                inp,
                &self.w,
                &x[..inp * n],
                Tr::N,
            );
        }
    }

    /// `y += b` column by column.
    fn add_bias(&self, y: &mut [f32], n: usize) {
        for col in y[..self.out * n].chunks_exact_mut(self.out) {
            for (v, b) in col.iter_mut().zip(&self.b) {
                *v += b;
            }
        }
    }

    /// `y ← f(y + b)` column by column, in one pass over `y`.
    fn add_bias_act(&self, y: &mut [f32], n: usize, act: Act) {
        if act != Act::Tanh {
            self.add_bias(y, n);
            act_forward(act, &mut y[..self.out * n]);
            return;
        }
        if gemm32::bias_tanh(&mut y[..self.out * n], &self.b) {
            return;
        }
        for col in y[..self.out * n].chunks_exact_mut(self.out) {
            for (v, b) in col.iter_mut().zip(&self.b) {
                *v = tanh32(*v + b);
            }
        }
    }

    /// `dx = Wᵀ dy`.
    fn mul_t(&self, dy: &[f32], n: usize, dx: &mut [f32]) {
        let (inp, out) = (self.inp, self.out);
        if self.thin() && !gemm32::fast() {
            for j in 0..n {
                let dxj = &mut dx[j * inp..(j + 1) * inp];
                // The first row assigns, the others accumulate (no per-column memset).
                let d0 = dy[j * out];
                for (d, w) in dxj.iter_mut().zip(&self.wt[..inp]) {
                    *d = d0 * w;
                }
                for r in 1..out {
                    axpy(dy[r + j * out], &self.wt[r * inp..(r + 1) * inp], dxj);
                }
            }
        } else {
            // Wᵀ column-major is W row-major.
            gemm32::gemm(
                0.0,
                &mut dx[..inp * n],
                inp,
                n,
                out,
                &self.wt,
                &dy[..out * n],
                Tr::N,
            );
        }
    }
}

/// Parameter gradients of a [`Net`]: per layer, W's (column-major, or row-major for thin
/// layers) and b's.
#[derive(Clone, Debug)]
struct Grads {
    w: Vec<Vec<f32>>,
    b: Vec<Vec<f32>>,
}

impl Grads {
    fn new(net: &Net) -> Grads {
        Grads {
            w: net
                .layers
                .iter()
                .map(|l| vec![0.0; l.out * l.inp])
                .collect(),
            b: net.layers.iter().map(|l| vec![0.0; l.out]).collect(),
        }
    }

    fn zero(&mut self) {
        self.w.iter_mut().for_each(|g| g.fill(0.0));
        self.b.iter_mut().for_each(|g| g.fill(0.0));
    }

    /// Adds the gradient into `out` (flat, visit order: per layer W column-major, then b).
    fn add_to(&self, net: &Net, out: &mut [f64]) {
        let mut off = 0;
        for ((l, gw), gb) in net.layers.iter().zip(&self.w).zip(&self.b) {
            if l.thin() {
                for p in 0..l.inp {
                    for r in 0..l.out {
                        out[off + r + p * l.out] += gw[r * l.inp + p] as f64;
                    }
                }
            } else {
                for (o, g) in out[off..off + gw.len()].iter_mut().zip(gw) {
                    *o += *g as f64;
                }
            }
            off += gw.len();
            for (o, g) in out[off..off + gb.len()].iter_mut().zip(gb) {
                *o += *g as f64;
            }
            off += gb.len();
        }
    }

    /// `gW += dy xᵀ`, `gb += Σ_j dy_j` for layer `i`.
    fn accumulate(&mut self, l: &Dense, i: usize, dy: &[f32], x: &[f32], n: usize) {
        let (inp, out) = (l.inp, l.out);
        let (gw, gb) = (&mut self.w[i], &mut self.b[i]);
        if l.thin() && !gemm32::fast() {
            for j in 0..n {
                let xj = &x[j * inp..(j + 1) * inp];
                for r in 0..out {
                    let g = dy[r + j * out];
                    axpy(g, xj, &mut gw[r * inp..(r + 1) * inp]);
                    gb[r] += g;
                }
            }
            return;
        }
        if l.thin() {
            // A thin layer's gradient is kept row-major: gWᵀ (inp × out) += x dyᵀ.
            gemm32::gemm(1.0, gw, inp, out, n, &x[..inp * n], &dy[..out * n], Tr::T);
        } else {
            gemm32::gemm(1.0, gw, out, inp, n, &dy[..out * n], &x[..inp * n], Tr::T);
        }
        for col in dy[..out * n].chunks_exact(out) {
            for (b, d) in gb.iter_mut().zip(col) {
                *b += d;
            }
        }
    }
}

/// An f32 copy of an [`Mlp`] (or of a tangent direction of its parameters).
#[derive(Clone, Debug)]
pub struct Net {
    layers: Vec<Dense>,
    act: Act,
    out_act: Act,
}

impl Net {
    /// The same shapes and activations as `m`, with its current parameters.
    pub fn new(m: &Mlp<f64>) -> Net {
        let mut net = Net {
            layers: m
                .layers
                .iter()
                .map(|l| Dense::new(l.inp(), l.out()))
                .collect(),
            act: m.act,
            out_act: m.out_act,
        };
        net.load_flat(&m.flat_params());
        net
    }

    /// Parameters (weights and biases of every layer).
    pub fn num_params(&self) -> usize {
        self.layers.iter().map(|l| l.out * (l.inp + 1)).sum()
    }

    /// Loads the first [`Net::num_params`] entries of `theta` (visit order of [`Mlp`]).
    pub fn load_flat(&mut self, theta: &[f64]) {
        let mut off = 0;
        for l in &mut self.layers {
            let nw = l.out * l.inp;
            let (w, b) = theta[off..off + nw + l.out].split_at(nw);
            l.set(w, b);
            off += nw + l.out;
        }
    }

    fn act_of(&self, i: usize) -> Act {
        if i + 1 == self.layers.len() {
            self.out_act
        } else {
            self.act
        }
    }

    fn inp(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inp)
    }

    fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }

    /// Per-layer buffers of `cols` columns.
    fn buffers(&self, cols: usize) -> Vec<Vec<f32>> {
        self.layers
            .iter()
            .map(|l| vec![0.0; l.out * cols])
            .collect()
    }

    /// Forward of `n` columns of `x` into `h` (the output of every layer).
    fn forward(&self, x: &[f32], n: usize, h: &mut [Vec<f32>]) {
        for (i, l) in self.layers.iter().enumerate() {
            let (prev, rest) = h.split_at_mut(i);
            let input = if i == 0 { x } else { &prev[i - 1] };
            let y = &mut rest[0];
            l.mul(input, n, y, 0.0);
            l.add_bias_act(y, n, self.act_of(i));
        }
    }

    /// Backward through cached outputs `h` (of input `x`): `d.last()` holds ∂L/∂(output);
    /// accumulates the parameter gradients into `g` (the input gradient is not formed).
    fn backward(&self, x: &[f32], h: &[Vec<f32>], n: usize, d: &mut [Vec<f32>], g: &mut Grads) {
        let last = self.layers.len() - 1;
        for i in (0..=last).rev() {
            let l = &self.layers[i];
            let (lo, hi) = d.split_at_mut(i);
            let di = &mut hi[0][..l.out * n];
            act_backward(self.act_of(i), &h[i][..l.out * n], di);
            let input = if i == 0 { x } else { &h[i - 1] };
            g.accumulate(l, i, di, input, n);
            if i > 0 {
                l.mul_t(di, n, &mut lo[i - 1]);
            }
        }
    }

    /// Forward-mode tangent of the output for parameter direction `tan` (same shapes), input
    /// constant, through the cached outputs `h`; every layer's tangent lands in `t`.
    fn jvp(&self, tan: &Net, x: &[f32], h: &[Vec<f32>], n: usize, t: &mut [Vec<f32>]) {
        for (i, (l, v)) in self.layers.iter().zip(&tan.layers).enumerate() {
            let (prev, rest) = t.split_at_mut(i);
            let ti = &mut rest[0];
            let input = if i == 0 { x } else { &h[i - 1] };
            v.mul(input, n, ti, 0.0);
            if i > 0 {
                l.mul(&prev[i - 1], n, ti, 1.0);
            }
            v.add_bias(ti, n);
            act_backward(self.act_of(i), &h[i][..l.out * n], &mut ti[..l.out * n]);
        }
    }
}

/// Per-thread workspace.
#[derive(Debug)]
struct Work {
    h: Vec<Vec<f32>>,
    t: Vec<Vec<f32>>,
    d: Vec<Vec<f32>>,
    g: Grads,
    /// Scalar accumulators (f64).
    s: [f64; 2],
    /// Log-std gradient accumulator.
    dls: Vec<f64>,
}

impl Work {
    fn new(net: &Net, cols: usize, tangents: bool) -> Work {
        Work {
            h: net.buffers(cols),
            t: if tangents {
                net.buffers(cols)
            } else {
                Vec::new()
            },
            d: net.buffers(cols),
            g: Grads::new(net),
            s: [0.0; 2],
            dls: vec![0.0; net.out()],
        }
    }

    fn reset(&mut self) {
        self.g.zero();
        self.s = [0.0; 2];
        self.dls.fill(0.0);
    }
}

/// Runs `f(work, block)` for every block index of `idx`, split in contiguous ranges over the
/// workspaces (one per thread) on the rayon pool.
fn par_blocks<F>(idx: &[usize], work: &mut [Work], f: F)
where
    F: Fn(&mut Work, usize) + Sync,
{
    let per = idx.len().div_ceil(work.len().max(1)).max(1);
    idx.par_chunks(per)
        .zip(work.par_iter_mut())
        .for_each(|(chunk, w)| {
            for &b in chunk {
                f(w, b);
            }
        });
}

/// Column blocks of at most [`BLOCK`] columns covering `ranges` (first column, columns).
fn blocks_of(ranges: &[(usize, usize)]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for &(start, len) in ranges {
        let mut c = 0;
        while c < len {
            let n = (len - c).min(BLOCK);
            out.push((start + c, n));
            c += n;
        }
    }
    out
}

fn workers(blocks: usize) -> usize {
    rayon::current_num_threads().clamp(1, blocks.max(1))
}

fn to_f32(m: &DMatrix<f64>, out: &mut Vec<f32>) {
    out.extend(m.as_slice().iter().map(|v| *v as f32));
}

/// The value net in f32 on a fixed input batch.
#[derive(Debug)]
pub struct ValueEngine {
    net: Net,
    x: Vec<f32>,
    blocks: Vec<(usize, usize)>,
    all: Vec<usize>,
    work: Vec<Work>,
    /// Every layer's output per block from [`ValueEngine::predict`]; the first
    /// [`ValueEngine::mse_grad`] at the same parameters backpropagates through these instead
    /// of repeating the forward pass.
    cache: Vec<Vec<Vec<f32>>>,
    cache_valid: bool,
}

impl ValueEngine {
    /// `x`: the value net's inputs (one frame per column).
    pub fn new(net: &Mlp<f64>, x: &DMatrix<f64>) -> ValueEngine {
        let net = Net::new(net);
        let mut xs = Vec::with_capacity(x.len());
        to_f32(x, &mut xs);
        let blocks = blocks_of(&[(0, x.ncols())]);
        let work = (0..workers(blocks.len()))
            .map(|_| Work::new(&net, BLOCK, false))
            .collect();
        ValueEngine {
            all: (0..blocks.len()).collect(),
            cache: blocks.iter().map(|&(_, n)| net.buffers(n)).collect(),
            cache_valid: false,
            net,
            x: xs,
            blocks,
            work,
        }
    }

    /// Reloads the parameters (after an optimiser step).
    pub fn load(&mut self, m: &Mlp<f64>) {
        self.net.load_flat(&m.flat_params());
        self.cache_valid = false;
    }

    /// Predictions for every column.
    pub fn predict(&mut self) -> Vec<f64> {
        let (net, x, blocks) = (&self.net, &self.x, &self.blocks);
        let inp = net.inp();
        self.cache
            .par_iter_mut()
            .zip(blocks.par_iter())
            .for_each(|(h, &(c0, n))| net.forward(&x[c0 * inp..(c0 + n) * inp], n, h));
        self.cache_valid = true;
        self.cache
            .iter()
            .flat_map(|h| h[h.len() - 1].iter().map(|v| *v as f64))
            .collect()
    }

    /// Mean squared error to `targets` and its gradient (flat, visit order of the value
    /// net's [`Mlp`]).
    pub fn mse_grad(&mut self, targets: &[f64]) -> (f64, Vec<f64>) {
        let nf = targets.len().max(1) as f64;
        let (net, x, blocks) = (&self.net, &self.x, &self.blocks);
        let cached = self.cache_valid.then_some(&self.cache);
        let inp = net.inp();
        self.work.iter_mut().for_each(Work::reset);
        par_blocks(&self.all, &mut self.work, |w, b| {
            let (c0, n) = blocks[b];
            let xb = &x[c0 * inp..(c0 + n) * inp];
            let h = match cached {
                Some(c) => &c[b],
                None => {
                    net.forward(xb, n, &mut w.h);
                    &w.h
                }
            };
            let last = h.len() - 1;
            let (y, d) = (&h[last], &mut w.d[last]);
            for j in 0..n {
                let e = y[j] as f64 - targets[c0 + j];
                w.s[0] += e * e;
                d[j] = (2.0 * e / nf) as f32;
            }
            net.backward(xb, h, n, &mut w.d, &mut w.g);
        });
        let mut grad = vec![0.0; net.num_params()];
        let mut loss = 0.0;
        for w in &self.work {
            w.g.add_to(net, &mut grad);
            loss += w.s[0];
        }
        (loss / nf, grad)
    }
}

/// What the policy's f32 passes keep per block at θ_old.
#[derive(Debug)]
struct Cached {
    /// Output of every layer (the last one is the means).
    h: Vec<Vec<f32>>,
    /// log π_old(a) per column.
    logp: Vec<f64>,
}

/// The MLP policy in f32 on a fixed batch, with its activations at θ_old cached.
#[derive(Debug)]
pub struct PolicyEngine {
    net: Net,
    tan: Net,
    cand: Net,
    /// Parameters of the mean network (θ's log-std entries follow).
    n_mean: usize,
    log_std: Vec<f64>,
    x: Vec<f32>,
    actions: Vec<f32>,
    adv: Vec<f64>,
    blocks: Vec<(usize, usize)>,
    all: Vec<usize>,
    fvp: Vec<usize>,
    fvp_frames: usize,
    old: Vec<Cached>,
    work: Vec<Work>,
}

fn log_prob(means: &[f32], actions: &[f32], log_std: &[f64], out: &mut [f64]) {
    let d = log_std.len();
    for (j, o) in out.iter_mut().enumerate() {
        let mut s = 0.0;
        for (i, &ls) in log_std.iter().enumerate() {
            let z = (actions[j * d + i] as f64 - means[j * d + i] as f64) / ls.exp();
            s += -0.5 * z * z - ls - 0.5 * LN_2PI;
        }
        *o = s;
    }
}

impl PolicyEngine {
    /// The MLP policy's mean net and log-std, the batch's inputs (per shard, in batch order:
    /// its f64 forward cache at θ_old, whose first layer input is the normalised observation,
    /// and its sampled actions) and advantages. `fvp_shards` says which shards the
    /// Fisher-vector products use. `None` if the policy is not an MLP.
    pub fn new<'a>(
        policy: &Policy<f64>,
        inputs: impl IntoIterator<Item = (&'a PolicyCache<f64>, &'a DMatrix<f64>)>,
        adv: &[f64],
        fvp_shards: &[bool],
    ) -> Option<PolicyEngine> {
        let Policy::Mlp(p) = policy else {
            return None;
        };
        let net = Net::new(&p.mean);
        let mut x = Vec::new();
        let mut actions = Vec::new();
        let mut ranges = Vec::new();
        let mut fvp_ranges = Vec::new();
        let mut col = 0;
        for (k, (cache, acts)) in inputs.into_iter().enumerate() {
            let PolicyCache::Mlp(c) = cache else {
                return None;
            };
            let xin = &c.xs[0];
            to_f32(xin, &mut x);
            to_f32(acts, &mut actions);
            ranges.push((col, xin.ncols()));
            if fvp_shards.get(k).copied().unwrap_or(false) {
                fvp_ranges.push((col, xin.ncols()));
            }
            col += xin.ncols();
        }
        let blocks = blocks_of(&ranges);
        let fvp_blocks = blocks_of(&fvp_ranges);
        let fvp: Vec<usize> = fvp_blocks
            .iter()
            .filter_map(|fb| blocks.iter().position(|b| b == fb))
            .collect();
        let fvp_frames = fvp_blocks.iter().map(|b| b.1).sum();
        let log_std: Vec<f64> = p.log_std.value.iter().copied().collect();
        let work = (0..workers(blocks.len()))
            .map(|_| Work::new(&net, BLOCK, true))
            .collect();
        let inp = net.inp();
        let d = net.out();
        let mut old: Vec<Cached> = blocks
            .iter()
            .map(|&(_, n)| Cached {
                h: net.buffers(n),
                logp: vec![0.0; n],
            })
            .collect();
        old.par_iter_mut()
            .zip(blocks.par_iter())
            .for_each(|(c, &(c0, n))| {
                net.forward(&x[c0 * inp..(c0 + n) * inp], n, &mut c.h);
                let means = &c.h[c.h.len() - 1];
                log_prob(means, &actions[c0 * d..(c0 + n) * d], &log_std, &mut c.logp);
            });
        Some(PolicyEngine {
            tan: net.clone(),
            cand: net.clone(),
            n_mean: net.num_params(),
            net,
            log_std,
            x,
            actions,
            adv: adv.to_vec(),
            all: (0..blocks.len()).collect(),
            blocks,
            fvp,
            fvp_frames,
            old,
            work,
        })
    }

    /// Frames in the batch.
    pub fn frames(&self) -> usize {
        self.adv.len()
    }

    /// The surrogate L = mean_n exp(log π − log π_old) A_n at θ_old and its gradient
    /// (flat θ: mean net, then log-std), through the cached activations.
    pub fn surrogate_grad(&mut self) -> (f64, Vec<f64>) {
        let nf = self.frames().max(1) as f64;
        let (net, x, blocks, old, actions, adv, ls) = (
            &self.net,
            &self.x,
            &self.blocks,
            &self.old,
            &self.actions,
            &self.adv,
            &self.log_std,
        );
        let (inp, d) = (net.inp(), net.out());
        let inv_var: Vec<f64> = ls.iter().map(|l| (-2.0 * l).exp()).collect();
        self.work.iter_mut().for_each(Work::reset);
        par_blocks(&self.all, &mut self.work, |w, b| {
            let (c0, n) = blocks[b];
            let c = &old[b];
            let means = &c.h[c.h.len() - 1];
            let last = w.d.len() - 1;
            let dm = &mut w.d[last];
            for j in 0..n {
                // At θ_old the ratio π/π_old is exactly 1.
                let wj = adv[c0 + j] / nf;
                w.s[0] += wj;
                for i in 0..d {
                    let diff = actions[(c0 + j) * d + i] as f64 - means[j * d + i] as f64;
                    dm[j * d + i] = (wj * diff * inv_var[i]) as f32;
                    w.dls[i] += wj * (diff * diff * inv_var[i] - 1.0);
                }
            }
            net.backward(&x[c0 * inp..(c0 + n) * inp], &c.h, n, &mut w.d, &mut w.g);
        });
        let mut grad = vec![0.0; self.n_mean + d];
        let mut surr = 0.0;
        for w in &self.work {
            w.g.add_to(net, &mut grad[..self.n_mean]);
            for i in 0..d {
                grad[self.n_mean + i] += w.dls[i];
            }
            surr += w.s[0];
        }
        (surr, grad)
    }

    /// F v (no damping) on the Fisher-vector shards: Jᵀ diag(σ⁻²) J v / frames for the mean
    /// net, 2 v for the log-std (the f64 path's [`fisher_vector_product`]).
    ///
    /// [`fisher_vector_product`]: magail_model::policy::fisher_vector_product
    pub fn fvp(&mut self, v: &[f64]) -> Vec<f64> {
        let d = self.net.out();
        self.tan.load_flat(v);
        let nf = self.fvp_frames.max(1) as f64;
        let scale: Vec<f32> = self
            .log_std
            .iter()
            .map(|l| ((-2.0 * l).exp() / nf) as f32)
            .collect();
        let (net, tan, x, blocks, old) = (&self.net, &self.tan, &self.x, &self.blocks, &self.old);
        let inp = net.inp();
        self.work.iter_mut().for_each(Work::reset);
        par_blocks(&self.fvp, &mut self.work, |w, b| {
            let (c0, n) = blocks[b];
            let c = &old[b];
            let xb = &x[c0 * inp..(c0 + n) * inp];
            net.jvp(tan, xb, &c.h, n, &mut w.t);
            let last = w.t.len() - 1;
            for (u, t) in w.d[last][..d * n]
                .chunks_exact_mut(d)
                .zip(w.t[last][..d * n].chunks_exact(d))
            {
                for i in 0..d {
                    u[i] = t[i] * scale[i];
                }
            }
            net.backward(xb, &c.h, n, &mut w.d, &mut w.g);
        });
        let mut out = vec![0.0; v.len()];
        for w in &self.work {
            w.g.add_to(net, &mut out[..self.n_mean]);
        }
        for i in 0..d {
            out[self.n_mean + i] += 2.0 * v[self.n_mean + i];
        }
        out
    }

    /// Surrogate and mean KL(π_old ‖ π_θ') at candidate θ' (forward only).
    pub fn eval(&mut self, theta: &[f64]) -> (f64, f64) {
        if theta.len() != self.n_mean + self.net.out() {
            return (f64::NAN, f64::NAN);
        }
        self.cand.load_flat(theta);
        let d = self.net.out();
        let ls_new = &theta[self.n_mean..];
        let ls_old = &self.log_std;
        let std_new: Vec<f64> = ls_new.iter().map(|l| l.exp()).collect();
        let two_var_new: Vec<f64> = ls_new.iter().map(|l| 2.0 * (2.0 * l).exp()).collect();
        let var_old: Vec<f64> = ls_old.iter().map(|l| (2.0 * l).exp()).collect();
        let nf = self.frames().max(1) as f64;
        let (cand, x, blocks, old, actions, adv) = (
            &self.cand,
            &self.x,
            &self.blocks,
            &self.old,
            &self.actions,
            &self.adv,
        );
        let inp = cand.inp();
        self.work.iter_mut().for_each(Work::reset);
        par_blocks(&self.all, &mut self.work, |w, b| {
            let (c0, n) = blocks[b];
            cand.forward(&x[c0 * inp..(c0 + n) * inp], n, &mut w.h);
            let c = &old[b];
            let means = &w.h[w.h.len() - 1];
            let old_means = &c.h[c.h.len() - 1];
            let acts = &actions[c0 * d..(c0 + n) * d];
            for j in 0..n {
                let (mut lp, mut kl) = (0.0, 0.0);
                for i in 0..d {
                    let mu = means[j * d + i] as f64;
                    let z = (acts[j * d + i] as f64 - mu) / std_new[i];
                    lp += -0.5 * z * z - ls_new[i] - 0.5 * LN_2PI;
                    let dm = old_means[j * d + i] as f64 - mu;
                    kl += ls_new[i] - ls_old[i] + (var_old[i] + dm * dm) / two_var_new[i] - 0.5;
                }
                w.s[0] += (lp - c.logp[j]).exp() * adv[c0 + j];
                w.s[1] += kl;
            }
        });
        let (s, k) = self
            .work
            .iter()
            .fold((0.0, 0.0), |(s, k), w| (s + w.s[0], k + w.s[1]));
        (s / nf, k / nf)
    }
}

/// One forward and one backward pass of the policy's log-likelihood over the batch in f32
/// (the unit `magail bench learner` relates the f32 iteration to). Returns the mean
/// log-likelihood, or `None` for a policy that is not an MLP.
/// `inputs` as for [`PolicyEngine::new`].
pub fn forward_backward<'a>(
    policy: &Policy<f64>,
    inputs: impl IntoIterator<Item = (&'a PolicyCache<f64>, &'a DMatrix<f64>)>,
) -> Option<f64> {
    let inputs: Vec<_> = inputs.into_iter().collect();
    let frames = inputs.iter().map(|(_, a)| a.ncols()).sum();
    let shards = vec![false; inputs.len()];
    let mut eng = PolicyEngine::new(policy, inputs, &vec![1.0; frames], &shards)?;
    let mean_logp = eng.old.iter().flat_map(|c| c.logp.iter()).sum::<f64>() / frames.max(1) as f64;
    let (_, g) = eng.surrogate_grad();
    std::hint::black_box(g);
    Some(mean_logp)
}

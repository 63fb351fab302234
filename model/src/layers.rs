//! Dense layers with explicit forward, backward (cached activations) and forward-mode tangents.

use crate::linalg::{Tr, add_col_bias, add_row_sums, gemm};
use crate::params::{Module, Param, randn, visit_child, visit_child_mut};
use crate::real::{Real, sigmoid};
use crate::rng::Rng;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Element-wise activation. Derivatives are expressed through the output `y`, so caches only
/// keep outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Act {
    /// y = x
    Identity,
    /// y = tanh x
    Tanh,
    /// y = max(0, x)
    Relu,
    /// y = x (x > 0), e^x − 1 otherwise
    Elu,
    /// y = 1 / (1 + e^−x)
    Sigmoid,
}

impl Act {
    /// Apply in place.
    pub fn apply<T: Real>(self, m: &mut DMatrix<T>) {
        let z = T::c(0.0);
        match self {
            Act::Identity => {}
            Act::Tanh => T::tanh_inplace(m.as_mut_slice()),
            Act::Relu => m.apply(|v| {
                if *v < z {
                    *v = z
                }
            }),
            Act::Elu => m.apply(|v| {
                if *v <= z {
                    *v = v.exp() - T::c(1.0)
                }
            }),
            Act::Sigmoid => m.apply(|v| *v = sigmoid(*v)),
        }
    }
    /// dy/dx as a function of the output y.
    #[inline(always)]
    pub fn deriv<T: Real>(self, y: T) -> T {
        let one = T::c(1.0);
        match self {
            Act::Identity => one,
            Act::Tanh => one - y * y,
            Act::Relu => {
                if y > T::c(0.0) {
                    one
                } else {
                    T::c(0.0)
                }
            }
            Act::Elu => {
                if y > T::c(0.0) {
                    one
                } else {
                    y + one
                }
            }
            Act::Sigmoid => y * (one - y),
        }
    }
    /// d²y/dx² as a function of the output y (for the WGAN gradient penalty's double backward).
    #[inline(always)]
    pub fn deriv2<T: Real>(self, y: T) -> T {
        let one = T::c(1.0);
        match self {
            Act::Identity | Act::Relu => T::c(0.0),
            Act::Tanh => T::c(-2.0) * y * (one - y * y),
            Act::Elu => {
                if y > T::c(0.0) {
                    T::c(0.0)
                } else {
                    y + one
                }
            }
            Act::Sigmoid => y * (one - y) * (one - T::c(2.0) * y),
        }
    }
    /// `d ← d ⊙ f'(y)` (backward and tangent propagation alike).
    pub fn backward_inplace<T: Real>(self, y: &DMatrix<T>, d: &mut DMatrix<T>) {
        if self == Act::Identity {
            return;
        }
        for (di, &yi) in d.as_mut_slice().iter_mut().zip(y.as_slice()) {
            *di *= self.deriv(yi);
        }
    }
}

/// `y = W x + b`, W: out × in, x: in × batch.
#[derive(Clone, Debug)]
pub struct Linear<T: Real> {
    /// Weight, out × in.
    pub w: Param<T>,
    /// Bias, out × 1.
    pub b: Param<T>,
}

impl<T: Real> Linear<T> {
    /// LeCun-normal init scaled by `gain` (weights std = gain/√in), zero bias.
    pub fn new(inp: usize, out: usize, gain: f64, rng: &mut Rng) -> Self {
        let std = gain / (inp.max(1) as f64).sqrt();
        Linear {
            w: Param::new(randn(out, inp, std, rng)),
            b: Param::zeros(out, 1),
        }
    }
    /// Input width.
    pub fn inp(&self) -> usize {
        self.w.value.ncols()
    }
    /// Output width.
    pub fn out(&self) -> usize {
        self.w.value.nrows()
    }
    /// Forward into a preallocated `out × batch` buffer.
    pub fn forward_into(&self, x: &DMatrix<T>, y: &mut DMatrix<T>) {
        gemm(T::c(0.0), y, T::c(1.0), &self.w.value, Tr::N, x, Tr::N);
        add_col_bias(y, &self.b.value);
    }
    /// Allocating forward.
    pub fn forward(&self, x: &DMatrix<T>) -> DMatrix<T> {
        let mut y = DMatrix::zeros(self.out(), x.ncols());
        self.forward_into(x, &mut y);
        y
    }
    /// Accumulate dW += dy xᵀ, db += Σ dy; return dx = Wᵀ dy.
    pub fn backward(&mut self, x: &DMatrix<T>, dy: &DMatrix<T>) -> DMatrix<T> {
        self.backward_params(x, dy);
        let mut dx = DMatrix::zeros(self.inp(), dy.ncols());
        gemm(
            T::c(0.0),
            &mut dx,
            T::c(1.0),
            &self.w.value,
            Tr::T,
            dy,
            Tr::N,
        );
        dx
    }
    /// Parameter gradients only (first layer: the input gradient is not needed).
    pub fn backward_params(&mut self, x: &DMatrix<T>, dy: &DMatrix<T>) {
        gemm(T::c(1.0), &mut self.w.grad, T::c(1.0), dy, Tr::N, x, Tr::T);
        add_row_sums(dy, &mut self.b.grad);
    }
    /// Tangent of y: dy = W dx + V_w x + v_b (dx = None means the input is constant).
    pub fn jvp(
        &self,
        x: &DMatrix<T>,
        dx: Option<&DMatrix<T>>,
        vw: &DMatrix<T>,
        vb: &DMatrix<T>,
    ) -> DMatrix<T> {
        let mut t = DMatrix::zeros(self.out(), x.ncols());
        gemm(T::c(0.0), &mut t, T::c(1.0), vw, Tr::N, x, Tr::N);
        if let Some(dx) = dx {
            gemm(
                T::c(1.0),
                &mut t,
                T::c(1.0),
                &self.w.value,
                Tr::N,
                dx,
                Tr::N,
            );
        }
        add_col_bias(&mut t, vb);
        t
    }
}

impl<T: Real> Module<T> for Linear<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        f("w", &self.w);
        f("b", &self.b);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        f("w", &mut self.w);
        f("b", &mut self.b);
    }
}

/// Multi-layer perceptron: Linear → act → … → Linear → out_act.
#[derive(Clone, Debug)]
pub struct Mlp<T: Real> {
    /// Layers in order.
    pub layers: Vec<Linear<T>>,
    /// Hidden activation.
    pub act: Act,
    /// Output activation.
    pub out_act: Act,
}

/// Activations cached by [`Mlp::forward`]: `xs[i]` is the input of layer i, `xs.last()` the output.
#[derive(Clone, Debug)]
pub struct MlpCache<T: Real> {
    /// Inputs of every layer followed by the final output.
    pub xs: Vec<DMatrix<T>>,
}

impl<T: Real> MlpCache<T> {
    /// Network output.
    pub fn out(&self) -> &DMatrix<T> {
        &self.xs[self.xs.len() - 1]
    }
}

/// Preallocated per-layer outputs for allocation-free inference.
#[derive(Clone, Debug)]
pub struct MlpBuf<T: Real> {
    /// Output of each layer.
    pub hs: Vec<DMatrix<T>>,
}

impl<T: Real> Mlp<T> {
    /// `sizes = [in, h1, …, out]`. The last layer uses `out_gain` (small for policy means).
    pub fn new(sizes: &[usize], act: Act, out_act: Act, out_gain: f64, rng: &mut Rng) -> Self {
        let n = sizes.len().saturating_sub(1);
        let layers = (0..n)
            .map(|i| {
                let gain = if i + 1 == n {
                    out_gain
                } else if act == Act::Relu || act == Act::Elu {
                    2f64.sqrt()
                } else {
                    1.0
                };
                Linear::new(sizes[i], sizes[i + 1], gain, rng)
            })
            .collect();
        Mlp {
            layers,
            act,
            out_act,
        }
    }
    /// Input width.
    pub fn inp(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inp())
    }
    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out())
    }
    fn act_of(&self, i: usize) -> Act {
        if i + 1 == self.layers.len() {
            self.out_act
        } else {
            self.act
        }
    }
    /// Forward keeping activations.
    pub fn forward(&self, x: &DMatrix<T>) -> MlpCache<T> {
        let mut xs = Vec::with_capacity(self.layers.len() + 1);
        xs.push(x.clone());
        for (i, l) in self.layers.iter().enumerate() {
            let mut y = l.forward(&xs[i]);
            self.act_of(i).apply(&mut y);
            xs.push(y);
        }
        MlpCache { xs }
    }
    /// Buffers for [`Mlp::forward_into`] at a batch size.
    pub fn buffers(&self, batch: usize) -> MlpBuf<T> {
        MlpBuf {
            hs: self
                .layers
                .iter()
                .map(|l| DMatrix::zeros(l.out(), batch))
                .collect(),
        }
    }
    /// Allocation-free forward; the output is `buf.hs.last()`.
    pub fn forward_into(&self, x: &DMatrix<T>, buf: &mut MlpBuf<T>) {
        for i in 0..self.layers.len() {
            let (prev, rest) = buf.hs.split_at_mut(i);
            let input = if i == 0 { x } else { &prev[i - 1] };
            self.layers[i].forward_into(input, &mut rest[0]);
            self.act_of(i).apply(&mut rest[0]);
        }
    }
    /// Backward from d(out); accumulates parameter gradients, returns d(input).
    pub fn backward(&mut self, cache: &MlpCache<T>, dout: &DMatrix<T>) -> DMatrix<T> {
        let mut d = dout.clone();
        for i in (0..self.layers.len()).rev() {
            let act = self.act_of(i);
            act.backward_inplace(&cache.xs[i + 1], &mut d);
            d = self.layers[i].backward(&cache.xs[i], &d);
        }
        d
    }
    /// Forward-mode tangent of the output for parameter tangents `tangents` (two per layer,
    /// w then b, in visit order) and an optional input tangent.
    pub fn jvp(
        &self,
        cache: &MlpCache<T>,
        dx: Option<&DMatrix<T>>,
        tangents: &[DMatrix<T>],
    ) -> DMatrix<T> {
        let mut t: Option<DMatrix<T>> = dx.cloned();
        for (i, l) in self.layers.iter().enumerate() {
            let mut ti = l.jvp(
                &cache.xs[i],
                t.as_ref(),
                &tangents[2 * i],
                &tangents[2 * i + 1],
            );
            self.act_of(i).backward_inplace(&cache.xs[i + 1], &mut ti);
            t = Some(ti);
        }
        t.unwrap_or_else(|| DMatrix::zeros(self.out(), cache.xs[0].ncols()))
    }
}

impl<T: Real> Mlp<T> {
    /// WGAN-GP term for a scalar-output MLP: `P = λ · mean_n (‖∇_x D(x_n)‖ − 1)²`.
    /// Accumulates ∂P/∂θ into the gradients (a hand-written double backward: a reverse pass
    /// through the input-gradient computation, then an ordinary backward of the second-order
    /// terms) and returns P.
    pub fn gradient_penalty_backward(&mut self, x: &DMatrix<T>, lambda: T) -> T {
        let cache = self.forward(x);
        let nl = self.layers.len();
        let n = x.ncols();
        let one = T::c(1.0);
        // Input gradient: g_L = 1, e_i = f_i'(z_i) ⊙ g_{i+1}, g_i = W_iᵀ e_i.
        let mut es = vec![DMatrix::zeros(0, 0); nl];
        let mut gs = vec![DMatrix::zeros(0, 0); nl + 1];
        gs[nl] = DMatrix::from_element(1, n, one);
        for i in (0..nl).rev() {
            let mut e = gs[i + 1].clone();
            self.act_of(i).backward_inplace(&cache.xs[i + 1], &mut e);
            let mut g = DMatrix::zeros(self.layers[i].inp(), n);
            gemm(
                T::c(0.0),
                &mut g,
                one,
                &self.layers[i].w.value,
                Tr::T,
                &e,
                Tr::N,
            );
            es[i] = e;
            gs[i] = g;
        }
        // P and ∂P/∂g_0.
        let nf = T::c(n.max(1) as f64);
        let mut penalty = T::c(0.0);
        let mut gbar = DMatrix::zeros(gs[0].nrows(), n);
        for j in 0..n {
            let norm = gs[0].column(j).norm();
            let d = norm - one;
            penalty += lambda * d * d / nf;
            if norm > T::c(0.0) {
                let s = T::c(2.0) * lambda * d / (norm * nf);
                gbar.column_mut(j).copy_from(&(gs[0].column(j) * s));
            }
        }
        // Reverse through g_i = W_iᵀ e_i and e_i = f'(z_i) ⊙ g_{i+1}, bottom to top.
        let mut zbar2: Vec<DMatrix<T>> = Vec::with_capacity(nl);
        for i in 0..nl {
            let mut ebar = DMatrix::zeros(self.layers[i].out(), n);
            gemm(
                T::c(0.0),
                &mut ebar,
                one,
                &self.layers[i].w.value,
                Tr::N,
                &gbar,
                Tr::N,
            );
            gemm(
                one,
                &mut self.layers[i].w.grad,
                one,
                &es[i],
                Tr::N,
                &gbar,
                Tr::T,
            );
            let act = self.act_of(i);
            let y = &cache.xs[i + 1];
            let mut zb = DMatrix::zeros(ebar.nrows(), n);
            let mut next = ebar.clone();
            for ((zv, nv), ((&yv, &eb), &g)) in zb
                .iter_mut()
                .zip(next.iter_mut())
                .zip(y.iter().zip(ebar.iter()).zip(gs[i + 1].iter()))
            {
                *zv = act.deriv2(yv) * g * eb;
                *nv = act.deriv(yv) * eb;
            }
            zbar2.push(zb);
            gbar = next;
        }
        // Ordinary backward of the second-order terms z̄_i through the forward graph.
        let mut ybar: Option<DMatrix<T>> = None;
        for i in (0..nl).rev() {
            let mut zb = zbar2[i].clone();
            if let Some(yb) = &ybar {
                let mut t = yb.clone();
                self.act_of(i).backward_inplace(&cache.xs[i + 1], &mut t);
                zb += t;
            }
            ybar = Some(self.layers[i].backward(&cache.xs[i], &zb));
        }
        penalty
    }
}

impl<T: Real> Module<T> for Mlp<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        for (i, l) in self.layers.iter().enumerate() {
            visit_child(l, &format!("l{i}"), f);
        }
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        for (i, l) in self.layers.iter_mut().enumerate() {
            visit_child_mut(l, &format!("l{i}"), f);
        }
    }
}

#[cfg(test)]
pub(crate) mod gradcheck {
    //! Central-difference gradient checking used by every layer test.
    use crate::params::{Module, ModuleExt};

    /// Max relative error between analytic and numeric gradient, with a floor on the
    /// denominator so exact zeros do not blow up the ratio.
    pub fn rel_err(analytic: &[f64], numeric: &[f64]) -> f64 {
        assert_eq!(analytic.len(), numeric.len());
        analytic
            .iter()
            .zip(numeric)
            .map(|(a, n)| (a - n).abs() / a.abs().max(n.abs()).max(1e-3))
            .fold(0.0, f64::max)
    }

    /// Numeric gradient of `loss` w.r.t. a flat vector, by central differences.
    pub fn numeric(x: &[f64], eps: f64, mut loss: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
        let mut x = x.to_vec();
        (0..x.len())
            .map(|i| {
                let x0 = x[i];
                x[i] = x0 + eps;
                let lp = loss(&x);
                x[i] = x0 - eps;
                let lm = loss(&x);
                x[i] = x0;
                (lp - lm) / (2.0 * eps)
            })
            .collect()
    }

    /// Check the parameter gradient of a module: `loss(m)` is the scalar, `grad(m)` runs
    /// forward + backward accumulating into the module's grads. Returns the max rel error.
    pub fn check_params<M: Module<f64> + Clone>(
        m: &M,
        loss: impl Fn(&M) -> f64,
        grad: impl Fn(&mut M),
    ) -> f64 {
        let mut a = m.clone();
        a.zero_grad();
        grad(&mut a);
        let analytic = a.flat_grad();
        let theta = m.flat_params();
        let mut probe = m.clone();
        let num = numeric(&theta, 1e-5, |t| {
            probe.set_flat_params(t).expect("length");
            loss(&probe)
        });
        rel_err(&analytic, &num)
    }
}

#[cfg(test)]
mod tests {
    use super::gradcheck::*;
    use super::*;

    fn rand(r: usize, c: usize, rng: &mut Rng) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.normal())
    }

    #[test]
    fn mlp_gradients_every_activation() {
        for act in [Act::Tanh, Act::Relu, Act::Elu, Act::Sigmoid, Act::Identity] {
            let mut rng = Rng::new(3);
            let mlp = Mlp::<f64>::new(&[5, 7, 6, 3], act, Act::Tanh, 1.0, &mut rng);
            let x = rand(5, 4, &mut rng);
            let r = rand(3, 4, &mut rng);
            let loss = |m: &Mlp<f64>| m.forward(&x).out().component_mul(&r).sum();
            let err = check_params(&mlp, loss, |m| {
                let c = m.forward(&x);
                m.backward(&c, &r);
            });
            assert!(err < 1e-6, "{act:?}: param grad rel err {err:e}");
            // input gradient
            let mut m2 = mlp.clone();
            let c = m2.forward(&x);
            let dx = m2.backward(&c, &r);
            let num = numeric(x.as_slice(), 1e-5, |xs| {
                let xm = DMatrix::from_column_slice(5, 4, xs);
                mlp.forward(&xm).out().component_mul(&r).sum()
            });
            let err = rel_err(dx.as_slice(), &num);
            assert!(err < 1e-6, "{act:?}: input grad rel err {err:e}");
        }
    }

    #[test]
    fn mlp_jvp_matches_directional_difference() {
        use crate::params::ModuleExt;
        let mut rng = Rng::new(5);
        let mlp = Mlp::<f64>::new(&[4, 8, 3], Act::Tanh, Act::Identity, 1.0, &mut rng);
        let x = rand(4, 6, &mut rng);
        let v: Vec<f64> = (0..mlp.num_params()).map(|_| rng.normal()).collect();
        let shapes = mlp.param_shapes();
        let mut off = 0;
        let tangents: Vec<DMatrix<f64>> = shapes
            .iter()
            .map(|(_, (r, c))| {
                let m = DMatrix::from_column_slice(*r, *c, &v[off..off + r * c]);
                off += r * c;
                m
            })
            .collect();
        let jv = mlp.jvp(&mlp.forward(&x), None, &tangents);
        let theta = mlp.flat_params();
        let eps = 1e-6;
        let mut p = mlp.clone();
        let at = |p: &mut Mlp<f64>, s: f64| {
            let t: Vec<f64> = theta.iter().zip(&v).map(|(a, b)| a + s * b).collect();
            p.set_flat_params(&t).expect("len");
            p.forward(&x).out().clone()
        };
        let fd = (at(&mut p, eps) - at(&mut p, -eps)) / (2.0 * eps);
        let err = rel_err(jv.as_slice(), fd.as_slice());
        assert!(err < 1e-6, "jvp rel err {err:e}");
    }

    #[test]
    fn gradient_penalty_double_backward_matches_finite_differences() {
        for act in [Act::Tanh, Act::Elu, Act::Sigmoid, Act::Relu] {
            let mut rng = Rng::new(17);
            let mlp = Mlp::<f64>::new(&[4, 6, 5, 1], act, Act::Identity, 1.0, &mut rng);
            let x = rand(4, 7, &mut rng);
            let penalty = |m: &Mlp<f64>| {
                // ∇_x D by finite-difference-free means: the backward pass of D
                let mut mm = m.clone();
                let c = mm.forward(&x);
                let g = mm.backward(&c, &DMatrix::from_element(1, 7, 1.0));
                (0..7)
                    .map(|j| (g.column(j).norm() - 1.0).powi(2))
                    .sum::<f64>()
                    * 10.0
                    / 7.0
            };
            let mut a = mlp.clone();
            let p = a.gradient_penalty_backward(&x, 10.0);
            assert!((p - penalty(&mlp)).abs() < 1e-12);
            let err = check_params(&mlp, penalty, |m| {
                m.gradient_penalty_backward(&x, 10.0);
            });
            eprintln!("GRADCHECK WGAN-GP double backward ({act:?}): {err:e}");
            assert!(err < 1e-6, "{act:?}: gradient penalty rel err {err:e}");
        }
    }
}

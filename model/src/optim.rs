//! Optimisers over flat parameter vectors (RMSprop, Adam), gradient clipping by global norm and
//! weight clipping (WGAN). Optimiser state is f64 and serde-serialisable so checkpoints can
//! resume exactly.

use crate::params::{Module, ModuleExt};
use crate::real::Real;
use serde::{Deserialize, Serialize};

/// Adam (Kingma & Ba) with bias correction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    /// First moments.
    pub m: Vec<f64>,
    /// Second moments.
    pub v: Vec<f64>,
}

impl Adam {
    /// Usual hyper-parameters (β = 0.9, 0.999, ε = 1e-8) for `n` parameters.
    pub fn new(n: usize, lr: f64) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
    /// One step: θ ← θ − lr · m̂ / (√v̂ + ε) (descent on the gradient).
    pub fn step<T: Real>(&mut self, theta: &mut [T], grad: &[T]) {
        self.t += 1;
        let b1t = 1.0 - self.beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let b2t = 1.0 - self.beta2.powi(self.t.min(i32::MAX as u64) as i32);
        for i in 0..theta.len().min(grad.len()).min(self.m.len()) {
            let g = grad[i].f();
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * g;
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * g * g;
            let mh = self.m[i] / b1t;
            let vh = self.v[i] / b2t;
            theta[i] -= T::c(self.lr * mh / (vh.sqrt() + self.eps));
        }
    }
    /// Step a module using its accumulated gradients.
    pub fn step_module<T: Real, M: Module<T> + ?Sized>(&mut self, m: &mut M) {
        let mut th = m.flat_params();
        self.step(&mut th, &m.flat_grad());
        let _ = m.set_flat_params(&th);
    }
}

/// RMSprop (Tieleman & Hinton; PyTorch form without momentum).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RmsProp {
    /// Learning rate (5e-5 for the WGAN critic).
    pub lr: f64,
    /// Square-average decay.
    pub alpha: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Running mean of g².
    pub sq: Vec<f64>,
}

impl RmsProp {
    /// α = 0.99, ε = 1e-8 for `n` parameters.
    pub fn new(n: usize, lr: f64) -> Self {
        RmsProp {
            lr,
            alpha: 0.99,
            eps: 1e-8,
            sq: vec![0.0; n],
        }
    }
    /// One step: s ← α s + (1 − α) g², θ ← θ − lr g / (√s + ε).
    pub fn step<T: Real>(&mut self, theta: &mut [T], grad: &[T]) {
        for i in 0..theta.len().min(grad.len()).min(self.sq.len()) {
            let g = grad[i].f();
            self.sq[i] = self.alpha * self.sq[i] + (1.0 - self.alpha) * g * g;
            theta[i] -= T::c(self.lr * g / (self.sq[i].sqrt() + self.eps));
        }
    }
    /// Step a module using its accumulated gradients.
    pub fn step_module<T: Real, M: Module<T> + ?Sized>(&mut self, m: &mut M) {
        let mut th = m.flat_params();
        self.step(&mut th, &m.flat_grad());
        let _ = m.set_flat_params(&th);
    }
}

/// Scale `grad` so its L2 norm is at most `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm<T: Real>(grad: &mut [T], max_norm: f64) -> f64 {
    let norm = grad.iter().map(|g| g.f() * g.f()).sum::<f64>().sqrt();
    if norm > max_norm && norm > 0.0 {
        let s = T::c(max_norm / norm);
        grad.iter_mut().for_each(|g| *g *= s);
    }
    norm
}

/// Clip the accumulated gradients of a module by global norm; returns the norm before.
pub fn clip_module_grad_norm<T: Real, M: Module<T> + ?Sized>(m: &mut M, max_norm: f64) -> f64 {
    let norm = m
        .flat_grad()
        .iter()
        .map(|g| g.f() * g.f())
        .sum::<f64>()
        .sqrt();
    if norm > max_norm && norm > 0.0 {
        let s = T::c(max_norm / norm);
        m.visit_mut(&mut |_, p| p.grad.iter_mut().for_each(|g| *g *= s));
    }
    norm
}

/// Clamp every parameter to [−c, c] (WGAN weight clipping).
pub fn clip_weights<T: Real, M: Module<T> + ?Sized>(m: &mut M, c: f64) {
    let (lo, hi) = (T::c(-c), T::c(c));
    m.visit_mut(&mut |_, p| {
        p.value.iter_mut().for_each(|v| {
            if *v < lo {
                *v = lo
            } else if *v > hi {
                *v = hi
            }
        })
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_matches_hand_computed_steps() {
        let mut opt = Adam::new(2, 0.1);
        let mut th = [1.0f64, -2.0];
        opt.step(&mut th, &[0.5, -4.0]);
        // step 1: m̂ = g, v̂ = g² → Δ = lr·g/(|g|+ε) ≈ ±lr
        assert!((th[0] - (1.0 - 0.1 * 0.5 / (0.5 + 1e-8))).abs() < 1e-15);
        assert!((th[1] - (-2.0 + 0.1 * 4.0 / (4.0 + 1e-8))).abs() < 1e-15);
        opt.step(&mut th, &[1.0, 0.0]);
        // step 2 for θ0: m = 0.9·0.05 + 0.1·1 = 0.145, v = 0.999·0.00025 + 0.001·1 = 0.00124975
        let (m, v) = (0.145, 0.00124975);
        let mh = m / (1.0 - 0.81);
        let vh: f64 = v / (1.0 - 0.998001);
        let expect = (1.0 - 0.1 * 0.5 / (0.5 + 1e-8)) - 0.1 * mh / (vh.sqrt() + 1e-8);
        assert!((th[0] - expect).abs() < 1e-12, "{} vs {expect}", th[0]);
        // state round-trips through JSON
        let s = serde_json::to_string(&opt).expect("ser");
        let back: Adam = serde_json::from_str(&s).expect("de");
        assert_eq!(back, opt);
    }

    #[test]
    fn rmsprop_matches_hand_computed_steps_and_clipping() {
        let mut opt = RmsProp::new(1, 0.01);
        let mut th = [0.3f64];
        opt.step(&mut th, &[2.0]);
        // s = 0.01·4 = 0.04, Δ = 0.01·2/0.2 = 0.1
        assert!((th[0] - (0.3 - 0.01 * 2.0 / (0.2 + 1e-8))).abs() < 1e-15);
        opt.step(&mut th, &[-1.0]);
        let s: f64 = 0.99 * 0.04 + 0.01;
        assert!(
            (th[0] - (0.3 - 0.01 * 2.0 / (0.2 + 1e-8) + 0.01 / (s.sqrt() + 1e-8))).abs() < 1e-15
        );
        let mut g = [3.0f64, 4.0];
        let n = clip_grad_norm(&mut g, 1.0);
        assert_eq!(n, 5.0);
        assert!((g[0] - 0.6).abs() < 1e-15 && (g[1] - 0.8).abs() < 1e-15);
        let mut lin = crate::layers::Linear::<f64>::new(3, 2, 5.0, &mut crate::rng::Rng::new(1));
        clip_weights(&mut lin, 0.01);
        assert!(lin.w.value.iter().all(|v| v.abs() <= 0.01));
        assert!(lin.w.value.iter().any(|v| v.abs() == 0.01));
    }
}

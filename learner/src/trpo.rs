//! The TRPO update (Schulman et al. 2015) over a flat parameter vector, independent of the
//! network: the caller supplies the surrogate gradient, Fisher-vector products and an
//! evaluator of (surrogate, mean KL) at candidate parameters.

use crate::cg::{conjugate_gradient, dot};
use serde::{Deserialize, Serialize};

/// TRPO hyper-parameters (docs/design.md §5.6).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrpoConfig {
    /// δ: the KL trust-region radius.
    pub max_kl: f64,
    pub damping: f64,
    pub cg_iters: usize,
    /// Maximum step halvings in the line search.
    pub backtracks: usize,
    /// Accept a step whose KL is at most this multiple of δ.
    pub kl_slack: f64,
}

impl Default for TrpoConfig {
    fn default() -> Self {
        TrpoConfig {
            max_kl: 0.01,
            damping: 0.1,
            cg_iters: 10,
            backtracks: 10,
            kl_slack: 1.5,
        }
    }
}

/// What one TRPO step did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrpoStats {
    pub accepted: bool,
    /// Mean KL between the old and the accepted policy (0 when reverted).
    pub kl: f64,
    /// Surrogate improvement of the accepted step (0 when reverted).
    pub surrogate_gain: f64,
    /// Improvement predicted by the linearised surrogate for the full step.
    pub expected_gain: f64,
    pub backtracks: usize,
    pub cg_iterations: usize,
    pub grad_norm: f64,
    pub step_norm: f64,
}

/// One TRPO update from `theta`.
///
/// - `g` is ∇θ of the surrogate at `theta` (to be maximised);
/// - `fvp(v)` returns F v (without damping; damping is added here);
/// - `eval(θ')` returns the surrogate and the mean KL(π_θ ‖ π_θ') at θ'.
///
/// Returns the new parameters (`theta` unchanged if no step was accepted) and the stats.
pub fn trpo_step(
    theta: &[f64],
    g: &[f64],
    mut fvp: impl FnMut(&[f64]) -> Vec<f64>,
    mut eval: impl FnMut(&[f64]) -> (f64, f64),
    surrogate_before: f64,
    cfg: &TrpoConfig,
) -> (Vec<f64>, TrpoStats) {
    let mut stats = TrpoStats {
        grad_norm: dot(g, g).sqrt(),
        ..TrpoStats::default()
    };
    if !stats.grad_norm.is_finite() || stats.grad_norm <= 0.0 {
        return (theta.to_vec(), stats);
    }
    let damping = cfg.damping;
    let mut damped = |v: &[f64]| {
        let mut out = fvp(v);
        for (o, x) in out.iter_mut().zip(v) {
            *o += damping * x;
        }
        out
    };
    let sol = conjugate_gradient(&mut damped, g, cfg.cg_iters, 1e-10);
    stats.cg_iterations = sol.iterations;
    let x = sol.x;
    // xᵀ(F + damping·I)x from CG's own recursion: one Fisher-vector product fewer than
    // forming it (the same value in exact arithmetic; a step that overshoots is caught by
    // the line search's KL check).
    let xfx = sol.x_a_x;
    if !xfx.is_finite() || xfx <= 0.0 {
        return (theta.to_vec(), stats);
    }
    let scale = (2.0 * cfg.max_kl / xfx).sqrt();
    let step: Vec<f64> = x.iter().map(|v| v * scale).collect();
    stats.step_norm = dot(&step, &step).sqrt();
    stats.expected_gain = dot(g, &step);
    let mut fraction = 1.0;
    for k in 0..=cfg.backtracks {
        let candidate: Vec<f64> = theta
            .iter()
            .zip(&step)
            .map(|(t, s)| t + fraction * s)
            .collect();
        let (surr, kl) = eval(&candidate);
        let gain = surr - surrogate_before;
        if surr.is_finite() && kl.is_finite() && kl <= cfg.kl_slack * cfg.max_kl && gain > 0.0 {
            stats.accepted = true;
            stats.kl = kl;
            stats.surrogate_gain = gain;
            stats.backtracks = k;
            return (candidate, stats);
        }
        fraction *= 0.5;
    }
    stats.backtracks = cfg.backtracks;
    (theta.to_vec(), stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_sim::rng::Rng;

    /// A linear-Gaussian contextual bandit with closed-form KL and Fisher:
    /// x ~ N(0, 1), a ~ N(θ₀ + θ₁ x, σ²) with fixed σ, reward r = −(a − (1 + 2x))².
    /// Mean KL between θ and θ' is E[(Δθ₀ + Δθ₁ x)²] / (2σ²) over the batch and
    /// F = E[φ φᵀ] / σ² with φ = (1, x).
    struct Bandit {
        xs: Vec<f64>,
        acts: Vec<f64>,
        adv: Vec<f64>,
        sigma: f64,
    }

    impl Bandit {
        fn mean(theta: &[f64], x: f64) -> f64 {
            theta[0] + theta[1] * x
        }
        fn logp(&self, theta: &[f64], x: f64, a: f64) -> f64 {
            let z = (a - Bandit::mean(theta, x)) / self.sigma;
            -0.5 * z * z
        }
        fn surrogate(&self, old: &[f64], theta: &[f64]) -> f64 {
            let n = self.xs.len() as f64;
            (0..self.xs.len())
                .map(|i| {
                    (self.logp(theta, self.xs[i], self.acts[i])
                        - self.logp(old, self.xs[i], self.acts[i]))
                    .exp()
                        * self.adv[i]
                })
                .sum::<f64>()
                / n
        }
        fn kl(&self, old: &[f64], theta: &[f64]) -> f64 {
            let n = self.xs.len() as f64;
            self.xs
                .iter()
                .map(|&x| (Bandit::mean(theta, x) - Bandit::mean(old, x)).powi(2))
                .sum::<f64>()
                / (2.0 * self.sigma * self.sigma * n)
        }
        fn grad(&self, theta: &[f64]) -> Vec<f64> {
            let n = self.xs.len() as f64;
            let mut g = vec![0.0; 2];
            for i in 0..self.xs.len() {
                let d = (self.acts[i] - Bandit::mean(theta, self.xs[i]))
                    / (self.sigma * self.sigma)
                    * self.adv[i];
                g[0] += d / n;
                g[1] += d * self.xs[i] / n;
            }
            g
        }
        fn fisher(&self, v: &[f64]) -> Vec<f64> {
            let n = self.xs.len() as f64;
            let mut out = vec![0.0; 2];
            for &x in &self.xs {
                let jv = v[0] + v[1] * x;
                out[0] += jv / (self.sigma * self.sigma * n);
                out[1] += jv * x / (self.sigma * self.sigma * n);
            }
            out
        }
    }

    fn expected_return(theta: &[f64], sigma: f64) -> f64 {
        // E[−(θ₀ + θ₁x + σε − 1 − 2x)²] = −((θ₀ − 1)² + (θ₁ − 2)² + σ²).
        -((theta[0] - 1.0).powi(2) + (theta[1] - 2.0).powi(2) + sigma * sigma)
    }

    #[test]
    fn trpo_raises_the_return_and_respects_the_trust_region() {
        let cfg = TrpoConfig::default();
        let sigma = 0.5;
        let mut theta = vec![0.0, 0.0];
        let mut rng = Rng::new(9);
        let start = expected_return(&theta, sigma);
        let mut accepted = 0;
        for _ in 0..30 {
            let xs: Vec<f64> = (0..2000).map(|_| rng.normal_uncached()).collect();
            let acts: Vec<f64> = xs
                .iter()
                .map(|&x| Bandit::mean(&theta, x) + sigma * rng.normal_uncached())
                .collect();
            let rewards: Vec<f64> = xs
                .iter()
                .zip(&acts)
                .map(|(x, a)| -(a - 1.0 - 2.0 * x).powi(2))
                .collect();
            let mean_r = rewards.iter().sum::<f64>() / rewards.len() as f64;
            let adv = rewards.iter().map(|r| r - mean_r).collect();
            let b = Bandit {
                xs,
                acts,
                adv,
                sigma,
            };
            let old = theta.clone();
            let g = b.grad(&theta);
            let before = b.surrogate(&old, &old);
            let (next, stats) = trpo_step(
                &theta,
                &g,
                |v| b.fisher(v),
                |t| (b.surrogate(&old, t), b.kl(&old, t)),
                before,
                &cfg,
            );
            if stats.accepted {
                accepted += 1;
                assert!(stats.kl <= 1.5 * cfg.max_kl + 1e-12, "KL {}", stats.kl);
                assert!((b.kl(&old, &next) - stats.kl).abs() < 1e-12);
                assert!(stats.surrogate_gain > 0.0);
            } else {
                assert_eq!(next, theta, "a rejected step keeps θ");
            }
            theta = next;
        }
        let end = expected_return(&theta, sigma);
        assert!(accepted >= 20, "only {accepted} steps accepted");
        assert!(end > start + 3.0, "return {start} → {end}");
        assert!(
            (theta[0] - 1.0).abs() < 0.3 && (theta[1] - 2.0).abs() < 0.3,
            "θ = {theta:?}"
        );
    }

    #[test]
    fn full_step_lands_on_the_kl_boundary_for_a_quadratic_kl() {
        // With KL exactly ½ Δᵀ F Δ and no damping, the full step has KL = δ.
        let cfg = TrpoConfig {
            damping: 0.0,
            ..TrpoConfig::default()
        };
        let f = [[2.0, 0.3], [0.3, 1.0]];
        let fv = |v: &[f64]| {
            vec![
                f[0][0] * v[0] + f[0][1] * v[1],
                f[1][0] * v[0] + f[1][1] * v[1],
            ]
        };
        let g = [1.0, -0.5];
        let kl = |t: &[f64]| 0.5 * dot(t, &fv(t));
        let (next, stats) = trpo_step(&[0.0, 0.0], &g, fv, |t| (dot(&g, t), kl(t)), 0.0, &cfg);
        assert!(stats.accepted && stats.backtracks == 0);
        assert!((kl(&next) - cfg.max_kl).abs() < 1e-9, "KL {}", kl(&next));
    }

    #[test]
    fn a_step_that_never_improves_is_reverted() {
        let cfg = TrpoConfig::default();
        let (next, stats) = trpo_step(
            &[1.0, 2.0],
            &[1.0, 0.0],
            |v| v.to_vec(),
            |_| (-1.0, 0.0),
            0.0,
            &cfg,
        );
        assert!(!stats.accepted);
        assert_eq!(next, vec![1.0, 2.0]);
        assert_eq!(stats.backtracks, cfg.backtracks);
        // NaN surrogates are never accepted either.
        let (_, stats) = trpo_step(
            &[0.0],
            &[1.0],
            |v| v.to_vec(),
            |_| (f64::NAN, 0.0),
            0.0,
            &cfg,
        );
        assert!(!stats.accepted);
    }
}

//! Diagonal Gaussian with a state-independent learned log-std: log-likelihood, KL, entropy and
//! their gradients. Means are `d × N` (one sample per column), log-std is `d × 1`.

use crate::real::Real;
use nalgebra::DMatrix;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// log π(a | μ, σ) per sample (length N).
pub fn log_prob<T: Real>(mean: &DMatrix<T>, log_std: &DMatrix<T>, act: &DMatrix<T>) -> Vec<T> {
    let d = mean.nrows();
    (0..mean.ncols())
        .map(|j| {
            let mut s = T::c(0.0);
            for i in 0..d {
                let ls = log_std[(i, 0)];
                let z = (act[(i, j)] - mean[(i, j)]) / ls.exp();
                s += T::c(-0.5) * z * z - ls - T::c(0.5 * LN_2PI);
            }
            s
        })
        .collect()
}

/// Gradients of Σ_j w_j log π(a_j) w.r.t. the means (d × N) and the log-std (d × 1).
pub fn log_prob_backward<T: Real>(
    mean: &DMatrix<T>,
    log_std: &DMatrix<T>,
    act: &DMatrix<T>,
    w: &[T],
) -> (DMatrix<T>, DMatrix<T>) {
    let d = mean.nrows();
    let mut dmean = DMatrix::zeros(d, mean.ncols());
    let mut dls = DMatrix::zeros(d, 1);
    for (j, &wj) in w.iter().enumerate().take(mean.ncols()) {
        for i in 0..d {
            let inv_var = (T::c(-2.0) * log_std[(i, 0)]).exp();
            let diff = act[(i, j)] - mean[(i, j)];
            dmean[(i, j)] = wj * diff * inv_var;
            dls[(i, 0)] += wj * (diff * diff * inv_var - T::c(1.0));
        }
    }
    (dmean, dls)
}

/// KL(old ‖ new) per sample for diagonal Gaussians.
pub fn kl<T: Real>(
    mean_old: &DMatrix<T>,
    ls_old: &DMatrix<T>,
    mean_new: &DMatrix<T>,
    ls_new: &DMatrix<T>,
) -> Vec<T> {
    let d = mean_old.nrows();
    (0..mean_old.ncols())
        .map(|j| {
            let mut s = T::c(0.0);
            for i in 0..d {
                let (lo, ln) = (ls_old[(i, 0)], ls_new[(i, 0)]);
                let dm = mean_old[(i, j)] - mean_new[(i, j)];
                s += ln - lo
                    + ((T::c(2.0) * lo).exp() + dm * dm) / (T::c(2.0) * (T::c(2.0) * ln).exp())
                    - T::c(0.5);
            }
            s
        })
        .collect()
}

/// Gradients of Σ_j w_j KL_j(old ‖ new) w.r.t. the new means and new log-std.
pub fn kl_backward<T: Real>(
    mean_old: &DMatrix<T>,
    ls_old: &DMatrix<T>,
    mean_new: &DMatrix<T>,
    ls_new: &DMatrix<T>,
    w: &[T],
) -> (DMatrix<T>, DMatrix<T>) {
    let d = mean_old.nrows();
    let mut dmean = DMatrix::zeros(d, mean_new.ncols());
    let mut dls = DMatrix::zeros(d, 1);
    for (j, &wj) in w.iter().enumerate().take(mean_new.ncols()) {
        for i in 0..d {
            let (lo, ln) = (ls_old[(i, 0)], ls_new[(i, 0)]);
            let inv_var_n = (T::c(-2.0) * ln).exp();
            let dm = mean_new[(i, j)] - mean_old[(i, j)];
            dmean[(i, j)] = wj * dm * inv_var_n;
            // d/dln [ln + (σo² + dm²) e^{-2ln}/2] = 1 − (σo² + dm²) e^{-2ln}
            dls[(i, 0)] += wj * (T::c(1.0) - ((T::c(2.0) * lo).exp() + dm * dm) * inv_var_n);
        }
    }
    (dmean, dls)
}

/// Entropy of the diagonal Gaussian (state-independent).
pub fn entropy<T: Real>(log_std: &DMatrix<T>) -> T {
    let mut s = T::c(0.0);
    for &ls in log_std.iter() {
        s += ls + T::c(0.5 * (1.0 + LN_2PI));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;
    use crate::rng::Rng;

    #[test]
    fn log_prob_closed_form_and_gradients() {
        let mut rng = Rng::new(41);
        let (d, n) = (3, 5);
        let mean = DMatrix::from_fn(d, n, |_, _| rng.normal());
        let ls = DMatrix::from_fn(d, 1, |_, _| 0.3 * rng.normal());
        let act = DMatrix::from_fn(d, n, |_, _| rng.normal());
        let w: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        // closed form for sample 0 against the univariate density product
        let mut p = 1.0;
        for i in 0..d {
            let s = ls[(i, 0)].exp();
            let z = (act[(i, 0)] - mean[(i, 0)]) / s;
            p *= (-0.5 * z * z).exp() / (s * (2.0 * std::f64::consts::PI).sqrt());
        }
        assert!((log_prob(&mean, &ls, &act)[0] - p.ln()).abs() < 1e-12);
        let obj = |m: &DMatrix<f64>, l: &DMatrix<f64>| {
            log_prob(m, l, &act)
                .iter()
                .zip(&w)
                .map(|(a, b)| a * b)
                .sum::<f64>()
        };
        let (dm, dl) = log_prob_backward(&mean, &ls, &act, &w);
        let nm = numeric(mean.as_slice(), 1e-5, |v| {
            obj(&DMatrix::from_column_slice(d, n, v), &ls)
        });
        let nl = numeric(ls.as_slice(), 1e-5, |v| {
            obj(&mean, &DMatrix::from_column_slice(d, 1, v))
        });
        let (e1, e2) = (rel_err(dm.as_slice(), &nm), rel_err(dl.as_slice(), &nl));
        eprintln!("GRADCHECK gaussian logp dmean {e1:e} dlogstd {e2:e}");
        assert!(e1 < 1e-6 && e2 < 1e-6, "logp grads {e1:e} {e2:e}");
    }

    #[test]
    fn kl_closed_form_and_gradients() {
        let mut rng = Rng::new(42);
        let (d, n) = (3, 4);
        let mo = DMatrix::from_fn(d, n, |_, _| rng.normal());
        let lo = DMatrix::from_fn(d, 1, |_, _| 0.3 * rng.normal());
        let mn = DMatrix::from_fn(d, n, |_, _| rng.normal());
        let ln = DMatrix::from_fn(d, 1, |_, _| 0.3 * rng.normal());
        let w: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
        assert!(kl(&mo, &lo, &mo, &lo).iter().all(|v| v.abs() < 1e-14));
        // 1-D closed form: ln(σn/σo) + (σo² + Δ²)/(2σn²) − ½
        let k0: f64 = (0..d)
            .map(|i| {
                let (so, sn) = (lo[(i, 0)].exp(), ln[(i, 0)].exp());
                (sn / so).ln() + (so * so + (mo[(i, 0)] - mn[(i, 0)]).powi(2)) / (2.0 * sn * sn)
                    - 0.5
            })
            .sum();
        assert!((kl(&mo, &lo, &mn, &ln)[0] - k0).abs() < 1e-12);
        let obj = |m: &DMatrix<f64>, l: &DMatrix<f64>| {
            kl(&mo, &lo, m, l)
                .iter()
                .zip(&w)
                .map(|(a, b)| a * b)
                .sum::<f64>()
        };
        let (dm, dl) = kl_backward(&mo, &lo, &mn, &ln, &w);
        let nm = numeric(mn.as_slice(), 1e-5, |v| {
            obj(&DMatrix::from_column_slice(d, n, v), &ln)
        });
        let nl = numeric(ln.as_slice(), 1e-5, |v| {
            obj(&mn, &DMatrix::from_column_slice(d, 1, v))
        });
        let (e1, e2) = (rel_err(dm.as_slice(), &nm), rel_err(dl.as_slice(), &nl));
        eprintln!("GRADCHECK gaussian kl dmean {e1:e} dlogstd {e2:e}");
        assert!(e1 < 1e-6 && e2 < 1e-6, "kl grads {e1:e} {e2:e}");
    }

    #[test]
    fn entropy_matches_monte_carlo() {
        let mut rng = Rng::new(43);
        let ls = DMatrix::<f64>::from_column_slice(3, 1, &[-0.5, 0.2, 0.0]);
        let n = 200_000;
        let mean = DMatrix::zeros(3, n);
        let act = DMatrix::from_fn(3, n, |i, _| ls[(i, 0)].exp() * rng.normal());
        let mc = -log_prob(&mean, &ls, &act).iter().sum::<f64>() / n as f64;
        let h = entropy(&ls);
        assert!((mc - h).abs() < 0.01, "entropy {h} vs Monte Carlo {mc}");
    }
}

//! Gaussian pieces the baselines share (Cholesky with a named failure, log density, sampling).

use super::spec::BaselineError;
use crate::rng::Rng;
use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

pub(super) fn chol(m: DMatrix<f64>, comp: usize) -> Result<Cholesky<f64, Dyn>, BaselineError> {
    Cholesky::new(m).ok_or(BaselineError::NotPositiveDefinite(comp))
}

pub(super) fn log_gauss(ch: &Cholesky<f64, Dyn>, diff: &DVector<f64>) -> f64 {
    let l = ch.l_dirty();
    let y = l
        .solve_lower_triangular(diff)
        .unwrap_or_else(|| DVector::from_element(diff.len(), f64::INFINITY));
    let logdet: f64 = (0..diff.len()).map(|i| l[(i, i)].ln()).sum::<f64>() * 2.0;
    -0.5 * (y.dot(&y) + logdet + diff.len() as f64 * (2.0 * std::f64::consts::PI).ln())
}

pub(super) fn sample_gauss(
    mean: &DVector<f64>,
    ch: &Cholesky<f64, Dyn>,
    rng: &mut Rng,
) -> DVector<f64> {
    let z = DVector::from_fn(mean.len(), |_, _| rng.normal());
    mean + ch.l() * z
}

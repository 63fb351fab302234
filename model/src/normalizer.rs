//! Per-dimension input normaliser fitted on expert demonstrations.

use crate::real::Real;
use nalgebra::DMatrix;

/// `x ↦ (x − mean) / std`, per dimension. Constant dimensions (std below 1e-6) get std 1 so
/// they map to 0 instead of blowing up.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer<T: Real> {
    /// Per-dimension mean (dim × 1).
    pub mean: DMatrix<T>,
    /// Per-dimension standard deviation (dim × 1), always > 0.
    pub std: DMatrix<T>,
}

/// The scale of a hidden input dimension (see [`Normalizer::hide`]).
pub const HIDDEN_SCALE: f64 = 1e30;

impl<T: Real> Normalizer<T> {
    /// Identity normaliser.
    pub fn identity(dim: usize) -> Self {
        Normalizer {
            mean: DMatrix::zeros(dim, 1),
            std: DMatrix::from_element(dim, 1, T::c(1.0)),
        }
    }
    /// Fit on samples (dim × N, one sample per column).
    pub fn fit(x: &DMatrix<T>) -> Self {
        let (d, n) = x.shape();
        let mut mean = vec![0.0f64; d];
        let mut m2 = vec![0.0f64; d];
        for j in 0..n {
            for i in 0..d {
                mean[i] += x[(i, j)].f();
            }
        }
        let nf = n.max(1) as f64;
        mean.iter_mut().for_each(|m| *m /= nf);
        for j in 0..n {
            for i in 0..d {
                let dv = x[(i, j)].f() - mean[i];
                m2[i] += dv * dv;
            }
        }
        let std: Vec<T> = m2
            .iter()
            .map(|s| {
                let sd = (s / nf).sqrt();
                T::c(if sd < 1e-6 { 1.0 } else { sd })
            })
            .collect();
        Normalizer {
            mean: DMatrix::from_iterator(d, 1, mean.into_iter().map(T::c)),
            std: DMatrix::from_vec(d, 1, std),
        }
    }
    /// Hides input dimensions `idx` from the network: mean 0 and a scale of
    /// [`HIDDEN_SCALE`], so a normalised value there is ≈ 1e-30 × the raw input — below the
    /// rounding of anything it is added to — and its weights get no usable gradient. Finite
    /// (snapshots refuse non-finite scales) and representable in f32, so actors hide the
    /// same dimensions.
    pub fn hide(&mut self, idx: &[usize]) {
        for &i in idx {
            if i < self.dim() {
                self.mean[i] = T::c(0.0);
                self.std[i] = T::c(HIDDEN_SCALE);
            }
        }
    }
    /// Width.
    pub fn dim(&self) -> usize {
        self.mean.nrows()
    }
    /// Normalise in place (columns are samples).
    pub fn apply(&self, x: &mut DMatrix<T>) {
        let d = self.dim();
        let (m, s) = (self.mean.as_slice(), self.std.as_slice());
        for col in x.as_mut_slice().chunks_exact_mut(d.max(1)) {
            for i in 0..d {
                col[i] = (col[i] - m[i]) / s[i];
            }
        }
    }
    /// Normalise into a buffer of the same shape.
    pub fn apply_into(&self, x: &DMatrix<T>, out: &mut DMatrix<T>) {
        out.copy_from(x);
        self.apply(out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_normaliser_gives_zero_mean_unit_std() {
        let mut rng = crate::rng::Rng::new(3);
        let x = DMatrix::<f64>::from_fn(3, 1000, |i, _| {
            if i == 2 {
                5.0
            } else {
                4.0 + (i as f64 + 1.0) * rng.normal()
            }
        });
        let nz = Normalizer::fit(&x);
        let mut y = x.clone();
        nz.apply(&mut y);
        for i in 0..2 {
            let row = y.row(i);
            let mean = row.mean();
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / 1000.0;
            assert!(
                mean.abs() < 1e-12 && (var - 1.0).abs() < 1e-12,
                "dim {i}: {mean} {var}"
            );
        }
        assert!(y.row(2).iter().all(|v| *v == 0.0), "constant dim maps to 0");
    }

    /// A hidden dimension normalises to ≈ 0 whatever its value (the policy's output does not
    /// change by a bit when it moves), the others are untouched, and the hidden scale survives a
    /// snapshot round trip in f32 (actors see what the learner saw).
    #[test]
    fn hidden_dimensions_normalise_to_zero_and_survive_a_snapshot() {
        use crate::config::ModelConfig;
        use crate::nets::Policy;
        use crate::policy::{GaussianPolicy, SeqBatch};
        let mut rng = crate::rng::Rng::new(4);
        let cfg = ModelConfig::tiny();
        let d = cfg.obs_dim();
        let x = DMatrix::<f64>::from_fn(d, 50, |_, _| 2.0 * rng.normal() + 1.0);
        let mut nz = Normalizer::fit(&x);
        let plain = nz.clone();
        nz.hide(&[67, 68, 72]);
        let (mut a, mut b) = (x.clone(), x.clone());
        nz.apply(&mut a);
        plain.apply(&mut b);
        for i in 0..d {
            if [67, 68, 72].contains(&i) {
                assert!(a.row(i).iter().all(|v| v.abs() < 1e-28), "dim {i} hidden");
            } else {
                assert_eq!(a.row(i), b.row(i), "dim {i} untouched");
            }
        }
        let mut p = Policy::<f64>::new(&cfg);
        p.set_normalizer(nz);
        let mut moved = x.clone();
        for j in 0..50 {
            moved[(67, j)] += 10.0;
            moved[(72, j)] -= 3.0;
        }
        let mean =
            |p: &Policy<f64>, o: &DMatrix<f64>| p.forward(&SeqBatch::new(o.clone(), 10, 5)).0;
        assert_eq!(
            mean(&p, &x),
            mean(&p, &moved),
            "hidden inputs change nothing"
        );
        let bytes = crate::snapshot::Snapshot::from_policy(&p, 1)
            .to_bytes()
            .expect("encode");
        let q: Policy<f32> = crate::snapshot::Snapshot::from_bytes(&bytes)
            .and_then(|s| s.load_policy())
            .expect("load");
        assert_eq!(q.normalizer().std[67], HIDDEN_SCALE as f32);
        assert_eq!(q.normalizer().mean[67], 0.0);
        assert!(q.normalizer().std[0].is_finite());
    }
}

//! Static Gaussian (SG): one Gaussian over actions, maximum likelihood, whatever the state.

use super::gauss::{chol, log_gauss, sample_gauss};
use super::spec::{BaselineError, BaselineSpec, FrameBaseline};
use crate::config::ModelConfig;
use crate::rng::Rng;
use crate::snapshot::{Snapshot, SnapshotError, Tensor};
use nalgebra::{Cholesky, DMatrix, DVector};
use std::collections::BTreeMap;

/// `kind` of a Static Gaussian snapshot.
pub const KIND_SG: &str = "static_gaussian";

/// The registry's entry.
pub const SPEC: BaselineSpec = BaselineSpec {
    name: "sg",
    snapshot_kind: KIND_SG,
    fitting: "fitting the static Gaussian",
    fit: |data| Ok(Box::new(StaticGaussian::fit(data.actions, 1e-6)?)),
    load: |snap| Ok(Box::new(StaticGaussian::from_snapshot(snap)?)),
};

/// Static Gaussian: one Gaussian over actions, maximum likelihood (mean, full covariance).
#[derive(Clone, Debug, PartialEq)]
pub struct StaticGaussian {
    /// MLE mean.
    pub mean: DVector<f64>,
    /// MLE covariance (1/N), plus `reg`·I.
    pub cov: DMatrix<f64>,
}

impl StaticGaussian {
    /// Fit to actions (d × N).
    pub fn fit(actions: &DMatrix<f64>, reg: f64) -> Result<Self, BaselineError> {
        let (d, n) = actions.shape();
        if n < 2 {
            return Err(BaselineError::TooFewSamples { need: 2, got: n });
        }
        let mean = actions.column_mean();
        let mut cov = DMatrix::zeros(d, d);
        for j in 0..n {
            let c = actions.column(j) - &mean;
            cov += &c * c.transpose();
        }
        cov /= n as f64;
        for i in 0..d {
            cov[(i, i)] += reg;
        }
        chol(cov.clone(), 0)?;
        Ok(StaticGaussian { mean, cov })
    }
    /// Draw one action.
    pub fn sample(&self, rng: &mut Rng) -> DVector<f64> {
        match Cholesky::new(self.cov.clone()) {
            Some(ch) => sample_gauss(&self.mean, &ch, rng),
            None => self.mean.clone(),
        }
    }
    /// log density of an action.
    pub fn log_prob(&self, a: &DVector<f64>) -> f64 {
        match Cholesky::new(self.cov.clone()) {
            Some(ch) => log_gauss(&ch, &(a - &self.mean)),
            None => f64::NEG_INFINITY,
        }
    }

    /// Its snapshot (`sg.mean`, `sg.cov`).
    pub fn to_snapshot(&self, config: &ModelConfig, version: u64) -> Snapshot {
        let sg = self;
        let mut tensors = BTreeMap::new();
        tensors.insert(
            "sg.mean".into(),
            Tensor::from_matrix(&DMatrix::from_column_slice(
                sg.mean.len(),
                1,
                sg.mean.as_slice(),
            )),
        );
        tensors.insert("sg.cov".into(), Tensor::from_matrix(&sg.cov));
        Snapshot {
            kind: KIND_SG.into(),
            version,
            config: config.clone(),
            extra: String::new(),
            tensors,
        }
    }

    /// Loads it from a snapshot of kind [`KIND_SG`].
    pub fn from_snapshot(snap: &Snapshot) -> Result<StaticGaussian, SnapshotError> {
        snap.expect_kind(KIND_SG)?;
        let d = snap
            .tensors
            .get("sg.mean")
            .map(|t| t.rows)
            .ok_or_else(|| SnapshotError::MissingTensor("sg.mean".into()))?;
        let mean = snap.take::<f64>("sg.mean", (d, 1))?;
        let cov = snap.take::<f64>("sg.cov", (d, d))?;
        Ok(StaticGaussian {
            mean: mean.column(0).into_owned(),
            cov,
        })
    }
}

impl FrameBaseline for StaticGaussian {
    fn act(&self, _: &[f32], rng: Option<&mut Rng>) -> [f64; 3] {
        let a = match rng {
            Some(rng) => self.sample(rng),
            None => self.mean.clone(),
        };
        [a[0], a[1], a[2]]
    }

    fn to_snapshot(&self, config: &ModelConfig, version: u64) -> Snapshot {
        StaticGaussian::to_snapshot(self, config, version)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn static_gaussian_recovers_known_moments() {
        let mut rng = Rng::new(1);
        let mean = DVector::from_vec(vec![0.1, 0.5, 0.05]);
        let cov = DMatrix::from_row_slice(
            3,
            3,
            &[0.04, 0.01, 0.0, 0.01, 0.09, -0.02, 0.0, -0.02, 0.01],
        );
        let l = Cholesky::new(cov.clone()).expect("pd").l();
        let n = 100_000;
        let acts = DMatrix::from_fn(3, n, |_, _| 0.0);
        let mut acts = acts;
        for j in 0..n {
            let z = DVector::from_fn(3, |_, _| rng.normal());
            acts.set_column(j, &(&mean + &l * z));
        }
        let sg = StaticGaussian::fit(&acts, 0.0).expect("fit");
        assert!((&sg.mean - &mean).amax() < 0.003, "mean {}", sg.mean);
        assert!((&sg.cov - &cov).amax() < 0.002, "cov {}", sg.cov);
        let s = sg.sample(&mut rng);
        assert_eq!(s.len(), 3);
        assert!(sg.log_prob(&mean) > sg.log_prob(&(&mean + DVector::from_element(3, 0.5))));
    }

    #[test]
    fn a_static_gaussian_round_trips_through_its_snapshot() {
        let mut rng = Rng::new(9);
        let a = DMatrix::from_fn(3, 400, |_, _| 0.1 * rng.normal());
        let sg = StaticGaussian::fit(&a, 1e-6).expect("sg");
        let bytes = sg
            .to_snapshot(&ModelConfig::tiny(), 3)
            .to_bytes()
            .expect("enc");
        let back = Snapshot::from_bytes(&bytes)
            .and_then(|s| StaticGaussian::from_snapshot(&s))
            .expect("dec");
        assert_eq!(back, sg);
        // Through the registry, by the snapshot's kind, the same actions.
        let snap = Snapshot::from_bytes(&bytes).expect("dec");
        let loaded = crate::baselines::load(&snap)
            .expect("a baseline kind")
            .expect("loads");
        assert_eq!(loaded.act(&[], None), FrameBaseline::act(&sg, &[], None));
        // A baseline snapshot is not a policy.
        assert!(matches!(
            snap.load_policy::<f64>(),
            Err(SnapshotError::BadField { field: "kind", .. })
        ));
    }
}

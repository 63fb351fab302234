//! Mixture Regression (MR): a GMM over the joint [normalised features; action] fitted by EM,
//! actions by Gaussian-mixture regression. f64 throughout; all linear algebra through
//! nalgebra's Cholesky.

use super::gauss::{chol, log_gauss, sample_gauss};
use super::spec::{BaselineError, BaselineSpec, FitData, FrameBaseline};
use crate::config::ModelConfig;
use crate::normalizer::Normalizer;
use crate::rng::Rng;
use crate::snapshot::{Snapshot, SnapshotError, Tensor};
use nalgebra::{Cholesky, DMatrix, DVector, Dyn};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `kind` of a Mixture Regression snapshot.
pub const KIND_MR: &str = "mixture_regression";

/// The registry's entry.
pub const SPEC: BaselineSpec = BaselineSpec {
    name: "mr",
    snapshot_kind: KIND_MR,
    fitting: "fitting the mixture regression (EM)",
    fit: fit_to_demos,
    load: |snap| Ok(Box::new(MixtureRegression::from_snapshot(snap)?)),
};

/// EM over the joint [features; action] on a thinned set of frames (at most ≈ 8 000: EM's cost
/// grows with frames × components × d², and neighbouring frames add little).
fn fit_to_demos(data: FitData<'_>) -> Result<Box<dyn FrameBaseline>, BaselineError> {
    let (x, a) = (data.obs, data.actions);
    let stride = (x.ncols() / 8_000).max(1);
    let keep: Vec<usize> = (0..x.ncols()).step_by(stride).collect();
    let em = EmConfig {
        components: 5,
        max_iters: 60,
        seed: data.seed,
        ..EmConfig::default()
    };
    let thin = |m: &DMatrix<f64>| m.select_columns(&keep);
    Ok(Box::new(MixtureRegression::fit(&thin(x), &thin(a), &em)?))
}

/// One mixture component with its regression pieces precomputed.
#[derive(Clone, Debug, PartialEq)]
pub struct Component {
    /// Mixing weight π_k.
    pub weight: f64,
    /// Joint mean [μ_x; μ_a].
    pub mean: DVector<f64>,
    /// Joint covariance.
    pub cov: DMatrix<f64>,
}

/// Mixture Regression: a GMM over the joint [normalised features; action].
#[derive(Clone, Debug)]
pub struct MixtureRegression {
    /// Components.
    pub comps: Vec<Component>,
    /// Feature width.
    pub dx: usize,
    /// Action width.
    pub da: usize,
    /// Feature normaliser (fitted on the training features).
    pub norm: Normalizer<f64>,
    /// Final mean log-likelihood per sample.
    pub log_likelihood: f64,
    /// EM iterations run.
    pub iterations: usize,
    cond: Vec<CondPart>,
}

#[derive(Clone, Debug)]
struct CondPart {
    chol_xx: Cholesky<f64, Dyn>,
    /// Σ_ax Σ_xx⁻¹ (da × dx).
    gain: DMatrix<f64>,
    chol_cond: Cholesky<f64, Dyn>,
}

/// EM settings.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct EmConfig {
    /// Components K.
    pub components: usize,
    /// Max EM iterations.
    pub max_iters: usize,
    /// Stop when the mean log-likelihood improves by less than this.
    pub tol: f64,
    /// Added to every covariance diagonal (normalised units).
    pub reg: f64,
    /// Seed for k-means++ initialisation.
    pub seed: u64,
}

impl Default for EmConfig {
    fn default() -> Self {
        EmConfig {
            components: 8,
            max_iters: 200,
            tol: 1e-6,
            reg: 1e-3,
            seed: 0,
        }
    }
}

impl MixtureRegression {
    /// Fit by EM on features x (dx × N) and actions a (da × N).
    pub fn fit(x: &DMatrix<f64>, a: &DMatrix<f64>, cfg: &EmConfig) -> Result<Self, BaselineError> {
        let (dx, n) = x.shape();
        let da = a.nrows();
        if a.ncols() != n {
            return Err(BaselineError::Mismatch(n, a.ncols()));
        }
        let k = cfg.components.max(1);
        if n < 2 * k {
            return Err(BaselineError::TooFewSamples {
                need: 2 * k,
                got: n,
            });
        }
        let norm = Normalizer::fit(x);
        let mut xn = x.clone();
        norm.apply(&mut xn);
        let d = dx + da;
        let z = DMatrix::from_fn(
            d,
            n,
            |i, j| if i < dx { xn[(i, j)] } else { a[(i - dx, j)] },
        );
        // k-means++ seeding of the means.
        let mut rng = Rng::new(cfg.seed);
        let mut centers: Vec<DVector<f64>> = vec![z.column(rng.below(n)).into_owned()];
        let mut d2 = vec![f64::INFINITY; n];
        while centers.len() < k {
            let c = &centers[centers.len() - 1];
            for (j, dj) in d2.iter_mut().enumerate() {
                *dj = dj.min((z.column(j) - c).norm_squared());
            }
            let total: f64 = d2.iter().sum();
            let mut r = rng.uniform() * total;
            let mut pick = n - 1;
            for (j, dj) in d2.iter().enumerate() {
                if r < *dj {
                    pick = j;
                    break;
                }
                r -= dj;
            }
            centers.push(z.column(pick).into_owned());
        }
        let gmean = z.column_mean();
        let mut gcov = DMatrix::zeros(d, d);
        for j in 0..n {
            let c = z.column(j) - &gmean;
            gcov += &c * c.transpose();
        }
        gcov /= n as f64;
        let reg_eye = DMatrix::<f64>::identity(d, d) * cfg.reg;
        let mut comps: Vec<Component> = centers
            .into_iter()
            .map(|mean| Component {
                weight: 1.0 / k as f64,
                mean,
                cov: &gcov + &reg_eye,
            })
            .collect();
        let mut resp = DMatrix::zeros(k, n);
        let mut prev = f64::NEG_INFINITY;
        let mut ll = prev;
        let mut iters = 0;
        for it in 0..cfg.max_iters.max(1) {
            iters = it + 1;
            // E step (log-sum-exp).
            let chols: Vec<_> = comps
                .iter()
                .enumerate()
                .map(|(c, cp)| chol(cp.cov.clone(), c))
                .collect::<Result<_, _>>()?;
            ll = 0.0;
            for j in 0..n {
                let zj = z.column(j).into_owned();
                let mut lp = vec![0.0; k];
                for c in 0..k {
                    lp[c] = comps[c].weight.max(1e-300).ln()
                        + log_gauss(&chols[c], &(&zj - &comps[c].mean));
                }
                let mx = lp.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let lse = mx + lp.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
                ll += lse;
                for c in 0..k {
                    resp[(c, j)] = (lp[c] - lse).exp();
                }
            }
            ll /= n as f64;
            // M step.
            for (c, comp) in comps.iter_mut().enumerate() {
                let nk: f64 = resp.row(c).sum().max(1e-10);
                let mut mean = DVector::zeros(d);
                for j in 0..n {
                    mean += z.column(j) * resp[(c, j)];
                }
                mean /= nk;
                let mut cov = DMatrix::zeros(d, d);
                for j in 0..n {
                    let df = z.column(j) - &mean;
                    cov += (&df * df.transpose()) * resp[(c, j)];
                }
                cov /= nk;
                cov += &reg_eye;
                *comp = Component {
                    weight: nk / n as f64,
                    mean,
                    cov,
                };
            }
            if (ll - prev).abs() < cfg.tol {
                break;
            }
            prev = ll;
        }
        let mut mr = MixtureRegression {
            comps,
            dx,
            da,
            norm,
            log_likelihood: ll,
            iterations: iters,
            cond: Vec::new(),
        };
        mr.prepare()?;
        Ok(mr)
    }

    /// Rebuild from stored components (e.g. a snapshot); recomputes the regression pieces.
    pub fn from_parts(
        comps: Vec<Component>,
        dx: usize,
        da: usize,
        norm: Normalizer<f64>,
    ) -> Result<Self, BaselineError> {
        let mut mr = MixtureRegression {
            comps,
            dx,
            da,
            norm,
            log_likelihood: f64::NAN,
            iterations: 0,
            cond: Vec::new(),
        };
        mr.prepare()?;
        Ok(mr)
    }

    fn prepare(&mut self) -> Result<(), BaselineError> {
        let (dx, da) = (self.dx, self.da);
        self.cond = self
            .comps
            .iter()
            .enumerate()
            .map(|(c, comp)| {
                let sxx = comp.cov.view((0, 0), (dx, dx)).into_owned();
                let sax = comp.cov.view((dx, 0), (da, dx)).into_owned();
                let saa = comp.cov.view((dx, dx), (da, da)).into_owned();
                let chol_xx = chol(sxx, c)?;
                // gain = Σ_ax Σ_xx⁻¹ = (Σ_xx⁻¹ Σ_xa)ᵀ
                let gain = chol_xx.solve(&sax.transpose()).transpose();
                let cond = &saa - &gain * sax.transpose();
                let chol_cond = chol((&cond + cond.transpose()) * 0.5, c)?;
                Ok(CondPart {
                    chol_xx,
                    gain,
                    chol_cond,
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(())
    }

    /// Component responsibilities h_k(x) and conditional means μ_{a|x,k} for raw features x.
    fn conditionals(&self, x: &[f64]) -> (Vec<f64>, Vec<DVector<f64>>) {
        let mut xm = DMatrix::from_column_slice(self.dx, 1, x);
        self.norm.apply(&mut xm);
        let xv = xm.column(0).into_owned();
        let mut lw = Vec::with_capacity(self.comps.len());
        let mut means = Vec::with_capacity(self.comps.len());
        for (comp, cp) in self.comps.iter().zip(&self.cond) {
            let mx = comp.mean.rows(0, self.dx).into_owned();
            let ma = comp.mean.rows(self.dx, self.da).into_owned();
            let diff = &xv - &mx;
            lw.push(comp.weight.max(1e-300).ln() + log_gauss(&cp.chol_xx, &diff));
            means.push(ma + &cp.gain * diff);
        }
        let mx = lw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut h: Vec<f64> = lw.iter().map(|v| (v - mx).exp()).collect();
        let s: f64 = h.iter().sum();
        h.iter_mut().for_each(|v| *v /= s);
        (h, means)
    }

    /// GMR prediction: E[a | x] = Σ_k h_k(x) μ_{a|x,k}.
    pub fn predict_mean(&self, x: &[f64]) -> DVector<f64> {
        let (h, means) = self.conditionals(x);
        let mut out = DVector::zeros(self.da);
        for (hk, mk) in h.iter().zip(&means) {
            out += mk * *hk;
        }
        out
    }

    /// Sample a ~ p(a | x): pick k ~ h(x), then N(μ_{a|x,k}, Σ_{a|x,k}).
    pub fn sample(&self, x: &[f64], rng: &mut Rng) -> DVector<f64> {
        let (h, means) = self.conditionals(x);
        let mut r = rng.uniform();
        let mut k = h.len() - 1;
        for (i, hi) in h.iter().enumerate() {
            if r < *hi {
                k = i;
                break;
            }
            r -= hi;
        }
        sample_gauss(&means[k], &self.cond[k].chol_cond, rng)
    }

    /// Its snapshot (`mr.weights` K×1, `mr.means` d×K, `mr.cov.<k>` d×d, `mr.norm.mean`,
    /// `mr.norm.std`; dx in `extra`).
    pub fn to_snapshot(&self, config: &ModelConfig, version: u64) -> Snapshot {
        let mr = self;
        let mut tensors = BTreeMap::new();
        let k = mr.comps.len();
        let d = mr.dx + mr.da;
        tensors.insert(
            "mr.weights".into(),
            Tensor::from_matrix(&DMatrix::from_iterator(
                k,
                1,
                mr.comps.iter().map(|c| c.weight),
            )),
        );
        tensors.insert(
            "mr.means".into(),
            Tensor::from_matrix(&DMatrix::from_fn(d, k, |i, j| mr.comps[j].mean[i])),
        );
        for (i, c) in mr.comps.iter().enumerate() {
            tensors.insert(format!("mr.cov.{i}"), Tensor::from_matrix(&c.cov));
        }
        tensors.insert("mr.norm.mean".into(), Tensor::from_matrix(&mr.norm.mean));
        tensors.insert("mr.norm.std".into(), Tensor::from_matrix(&mr.norm.std));
        Snapshot {
            kind: KIND_MR.into(),
            version,
            config: config.clone(),
            extra: format!("{{\"dx\":{}}}", mr.dx),
            tensors,
        }
    }

    /// Loads it from a snapshot of kind [`KIND_MR`].
    pub fn from_snapshot(snap: &Snapshot) -> Result<MixtureRegression, SnapshotError> {
        snap.expect_kind(KIND_MR)?;
        let extra: serde_json::Value =
            serde_json::from_str(&snap.extra).map_err(|e| SnapshotError::BadField {
                field: "extra",
                msg: e.to_string(),
            })?;
        let dx = extra
            .get("dx")
            .and_then(|v| v.as_u64())
            .ok_or(SnapshotError::MissingField("extra.dx"))? as usize;
        let k = snap
            .tensors
            .get("mr.weights")
            .map(|t| t.rows)
            .ok_or_else(|| SnapshotError::MissingTensor("mr.weights".into()))?;
        let d = snap
            .tensors
            .get("mr.means")
            .map(|t| t.rows)
            .ok_or_else(|| SnapshotError::MissingTensor("mr.means".into()))?;
        if dx >= d {
            return Err(SnapshotError::BadField {
                field: "extra",
                msg: format!("dx = {dx} but the joint width is {d}"),
            });
        }
        let w = snap.take::<f64>("mr.weights", (k, 1))?;
        let means = snap.take::<f64>("mr.means", (d, k))?;
        let mut comps = Vec::with_capacity(k);
        for i in 0..k {
            let cov = snap.take::<f64>(&format!("mr.cov.{i}"), (d, d))?;
            comps.push(Component {
                weight: w[(i, 0)],
                mean: means.column(i).into_owned(),
                cov,
            });
        }
        let norm = Normalizer {
            mean: snap.take("mr.norm.mean", (dx, 1))?,
            std: snap.take("mr.norm.std", (dx, 1))?,
        };
        MixtureRegression::from_parts(comps, dx, d - dx, norm).map_err(|e| {
            SnapshotError::BadField {
                field: "mr",
                msg: e.to_string(),
            }
        })
    }
}

impl FrameBaseline for MixtureRegression {
    fn act(&self, features: &[f32], rng: Option<&mut Rng>) -> [f64; 3] {
        let x: Vec<f64> = features.iter().map(|v| *v as f64).collect();
        let a = match rng {
            Some(rng) => self.sample(&x, rng),
            None => self.predict_mean(&x),
        };
        [a[0], a[1], a[2]]
    }

    fn to_snapshot(&self, config: &ModelConfig, version: u64) -> Snapshot {
        MixtureRegression::to_snapshot(self, config, version)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn em_recovers_a_known_two_component_mixture_and_gmr_regresses() {
        // joint (x, a): component A weight 0.3 around (−2, 1) with a = 1 + 0.5(x+2),
        // component B weight 0.7 around (3, −1) with a = −1 − 0.8(x−3).
        let mut rng = Rng::new(2);
        let n = 6000;
        let mut x = DMatrix::zeros(1, n);
        let mut a = DMatrix::zeros(1, n);
        for j in 0..n {
            let u = rng.normal();
            let e = 0.1 * rng.normal();
            if rng.uniform() < 0.3 {
                x[(0, j)] = -2.0 + 0.5 * u;
                a[(0, j)] = 1.0 + 0.5 * (x[(0, j)] + 2.0) + e;
            } else {
                x[(0, j)] = 3.0 + 0.7 * u;
                a[(0, j)] = -1.0 - 0.8 * (x[(0, j)] - 3.0) + e;
            }
        }
        let mr = MixtureRegression::fit(
            &x,
            &a,
            &EmConfig {
                components: 2,
                reg: 1e-6,
                seed: 3,
                ..Default::default()
            },
        )
        .expect("fit");
        let mut comps: Vec<_> = mr.comps.clone();
        // back to raw x units for comparison
        let (mu, sd) = (mr.norm.mean[(0, 0)], mr.norm.std[(0, 0)]);
        comps.sort_by(|p, q| p.mean[0].total_cmp(&q.mean[0]));
        let (ca, cb) = (&comps[0], &comps[1]);
        assert!(
            (ca.weight - 0.3).abs() < 0.02 && (cb.weight - 0.7).abs() < 0.02,
            "weights {} {}",
            ca.weight,
            cb.weight
        );
        assert!(
            (ca.mean[0] * sd + mu + 2.0).abs() < 0.05,
            "mean xA {}",
            ca.mean[0] * sd + mu
        );
        assert!((cb.mean[0] * sd + mu - 3.0).abs() < 0.05);
        assert!((ca.mean[1] - 1.0).abs() < 0.05 && (cb.mean[1] + 1.0).abs() < 0.05);
        // var(x) per component
        assert!(
            (ca.cov[(0, 0)] * sd * sd - 0.25).abs() < 0.03,
            "var xA {}",
            ca.cov[(0, 0)] * sd * sd
        );
        assert!((cb.cov[(0, 0)] * sd * sd - 0.49).abs() < 0.05);
        // GMR: conditional means follow each component's regression line
        let pa = mr.predict_mean(&[-2.2]);
        assert!(
            (pa[0] - (1.0 + 0.5 * (-0.2))).abs() < 0.05,
            "gmr at −2.2: {}",
            pa[0]
        );
        let pb = mr.predict_mean(&[3.5]);
        assert!(
            (pb[0] - (-1.0 - 0.8 * 0.5)).abs() < 0.05,
            "gmr at 3.5: {}",
            pb[0]
        );
        // sampling near x = 3.5 has the conditional spread (~0.1)
        let s: Vec<f64> = (0..2000).map(|_| mr.sample(&[3.5], &mut rng)[0]).collect();
        let m = s.iter().sum::<f64>() / 2000.0;
        let sdv = (s.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 2000.0).sqrt();
        assert!(
            (m - pb[0]).abs() < 0.02 && (sdv - 0.1).abs() < 0.02,
            "sample mean {m} sd {sdv}"
        );
    }

    #[test]
    fn single_component_gmr_equals_linear_regression_closed_form() {
        let mut rng = Rng::new(5);
        let n = 3000;
        let x = DMatrix::from_fn(2, n, |_, _| rng.normal());
        let a = DMatrix::from_fn(1, n, |_, j| {
            0.5 + 2.0 * x[(0, j)] - 1.0 * x[(1, j)] + 0.01 * rng.normal()
        });
        let mr = MixtureRegression::fit(
            &x,
            &a,
            &EmConfig {
                components: 1,
                reg: 1e-9,
                ..Default::default()
            },
        )
        .expect("fit");
        let p = mr.predict_mean(&[0.3, -0.7]);
        assert!((p[0] - (0.5 + 0.6 + 0.7)).abs() < 0.01, "{}", p[0]);
        assert!(matches!(
            MixtureRegression::fit(
                &x.columns(0, 3).into_owned(),
                &a.columns(0, 3).into_owned(),
                &EmConfig::default()
            ),
            Err(BaselineError::TooFewSamples { .. })
        ));
    }

    #[test]
    fn a_mixture_regression_round_trips_through_its_snapshot() {
        let mut rng = Rng::new(9);
        let x = DMatrix::from_fn(2, 400, |_, _| rng.normal());
        let a = DMatrix::from_fn(3, 400, |i, j| x[(i % 2, j)] * 0.5 + 0.1 * rng.normal());
        let em = EmConfig {
            components: 3,
            ..Default::default()
        };
        let mr = MixtureRegression::fit(&x, &a, &em).expect("mr");
        let bytes = mr
            .to_snapshot(&ModelConfig::tiny(), 3)
            .to_bytes()
            .expect("enc");
        let snap = Snapshot::from_bytes(&bytes).expect("dec");
        let back = MixtureRegression::from_snapshot(&snap).expect("load");
        assert_eq!(back.comps, mr.comps);
        assert_eq!(
            back.predict_mean(&[0.3, -0.2]),
            mr.predict_mean(&[0.3, -0.2])
        );
        let loaded = crate::baselines::load(&snap)
            .expect("a baseline kind")
            .expect("loads");
        assert_eq!(
            loaded.act(&[0.3, -0.2], None),
            FrameBaseline::act(&mr, &[0.3, -0.2], None)
        );
    }
}

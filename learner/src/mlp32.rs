//! The f32 backend of [`crate::update::policy_update`] for MLP policies: the kernels crate's
//! engines ([`magail_kernels::mlp32`]) behind the backend traits [`ValueFit`] and [`TrpoObjective`],
//! so the update itself (GAE, the value-fit schedule, CG, the line search) is the one every
//! precision shares.

use crate::backend::{TrpoObjective, ValueFit};
use crate::batch::PolicyBatch;
use magail_kernels::mlp32::{PolicyEngine, ValueEngine};
use magail_model::nets::{Policy, ValueNet};
use magail_model::params::Module;
use nalgebra::DMatrix;

/// The f32 policy engine over `batch` (`None` if the policy is not an MLP).
pub fn policy_engine(
    policy: &Policy<f64>,
    batch: &PolicyBatch,
    adv: &[f64],
    fvp_shards: &[bool],
) -> Option<PolicyEngine> {
    PolicyEngine::new(policy, batch.mlp_inputs(), adv, fvp_shards)
}

/// One f32 forward and backward pass over `batch` (the unit `magail bench learner` relates the
/// f32 iteration to); `None` for a policy that is not an MLP.
pub fn forward_backward(policy: &Policy<f64>, batch: &PolicyBatch) -> Option<f64> {
    magail_kernels::mlp32::forward_backward(policy, batch.mlp_inputs())
}

/// The value half of the update in f32: one engine over the whole batch for predictions and
/// full-batch steps; a minibatch step builds a small engine of its own (cheaper than one
/// full-batch pass).
pub struct F32ValueFit<'a> {
    states: &'a DMatrix<f64>,
    engine: ValueEngine,
}

impl std::fmt::Debug for F32ValueFit<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("F32ValueFit")
            .field("frames", &self.states.ncols())
            .finish()
    }
}

impl<'a> F32ValueFit<'a> {
    pub fn new(value: &ValueNet<f64>, states: &'a DMatrix<f64>) -> F32ValueFit<'a> {
        F32ValueFit {
            states,
            engine: ValueEngine::new(&value.net, states),
        }
    }
}

impl ValueFit for F32ValueFit<'_> {
    fn predict(&mut self, _: &ValueNet<f64>) -> Vec<f64> {
        self.engine.predict()
    }

    fn loss_grad(
        &mut self,
        value: &mut ValueNet<f64>,
        idx: Option<&[usize]>,
        targets: &[f64],
    ) -> f64 {
        let (loss, grad) = match idx {
            None => self.engine.mse_grad(targets),
            Some(idx) => {
                let states = crate::bc::select_columns(self.states, idx);
                ValueEngine::new(&value.net, &states).mse_grad(targets)
            }
        };
        let mut off = 0;
        value.visit_mut(&mut |_, prm| {
            let n = prm.grad.len();
            prm.grad.as_mut_slice().copy_from_slice(&grad[off..off + n]);
            off += n;
        });
        loss
    }

    fn reload(&mut self, value: &ValueNet<f64>) {
        self.engine.load(&value.net);
    }
}

impl TrpoObjective for PolicyEngine {
    fn surrogate_grad(&mut self) -> (f64, Vec<f64>) {
        PolicyEngine::surrogate_grad(self)
    }

    fn fvp(&mut self, v: &[f64]) -> Vec<f64> {
        PolicyEngine::fvp(self, v)
    }

    fn eval(&mut self, theta: &[f64]) -> (f64, f64) {
        PolicyEngine::eval(self, theta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::params::ModuleExt;

    /// The Fisher is symmetric: uᵀ F v = vᵀ F u (an independent check of the JVP against the
    /// backward pass), and positive: vᵀ F v > 0.
    #[test]
    fn fisher_vector_products_are_symmetric_and_positive() {
        use crate::batch::PolicyBatch;
        use crate::gail::GailState;
        let cfg = crate::fixtures::mlp_only_config();
        let trajs = crate::fixtures::synthetic_trajectories(cfg.model.obs_dim(), 2_100, 300, 5);
        let state = GailState::new(Policy::new(&cfg.model), &cfg);
        let batch = PolicyBatch::new(&state.policy, &trajs, 2);
        let adv = vec![1.0; batch.frames()];
        let mut eng = policy_engine(&state.policy, &batch, &adv, &vec![true; batch.shards()])
            .expect("an MLP policy");
        let mut rng = magail_model::Rng::new(2);
        let n = state.policy.num_params();
        let u: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let v: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let (fu, fv) = (eng.fvp(&u), eng.fvp(&v));
        let (a, b) = (dot(&u, &fv), dot(&v, &fu));
        assert!((a - b).abs() < 1e-5 * a.abs().max(b.abs()), "{a} vs {b}");
        assert!(dot(&v, &fv) > 0.0);
        // Linear in v.
        let w: Vec<f64> = u.iter().zip(&v).map(|(x, y)| 2.0 * x - y).collect();
        let fw = eng.fvp(&w);
        let lin: Vec<f64> = fu.iter().zip(&fv).map(|(x, y)| 2.0 * x - y).collect();
        let err = fw
            .iter()
            .zip(&lin)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        let scale = lin.iter().map(|x| x.abs()).fold(0.0, f64::max);
        assert!(err < 1e-5 * scale, "{err} vs {scale}");
    }
}

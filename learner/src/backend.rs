//! What a precision backend of the policy update implements ([`crate::update`] runs GAE, the
//! value-fit schedule, CG and the line search once, over these): the f64 shard passes in
//! `update.rs`, the f32 engines in [`crate::mlp32`]. A new precision or policy kind implements
//! these two traits; it never writes a second update.

use magail_model::nets::ValueNet;

/// The value half of an update in some precision: predictions over the whole batch and the
/// squared-error gradient on a subset of its frames.
pub(crate) trait ValueFit {
    /// V(s) of every frame, batch order.
    fn predict(&mut self, value: &ValueNet<f64>) -> Vec<f64>;
    /// Mean squared error of V on the frames `idx` (all of them for `None`) against
    /// `targets`; its gradient is left in `value`'s parameter gradients.
    fn loss_grad(
        &mut self,
        value: &mut ValueNet<f64>,
        idx: Option<&[usize]>,
        targets: &[f64],
    ) -> f64;
    /// `value` moved (an optimiser step): whatever was cached from it is stale.
    fn reload(&mut self, value: &ValueNet<f64>);
}

/// TRPO's objective in some precision, at the policy's θ_old with fixed advantages: the
/// surrogate L(θ) = mean of π_θ/π_θold · A and its gradient, Fisher-vector products
/// F v = Jᵀ M J v, and the (surrogate, mean KL) of a candidate θ for the line search.
pub(crate) trait TrpoObjective {
    fn surrogate_grad(&mut self) -> (f64, Vec<f64>);
    fn fvp(&mut self, v: &[f64]) -> Vec<f64>;
    fn eval(&mut self, theta: &[f64]) -> (f64, f64);
}

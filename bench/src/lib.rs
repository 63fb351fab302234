//! The measuring code behind `magail bench`, kept out of the product crates: what each
//! benchmark times is the product code itself (the model's passes, the learner's iteration and
//! BC epoch); this crate only builds the inputs, runs them and reports ratios measured in the
//! same run. The Python and shell side-by-side scripts live beside it in `bench/`.
//!
//! - [`model`]: policy steps per second and the global-memory read against a plain gemm.
//! - [`learner`]: one learner iteration and one BC epoch against one forward+backward pass.

pub mod learner;
pub mod model;

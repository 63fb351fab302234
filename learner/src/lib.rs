//! Training (BC, WGAN critic, GAE, TRPO, InfoGAIL, baselines) and the learner's gRPC service.
//!
//! The optimisation pieces here are independent of the networks: [`cg`] and [`trpo`] work on
//! flat parameter vectors through closures, [`gae`] on reward and value sequences. The training
//! loop over the model crate's policies lands with issue #4 and the service with issue #5.

pub mod cg;
pub mod gae;
pub mod trpo;

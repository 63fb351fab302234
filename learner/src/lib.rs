//! Training (BC, WGAN critic, GAE, TRPO, InfoGAIL, baselines) and, with issue #5, the
//! learner's gRPC service.
//!
//! The optimisation pieces are independent of the networks: [`cg`] and [`trpo`] work on flat
//! parameter vectors through closures, [`gae`] on reward and value sequences. [`bc`] and
//! [`gail`] drive the model crate's policies; [`train`] runs a whole algorithm into a run
//! directory; [`eval`] scores any agent against the experts on held-out seeds; [`service`] is
//! the gRPC learner that trains with remote actors; [`tensorboard`] writes the per-iteration
//! figures as TensorBoard event files.

pub mod backend;
pub mod batch;
pub mod bc;
pub mod camera;
pub mod cg;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod eval;
pub mod fixtures;
pub mod gae;
pub mod gail;
pub mod mlp32;
pub mod rewards;
pub mod selection;
pub mod shards32;
pub mod state;
pub mod tensorboard;
pub mod train;
pub mod trpo;
pub mod update;

//! Training (BC, WGAN critic, GAE, TRPO, InfoGAIL, baselines) and the learner's gRPC service.
//!
//! Training lands with issue #4 and the service with issue #5. This crate exports nothing yet.

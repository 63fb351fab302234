//! Rollouts of frozen policy snapshots in the simulator (used by the distributed actors, by the
//! learner's in-process actors and by evaluation, so those paths cannot drift apart), the
//! actor's gRPC client loop ([`client`]), and the small Prometheus text endpoint that the actor
//! and the learner both serve ([`metrics_http`]).

pub mod client;
pub mod metrics_http;
pub mod rollout;

pub use rollout::{Agent, RolloutError, RolloutOptions, Trajectory, rollout, rollout_parallel};

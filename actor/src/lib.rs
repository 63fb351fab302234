//! Rollouts of frozen policy snapshots in the simulator (used by the distributed actors, by the
//! learner's in-process actors and by evaluation, so those paths cannot drift apart) and the
//! actor's gRPC client loop ([`client`]).

pub mod client;
pub mod rollout;

pub use rollout::{Agent, RolloutError, RolloutOptions, Trajectory, rollout, rollout_parallel};

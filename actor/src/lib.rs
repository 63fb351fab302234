//! Rollouts of frozen policy snapshots in the simulator, and the actor's gRPC client loop.
//!
//! The rollout code lands with single-process training (issue #4) and the client loop with the
//! distributed service (issue #5). This crate exports nothing yet.

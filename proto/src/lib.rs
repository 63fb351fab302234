//! Wire types of the `magail.v1` gRPC protocol and the one place where wire and domain types
//! convert.
//!
//! `magail.proto` (beside this crate) is compiled at build time by `protox` (pure Rust, no
//! system `protoc`) and `tonic-prost-build`; the generated messages, the `LearnerClient` and
//! the `LearnerServer` live in [`v1`], and [`FILE_DESCRIPTOR_SET`] feeds gRPC reflection.
//!
//! # Invariants
//!
//! - **Nothing unvalidated leaves this crate as a domain type.** A [`ValidTrajectory`] can
//!   only be made by [`validate_trajectory`], which checks actor id, dimensions, frame count,
//!   buffer lengths, finiteness of every float, latent code, episode end and version.
//! - **A claimed size is checked before anything is sized from it**: a trajectory's `frames`
//!   against `max_frames` before any length arithmetic (which is overflow-checked), a
//!   snapshot's `total_bytes` against the 1 GiB limit before any buffer exists; the assembler's
//!   memory grows with bytes received, not bytes claimed.
//! - **An assembler never yields bytes whose checksum does not match**, nor a snapshot with a
//!   missing, repeated or reordered chunk; any refused chunk empties it.
//! - **STALE_VERSION means well-formed but old**: stale is decided last, so it is counted
//!   apart from malformed episodes (INVALID_ARGUMENT) and unknown actors.
//! - Nothing here panics on input from outside the process and nothing here does I/O.
//!
//! # Map
//!
//! - [`trajectory`]: [`validate_trajectory`], [`Rejection`] (reason + gRPC code + detail),
//!   [`TrajectoryBuilder`] / [`trajectory_message`] for actors, ack constructors,
//!   [`check_join`], [`Expectations::spec`] and [`max_trajectory_message_bytes`] (the tight
//!   decoding limit).
//! - [`snapshot`]: [`chunk_snapshot`] (≤ 1 MiB chunks sharing one buffer) and
//!   [`SnapshotAssembler`].
//! - [`convert`]: `FrameInfo` ↔ flat wire layout, `Emergent` ↔ `EmergentMetrics`,
//!   KL per `Quantity`, [`validate_evaluate`].
//! - [`auth`]: `authorization: Bearer <token>` interceptors for clients and the server.

pub mod auth;
pub mod convert;
pub mod snapshot;
pub mod trajectory;

/// Generated `magail.v1` messages and enums, `learner_client::LearnerClient` and
/// `learner_server::{Learner, LearnerServer}`.
#[allow(missing_debug_implementations, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("magail.v1");
}

/// Encoded `FileDescriptorSet` of `magail.proto`, for
/// `tonic_reflection::server::Builder::register_encoded_file_descriptor_set`.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("magail_descriptor");

/// Fully qualified name of the service (for health reporting and logs).
pub const SERVICE_NAME: &str = "magail.v1.Learner";

pub use convert::{
    EvalLimits, EvalSpec, PolicyRef, frames_from_flat, frames_to_flat, validate_evaluate,
};
pub use prost::bytes::Bytes;
pub use snapshot::{
    AssembledSnapshot, AssemblyError, MAX_CHUNK_BYTES, MAX_SNAPSHOT_BYTES, PartialSnapshot,
    SnapshotAssembler, SnapshotTooLarge, chunk_snapshot,
};
pub use trajectory::{
    ACTION_DIM, ActorPredicate, BuildError, Ending, Expectations, INFO_DIM, KnownActors,
    OBS_CAMERA_TRUNK, OBS_FEATURES, Rejection, TrajectoryBuilder, TrajectoryHeader,
    TrajectoryParts, ValidTrajectory, accepted_ack, check_join, max_trajectory_message_bytes,
    status_code, trajectory_message, validate_trajectory,
};

//! Trajectories: building the wire message on the actor, validating it on the learner.
//!
//! [`validate_trajectory`] is the only way to obtain a [`ValidTrajectory`]; its checks run in a
//! fixed order, cheapest and most fundamental first:
//!
//! 1. `actor_id` is known (UNKNOWN_ACTOR);
//! 2. `obs_dim`, `action_dim`, `info_dim` match (BAD_DIMENSIONS);
//! 3. `frames` is in `1..=max_frames` (BAD_LENGTH) — before anything is sized from it;
//! 4. every buffer holds exactly `frames × width` values (BAD_LENGTH);
//! 5. every float is finite (NON_FINITE), `rollout_seconds` included;
//! 6. the latent code matches the run (BAD_LATENT) and `end` is a known value (BAD_FIELD);
//! 7. `policy_version` is the current version (STALE_VERSION).
//!
//! So STALE_VERSION always means "a well-formed episode of another version", which keeps the
//! stale counter apart from the malformed ones.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fmt;
use std::hash::BuildHasher;

use magail_sim::FrameInfo;
use magail_sim::env::N_INFO;

use crate::v1::{EpisodeEnd, JoinRequest, RejectReason, Trajectory, TrajectoryAck, TrajectorySpec};

/// Width of one per-frame info record on the wire: the fields of [`FrameInfo`] in
/// [`FrameInfo::NAMES`] order.
pub const INFO_DIM: usize = N_INFO;

/// Width of one action on the wire (steer, accel, brake).
pub const ACTION_DIM: usize = 3;

/// An upper bound on the encoded size of any trajectory that validation can accept with this
/// shape: the tight value for `LearnerServer::max_decoding_message_size` and
/// `JoinResponse.max_message_bytes`, so memory per in-flight message is bounded by what a
/// legal episode needs (about 188 KB for 500 frames of the 73 features, 6.3 MB for the
/// 3×32×32 camera) instead of tonic's blanket 4 MiB.
pub fn max_trajectory_message_bytes(obs_dim: usize, action_dim: usize, max_frames: usize) -> usize {
    // Packed floats are 4 bytes each; each of the 4 buffers adds a tag and a length varint
    // (at most 11 bytes); the 11 scalar fields take at most 11 bytes each.
    let per_frame = obs_dim
        .saturating_add(action_dim)
        .saturating_add(1)
        .saturating_add(INFO_DIM);
    max_frames
        .saturating_mul(per_frame)
        .saturating_mul(4)
        .saturating_add(4 * 11 + 11 * 11)
}

/// Who the learner currently knows; implemented for the usual id collections.
pub trait KnownActors {
    /// Whether `actor_id` was assigned by this learner and has not left.
    fn contains_actor(&self, actor_id: u64) -> bool;
}

impl<S: BuildHasher> KnownActors for HashSet<u64, S> {
    fn contains_actor(&self, actor_id: u64) -> bool {
        self.contains(&actor_id)
    }
}

impl<V, S: BuildHasher> KnownActors for HashMap<u64, V, S> {
    fn contains_actor(&self, actor_id: u64) -> bool {
        self.contains_key(&actor_id)
    }
}

impl KnownActors for BTreeSet<u64> {
    fn contains_actor(&self, actor_id: u64) -> bool {
        self.contains(&actor_id)
    }
}

impl<V> KnownActors for BTreeMap<u64, V> {
    fn contains_actor(&self, actor_id: u64) -> bool {
        self.contains_key(&actor_id)
    }
}

impl KnownActors for [u64] {
    fn contains_actor(&self, actor_id: u64) -> bool {
        self.contains(&actor_id)
    }
}

/// Adapts a predicate (e.g. a lookup in the learner's registry) to [`KnownActors`].
#[derive(Clone, Copy)]
pub struct ActorPredicate<F>(pub F);

impl<F: Fn(u64) -> bool> KnownActors for ActorPredicate<F> {
    fn contains_actor(&self, actor_id: u64) -> bool {
        (self.0)(actor_id)
    }
}

impl<F> fmt::Debug for ActorPredicate<F> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ActorPredicate(..)")
    }
}

/// What the learner accepts right now. `info_dim` is not configurable: it is [`INFO_DIM`].
#[derive(Clone, Copy)]
pub struct Expectations<'a> {
    /// Required observation width.
    pub obs_dim: usize,
    /// Required action width (normally [`ACTION_DIM`]).
    pub action_dim: usize,
    /// Largest accepted frame count (the episode length).
    pub max_frames: usize,
    /// The only accepted policy version.
    pub current_version: u64,
    /// Number of categorical latent codes (InfoGAIL); 0 when trajectories carry none.
    pub latent_codes: u32,
    /// The actors the learner knows.
    pub known_actors: &'a (dyn KnownActors + Sync),
}

impl fmt::Debug for Expectations<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Expectations")
            .field("obs_dim", &self.obs_dim)
            .field("action_dim", &self.action_dim)
            .field("max_frames", &self.max_frames)
            .field("current_version", &self.current_version)
            .field("latent_codes", &self.latent_codes)
            .finish_non_exhaustive()
    }
}

impl Expectations<'_> {
    /// The `TrajectorySpec` to send in `JoinResponse`, from the same values validation uses.
    pub fn spec(&self) -> TrajectorySpec {
        TrajectorySpec {
            obs_dim: u32::try_from(self.obs_dim).unwrap_or(u32::MAX),
            action_dim: u32::try_from(self.action_dim).unwrap_or(u32::MAX),
            info_dim: INFO_DIM as u32,
            max_frames: self.max_frames as u64,
            latent_codes: self.latent_codes,
            info_names: FrameInfo::NAMES.iter().map(|n| (*n).to_owned()).collect(),
        }
    }
}

/// Observation kind of the features runs (the sim's 73-value vector).
pub const OBS_FEATURES: &str = "features";
/// Observation kind of camera runs: the frozen trunk's output of the camera raster followed by
/// its auxiliary features, computed by the actor with the trunk in the policy snapshot.
pub const OBS_CAMERA_TRUNK: &str = "camera-trunk";

/// Checks a `JoinRequest` against the run before an id is handed out: FAILED_PRECONDITION
/// naming the field when the actor's simulator produces other widths or cannot run episodes
/// of `episode_frames`, INVALID_ARGUMENT when it declares no environments or no capabilities.
pub fn check_join(
    req: &JoinRequest,
    spec: &TrajectorySpec,
    episode_frames: u32,
    observation_kind: &str,
) -> Result<(), tonic::Status> {
    let Some(caps) = req.capabilities.as_ref() else {
        return Err(tonic::Status::invalid_argument("capabilities are missing"));
    };
    if caps.num_envs == 0 {
        return Err(tonic::Status::invalid_argument(
            "capabilities.num_envs is 0",
        ));
    }
    // A camera-trunk run's observation width comes from the trunk the snapshots carry, so the
    // actor must declare the kind rather than the width.
    let features = observation_kind == OBS_FEATURES;
    if !features && !caps.observation_kinds.iter().any(|k| k == observation_kind) {
        return Err(tonic::Status::failed_precondition(format!(
            "this run needs observation kind {observation_kind:?}; the actor offers {:?}",
            caps.observation_kinds
        )));
    }
    for (field, got, want) in [
        ("obs_dim", caps.obs_dim, spec.obs_dim),
        ("action_dim", caps.action_dim, spec.action_dim),
        ("info_dim", caps.info_dim, spec.info_dim),
    ] {
        if got != want && (features || field != "obs_dim") {
            return Err(tonic::Status::failed_precondition(format!(
                "capabilities.{field} is {got}, this run needs {want}"
            )));
        }
    }
    if caps.max_episode_frames != 0 && caps.max_episode_frames < episode_frames {
        return Err(tonic::Status::failed_precondition(format!(
            "capabilities.max_episode_frames is {}, this run needs {episode_frames}",
            caps.max_episode_frames
        )));
    }
    Ok(())
}

/// The gRPC status code a rejection reason corresponds to: INVALID_ARGUMENT for malformed
/// episodes, FAILED_PRECONDITION for stale versions and unknown actors, RESOURCE_EXHAUSTED for
/// a full queue, ALREADY_EXISTS for a duplicate, OK for UNSPECIFIED (no rejection).
pub fn status_code(reason: RejectReason) -> tonic::Code {
    match reason {
        RejectReason::Unspecified => tonic::Code::Ok,
        RejectReason::StaleVersion | RejectReason::UnknownActor => tonic::Code::FailedPrecondition,
        RejectReason::QueueFull => tonic::Code::ResourceExhausted,
        RejectReason::Duplicate => tonic::Code::AlreadyExists,
        RejectReason::BadDimensions
        | RejectReason::NonFinite
        | RejectReason::BadLength
        | RejectReason::BadLatent
        | RejectReason::BadField => tonic::Code::InvalidArgument,
    }
}

/// Why a trajectory was refused: a reason for metrics and a sentence naming the field.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}: {detail}", reason.as_str_name())]
pub struct Rejection {
    reason: RejectReason,
    detail: String,
}

impl Rejection {
    /// A rejection for `reason`; `detail` should name the field and the value. `UNSPECIFIED`
    /// is not a rejection and becomes `BAD_FIELD`.
    pub fn new(reason: RejectReason, detail: impl Into<String>) -> Rejection {
        let reason = if reason == RejectReason::Unspecified {
            RejectReason::BadField
        } else {
            reason
        };
        Rejection {
            reason,
            detail: detail.into(),
        }
    }

    /// The learner's queue is full (or the actor is over its in-flight window).
    pub fn queue_full(detail: impl Into<String>) -> Rejection {
        Rejection::new(RejectReason::QueueFull, detail)
    }

    /// The actor already sent an episode with this sequence number.
    pub fn duplicate(actor_id: u64, sequence: u64) -> Rejection {
        Rejection::new(
            RejectReason::Duplicate,
            format!("sequence {sequence} of actor {actor_id} was already received"),
        )
    }

    /// The rejection an ack describes, `None` when the ack is an acceptance.
    pub fn from_ack(ack: &TrajectoryAck) -> Option<Rejection> {
        if ack.accepted {
            return None;
        }
        let reason = RejectReason::try_from(ack.reason).unwrap_or(RejectReason::BadField);
        Some(Rejection::new(reason, ack.detail.clone()))
    }

    pub fn reason(&self) -> RejectReason {
        self.reason
    }

    /// The sentence naming the field, e.g. `observations[1234] is NaN (frame 16, column 66)`.
    pub fn detail(&self) -> &str {
        &self.detail
    }

    /// See [`status_code`].
    pub fn code(&self) -> tonic::Code {
        status_code(self.reason)
    }

    /// A well-formed episode of another policy version (counted apart from invalid ones).
    pub fn is_stale(&self) -> bool {
        self.reason == RejectReason::StaleVersion
    }

    /// The episode itself is malformed (INVALID_ARGUMENT).
    pub fn is_malformed(&self) -> bool {
        self.code() == tonic::Code::InvalidArgument
    }

    /// The rejection as a gRPC status, for handlers that fail a call with it.
    pub fn to_status(&self) -> tonic::Status {
        tonic::Status::new(self.code(), self.to_string())
    }

    /// The acknowledgement telling the actor about this rejection.
    pub fn to_ack(&self, sequence: u64, current_version: u64) -> TrajectoryAck {
        TrajectoryAck {
            sequence,
            accepted: false,
            reason: self.reason as i32,
            detail: self.detail.clone(),
            code: self.code() as i32,
            current_version,
        }
    }
}

impl From<Rejection> for tonic::Status {
    fn from(r: Rejection) -> tonic::Status {
        r.to_status()
    }
}

/// The acknowledgement of an accepted episode.
pub fn accepted_ack(sequence: u64, current_version: u64) -> TrajectoryAck {
    TrajectoryAck {
        sequence,
        accepted: true,
        reason: RejectReason::Unspecified as i32,
        detail: String::new(),
        code: tonic::Code::Ok as i32,
        current_version,
    }
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Ending {
    /// The frame limit was reached; the last state is not terminal (bootstrap from it).
    TimeLimit,
    /// The simulator ended the episode; the last state is terminal.
    Terminated,
}

impl From<Ending> for EpisodeEnd {
    fn from(e: Ending) -> EpisodeEnd {
        match e {
            Ending::TimeLimit => EpisodeEnd::TimeLimit,
            Ending::Terminated => EpisodeEnd::Terminated,
        }
    }
}

impl TryFrom<EpisodeEnd> for Ending {
    type Error = Rejection;
    fn try_from(e: EpisodeEnd) -> Result<Ending, Rejection> {
        match e {
            EpisodeEnd::TimeLimit => Ok(Ending::TimeLimit),
            EpisodeEnd::Terminated => Ok(Ending::Terminated),
            EpisodeEnd::Unspecified => Err(Rejection::new(
                RejectReason::BadField,
                "end is EPISODE_END_UNSPECIFIED",
            )),
        }
    }
}

/// A trajectory that passed [`validate_trajectory`]: dimensions, lengths, finiteness, latent
/// code, version and actor id all checked. It can only be made by validation, so holding one
/// is proof of those checks.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidTrajectory {
    actor_id: u64,
    sequence: u64,
    policy_version: u64,
    episode_seed: u64,
    obs_dim: usize,
    action_dim: usize,
    frames: usize,
    observations: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    info: Vec<FrameInfo>,
    latent_code: Option<u32>,
    ending: Ending,
    rollout_seconds: f32,
}

/// The owned contents of a [`ValidTrajectory`], for moving its buffers into a training batch.
/// Invariants as documented on each field hold for parts produced by
/// [`ValidTrajectory::into_parts`].
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectoryParts {
    pub actor_id: u64,
    pub sequence: u64,
    pub policy_version: u64,
    pub episode_seed: u64,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// `frames >= 1`.
    pub frames: usize,
    /// `frames × obs_dim` finite values, frame-major.
    pub observations: Vec<f32>,
    /// `frames × action_dim` finite values, frame-major.
    pub actions: Vec<f32>,
    /// `frames` finite values.
    pub log_probs: Vec<f32>,
    /// `frames` records with finite fields.
    pub info: Vec<FrameInfo>,
    pub latent_code: Option<u32>,
    pub ending: Ending,
    /// Finite and non-negative.
    pub rollout_seconds: f32,
}

impl ValidTrajectory {
    pub fn actor_id(&self) -> u64 {
        self.actor_id
    }
    pub fn sequence(&self) -> u64 {
        self.sequence
    }
    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }
    pub fn episode_seed(&self) -> u64 {
        self.episode_seed
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Number of frames, at least 1.
    pub fn frames(&self) -> usize {
        self.frames
    }
    /// `frames × obs_dim` values, frame-major.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }
    /// `frames × action_dim` values, frame-major.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }
    /// One log-probability per frame.
    pub fn log_probs(&self) -> &[f32] {
        &self.log_probs
    }
    /// One info record per frame.
    pub fn info(&self) -> &[FrameInfo] {
        &self.info
    }
    pub fn latent_code(&self) -> Option<u32> {
        self.latent_code
    }
    pub fn ending(&self) -> Ending {
        self.ending
    }
    pub fn rollout_seconds(&self) -> f32 {
        self.rollout_seconds
    }
    /// Observation of frame `t`, `None` past the end.
    pub fn observation(&self, t: usize) -> Option<&[f32]> {
        frame_slice(&self.observations, self.frames, self.obs_dim, t)
    }
    /// Action of frame `t`, `None` past the end.
    pub fn action(&self, t: usize) -> Option<&[f32]> {
        frame_slice(&self.actions, self.frames, self.action_dim, t)
    }

    /// Moves the buffers out.
    pub fn into_parts(self) -> TrajectoryParts {
        TrajectoryParts {
            actor_id: self.actor_id,
            sequence: self.sequence,
            policy_version: self.policy_version,
            episode_seed: self.episode_seed,
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            frames: self.frames,
            observations: self.observations,
            actions: self.actions,
            log_probs: self.log_probs,
            info: self.info,
            latent_code: self.latent_code,
            ending: self.ending,
            rollout_seconds: self.rollout_seconds,
        }
    }
}

fn frame_slice(buf: &[f32], frames: usize, width: usize, t: usize) -> Option<&[f32]> {
    if t >= frames {
        return None;
    }
    let start = t.checked_mul(width)?;
    buf.get(start..start.checked_add(width)?)
}

fn reject(reason: RejectReason, detail: String) -> Rejection {
    Rejection::new(reason, detail)
}

fn check_dim(field: &str, got: u32, expected: usize) -> Result<usize, Rejection> {
    // A u32 always fits a usize on the 32/64-bit targets this builds for; compare as u64.
    if u64::from(got) != expected as u64 {
        return Err(reject(
            RejectReason::BadDimensions,
            format!("{field} is {got}, expected {expected}"),
        ));
    }
    Ok(expected)
}

fn check_len(field: &str, len: usize, frames: usize, width: usize) -> Result<(), Rejection> {
    let expected = frames.checked_mul(width).ok_or_else(|| {
        reject(
            RejectReason::BadLength,
            format!("{field}: frames {frames} × width {width} overflows"),
        )
    })?;
    if len != expected {
        return Err(reject(
            RejectReason::BadLength,
            format!("{field} has {len} values, expected frames {frames} × {width} = {expected}"),
        ));
    }
    Ok(())
}

fn check_finite(field: &str, xs: &[f32], width: usize) -> Result<(), Rejection> {
    if let Some(i) = xs.iter().position(|x| !x.is_finite()) {
        let w = width.max(1);
        return Err(reject(
            RejectReason::NonFinite,
            format!(
                "{field}[{i}] is {} (frame {}, column {})",
                xs[i],
                i / w,
                i % w
            ),
        ));
    }
    Ok(())
}

/// Checks a decoded trajectory against what the learner accepts and turns it into the domain
/// type, moving (not copying) its buffers. See the module docs for the order of the checks.
/// Allocates nothing before the frame count is known to be within `max_frames` and every
/// buffer length is consistent with it.
pub fn validate_trajectory(
    msg: Trajectory,
    exp: &Expectations<'_>,
) -> Result<ValidTrajectory, Rejection> {
    if !exp.known_actors.contains_actor(msg.actor_id) {
        return Err(reject(
            RejectReason::UnknownActor,
            format!(
                "actor_id {} was not assigned by this learner (join first)",
                msg.actor_id
            ),
        ));
    }
    let obs_dim = check_dim("obs_dim", msg.obs_dim, exp.obs_dim)?;
    let action_dim = check_dim("action_dim", msg.action_dim, exp.action_dim)?;
    let info_dim = check_dim("info_dim", msg.info_dim, INFO_DIM)?;

    if msg.frames == 0 {
        return Err(reject(RejectReason::BadLength, "frames is 0".to_owned()));
    }
    if msg.frames > exp.max_frames as u64 {
        return Err(reject(
            RejectReason::BadLength,
            format!(
                "frames is {}, above the limit of {}",
                msg.frames, exp.max_frames
            ),
        ));
    }
    // In range of `max_frames`, which is a usize.
    let frames = usize::try_from(msg.frames).map_err(|_| {
        reject(
            RejectReason::BadLength,
            format!("frames {} does not fit this platform", msg.frames),
        )
    })?;
    check_len("observations", msg.observations.len(), frames, obs_dim)?;
    check_len("actions", msg.actions.len(), frames, action_dim)?;
    check_len("log_probs", msg.log_probs.len(), frames, 1)?;
    check_len("info", msg.info.len(), frames, info_dim)?;

    check_finite("observations", &msg.observations, obs_dim)?;
    check_finite("actions", &msg.actions, action_dim)?;
    check_finite("log_probs", &msg.log_probs, 1)?;
    check_finite("info", &msg.info, info_dim)?;
    if !msg.rollout_seconds.is_finite() {
        return Err(reject(
            RejectReason::NonFinite,
            format!("rollout_seconds is {}", msg.rollout_seconds),
        ));
    }
    if msg.rollout_seconds < 0.0 {
        return Err(reject(
            RejectReason::BadField,
            format!("rollout_seconds is {}, negative", msg.rollout_seconds),
        ));
    }

    match (exp.latent_codes, msg.latent_code) {
        (0, None) => {}
        (0, Some(c)) => {
            return Err(reject(
                RejectReason::BadLatent,
                format!("latent_code is {c} but this run uses no latent code"),
            ));
        }
        (n, None) => {
            return Err(reject(
                RejectReason::BadLatent,
                format!("latent_code is missing; this run uses {n} codes"),
            ));
        }
        (n, Some(c)) if c >= n => {
            return Err(reject(
                RejectReason::BadLatent,
                format!("latent_code is {c}, not below the {n} codes of this run"),
            ));
        }
        (_, Some(_)) => {}
    }
    let ending = match EpisodeEnd::try_from(msg.end) {
        Ok(e) => Ending::try_from(e)?,
        Err(_) => {
            return Err(reject(
                RejectReason::BadField,
                format!("end is {}, not a known EpisodeEnd value", msg.end),
            ));
        }
    };

    if msg.policy_version != exp.current_version {
        return Err(reject(
            RejectReason::StaleVersion,
            format!(
                "policy_version is {}, the current version is {}",
                msg.policy_version, exp.current_version
            ),
        ));
    }

    let info = crate::convert::frames_from_valid_flat(&msg.info);
    Ok(ValidTrajectory {
        actor_id: msg.actor_id,
        sequence: msg.sequence,
        policy_version: msg.policy_version,
        episode_seed: msg.episode_seed,
        obs_dim,
        action_dim,
        frames,
        observations: msg.observations,
        actions: msg.actions,
        log_probs: msg.log_probs,
        info,
        latent_code: msg.latent_code,
        ending,
        rollout_seconds: msg.rollout_seconds,
    })
}

/// The identity and shape of an episode an actor is about to roll out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrajectoryHeader {
    pub actor_id: u64,
    pub sequence: u64,
    pub policy_version: u64,
    pub episode_seed: u64,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub latent_code: Option<u32>,
}

/// A frame or buffer handed to [`TrajectoryBuilder`] / [`trajectory_message`] had the wrong
/// size (a bug in the caller, reported instead of producing a message the learner rejects).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum BuildError {
    #[error("{field} has {got} values, expected {expected}")]
    Length {
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{field} width {width} does not fit the wire's u32")]
    Width { field: &'static str, width: usize },
}

fn wire_width(field: &'static str, width: usize) -> Result<u32, BuildError> {
    u32::try_from(width).map_err(|_| BuildError::Width { field, width })
}

fn expect_len(field: &'static str, got: usize, expected: usize) -> Result<(), BuildError> {
    if got == expected {
        Ok(())
    } else {
        Err(BuildError::Length {
            field,
            got,
            expected,
        })
    }
}

/// Accumulates an episode frame by frame (one builder per environment of a lockstep batch)
/// and produces the wire [`Trajectory`].
#[derive(Clone, Debug)]
pub struct TrajectoryBuilder {
    header: TrajectoryHeader,
    msg: Trajectory,
    frames: usize,
}

impl TrajectoryBuilder {
    /// A builder with room for `capacity_frames` frames.
    pub fn new(header: TrajectoryHeader, capacity_frames: usize) -> Result<Self, BuildError> {
        let msg = Trajectory {
            actor_id: header.actor_id,
            sequence: header.sequence,
            policy_version: header.policy_version,
            episode_seed: header.episode_seed,
            obs_dim: wire_width("obs_dim", header.obs_dim)?,
            action_dim: wire_width("action_dim", header.action_dim)?,
            info_dim: wire_width("info_dim", INFO_DIM)?,
            frames: 0,
            observations: Vec::with_capacity(capacity_frames.saturating_mul(header.obs_dim)),
            actions: Vec::with_capacity(capacity_frames.saturating_mul(header.action_dim)),
            log_probs: Vec::with_capacity(capacity_frames),
            info: Vec::with_capacity(capacity_frames.saturating_mul(INFO_DIM)),
            latent_code: header.latent_code,
            end: EpisodeEnd::Unspecified as i32,
            rollout_seconds: 0.0,
        };
        Ok(TrajectoryBuilder {
            header,
            msg,
            frames: 0,
        })
    }

    pub fn header(&self) -> &TrajectoryHeader {
        &self.header
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Appends frame t: the observation the policy saw, the action it sampled, the action's
    /// log-probability and the info record the step returned.
    pub fn push_frame(
        &mut self,
        observation: &[f32],
        action: &[f32],
        log_prob: f32,
        info: &FrameInfo,
    ) -> Result<(), BuildError> {
        expect_len("observation", observation.len(), self.header.obs_dim)?;
        expect_len("action", action.len(), self.header.action_dim)?;
        self.msg.observations.extend_from_slice(observation);
        self.msg.actions.extend_from_slice(action);
        self.msg.log_probs.push(log_prob);
        self.msg.info.extend_from_slice(&info.to_array());
        self.frames += 1;
        Ok(())
    }

    /// The finished message.
    pub fn finish(mut self, ending: Ending, rollout_seconds: f32) -> Trajectory {
        self.msg.frames = self.frames as u64;
        self.msg.end = EpisodeEnd::from(ending) as i32;
        self.msg.rollout_seconds = rollout_seconds;
        self.msg
    }
}

/// Builds the wire message of a whole episode from flat buffers (frame-major; `actions` of
/// width `header.action_dim`, one log-probability and one info record per frame). The frame
/// count is `log_probs.len()`.
pub fn trajectory_message(
    header: TrajectoryHeader,
    observations: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    info: &[FrameInfo],
    ending: Ending,
    rollout_seconds: f32,
) -> Result<Trajectory, BuildError> {
    let frames = log_probs.len();
    expect_len(
        "observations",
        observations.len(),
        frames.saturating_mul(header.obs_dim),
    )?;
    expect_len(
        "actions",
        actions.len(),
        frames.saturating_mul(header.action_dim),
    )?;
    expect_len("info", info.len(), frames)?;
    Ok(Trajectory {
        actor_id: header.actor_id,
        sequence: header.sequence,
        policy_version: header.policy_version,
        episode_seed: header.episode_seed,
        obs_dim: wire_width("obs_dim", header.obs_dim)?,
        action_dim: wire_width("action_dim", header.action_dim)?,
        info_dim: wire_width("info_dim", INFO_DIM)?,
        frames: frames as u64,
        observations,
        actions,
        log_probs,
        info: crate::convert::frames_to_flat(info),
        latent_code: header.latent_code,
        end: EpisodeEnd::from(ending) as i32,
        rollout_seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;

    const OBS: usize = 7;
    type Edit = fn(&mut Trajectory);
    const ACTOR: u64 = 42;
    const VERSION: u64 = 5;

    fn info(t: usize) -> FrameInfo {
        let mut a = [0.0f32; N_INFO];
        for (i, v) in a.iter_mut().enumerate() {
            *v = (t * 100 + i) as f32 * 0.25 - 3.0;
        }
        FrameInfo::from_array(&a)
    }

    fn header() -> TrajectoryHeader {
        TrajectoryHeader {
            actor_id: ACTOR,
            sequence: 9,
            policy_version: VERSION,
            episode_seed: 1234,
            obs_dim: OBS,
            action_dim: ACTION_DIM,
            latent_code: None,
        }
    }

    fn valid_msg(frames: usize) -> Trajectory {
        let mut b = TrajectoryBuilder::new(header(), frames).unwrap();
        for t in 0..frames {
            let obs: Vec<f32> = (0..OBS).map(|j| (t * OBS + j) as f32 * 0.5).collect();
            let act = [0.1 * t as f32, 0.5, 0.0];
            b.push_frame(&obs, &act, -1.5 - t as f32, &info(t)).unwrap();
        }
        b.finish(Ending::TimeLimit, 0.75)
    }

    fn known() -> HashSet<u64> {
        [ACTOR, 7].into_iter().collect()
    }

    fn exp(known: &HashSet<u64>) -> Expectations<'_> {
        Expectations {
            obs_dim: OBS,
            action_dim: ACTION_DIM,
            max_frames: 500,
            current_version: VERSION,
            latent_codes: 0,
            known_actors: known,
        }
    }

    fn rejected(msg: Trajectory, e: &Expectations<'_>) -> Rejection {
        match validate_trajectory(msg, e) {
            Ok(_) => panic!("expected a rejection"),
            Err(r) => r,
        }
    }

    #[test]
    fn round_trip_encode_decode_validate() {
        let msg = valid_msg(50);
        let bytes = msg.encode_to_vec();
        let decoded = Trajectory::decode(bytes.as_slice()).unwrap();
        assert_eq!(decoded, msg);
        let k = known();
        let v = validate_trajectory(decoded, &exp(&k)).unwrap();
        assert_eq!(v.actor_id(), ACTOR);
        assert_eq!(v.sequence(), 9);
        assert_eq!(v.policy_version(), VERSION);
        assert_eq!(v.episode_seed(), 1234);
        assert_eq!(v.frames(), 50);
        assert_eq!(v.ending(), Ending::TimeLimit);
        assert_eq!(v.rollout_seconds(), 0.75);
        assert_eq!(v.latent_code(), None);
        // Bit-exact buffers.
        let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(v.observations()), bits(&msg.observations));
        assert_eq!(bits(v.actions()), bits(&msg.actions));
        assert_eq!(bits(v.log_probs()), bits(&msg.log_probs));
        assert_eq!(v.info().len(), 50);
        for (t, f) in v.info().iter().enumerate() {
            assert_eq!(*f, info(t));
        }
        assert_eq!(
            v.observation(3).unwrap(),
            &msg.observations[3 * OBS..4 * OBS]
        );
        assert_eq!(v.action(49).unwrap(), &msg.actions[49 * 3..]);
        assert!(v.observation(50).is_none());
        let parts = v.clone().into_parts();
        assert_eq!(parts.frames, 50);
        assert_eq!(parts.observations, msg.observations);
    }

    #[test]
    fn builder_and_flat_constructor_agree() {
        let msg = valid_msg(12);
        let infos: Vec<FrameInfo> = (0..12).map(info).collect();
        let flat = trajectory_message(
            header(),
            msg.observations.clone(),
            msg.actions.clone(),
            msg.log_probs.clone(),
            &infos,
            Ending::TimeLimit,
            0.75,
        )
        .unwrap();
        assert_eq!(flat, msg);
        let err = trajectory_message(
            header(),
            vec![0.0; 5],
            vec![],
            vec![0.0],
            &infos[..1],
            Ending::Terminated,
            0.0,
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                BuildError::Length {
                    field: "observations",
                    ..
                }
            ),
            "{err}"
        );
        let mut b = TrajectoryBuilder::new(header(), 1).unwrap();
        let err = b
            .push_frame(&[0.0; OBS], &[0.0; 2], 0.0, &info(0))
            .unwrap_err();
        assert!(
            err.to_string().contains("action has 2 values, expected 3"),
            "{err}"
        );
        assert_eq!(b.frames(), 0);
    }

    #[test]
    fn unknown_actor_is_failed_precondition() {
        let k = known();
        let mut m = valid_msg(3);
        m.actor_id = 999;
        let r = rejected(m, &exp(&k));
        assert_eq!(r.reason(), RejectReason::UnknownActor);
        assert_eq!(r.code(), tonic::Code::FailedPrecondition);
        assert!(r.detail().contains("actor_id 999"), "{r}");
        // Predicates work too.
        let pred = ActorPredicate(|id| id == 999);
        let e = Expectations {
            known_actors: &pred,
            ..exp(&k)
        };
        assert!(validate_trajectory(valid_msg(3), &e).is_err());
        let mut m = valid_msg(3);
        m.actor_id = 999;
        assert!(validate_trajectory(m, &e).is_ok());
    }

    #[test]
    fn bad_dimensions_name_the_field() {
        let k = known();
        for (field, edit) in [
            (
                "obs_dim",
                (|m: &mut Trajectory| m.obs_dim = 8) as fn(&mut Trajectory),
            ),
            ("action_dim", |m| m.action_dim = 2),
            ("info_dim", |m| m.info_dim = 16),
        ] {
            let mut m = valid_msg(3);
            edit(&mut m);
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::BadDimensions, "{field}");
            assert_eq!(r.code(), tonic::Code::InvalidArgument);
            assert!(r.detail().starts_with(field), "{r}");
        }
    }

    #[test]
    fn bad_lengths_name_the_buffer() {
        let k = known();
        let cases: [(&str, Edit); 6] = [
            ("frames is 0", |m| m.frames = 0),
            ("above the limit", |m| m.frames = 501),
            ("observations has 20 values", |m| {
                m.observations.pop();
            }),
            ("actions has 10 values", |m| m.actions.push(0.0)),
            ("log_probs has 2 values", |m| {
                m.log_probs.pop();
            }),
            ("info has 50 values", |m| {
                m.info.pop();
            }),
        ];
        for (needle, edit) in cases {
            let mut m = valid_msg(3);
            edit(&mut m);
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::BadLength, "{r}");
            assert_eq!(r.code(), tonic::Code::InvalidArgument);
            assert!(r.detail().contains(needle), "{needle:?} not in {r}");
        }
    }

    #[test]
    fn non_finite_values_are_located() {
        let k = known();
        let cases: [(&str, Edit); 6] = [
            ("observations[16] is NaN (frame 2, column 2)", |m| {
                m.observations[16] = f32::NAN
            }),
            ("actions[4] is inf (frame 1, column 1)", |m| {
                m.actions[4] = f32::INFINITY
            }),
            ("log_probs[0] is -inf", |m| {
                m.log_probs[0] = f32::NEG_INFINITY
            }),
            ("info[17] is NaN (frame 1, column 0)", |m| {
                m.info[17] = f32::NAN
            }),
            ("rollout_seconds is NaN", |m| m.rollout_seconds = f32::NAN),
            ("observations[0] is NaN", |m| {
                // Non-finite wins over stale: stale means well-formed.
                m.observations[0] = f32::NAN;
                m.policy_version = 1;
            }),
        ];
        for (needle, edit) in cases {
            let mut m = valid_msg(3);
            edit(&mut m);
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::NonFinite, "{r}");
            assert!(r.is_malformed() && !r.is_stale());
            assert!(r.detail().contains(needle), "{needle:?} not in {r}");
        }
    }

    #[test]
    fn latent_code_must_match_the_run() {
        let k = known();
        let mut m = valid_msg(2);
        m.latent_code = Some(0);
        assert_eq!(rejected(m, &exp(&k)).reason(), RejectReason::BadLatent);
        let info_gail = Expectations {
            latent_codes: 3,
            ..exp(&k)
        };
        let r = rejected(valid_msg(2), &info_gail);
        assert_eq!(r.reason(), RejectReason::BadLatent);
        assert!(r.detail().contains("missing"), "{r}");
        let mut m = valid_msg(2);
        m.latent_code = Some(3);
        assert!(rejected(m, &info_gail).detail().contains("not below"));
        let mut m = valid_msg(2);
        m.latent_code = Some(2);
        assert_eq!(
            validate_trajectory(m, &info_gail).unwrap().latent_code(),
            Some(2)
        );
    }

    #[test]
    fn episode_end_and_rollout_seconds_are_checked() {
        let k = known();
        for end in [0, 3, -1] {
            let mut m = valid_msg(2);
            m.end = end;
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::BadField, "{r}");
            assert!(r.detail().starts_with("end is"), "{r}");
        }
        let mut m = valid_msg(2);
        m.rollout_seconds = -1.0;
        assert_eq!(rejected(m, &exp(&k)).reason(), RejectReason::BadField);
        let mut m = valid_msg(2);
        m.end = EpisodeEnd::Terminated as i32;
        assert_eq!(
            validate_trajectory(m, &exp(&k)).unwrap().ending(),
            Ending::Terminated
        );
    }

    #[test]
    fn stale_version_is_counted_apart() {
        let k = known();
        for v in [VERSION - 1, VERSION + 1, 0] {
            let mut m = valid_msg(3);
            m.policy_version = v;
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::StaleVersion);
            assert!(r.is_stale() && !r.is_malformed());
            assert_eq!(r.code(), tonic::Code::FailedPrecondition);
            assert!(r.detail().contains("current version is 5"), "{r}");
        }
    }

    #[test]
    fn a_claim_of_10_to_the_12_frames_is_refused_up_front() {
        let k = known();
        for frames in [1_000_000_000_000u64, u64::MAX] {
            let mut m = valid_msg(1);
            m.frames = frames;
            let r = rejected(m, &exp(&k));
            assert_eq!(r.reason(), RejectReason::BadLength);
            assert!(r.detail().contains("above the limit of 500"), "{r}");
        }
        // Even with no frame limit, the length arithmetic cannot overflow.
        let wide = Expectations {
            obs_dim: u32::MAX as usize,
            max_frames: usize::MAX,
            ..exp(&k)
        };
        let mut m = valid_msg(1);
        m.obs_dim = u32::MAX;
        m.frames = 1 << 40;
        let r = rejected(m, &wide);
        assert_eq!(r.reason(), RejectReason::BadLength);
    }

    #[test]
    fn join_is_checked_against_the_spec_validation_uses() {
        let k = known();
        let spec = exp(&k).spec();
        assert_eq!((spec.obs_dim, spec.action_dim, spec.info_dim), (7, 3, 17));
        assert_eq!(spec.max_frames, 500);
        assert_eq!(spec.info_names, FrameInfo::NAMES);
        let caps = crate::v1::ActorCapabilities {
            num_envs: 2,
            obs_dim: 7,
            action_dim: 3,
            info_dim: 17,
            max_episode_frames: 500,
            ..Default::default()
        };
        let mut req = JoinRequest {
            capabilities: Some(caps.clone()),
            ..Default::default()
        };
        assert!(check_join(&req, &spec, 500, OBS_FEATURES).is_ok());
        let s = check_join(&req, &spec, 501, OBS_FEATURES).unwrap_err();
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert!(
            s.message().contains("max_episode_frames"),
            "{}",
            s.message()
        );
        req.capabilities = Some(crate::v1::ActorCapabilities {
            obs_dim: 73,
            ..caps.clone()
        });
        let s = check_join(&req, &spec, 500, OBS_FEATURES).unwrap_err();
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert_eq!(s.message(), "capabilities.obs_dim is 73, this run needs 7");
        // A camera-trunk run takes its width from the snapshot's trunk: the actor must offer
        // the kind, and its features width does not matter.
        let s = check_join(&req, &spec, 500, OBS_CAMERA_TRUNK).unwrap_err();
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert!(s.message().contains("camera-trunk"), "{}", s.message());
        req.capabilities = Some(crate::v1::ActorCapabilities {
            obs_dim: 73,
            observation_kinds: vec![OBS_FEATURES.into(), OBS_CAMERA_TRUNK.into()],
            ..caps.clone()
        });
        assert!(check_join(&req, &spec, 500, OBS_CAMERA_TRUNK).is_ok());
        assert!(check_join(&req, &spec, 500, OBS_FEATURES).is_err());
        req.capabilities = Some(crate::v1::ActorCapabilities {
            num_envs: 0,
            ..caps
        });
        assert_eq!(
            check_join(&req, &spec, 500, OBS_FEATURES)
                .unwrap_err()
                .code(),
            tonic::Code::InvalidArgument
        );
        req.capabilities = None;
        assert_eq!(
            check_join(&req, &spec, 500, OBS_FEATURES)
                .unwrap_err()
                .code(),
            tonic::Code::InvalidArgument
        );
    }

    #[test]
    fn message_limit_fits_the_largest_legal_episode_tightly() {
        let mut m = valid_msg(500);
        // Worst-case scalars: every varint at its longest.
        m.actor_id = u64::MAX;
        m.sequence = u64::MAX;
        m.policy_version = u64::MAX;
        m.episode_seed = u64::MAX;
        m.latent_code = Some(u32::MAX);
        m.end = -1;
        m.rollout_seconds = 1.0;
        let len = prost::Message::encoded_len(&m);
        let limit = max_trajectory_message_bytes(OBS, ACTION_DIM, 500);
        assert!(len <= limit, "{len} > {limit}");
        assert!(limit - len < 128, "limit {limit} is loose for {len}");
        assert_eq!(
            max_trajectory_message_bytes(73, 3, 500),
            500 * (73 + 3 + 1 + 17) * 4 + 165
        );
        assert_eq!(max_trajectory_message_bytes(usize::MAX, 3, 500), usize::MAX);
    }

    #[test]
    fn rejections_map_to_statuses_and_acks() {
        let r = Rejection::queue_full("batch is full");
        assert_eq!(r.code(), tonic::Code::ResourceExhausted);
        let d = Rejection::duplicate(3, 17);
        assert_eq!(d.code(), tonic::Code::AlreadyExists);
        assert!(d.detail().contains("sequence 17 of actor 3"));
        let status: tonic::Status = d.clone().into();
        assert_eq!(status.code(), tonic::Code::AlreadyExists);
        assert_eq!(
            status.message(),
            "REJECT_REASON_DUPLICATE: sequence 17 of actor 3 was already received"
        );
        let ack = d.to_ack(17, 4);
        assert!(!ack.accepted);
        assert_eq!(ack.code, tonic::Code::AlreadyExists as i32);
        assert_eq!(Rejection::from_ack(&ack), Some(d));
        let ok = accepted_ack(18, 4);
        assert!(ok.accepted && ok.code == 0 && ok.reason == 0);
        assert_eq!(Rejection::from_ack(&ok), None);
        assert_eq!(
            Rejection::new(RejectReason::Unspecified, "x").reason(),
            RejectReason::BadField
        );
        assert_eq!(status_code(RejectReason::Unspecified), tonic::Code::Ok);
    }
}

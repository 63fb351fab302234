//! The actor process: joins a learner, keeps the newest complete snapshot, rolls out lockstep
//! batches of episodes with it through [`crate::rollout`] (the same code as single-process
//! training) and streams them up, reconnecting with backoff when the learner goes away.
//!
//! Invariants:
//! - **Only verified snapshots act.** Chunks go through `SnapshotAssembler` (order, length,
//!   CRC-32) and the bytes through `Snapshot::from_bytes` (its own checksum, shapes,
//!   finiteness) before the policy replaces the current one; a refused snapshot leaves the old
//!   one in place.
//! - **Every episode is stamped with the version that produced all its actions.** A batch is
//!   rolled out with one `Arc` of one snapshot; when a newer snapshot completed meanwhile the
//!   batch is dropped (counted as `dropped_stale`), never sent. The granularity is one lockstep
//!   batch (`--lockstep` episodes), which is why batches are small.
//! - **Bounded in flight.** At most `max_in_flight` (from `JoinResponse`) trajectories are sent
//!   and not yet acknowledged; the outbound channel has the same capacity.
//! - Episode seeds are `seed_base + counter` with the top bit cleared (never an evaluation
//!   seed); the counter and the sequence number live as long as the process, across
//!   reconnects, so no seed or sequence is reused.
//! - Nothing received from the learner is unwrapped: a malformed answer is an error that ends
//!   the session and triggers a reconnect.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use magail_client::{ClientError, ConnectOptions, Learner, LearnerConnection};
use magail_model::snapshot::Snapshot;
use magail_model::{Policy, Rng};
use magail_proto::v1::{self, GoodbyeReason, snapshot_event};
use magail_proto::{
    ACTION_DIM, Ending, INFO_DIM, OBS_CAMERA_TRUNK, OBS_FEATURES, SnapshotAssembler,
    TrajectoryHeader, trajectory_message,
};
use magail_sim::{FrameInfo, N_FEATURES, SimConfig, Tracks};
use prost::Message as _;
use thiserror::Error;
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_stream::StreamExt as _;
use tracing::Instrument as _;

use crate::rollout::{Agent, RolloutError, RolloutOptions, Trajectory, rollout_parallel};
use magail_metrics::Exposition;

/// Longest pause after a QUEUE_FULL before trying again without a new snapshot.
const FULL_PAUSE: Duration = Duration::from_secs(5);
/// With nothing granted, how long to wait for the next snapshot before asking again (a
/// lapsed or released reservation frees room in the same version).
const IDLE_RECHECK: Duration = Duration::from_secs(1);

/// How often a reservation is renewed while its episodes are rolled out: a quarter of the
/// lease the learner announced (`ReserveResponse.lease_seconds`), so a renewal or two may be
/// lost on a bad link without the lease lapsing; 2.5 s when the learner named none.
fn renewal_interval(lease_seconds: f64) -> Duration {
    if lease_seconds.is_finite() && lease_seconds > 0.0 {
        Duration::from_secs_f64((lease_seconds / 4.0).clamp(0.2, 10.0))
    } else {
        Duration::from_millis(2500)
    }
}

/// Runs `work` to its end, calling `renew` every `every` meanwhile. Each renewal is bounded by
/// `every`, and none holds up the work: the work's result is returned the moment it is there.
async fn renew_while<T, F, Fut>(
    every: Duration,
    work: impl std::future::Future<Output = T>,
    mut renew: F,
) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    tokio::pin!(work);
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            out = &mut work => return out,
            _ = tick.tick() => {
                tokio::select! {
                    out = &mut work => return out,
                    _ = tokio::time::timeout(every, renew()) => {}
                }
            }
        }
    }
}

type Client = LearnerConnection;

#[derive(Debug, Error)]
pub enum ActorError {
    #[error("invalid actor options: {0}")]
    Options(String),
    #[error("the learner at {url} has been unreachable for {seconds:.0}s; giving up ({last})")]
    GaveUp {
        url: String,
        seconds: f64,
        last: String,
    },
    #[error("the learner refused this actor: {0}")]
    Refused(String),
}

/// Why a session with the learner ended (other than an error, which leads to a reconnect).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ActorExit {
    /// The learner said goodbye (training finished or it shut down).
    Goodbye {
        reason: GoodbyeReason,
        message: String,
    },
    /// Our own shutdown signal.
    Stopped,
}

#[derive(Debug, Error)]
enum SessionError {
    #[error("cannot connect: {0}")]
    Connect(String),
    #[error("{rpc} failed: {status}")]
    Rpc {
        rpc: &'static str,
        status: tonic::Status,
    },
    #[error("the learner's answer is unusable: {0}")]
    Protocol(String),
    #[error("the snapshot stream ended without a goodbye")]
    WatchEnded,
    #[error("the acknowledgement stream ended")]
    AcksEnded,
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    #[error("a rollout task failed: {0}")]
    Task(String),
}

impl SessionError {
    /// Errors after which retrying cannot help.
    fn fatal(&self) -> bool {
        matches!(self, SessionError::Rpc { status, .. }
            if matches!(status.code(), tonic::Code::Unauthenticated
                | tonic::Code::FailedPrecondition | tonic::Code::InvalidArgument
                | tonic::Code::PermissionDenied))
    }
}

/// How an actor runs.
#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// The learner's URL, e.g. `http://127.0.0.1:50051`.
    pub learner: String,
    /// Name for the learner's logs and Status.
    pub name: String,
    /// Shared token (`authorization: Bearer`), when the learner requires one.
    pub auth_token: Option<String>,
    /// Episodes stepped in lockstep per batch (>= 1).
    pub lockstep: usize,
    /// Threads a batch is rolled out on (its episodes split evenly over them).
    pub threads: usize,
    /// First reconnect delay; doubles up to `max_backoff`, jittered ±25%.
    pub min_backoff: Duration,
    pub max_backoff: Duration,
    /// Give up after the learner has been unreachable this long (None: retry forever).
    pub give_up_after: Option<Duration>,
    /// Seeds the jitter and the action noise (with the actor id).
    pub seed: u64,
    /// PEM certificate(s) of the authority that signed the learner's TLS certificate; the
    /// learner URL must then be `https://`. `None`: plaintext.
    pub tls_ca: Option<Vec<u8>>,
    /// gzip every message both ways (episodes up, snapshots down). Worth it only where the
    /// link, not the CPU, is the limit: episodes and snapshots shrink to about half, at a
    /// compression cost on both ends (the learner always accepts and offers gzip).
    pub compress: bool,
    /// The arithmetic episodes are rolled out in.
    pub precision: ActingPrecision,
}

/// The arithmetic an actor acts in. Snapshots carry the learner's f64 weights; acting in f64
/// is what in-process training does, so a launch is the same run as `magail train` with the
/// same seed. f32 rounds the weights once per snapshot and steps faster, at the cost of that
/// equality (the episodes, and from them the whole run, differ).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ActingPrecision {
    #[default]
    F64,
    F32,
}

impl ActingPrecision {
    pub fn name(self) -> &'static str {
        match self {
            ActingPrecision::F64 => "f64",
            ActingPrecision::F32 => "f32",
        }
    }
}

impl Default for ActorOptions {
    fn default() -> Self {
        ActorOptions {
            learner: "http://127.0.0.1:50051".into(),
            name: "actor".into(),
            auth_token: None,
            lockstep: 2,
            threads: default_threads(),
            min_backoff: Duration::from_millis(200),
            max_backoff: Duration::from_secs(10),
            give_up_after: Some(Duration::from_secs(300)),
            seed: 0,
            tls_ca: None,
            compress: false,
            precision: ActingPrecision::default(),
        }
    }
}

/// Rollout threads by default: one per core.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// How the actor reaches its learner (the one client library's options).
pub fn connect_options(opts: &ActorOptions) -> ConnectOptions {
    ConnectOptions {
        token: opts.auth_token.clone(),
        tls_ca: opts.tls_ca.clone(),
        connect_timeout: Some(Duration::from_secs(5)),
        compress: opts.compress,
        keep_alive: Some(Duration::from_secs(20)),
    }
}

/// The actor's counters, rendered at `/metrics`.
#[derive(Debug, Default)]
pub struct ActorMetrics {
    pub snapshot_version: AtomicU64,
    pub snapshots_loaded: AtomicU64,
    pub snapshots_refused: AtomicU64,
    pub snapshot_bytes: AtomicU64,
    pub episodes_sent: AtomicU64,
    pub episodes_accepted: AtomicU64,
    pub episodes_dropped_stale: AtomicU64,
    /// Episodes the learner reserved for this actor (ReserveEpisodes).
    pub episodes_reserved: AtomicU64,
    /// Microseconds spent waiting because the learner wanted no episodes of the current version.
    pub idle_micros: AtomicU64,
    pub env_frames: AtomicU64,
    /// f64 bits of the last batch's environment frames per second.
    env_steps_per_second_bits: AtomicU64,
    pub reconnects: AtomicU64,
    pub connected: AtomicU64,
    rejected: Mutex<BTreeMap<String, u64>>,
}

impl ActorMetrics {
    fn set_steps_per_second(&self, v: f64) {
        self.env_steps_per_second_bits
            .store(v.to_bits(), Ordering::Relaxed);
    }

    pub fn env_steps_per_second(&self) -> f64 {
        f64::from_bits(self.env_steps_per_second_bits.load(Ordering::Relaxed))
    }

    fn reject(&self, reason: &str) {
        if let Ok(mut m) = self.rejected.lock() {
            *m.entry(reason.to_string()).or_default() += 1;
        }
    }

    /// Rejected episodes by reason.
    pub fn rejected(&self) -> BTreeMap<String, u64> {
        self.rejected.lock().map(|m| m.clone()).unwrap_or_default()
    }

    /// The Prometheus text of these counters.
    pub fn render(&self) -> String {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64;
        let mut e = Exposition::new();
        e.gauge(
            "magail_actor_snapshot_version",
            "Version of the snapshot this actor acts with (0 = none yet).",
            l(&self.snapshot_version),
        )
        .counter(
            "magail_actor_snapshots_loaded_total",
            "Complete, verified snapshots loaded.",
            l(&self.snapshots_loaded),
        )
        .counter(
            "magail_actor_snapshots_refused_total",
            "Snapshots refused (bad chunk, checksum or contents); the old one was kept.",
            l(&self.snapshots_refused),
        )
        .counter(
            "magail_actor_snapshot_bytes_total",
            "Snapshot bytes received.",
            l(&self.snapshot_bytes),
        )
        .counter(
            "magail_actor_episodes_sent_total",
            "Episodes streamed to the learner.",
            l(&self.episodes_sent),
        )
        .counter(
            "magail_actor_episodes_accepted_total",
            "Episodes the learner accepted.",
            l(&self.episodes_accepted),
        );
        e.family(
            "magail_actor_episodes_rejected_total",
            "counter",
            "Episodes the learner rejected, by reason.",
        );
        for (reason, n) in self.rejected() {
            e.sample(
                "magail_actor_episodes_rejected_total",
                &[("reason", &reason)],
                n as f64,
            );
        }
        e.counter(
            "magail_actor_episodes_dropped_stale_total",
            "Episodes dropped before sending because a newer snapshot arrived.",
            l(&self.episodes_dropped_stale),
        )
        .counter(
            "magail_actor_episodes_reserved_total",
            "Episodes the learner reserved for this actor before it rolled them out.",
            l(&self.episodes_reserved),
        )
        .counter(
            "magail_actor_idle_seconds_total",
            "Seconds spent idle because the learner needed no more episodes of the current version.",
            l(&self.idle_micros) / 1e6,
        )
        .counter(
            "magail_actor_env_frames_total",
            "Environment frames simulated.",
            l(&self.env_frames),
        )
        .gauge(
            "magail_actor_env_steps_per_second",
            "Environment frames per second of the last lockstep batch.",
            self.env_steps_per_second(),
        )
        .counter(
            "magail_actor_reconnects_total",
            "Reconnections to the learner.",
            l(&self.reconnects),
        )
        .gauge(
            "magail_actor_connected",
            "1 while a session with the learner is open.",
            l(&self.connected),
        );
        e.finish()
    }
}

/// A loaded, verified policy snapshot.
#[derive(Debug)]
struct Loaded {
    version: u64,
    policy: ActingPolicy,
}

/// A snapshot's policy in the arithmetic the actor acts in.
#[derive(Debug)]
enum ActingPolicy {
    F64(Policy<f64>),
    F32(Policy<f32>),
}

impl ActingPolicy {
    fn load(snap: &Snapshot, precision: ActingPrecision) -> Result<Self, String> {
        let policy = match precision {
            ActingPrecision::F64 => {
                ActingPolicy::F64(snap.load_policy().map_err(|e| e.to_string())?)
            }
            ActingPrecision::F32 => {
                ActingPolicy::F32(snap.load_policy().map_err(|e| e.to_string())?)
            }
        };
        Ok(policy)
    }

    fn code_dim(&self) -> usize {
        match self {
            ActingPolicy::F64(p) => p.config().code_dim,
            ActingPolicy::F32(p) => p.config().code_dim,
        }
    }

    fn rollout(
        &self,
        sim: &SimConfig,
        track: &Arc<Tracks>,
        seeds: &[u64],
        ro: &RolloutOptions,
    ) -> Result<Vec<Trajectory>, RolloutError> {
        match self {
            ActingPolicy::F64(p) => rollout_parallel(Agent::Policy(p), sim, track, seeds, ro),
            ActingPolicy::F32(p) => rollout_parallel(Agent::Policy(p), sim, track, seeds, ro),
        }
    }
}

/// What outlives one connection.
#[derive(Debug)]
struct Life {
    /// Where lockstep batches are rolled out.
    pool: Arc<rayon::ThreadPool>,
    instance: u64,
    actor_id: u64,
    learner_instance: String,
    policy: Option<Arc<Loaded>>,
    episodes: u64,
    sequence: u64,
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The reconnect delay before attempt `attempt` (0-based): doubling from `min`, capped at
/// `max`, times a jitter in [0.75, 1.25) drawn from `rng`.
pub fn backoff(attempt: u32, min: Duration, max: Duration, rng: &mut Rng) -> Duration {
    let base = min.as_secs_f64() * 2f64.powi(attempt.min(30) as i32);
    let capped = base.min(max.as_secs_f64());
    let jitter = 0.75 + 0.5 * rng.uniform();
    Duration::from_secs_f64((capped * jitter).max(0.001))
}

/// `delay`, shortened so that the next attempt comes no later than the end of the give-up
/// budget (`limit` after the learner became unreachable, `elapsed` ago): the last attempt is
/// made on time, and giving up does not wait a whole backoff step past the budget.
pub fn within_budget(delay: Duration, elapsed: Duration, limit: Option<Duration>) -> Duration {
    match limit {
        Some(limit) => delay.min(limit.saturating_sub(elapsed)),
        None => delay,
    }
}

/// Runs the actor until the learner says goodbye or `shutdown` turns true. Reconnects with
/// backoff in between; gives up after `give_up_after` without a working session.
/// Everything [`run`] checks before it first connects: at least one episode in lockstep, a
/// token that can travel as gRPC metadata, and an `http://` or `https://` learner URL with a
/// host. `magail actor --check` runs exactly this.
pub fn check_options(opts: &ActorOptions) -> Result<(), ActorError> {
    if opts.lockstep == 0 {
        return Err(ActorError::Options("lockstep must be at least 1".into()));
    }
    if opts.threads == 0 {
        return Err(ActorError::Options("threads must be at least 1".into()));
    }
    Learner::new(&opts.learner, &connect_options(opts))
        .map_err(|e| ActorError::Options(e.to_string()))?;
    Ok(())
}

pub async fn run(
    opts: ActorOptions,
    metrics: Arc<ActorMetrics>,
    mut shutdown: watch::Receiver<bool>,
) -> Result<ActorExit, ActorError> {
    check_options(&opts)?;
    let learner = Learner::new(&opts.learner, &connect_options(&opts))
        .map_err(|e| ActorError::Options(e.to_string()))?;
    let instance = mix(opts.seed ^ u64::from(std::process::id()) ^ now_nanos());
    let mut rng = Rng::new(instance);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads)
        .thread_name(|i| format!("magail-rollout-{i}"))
        .build()
        .map_err(|e| ActorError::Options(format!("rollout threads: {e}")))?;
    let mut life = Life {
        pool: Arc::new(pool),
        instance,
        actor_id: 0,
        learner_instance: String::new(),
        policy: None,
        episodes: 0,
        sequence: 0,
    };
    let mut attempt = 0u32;
    let mut unreachable_since: Option<Instant> = None;
    loop {
        if *shutdown.borrow() {
            return Ok(ActorExit::Stopped);
        }
        let joined_before = life.actor_id;
        let span = tracing::info_span!("session", actor = life.actor_id);
        let result = session(&opts, &learner, &mut life, &metrics, &mut shutdown)
            .instrument(span)
            .await;
        metrics.connected.store(0, Ordering::Relaxed);
        let (err, worked) = match result {
            Ok(exit) => return Ok(exit),
            Err((e, worked)) => {
                if worked {
                    attempt = 0;
                    unreachable_since = None;
                }
                (e, worked)
            }
        };
        if err.fatal() {
            return Err(ActorError::Refused(err.to_string()));
        }
        let since = *unreachable_since.get_or_insert_with(Instant::now);
        if let Some(limit) = opts.give_up_after
            && since.elapsed() >= limit
        {
            return Err(ActorError::GaveUp {
                url: opts.learner.clone(),
                seconds: since.elapsed().as_secs_f64(),
                last: err.to_string(),
            });
        }
        let delay = within_budget(
            backoff(attempt, opts.min_backoff, opts.max_backoff, &mut rng),
            since.elapsed(),
            opts.give_up_after,
        );
        attempt = attempt.saturating_add(1);
        if worked || joined_before != 0 {
            tracing::warn!(
                "lost the learner at {} ({err}); reconnecting in {:.1}s",
                opts.learner,
                delay.as_secs_f64()
            );
        } else {
            tracing::info!(
                "learner at {} not reachable yet ({err}); retrying in {:.1}s",
                opts.learner,
                delay.as_secs_f64()
            );
        }
        metrics.reconnects.fetch_add(1, Ordering::Relaxed);
        tokio::select! {
            () = tokio::time::sleep(delay) => {}
            _ = shutdown.changed() => return Ok(ActorExit::Stopped),
        }
    }
}

fn now_nanos() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn rpc(rpc: &'static str) -> impl FnOnce(tonic::Status) -> SessionError {
    move |status| SessionError::Rpc { rpc, status }
}

/// One connection's worth of work. The error's flag says whether the session got as far as a
/// successful Join (which resets the backoff).
async fn session(
    opts: &ActorOptions,
    learner: &Learner,
    life: &mut Life,
    metrics: &Arc<ActorMetrics>,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<ActorExit, (SessionError, bool)> {
    let mut client: Client = learner.connect().await.map_err(|e| {
        let reason = match e {
            ClientError::Connect { reason, .. } => reason,
            other => other.to_string(),
        };
        (SessionError::Connect(reason), false)
    })?;
    let caps = v1::ActorCapabilities {
        num_envs: u32::try_from(opts.lockstep).unwrap_or(u32::MAX),
        obs_dim: N_FEATURES as u32,
        action_dim: ACTION_DIM as u32,
        info_dim: INFO_DIM as u32,
        observation_kinds: vec![OBS_FEATURES.into(), OBS_CAMERA_TRUNK.into()],
        max_episode_frames: 0,
        build: env!("CARGO_PKG_VERSION").into(),
        threads: u32::try_from(opts.threads).unwrap_or(u32::MAX),
    };
    let join = client
        .join(v1::JoinRequest {
            actor_name: opts.name.clone(),
            capabilities: Some(caps),
            instance: life.instance,
            rejoin_actor_id: life.actor_id,
        })
        .await
        .map_err(|s| (rpc("Join")(s), false))?
        .into_inner();
    let out = joined_session(opts, client, join, life, metrics, shutdown).await;
    out.map_err(|e| (e, true))
}

struct RunShape {
    actor_id: u64,
    obs_dim: usize,
    seed_base: u64,
    max_message_bytes: usize,
    sim: SimConfig,
    track: Arc<Tracks>,
}

fn shape_of(join: &v1::JoinResponse) -> Result<RunShape, SessionError> {
    let bad = |m: String| SessionError::Protocol(m);
    if join.actor_id == 0 {
        return Err(bad("actor_id 0".into()));
    }
    let spec = join
        .trajectory_spec
        .as_ref()
        .ok_or_else(|| bad("trajectory_spec is missing".into()))?;
    if spec.info_names != FrameInfo::NAMES {
        return Err(bad(format!(
            "the learner's info layout {:?} differs from this actor's",
            spec.info_names
        )));
    }
    let ro = join
        .rollout
        .as_ref()
        .ok_or_else(|| bad("rollout spec is missing".into()))?;
    // Camera-trunk runs: the width is the snapshot trunk's output (checked against the policy
    // when it arrives, by the rollout); features runs must match the sim's vector.
    let camera = ro.observation_kind == OBS_CAMERA_TRUNK;
    let width_ok = if camera {
        (1..=1 << 20).contains(&spec.obs_dim)
    } else {
        spec.obs_dim as usize == N_FEATURES
    };
    if !width_ok || spec.action_dim as usize != ACTION_DIM {
        return Err(bad(format!(
            "the run needs obs_dim {} / action_dim {}, this actor produces {N_FEATURES} / {ACTION_DIM}",
            spec.obs_dim, spec.action_dim
        )));
    }
    if !ro.observation_kind.is_empty() && ro.observation_kind != OBS_FEATURES && !camera {
        return Err(bad(format!(
            "observation kind {:?} is not supported by this actor",
            ro.observation_kind
        )));
    }
    let sim: SimConfig = if ro.sim_config_json.is_empty() {
        SimConfig::default()
    } else {
        serde_json::from_str(&ro.sim_config_json)
            .map_err(|e| bad(format!("sim_config_json: {e}")))?
    };
    sim.validate()
        .map_err(|e| bad(format!("sim_config_json: {e}")))?;
    if ro.episode_frames as usize != sim.episode_frames {
        return Err(bad(format!(
            "episode_frames {} differs from the sim config's {}",
            ro.episode_frames, sim.episode_frames
        )));
    }
    let track = Arc::new(sim.build_tracks().map_err(|e| bad(format!("track: {e}")))?);
    Ok(RunShape {
        actor_id: join.actor_id,
        obs_dim: spec.obs_dim as usize,
        seed_base: ro.seed_base,
        max_message_bytes: usize::try_from(join.max_message_bytes).unwrap_or(usize::MAX),
        sim,
        track,
    })
}

async fn joined_session(
    opts: &ActorOptions,
    mut client: Client,
    join: v1::JoinResponse,
    life: &mut Life,
    metrics: &Arc<ActorMetrics>,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<ActorExit, SessionError> {
    let shape = shape_of(&join)?;
    if join.learner_instance != life.learner_instance {
        // Another learner incarnation: what we hold may not be its version line.
        life.policy = None;
        life.learner_instance = join.learner_instance.clone();
    }
    life.actor_id = shape.actor_id;
    metrics.connected.store(1, Ordering::Relaxed);
    tracing::info!(
        "joined the learner at {} as actor {} (learner version {}, {} episodes in flight at most)",
        opts.learner,
        shape.actor_id,
        join.current_version,
        join.max_in_flight.max(1)
    );
    let max_in_flight = join.max_in_flight.clamp(1, 1024) as usize;

    // Snapshots.
    let have = life.policy.as_ref().map_or(0, |p| p.version);
    let (policy_tx, policy_rx) = watch::channel(life.policy.clone());
    let events = client
        .watch_snapshots(v1::WatchSnapshotsRequest {
            actor_id: shape.actor_id,
            have_version: have,
        })
        .await
        .map_err(rpc("WatchSnapshots"))?
        .into_inner();
    let mut watcher = tokio::spawn(watch_snapshots(
        events,
        policy_tx,
        Arc::clone(metrics),
        opts.precision,
    ));

    // Trajectories and their acknowledgements.
    let (out_tx, out_rx) = mpsc::channel::<v1::Trajectory>(max_in_flight);
    let window = Arc::new(Semaphore::new(max_in_flight));
    let acks = client
        .stream_trajectories(tokio_stream::wrappers::ReceiverStream::new(out_rx))
        .await
        .map_err(rpc("StreamTrajectories"))?
        .into_inner();
    let full = Arc::new(AtomicU64::new(0));
    let mut ack_reader = tokio::spawn(read_acks(
        acks,
        Arc::clone(&window),
        Arc::clone(&full),
        Arc::clone(metrics),
    ));

    let mut asked_to_stop = false;
    let result = {
        let produced = produce(
            opts,
            client.clone(),
            &shape,
            life,
            policy_rx.clone(),
            out_tx,
            window,
            full,
            metrics,
        );
        tokio::pin!(produced);
        tokio::select! {
            biased;
            w = &mut watcher => match w {
                Ok(r) => r,
                Err(e) => Err(SessionError::Task(e.to_string())),
            },
            a = &mut ack_reader => match a {
                Ok(r) => r.and(Err(SessionError::AcksEnded)),
                Err(e) => Err(SessionError::Task(e.to_string())),
            },
            p = &mut produced => match p {
                // The watcher dropped its end: it ended (perhaps with a goodbye); its result
                // is the session's.
                Err(SessionError::WatchEnded) => {
                    match tokio::time::timeout(Duration::from_secs(2), &mut watcher).await {
                        Ok(Ok(r)) => r,
                        _ => Err(SessionError::WatchEnded),
                    }
                }
                other => other.map(|()| ActorExit::Stopped),
            },
            _ = shutdown.changed() => {
                asked_to_stop = true;
                Ok(ActorExit::Stopped)
            }
        }
    };
    // A normal end: `produced`, the trajectory stream's only sender, is gone, so the stream
    // ends (END_STREAM) once what was handed to it is sent, and the learner ends the
    // acknowledgements once it answered them. Waiting (briefly) for that closes the stream
    // between episodes instead of cutting the connection under the learner, which would
    // count it as broken. (An `Ok` never comes from the ack reader: it has not finished.)
    if result.is_ok() {
        let _ = tokio::time::timeout(Duration::from_secs(2), &mut ack_reader).await;
    }
    if asked_to_stop {
        let leave = client.leave(v1::LeaveRequest {
            actor_id: shape.actor_id,
            reason: "the actor was asked to stop".into(),
        });
        let _ = tokio::time::timeout(Duration::from_secs(2), leave).await;
    }
    watcher.abort();
    ack_reader.abort();
    life.policy = policy_rx.borrow().clone();
    if let Ok(ActorExit::Goodbye { message, .. }) = &result {
        tracing::info!("the learner said goodbye: {message}");
    }
    result
}

/// Assembles and loads snapshots until the stream ends; `Ok` only for a goodbye.
async fn watch_snapshots(
    mut events: tonic::Streaming<v1::SnapshotEvent>,
    policy_tx: watch::Sender<Option<Arc<Loaded>>>,
    metrics: Arc<ActorMetrics>,
    precision: ActingPrecision,
) -> Result<ActorExit, SessionError> {
    let mut assembler = SnapshotAssembler::new();
    loop {
        let ev = match events.next().await {
            None => return Err(SessionError::WatchEnded),
            Some(Err(status)) => return Err(rpc("WatchSnapshots")(status)),
            Some(Ok(ev)) => ev,
        };
        match ev.event {
            Some(snapshot_event::Event::Chunk(chunk)) => {
                metrics
                    .snapshot_bytes
                    .fetch_add(chunk.data.len() as u64, Ordering::Relaxed);
                let assembled = match assembler.push(&chunk) {
                    Ok(Some(s)) => s,
                    Ok(None) => continue,
                    Err(e) => {
                        metrics.snapshots_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(
                            "refused a snapshot chunk ({e}); keeping the current policy"
                        );
                        continue;
                    }
                };
                let version = assembled.version();
                let loaded = tokio::task::spawn_blocking(move || {
                    let snap =
                        Snapshot::from_bytes(assembled.bytes()).map_err(|e| e.to_string())?;
                    if snap.version != version {
                        return Err(format!(
                            "its contents say version {}, its chunks {version}",
                            snap.version
                        ));
                    }
                    ActingPolicy::load(&snap, precision)
                })
                .await
                .map_err(|e| SessionError::Task(e.to_string()))?;
                match loaded {
                    Ok(policy) => {
                        metrics.snapshots_loaded.fetch_add(1, Ordering::Relaxed);
                        metrics.snapshot_version.store(version, Ordering::Relaxed);
                        tracing::info!(
                            "now acting with policy version {version} ({})",
                            precision.name()
                        );
                        policy_tx.send_replace(Some(Arc::new(Loaded { version, policy })));
                    }
                    Err(e) => {
                        metrics.snapshots_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(
                            "snapshot version {version} arrived intact but cannot be loaded ({e}); keeping the current policy"
                        );
                    }
                }
            }
            Some(snapshot_event::Event::Goodbye(g)) => {
                return Ok(ActorExit::Goodbye {
                    reason: g.reason(),
                    message: g.message,
                });
            }
            None => {}
        }
    }
}

/// Reads acknowledgements, freeing one slot of the in-flight window per ack. A QUEUE_FULL
/// ack records the learner's version in `full`: its batch is complete, so more episodes of
/// that version are useless until the next snapshot.
async fn read_acks(
    mut acks: tonic::Streaming<v1::TrajectoryAck>,
    window: Arc<Semaphore>,
    full: Arc<AtomicU64>,
    metrics: Arc<ActorMetrics>,
) -> Result<ActorExit, SessionError> {
    while let Some(ack) = acks.next().await {
        let ack = ack.map_err(rpc("StreamTrajectories"))?;
        window.add_permits(1);
        if ack.accepted {
            metrics.episodes_accepted.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let reason = ack
            .reason()
            .as_str_name()
            .trim_start_matches("REJECT_REASON_");
        metrics.reject(reason);
        if ack.reason() == v1::RejectReason::QueueFull {
            full.store(ack.current_version, Ordering::Relaxed);
        }
        if ack.reason() == v1::RejectReason::StaleVersion
            || ack.reason() == v1::RejectReason::QueueFull
        {
            tracing::debug!(
                "episode {} not taken ({reason}): {}",
                ack.sequence,
                ack.detail
            );
        } else {
            tracing::warn!(
                "the learner rejected episode {} ({reason}): {}",
                ack.sequence,
                ack.detail
            );
        }
    }
    Err(SessionError::AcksEnded)
}

/// Rolls out and sends lockstep batches forever (until an error or the channel closes).
/// Before each batch it reserves room in the learner's batch (`ReserveEpisodes`) and rolls
/// out only what was granted; with nothing granted — the batch is full or others will fill it,
/// and the learner trains next — it idles until the next snapshot, so it neither competes
/// with the update for CPU nor simulates episodes that would be refused. Against a learner
/// without reservations it pauses after a QUEUE_FULL instead, until the next snapshot (or
/// [`FULL_PAUSE`], in case the queue was full for another reason).
#[allow(clippy::too_many_arguments)]
async fn produce(
    opts: &ActorOptions,
    mut client: Client,
    shape: &RunShape,
    life: &mut Life,
    mut policy_rx: watch::Receiver<Option<Arc<Loaded>>>,
    out_tx: mpsc::Sender<v1::Trajectory>,
    window: Arc<Semaphore>,
    full: Arc<AtomicU64>,
    metrics: &Arc<ActorMetrics>,
) -> Result<(), SessionError> {
    let mut waiting_logged = false;
    let mut reservations = true;
    let mut idle_logged = 0u64;
    let mut lease_seconds = 0.0;
    loop {
        let current = policy_rx.borrow_and_update().clone();
        let Some(loaded) = current else {
            if !waiting_logged {
                tracing::info!("waiting for the learner's first complete snapshot");
                waiting_logged = true;
            }
            if policy_rx.changed().await.is_err() {
                return Err(SessionError::WatchEnded);
            }
            continue;
        };
        if full.load(Ordering::Relaxed) == loaded.version {
            tracing::debug!(
                "the learner holds a full batch of version {}; pausing until the next snapshot",
                loaded.version
            );
            if let Ok(Err(_)) = tokio::time::timeout(FULL_PAUSE, policy_rx.changed()).await {
                return Err(SessionError::WatchEnded);
            }
            full.store(0, Ordering::Relaxed);
            continue;
        }
        // The learner's plan for the granted episodes (their seeds and the version's noise
        // seed), when it sends one; otherwise this actor's own seed range and noise stream.
        let mut planned: Option<(Vec<u64>, u64)> = None;
        let n = if reservations {
            let asked = client
                .reserve_episodes(v1::ReserveRequest {
                    actor_id: shape.actor_id,
                    policy_version: loaded.version,
                    episodes: u32::try_from(opts.lockstep).unwrap_or(u32::MAX),
                })
                .await;
            match asked {
                Ok(r) => {
                    let r = r.into_inner();
                    lease_seconds = r.lease_seconds;
                    let n = (r.granted as usize).min(opts.lockstep);
                    if n > 0 && r.episode_seeds.len() == r.granted as usize {
                        planned = Some((r.episode_seeds[..n].to_vec(), r.noise_seed));
                    }
                    n
                }
                Err(s) if s.code() == tonic::Code::Unimplemented => {
                    tracing::info!(
                        "the learner does not reserve episodes (an older build); rolling out without reservations"
                    );
                    reservations = false;
                    opts.lockstep
                }
                Err(s) => return Err(rpc("ReserveEpisodes")(s)),
            }
        } else {
            opts.lockstep
        };
        if n == 0 {
            if idle_logged != loaded.version {
                tracing::debug!(
                    "the learner needs no more episodes of version {} from this actor; idle until the next snapshot",
                    loaded.version
                );
                idle_logged = loaded.version;
            }
            let t = Instant::now();
            let changed = tokio::time::timeout(IDLE_RECHECK, policy_rx.changed()).await;
            metrics
                .idle_micros
                .fetch_add(t.elapsed().as_micros() as u64, Ordering::Relaxed);
            if let Ok(Err(_)) = changed {
                return Err(SessionError::WatchEnded);
            }
            continue;
        }
        if reservations {
            metrics
                .episodes_reserved
                .fetch_add(n as u64, Ordering::Relaxed);
        }
        let (seeds, noise_seed): (Vec<u64>, u64) = match planned {
            Some((seeds, noise)) => {
                life.episodes += seeds.len() as u64;
                (seeds, noise)
            }
            None => {
                let seeds = (0..n)
                    .map(|_| {
                        let s = shape.seed_base.wrapping_add(life.episodes) & !(1u64 << 63);
                        life.episodes += 1;
                        s
                    })
                    .collect();
                (seeds, mix(life.instance ^ life.episodes.rotate_left(32)))
            }
        };
        // The batch split evenly over the rollout threads (an episode does not depend on the
        // split: each has its own noise stream).
        let threads = life.pool.current_num_threads().max(1);
        let ro = RolloutOptions {
            lockstep: n.div_ceil(threads),
            stochastic: true,
            noise_seed,
            version: loaded.version,
            codes: loaded.policy.code_dim(),
        };
        let (sim, track, p, pool) = (
            shape.sim.clone(),
            Arc::clone(&shape.track),
            Arc::clone(&loaded),
            Arc::clone(&life.pool),
        );
        let started = Instant::now();
        let rollout = tokio::task::spawn_blocking(move || {
            pool.install(|| p.policy.rollout(&sim, &track, &seeds, &ro))
        });
        // While it rolls out, the actor renews its reservation (ReserveEpisodes for 0 more
        // episodes), so the lease can be short: a partitioned or hung actor's reservation
        // lapses within it and stops holding up the batch. (After the rollout, asking for the
        // next batch renews it again until its episodes arrive.)
        let trajs = if reservations {
            let (renewer, id, version) = (client.clone(), shape.actor_id, loaded.version);
            renew_while(renewal_interval(lease_seconds), rollout, move || {
                let mut c = renewer.clone();
                async move {
                    let req = v1::ReserveRequest {
                        actor_id: id,
                        policy_version: version,
                        episodes: 0,
                    };
                    if let Err(s) = c.reserve_episodes(req).await {
                        tracing::debug!("renewing the reservation: {}", s.message());
                    }
                }
            })
            .await
        } else {
            rollout.await
        }
        .map_err(|e| SessionError::Task(e.to_string()))??;
        let seconds = started.elapsed().as_secs_f64();
        let frames: usize = trajs.iter().map(Trajectory::frames).sum();
        metrics
            .env_frames
            .fetch_add(frames as u64, Ordering::Relaxed);
        metrics.set_steps_per_second(frames as f64 / seconds.max(1e-9));
        let per_episode = (seconds / trajs.len().max(1) as f64) as f32;
        for t in trajs {
            let newest = policy_rx.borrow().as_ref().map_or(0, |p| p.version);
            if newest != loaded.version {
                metrics
                    .episodes_dropped_stale
                    .fetch_add(1, Ordering::Relaxed);
                tracing::debug!(
                    "dropping an episode of version {} (version {newest} arrived)",
                    loaded.version
                );
                continue;
            }
            life.sequence += 1;
            let msg = to_wire(&t, shape, life.sequence, per_episode)?;
            if msg.encoded_len() > shape.max_message_bytes {
                tracing::error!(
                    "episode {} encodes to {} bytes, above the learner's limit of {}; not sent",
                    life.sequence,
                    msg.encoded_len(),
                    shape.max_message_bytes
                );
                continue;
            }
            let permit = Arc::clone(&window)
                .acquire_owned()
                .await
                .map_err(|_| SessionError::AcksEnded)?;
            permit.forget(); // returned by the ack reader
            if out_tx.send(msg).await.is_err() {
                return Err(SessionError::AcksEnded);
            }
            metrics.episodes_sent.fetch_add(1, Ordering::Relaxed);
        }
    }
}

fn to_wire(
    t: &Trajectory,
    shape: &RunShape,
    sequence: u64,
    seconds: f32,
) -> Result<v1::Trajectory, SessionError> {
    let header = TrajectoryHeader {
        actor_id: shape.actor_id,
        sequence,
        policy_version: t.version,
        episode_seed: t.seed,
        obs_dim: shape.obs_dim,
        action_dim: ACTION_DIM,
        latent_code: t.code.map(|c| c as u32),
    };
    let ending = if t.frames() < shape.sim.episode_frames {
        Ending::Terminated
    } else {
        Ending::TimeLimit
    };
    trajectory_message(
        header,
        t.obs.clone(),
        t.actions.clone(),
        t.logp.clone(),
        &t.info,
        ending,
        seconds.max(0.0),
    )
    .map_err(|e| SessionError::Protocol(format!("building episode {sequence}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_cap_with_bounded_jitter() {
        let mut rng = Rng::new(7);
        let (min, max) = (Duration::from_millis(100), Duration::from_secs(2));
        for attempt in 0..12 {
            let d = backoff(attempt, min, max, &mut rng).as_secs_f64();
            let base = (0.1 * 2f64.powi(attempt as i32)).min(2.0);
            assert!(
                d >= 0.75 * base - 1e-9 && d < 1.25 * base + 1e-9,
                "{attempt}: {d}"
            );
        }
    }

    #[test]
    fn the_last_backoff_sleep_ends_with_the_give_up_budget() {
        let s = Duration::from_secs_f64;
        // 3 s into a 4 s budget, a 3.2 s step would end at 6.2 s: cut to the 1 s left.
        assert_eq!(within_budget(s(3.2), s(3.0), Some(s(4.0))), s(1.0));
        assert_eq!(within_budget(s(0.4), s(1.0), Some(s(4.0))), s(0.4));
        assert_eq!(within_budget(s(2.0), s(5.0), Some(s(4.0))), Duration::ZERO);
        assert_eq!(within_budget(s(9.0), s(100.0), None), s(9.0));
    }

    #[test]
    fn metrics_render_every_family() {
        let m = ActorMetrics::default();
        m.reject("NON_FINITE");
        m.episodes_sent.store(3, Ordering::Relaxed);
        let t = m.render();
        for name in [
            "magail_actor_snapshot_version",
            "magail_actor_episodes_sent_total 3",
            "magail_actor_episodes_rejected_total{reason=\"NON_FINITE\"} 1",
            "magail_actor_env_steps_per_second",
        ] {
            assert!(t.contains(name), "{name} missing from {t}");
        }
    }

    #[test]
    fn a_reservation_is_renewed_four_times_per_lease() {
        assert_eq!(renewal_interval(10.0), Duration::from_millis(2500));
        assert_eq!(renewal_interval(0.1), Duration::from_millis(200));
        assert_eq!(renewal_interval(1e6), Duration::from_secs(10));
        // An older learner that names no lease.
        assert_eq!(renewal_interval(0.0), Duration::from_millis(2500));
        assert_eq!(renewal_interval(f64::NAN), Duration::from_millis(2500));
    }

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap()
    }

    #[test]
    fn renewals_run_while_the_rollout_runs_and_stop_with_it() {
        let renewals = Arc::new(AtomicU64::new(0));
        let r = Arc::clone(&renewals);
        let (out, at_end) = runtime().block_on(async move {
            let work = async {
                tokio::time::sleep(Duration::from_millis(300)).await;
                7
            };
            let count = Arc::clone(&r);
            let out = renew_while(Duration::from_millis(20), work, move || {
                let r = Arc::clone(&count);
                async move {
                    r.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await;
            let at_end = r.load(Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(100)).await;
            (out, at_end)
        });
        assert_eq!(out, 7);
        // Every 20 ms over 300 ms: 15 on an idle machine; a loaded one may skip some.
        assert!((3..=15).contains(&at_end), "{at_end} renewals");
        // None once the rollout is over.
        assert_eq!(renewals.load(Ordering::Relaxed), at_end);
    }

    #[test]
    fn a_renewal_that_hangs_never_holds_up_the_rollout() {
        let t0 = Instant::now();
        let out = runtime().block_on(async {
            let work = async {
                tokio::time::sleep(Duration::from_millis(50)).await;
                1
            };
            renew_while(Duration::from_millis(10), work, std::future::pending::<()>).await
        });
        assert_eq!(out, 1);
        assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    }
}

//! The learner as a gRPC service: `magail.v1.Learner` plus health and reflection on one port,
//! `/metrics` on another, and the training loop as a task (docs/design.md §5–§6).
//!
//! ```text
//!  actors ──StreamTrajectories──► receive(): validate_trajectory → current version? → Batch
//!                                                      (bounded: batch_episodes)      │ full
//!  training task: train::run (the loop `magail train` runs) on a blocking thread, with
//!                 RemoteActors as its rollout source: publish v → collect waits for Batch ──┘
//!                 → update → checkpoint → publish v+1 … → Goodbye(TRAINING_FINISHED) → eval
//!  actors ◄──WatchSnapshots── watch::channel<Broadcast> (newest Arc'd chunk list)
//! ```
//!
//! Invariants:
//! - **Nothing unvalidated reaches training.** Every trajectory passes `validate_trajectory`
//!   (widths, lengths, finiteness, latent code, end, known actor, current version), then the
//!   duplicate check, then the batch's own version check under its lock; only then is it held.
//! - **On-policy.** The batch only holds episodes stamped with the version it was opened for;
//!   the version moves only between batches, so an update sees one version only.
//! - **Bounded memory.** The batch holds at most `gail.batch_episodes` episodes (more get
//!   QUEUE_FULL), each stream buffers at most 8 acks and 4 snapshot events, messages are
//!   capped at the size of the largest legal episode, the snapshot broadcast is one shared
//!   buffer whatever the number of watchers.
//! - **The async server never blocks.** Setup, BC, `gail_update`, checkpoints, snapshot
//!   encoding and evaluations run on blocking threads (training's on its own fixed rayon
//!   pool); evaluations additionally on their own rayon pool behind a semaphore, so they never
//!   starve training's pool.
//! - **Probes never queue behind trajectories.** Trajectory streams (decode, validation) run
//!   on their own low-priority runtime (`threads.rs`); the runtime serving connections,
//!   health, Status and `/metrics` does no heavy work.
//! - **Bounded streams.** At most `2 × max_actors` trajectory streams are open at once (more
//!   get RESOURCE_EXHAUSTED); HTTP/2 windows cap unread data per connection and stream.
//! - Every episode is acknowledged with its reason; a slow watcher gets the newest snapshot
//!   and skips the ones it was too slow for.

mod framing;
mod grpc;
mod state;
mod threads;

pub use threads::default_ingest_threads;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use magail_actor::Trajectory;
use magail_model::snapshot::Snapshot;
use magail_proto::auth::ServerAuth;
use magail_proto::v1::learner_server::LearnerServer;
use magail_proto::v1::{GoodbyeReason, Phase};
use magail_proto::{
    ACTION_DIM, FILE_DESCRIPTOR_SET, SERVICE_NAME, TrajectoryParts, chunk_snapshot,
    max_trajectory_message_bytes,
};
use thiserror::Error;
use tokio::sync::watch;

use magail_learner::config::TrainConfig;
use magail_learner::gail::GailState;
use magail_learner::train::{
    Outcome, Progress, RolloutSource, Setup, TrainError, TrainOptions, TrainSummary,
    describe_iteration,
};
use state::{Broadcast, Published, Shared, StageProgress, lock};

#[derive(Debug, Error)]
pub enum ServiceError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error("invalid learner options: {0}")]
    Options(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("the gRPC server failed: {0}")]
    Server(String),
    #[error("a training task failed: {0}")]
    Task(String),
}

/// How the learner service runs (the training itself is configured by `TrainConfig`).
#[derive(Clone, Debug)]
pub struct ServiceOptions {
    /// Algorithm, run directory, demos and ablations, as for `magail train`.
    pub train: TrainOptions,
    /// gRPC address (port 0 = ephemeral).
    pub listen: SocketAddr,
    /// `/metrics` address; `None` serves no metrics.
    pub metrics_addr: Option<SocketAddr>,
    /// Shared token required from every caller of `magail.v1.Learner`.
    pub auth_token: Option<String>,
    /// Serve on a non-loopback address without a token (`--insecure`); refused otherwise.
    pub insecure: bool,
    /// Serve TLS with this certificate chain and private key (both PEM); `None` serves
    /// plaintext HTTP/2.
    pub tls: Option<TlsIdentity>,
    /// Most actors registered at once.
    pub max_actors: usize,
    /// Evaluations running at once, and the threads of their pool.
    pub eval_concurrency: usize,
    pub eval_threads: usize,
    /// Most episodes one Evaluate request may ask for.
    pub max_eval_episodes: u32,
    /// Worker threads decoding and validating trajectory streams (at lowered priority).
    pub ingest_threads: usize,
    /// After training finishes: how long to wait for watchers to take their goodbye.
    pub linger: Duration,
    /// After training finishes: keep answering Status, Evaluate and `/metrics` this long (or
    /// until the shutdown signal).
    pub serve_after_training: Duration,
}

impl ServiceOptions {
    pub fn new(train: TrainOptions, listen: SocketAddr) -> ServiceOptions {
        ServiceOptions {
            train,
            listen,
            metrics_addr: None,
            auth_token: None,
            insecure: false,
            tls: None,
            max_actors: 256,
            eval_concurrency: 1,
            eval_threads: 1,
            max_eval_episodes: 50,
            ingest_threads: default_ingest_threads(),
            linger: Duration::from_secs(5),
            serve_after_training: Duration::ZERO,
        }
    }
}

/// The learner's TLS identity: certificate chain and private key, PEM.
#[derive(Clone)]
pub struct TlsIdentity {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print key material.
        f.debug_struct("TlsIdentity")
            .field("cert_pem", &format_args!("{} bytes", self.cert_pem.len()))
            .field("key_pem", &"<redacted>")
            .finish()
    }
}

/// HTTP/2 flow-control windows of the gRPC server, set here rather than left to library
/// defaults because they bound the unread data the learner buffers: at most
/// `CONNECTION_WINDOW` per connection, `STREAM_WINDOW` per stream.
pub const CONNECTION_WINDOW: u32 = 1 << 20;
pub const STREAM_WINDOW: u32 = 1 << 20;

fn server_builder(tls: Option<&TlsIdentity>) -> Result<tonic::transport::Server, ServiceError> {
    let builder = tonic::transport::Server::builder()
        .initial_connection_window_size(CONNECTION_WINDOW)
        .initial_stream_window_size(STREAM_WINDOW);
    match tls {
        None => Ok(builder),
        Some(t) => builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(
                tonic::transport::Identity::from_pem(&t.cert_pem, &t.key_pem),
            ))
            .map_err(|e| {
                ServiceError::Options(format!(
                    "the TLS certificate or key is not usable: {e}{}",
                    std::error::Error::source(&e)
                        .map(|s| format!(" ({s})"))
                        .unwrap_or_default()
                ))
            }),
    }
}

/// How a run of the service ended.
#[derive(Debug)]
pub enum ServiceOutcome {
    /// Training finished and was evaluated (eval.json written).
    Finished(Box<TrainSummary>),
    /// Stopped by the shutdown signal after `iterations` iterations.
    Interrupted { iterations: usize },
}

/// A learner whose sockets are bound; [`BoundLearner::run`] starts serving and training.
#[derive(Debug)]
pub struct BoundLearner {
    shared: Arc<Shared>,
    cfg: TrainConfig,
    opts: ServiceOptions,
    grpc: tokio::net::TcpListener,
    addr: SocketAddr,
    metrics: Option<(tokio::net::TcpListener, SocketAddr)>,
    auth: ServerAuth,
    /// Runs the trajectory streams; dropped (without blocking) when the learner stops.
    ingest: threads::OwnedRuntime,
}

/// What [`check`] established: the options and configuration a learner would start with.
#[derive(Debug)]
pub struct CheckedOptions {
    resolved: TrainConfig,
    auth: ServerAuth,
    track: magail_sim::Tracks,
}

impl CheckedOptions {
    /// The configuration after the algorithm's ablation switches were applied.
    pub fn resolved(&self) -> &TrainConfig {
        &self.resolved
    }
}

/// Whether `ip` only reaches this machine (IPv4-mapped loopback included).
fn is_loopback(ip: std::net::IpAddr) -> bool {
    match ip {
        std::net::IpAddr::V4(v4) => v4.is_loopback(),
        std::net::IpAddr::V6(v6) => {
            v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback())
        }
    }
}

/// An address other machines can reach needs a token, unless the operator opted out.
fn check_exposure(opts: &ServiceOptions) -> Result<(), ServiceError> {
    if is_loopback(opts.listen.ip()) || opts.auth_token.is_some() {
        return Ok(());
    }
    if !opts.insecure {
        return Err(ServiceError::Options(format!(
            "refusing to listen on {} without an auth token: anyone who can reach it could \
             join, feed training episodes and read the policy; set MAGAIL_TOKEN (or \
             --auth-token), listen on 127.0.0.1, or pass --insecure to allow it",
            opts.listen
        )));
    }
    tracing::warn!(
        "listening on {} with no auth token (--insecure): anyone who can reach this address \
         can join, feed training episodes and read the policy",
        opts.listen
    );
    Ok(())
}

/// Everything [`bind`] checks before it binds a socket: a GAIL algorithm, a valid resolved
/// configuration with the features observation, a token that can travel as gRPC metadata, a
/// token whenever the address is reachable from other machines (unless `insecure`), and a
/// track the simulator can build. `magail learner --check` runs exactly this.
pub fn check(cfg: &TrainConfig, opts: &ServiceOptions) -> Result<CheckedOptions, ServiceError> {
    let t = &opts.train;
    if !t.algo.is_gail() {
        return Err(ServiceError::Options(format!(
            "the learner service trains GAIL variants (gail-gru, info-gail, ma-gail); {} has \
             no actor stage, use `magail train --algo {}`",
            t.algo.name(),
            t.algo.name()
        )));
    }
    let resolved = cfg.clone().for_algo(
        t.algo,
        t.no_reward_aug,
        t.no_local_memory,
        t.no_global_memory,
    );
    resolved
        .validate_resolved()
        .map_err(ServiceError::Options)?;
    // The camera observation travels as the frozen trunk's output ("camera-trunk"), which
    // is a features-shaped vector; a raw in-policy conv encoder is not served to actors.
    if !matches!(resolved.model.obs, magail_model::ObsSpec::Features { .. }) {
        return Err(ServiceError::Options(
            "remote actors support the features and camera-trunk observations only".into(),
        ));
    }
    let auth = ServerAuth::new(opts.auth_token.as_deref())
        .map_err(|e| ServiceError::Options(format!("auth token: {e}")))?;
    check_exposure(opts)?;
    let track = resolved
        .sim
        .build_tracks()
        .map_err(|e| ServiceError::Train(TrainError::Sim(e)))?;
    // Refuse an unusable certificate or key before anything listens.
    server_builder(opts.tls.as_ref())?;
    Ok(CheckedOptions {
        resolved,
        auth,
        track,
    })
}

/// Resolves the config, binds both addresses and prepares the shared state. Nothing is
/// trained yet, so the caller can print the addresses at once.
pub async fn bind(cfg: TrainConfig, opts: ServiceOptions) -> Result<BoundLearner, ServiceError> {
    let CheckedOptions {
        resolved,
        auth,
        track,
    } = check(&cfg, &opts)?;
    let t = &opts.train;
    let grpc = tokio::net::TcpListener::bind(opts.listen)
        .await
        .map_err(|source| ServiceError::Bind {
            addr: opts.listen,
            source,
        })?;
    let addr = grpc.local_addr().map_err(|source| ServiceError::Bind {
        addr: opts.listen,
        source,
    })?;
    let metrics = match opts.metrics_addr {
        Some(a) => Some(
            magail_metrics::bind(a)
                .await
                .map_err(|source| ServiceError::Bind { addr: a, source })?,
        ),
        None => None,
    };
    let obs_dim = resolved.model.obs.dim();
    let max_frames = resolved.sim.episode_frames;
    let track = Arc::new(track);
    let eval_pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.eval_threads.max(1))
        .thread_name(|i| format!("magail-eval-{i}"))
        .build()
        .map_err(|e| ServiceError::Options(format!("evaluation pool: {e}")))?;
    let train_pool =
        threads::train_pool().map_err(|e| ServiceError::Options(format!("training pool: {e}")))?;
    let ingest = threads::OwnedRuntime::ingest(opts.ingest_threads)
        .map_err(|e| ServiceError::Options(format!("ingest runtime: {e}")))?;
    let max_actors = opts.max_actors.max(1);
    let (broadcast, _) = watch::channel(Broadcast::default());
    let instance = format!(
        "{:016x}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
            ^ u64::from(std::process::id()).rotate_left(40)
    );
    let shared = Arc::new(Shared {
        run_dir: t.run_dir.clone(),
        instance,
        started: Instant::now(),
        obs_dim,
        observation_kind: match resolved.model.trunk {
            Some(_) => magail_proto::OBS_CAMERA_TRUNK,
            None => magail_proto::OBS_FEATURES,
        },
        max_frames,
        latent_codes: resolved.model.code_dim as u32,
        max_actors,
        max_in_flight: grpc::MAX_IN_FLIGHT,
        max_message_bytes: max_trajectory_message_bytes(obs_dim, ACTION_DIM, max_frames),
        max_eval_episodes: opts.max_eval_episodes.max(1),
        track,
        actors: Default::default(),
        next_actor: AtomicU64::new(0),
        batch: Default::default(),
        batch_full: Default::default(),
        version: AtomicU64::new(0),
        iteration: AtomicU64::new(0),
        phase: AtomicI32::new(Phase::Pretraining as i32),
        broadcast,
        policy: Default::default(),
        eval_slots: Arc::new(tokio::sync::Semaphore::new(opts.eval_concurrency.max(1))),
        eval_concurrency: opts.eval_concurrency.max(1),
        eval_pool: Arc::new(eval_pool),
        train_pool: Arc::new(train_pool),
        ingest: ingest.handle().clone(),
        stream_slots: Arc::new(tokio::sync::Semaphore::new(2 * max_actors)),
        max_streams: 2 * max_actors,
        rejection_log: Default::default(),
        counters: Default::default(),
        gauges: Default::default(),
        stage: Default::default(),
        cfg: resolved,
    });
    Ok(BoundLearner {
        shared,
        cfg,
        opts,
        grpc,
        addr,
        metrics,
        auth,
        ingest,
    })
}

impl BoundLearner {
    /// The bound gRPC address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The bound `/metrics` address.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics.as_ref().map(|(_, a)| *a)
    }

    /// Serves and trains until training finishes or `shutdown` resolves.
    pub async fn run(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send,
    ) -> Result<ServiceOutcome, ServiceError> {
        let BoundLearner {
            shared,
            cfg,
            opts,
            grpc,
            addr,
            metrics,
            auth,
            ingest,
        } = self;
        let (health_reporter, health) = tonic_health::server::health_reporter();
        health_reporter
            .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing)
            .await;
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| ServiceError::Server(e.to_string()))?;
        let svc = LearnerServer::new(grpc::LearnerService {
            shared: Arc::clone(&shared),
        })
        .max_decoding_message_size(shared.max_message_bytes)
        // Actors on slow links may gzip (`magail actor --compress`); the others are unaffected:
        // replies are compressed only for a client that asks for it.
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .send_compressed(tonic::codec::CompressionEncoding::Gzip);
        let svc = framing::TrackFraming::new(tonic::service::interceptor::InterceptedService::new(
            svc, auth,
        ));
        let (stop_server_tx, mut stop_server_rx) = watch::channel(false);
        let builder = server_builder(opts.tls.as_ref())?;
        let server = tokio::spawn(
            builder
                .http2_keepalive_interval(Some(Duration::from_secs(30)))
                .add_service(health)
                .add_service(reflection)
                .add_service(svc)
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(grpc),
                    async move {
                        let _ = stop_server_rx.wait_for(|s| *s).await;
                    },
                ),
        );
        tracing::info!(
            "learner serving magail.v1.Learner, health and reflection on {addr} ({})",
            if opts.tls.is_some() {
                "TLS"
            } else {
                "plaintext; no TLS"
            }
        );
        let metrics_task = metrics.map(|(listener, a)| {
            tracing::info!("metrics at http://{a}/metrics");
            let s = Arc::clone(&shared);
            let mut stop = stop_server_tx.subscribe();
            tokio::spawn(magail_metrics::serve(
                listener,
                Arc::new(move || s.render_metrics()),
                async move {
                    let _ = stop.wait_for(|s| *s).await;
                },
            ))
        });

        // The training task watches `stop` itself, so that a shutdown can checkpoint first.
        let (stop_tx, stop_rx) = watch::channel(false);
        let training = training(
            Arc::clone(&shared),
            cfg,
            opts.train.clone(),
            health_reporter.clone(),
            stop_rx,
        );
        tokio::pin!(shutdown);
        tokio::pin!(training);
        let mut stopped = false;
        let outcome = tokio::select! {
            r = &mut training => r,
            () = &mut shutdown => {
                stopped = true;
                tracing::info!("asked to stop: finishing the update in progress, if any, and writing a checkpoint");
                let _ = stop_tx.send(true);
                training.await
            }
        };
        if stopped || matches!(outcome, Ok(ServiceOutcome::Interrupted { .. }) | Err(_)) {
            tracing::info!("telling the actors the learner is shutting down");
            shared.broadcast.send_modify(|b| {
                if b.goodbye.is_none() {
                    b.goodbye = Some((
                        GoodbyeReason::ShuttingDown,
                        "the learner is shutting down".into(),
                    ));
                }
            });
        }
        if matches!(outcome, Ok(ServiceOutcome::Finished(_)))
            && !opts.serve_after_training.is_zero()
        {
            tracing::info!(
                "still answering Status, Evaluate and /metrics for {:.0}s (or until stopped)",
                opts.serve_after_training.as_secs_f64()
            );
            if !stopped {
                tokio::select! {
                    () = tokio::time::sleep(opts.serve_after_training) => {}
                    () = &mut shutdown => {}
                }
            }
        }
        health_reporter
            .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing)
            .await;
        // Give watchers a moment to take their goodbye, then stop serving.
        let deadline = Instant::now() + opts.linger;
        while shared.connected_actors() > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // A health Watch stays open until its status is cleared, and the server's graceful
        // stop waits for every open stream (5 s, then gives up): end the watches first.
        let mut statuses = health_reporter.clone();
        statuses.clear_service_status(SERVICE_NAME).await;
        statuses.clear_service_status("").await;
        let _ = stop_server_tx.send(true);
        match tokio::time::timeout(Duration::from_secs(5), server).await {
            Ok(Ok(Ok(()))) => {}
            Ok(Ok(Err(e))) => tracing::warn!("the gRPC server ended with an error: {e}"),
            Ok(Err(e)) => tracing::warn!("the gRPC server task failed: {e}"),
            Err(_) => tracing::warn!("the gRPC server did not stop within 5 s; leaving it"),
        }
        if let Some(m) = metrics_task {
            let _ = tokio::time::timeout(Duration::from_secs(1), m).await;
        }
        drop(ingest);
        outcome
    }
}

/// The service's progress sink: stages and BC epochs as log lines; each iteration as the
/// training loop's one-line description, plus the gauges `/metrics` and Status report.
fn log_progress(shared: &Shared, p: Progress) {
    let stage = |name, done: usize, total: usize| {
        *lock(&shared.stage) = StageProgress {
            name,
            done: done as u64,
            total: total as u64,
        }
    };
    match p {
        Progress::Stage(s) => {
            stage(s, 0, 0);
            tracing::info!("{s}");
        }
        Progress::BcStep {
            epoch,
            epochs,
            step,
            steps,
        } => stage("behavioural cloning", epoch * steps + step, epochs * steps),
        Progress::BcEpoch {
            epoch,
            epochs,
            train_nll,
            val_nll,
        } => tracing::info!(
            "BC epoch {}/{epochs}: NLL train {train_nll:.3}, validation {val_nll:.3}",
            epoch + 1
        ),
        Progress::Iteration { stats, of } => {
            stage("GAIL iterations", stats.iteration + 1, of);
            tracing::info!("{}", describe_iteration(&stats, of));
            let frames = stats.episodes as f64 * stats.mean_episode_frames;
            shared
                .iteration
                .store(stats.iteration as u64 + 1, Ordering::Relaxed);
            let mut g = lock(&shared.gauges);
            g.env_steps_per_second = frames / stats.rollout_seconds.max(1e-9);
            g.last = Some(*stats);
        }
    }
}

/// The training task: [`magail_learner::train::run`] on a blocking thread of training's pool, with the
/// remote actors as its rollout source. When `stop` turns true during setup, BC or the final
/// evaluation, that work is abandoned (nothing new to checkpoint); during collection or an
/// update the loop itself stops after the update in progress and writes a checkpoint.
async fn training(
    shared: Arc<Shared>,
    cfg: TrainConfig,
    topts: TrainOptions,
    health: tonic_health::server::HealthReporter,
    mut stop: watch::Receiver<bool>,
) -> Result<ServiceOutcome, ServiceError> {
    shared.set_phase(Phase::Pretraining);
    let mut actors = RemoteActors {
        shared: Arc::clone(&shared),
        runtime: tokio::runtime::Handle::current(),
        stop: stop.clone(),
        health,
        serving: false,
        resume: topts.resume,
    };
    let pool = Arc::clone(&shared.train_pool);
    let sink = Arc::clone(&shared);
    let mut job = tokio::task::spawn_blocking(move || {
        pool.install(|| {
            magail_learner::train::run(cfg, &topts, &mut actors, &mut |p| log_progress(&sink, p))
        })
    });
    let joined = tokio::select! {
        r = &mut job => r,
        _ = stop.wait_for(|s| *s) => match shared.phase() {
            Phase::Pretraining => {
                tracing::info!("stopped before training started; nothing to checkpoint");
                return Ok(ServiceOutcome::Interrupted { iterations: 0 });
            }
            Phase::Evaluating => {
                let iterations = shared.iteration.load(Ordering::Relaxed) as usize;
                tracing::info!(
                    "stopped during the final evaluation; the checkpoint of iteration {iterations} is on disk"
                );
                return Ok(ServiceOutcome::Interrupted { iterations });
            }
            _ => job.await,
        },
    };
    match joined.map_err(|e| ServiceError::Task(e.to_string()))?? {
        Outcome::Interrupted { iterations } => Ok(ServiceOutcome::Interrupted { iterations }),
        Outcome::Finished(summary) => {
            shared.set_phase(Phase::Finished);
            tracing::info!(
                "wrote {} ({} episodes, {:.1}s in all)",
                shared.run_dir.join("eval.json").display(),
                summary.eval.episodes,
                summary.seconds
            );
            Ok(ServiceOutcome::Finished(summary))
        }
    }
}

/// The remote actors as the training loop's rollout source. Its methods run on the training
/// thread (never on the async runtime) and reach the runtime only to wait.
struct RemoteActors {
    shared: Arc<Shared>,
    runtime: tokio::runtime::Handle,
    stop: watch::Receiver<bool>,
    health: tonic_health::server::HealthReporter,
    /// Whether health already says SERVING (from the first published policy on).
    serving: bool,
    /// `--resume`: the counters continue from the checkpoint the loop resumed from.
    resume: bool,
}

impl RolloutSource for RemoteActors {
    /// Encodes and broadcasts the policy as its version (unless `last`) and makes it the one
    /// Evaluate uses.
    fn publish(&mut self, state: &GailState, last: bool) -> Result<(), TrainError> {
        let shared = &self.shared;
        let version = state.version;
        let policy = Arc::new(state.policy.clone());
        *lock(&shared.stage) = StageProgress {
            name: "GAIL iterations",
            done: state.iteration as u64,
            total: shared.cfg.gail.iterations as u64,
        };
        shared
            .iteration
            .store(state.iteration as u64, Ordering::Relaxed);
        if last {
            *lock(&shared.policy) = Some((version, policy));
            shared.version.store(version, Ordering::Release);
        } else {
            shared.set_phase(Phase::Broadcasting);
            let fit = |why: String| TrainError::Fit {
                what: "snapshot",
                why,
            };
            // The learner's own f64 weights: actors acting in f64 then roll out exactly the
            // episodes in-process training would (an f32 actor rounds them on loading).
            let bytes = Snapshot::from_policy(&policy, version)
                .to_bytes()
                .map_err(|e| fit(e.to_string()))?;
            let len = bytes.len();
            let chunks = chunk_snapshot(version, bytes).map_err(|e| fit(e.to_string()))?;
            *lock(&shared.policy) = Some((version, policy));
            // The batch `magail train` would roll out for this iteration: its seeds, in its
            // order, with its noise seed (handed out with the reservations).
            let needed = shared.cfg.gail.batch_episodes;
            let plan = (
                magail_learner::gail::train_seeds(shared.cfg.seed, state.iteration, needed),
                magail_learner::gail::rollout_options(state, &shared.cfg).noise_seed,
            );
            shared.open_batch(version, needed, Some(plan));
            shared.broadcast.send_modify(|b| {
                b.snapshot = Some(Arc::new(Published {
                    version,
                    chunks,
                    bytes: len,
                    at: Instant::now(),
                }));
            });
            shared
                .counters
                .snapshots_published
                .fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                "published policy version {version} ({:.1} KiB) to {} connected actor(s)",
                len as f64 / 1024.0,
                shared.connected_actors()
            );
        }
        if !self.serving
            && self.resume
            && let Some(c) =
                magail_learner::checkpoint::service_counters(&shared.run_dir, state.iteration)
        {
            shared.counters.continue_from(&c);
            tracing::info!(
                "continuing the counters of the checkpoint: {} episodes accepted, {} stale, {} rejected",
                c.accepted,
                c.stale,
                c.rejected
            );
        }
        if !self.serving {
            self.runtime.block_on(
                self.health
                    .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::Serving),
            );
            self.serving = true;
        }
        Ok(())
    }

    /// Waits until the batch of the current version is full (or the stop signal).
    fn collect(
        &mut self,
        state: &GailState,
        _: &Setup,
    ) -> Result<Option<Vec<Trajectory>>, TrainError> {
        let shared = Arc::clone(&self.shared);
        shared.set_phase(Phase::Collecting);
        let n = state.iteration + 1;
        let stop = &mut self.stop;
        let full = self.runtime.block_on(async {
            let mut last_note = Instant::now();
            loop {
                let notified = shared.batch_full.notified();
                tokio::pin!(notified);
                notified.as_mut().enable();
                let (held, needed) = shared.batch_len();
                if held >= needed {
                    return true;
                }
                if *stop.borrow() {
                    shared.take_batch();
                    tracing::info!(
                        "stopping during iteration {n}: dropping the {held} collected episode(s) of version {}",
                        state.version
                    );
                    return false;
                }
                if last_note.elapsed() > Duration::from_secs(15) {
                    tracing::info!(
                        "iteration {n}: holding {held} of {needed} episodes of version {} from {} connected actor(s)",
                        state.version,
                        shared.connected_actors()
                    );
                    last_note = Instant::now();
                }
                tokio::select! {
                    _ = tokio::time::timeout(Duration::from_secs(1), notified) => {}
                    _ = stop.wait_for(|s| *s) => {}
                }
            }
        });
        if !full {
            return Ok(None);
        }
        let trajs = shared
            .take_batch()
            .into_iter()
            .map(|v| to_rollout(v.into_parts()))
            .collect();
        shared.set_phase(Phase::Training);
        Ok(Some(trajs))
    }

    fn stop_requested(&self) -> bool {
        *self.stop.borrow()
    }

    fn counters(&self) -> Option<magail_learner::checkpoint::ServiceCounters> {
        Some(self.shared.counters.snapshot())
    }

    fn resume_command(&self) -> &'static str {
        "magail learner --resume"
    }

    /// Says goodbye to the actors first, so the final evaluation has the cores to itself.
    fn finished(&mut self, iterations: usize) {
        let shared = &self.shared;
        shared.take_batch();
        shared.broadcast.send_modify(|b| {
            b.goodbye = Some((
                GoodbyeReason::TrainingFinished,
                format!("training finished after {iterations} iterations"),
            ));
        });
        tracing::info!(
            "training finished after {iterations} iterations; evaluating on held-out seeds"
        );
        shared.set_phase(Phase::Evaluating);
    }
}

fn to_rollout(p: TrajectoryParts) -> Trajectory {
    Trajectory {
        seed: p.episode_seed,
        version: p.policy_version,
        obs: p.observations,
        obs_dim: p.obs_dim,
        actions: p.actions,
        logp: p.log_probs,
        info: p.info,
        code: p.latent_code.map(|c| c as usize),
    }
}

/// Where a run directory's files are (for callers that print them).
pub fn run_files(run_dir: &std::path::Path) -> Vec<PathBuf> {
    [
        "config.json",
        "demos.bin",
        "bc.json",
        "metrics.jsonl",
        "eval.json",
        "checkpoints",
    ]
    .iter()
    .map(|f| run_dir.join(f))
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(listen: &str, token: Option<&str>, insecure: bool) -> ServiceOptions {
        let train = TrainOptions {
            algo: magail_learner::config::Algo::MaGail,
            run_dir: PathBuf::from("unused"),
            demos: None,
            no_reward_aug: false,
            no_local_memory: false,
            no_global_memory: false,
            resume: false,
        };
        let mut o = ServiceOptions::new(train, listen.parse().expect("address"));
        o.auth_token = token.map(str::to_string);
        o.insecure = insecure;
        o
    }

    #[test]
    fn a_reachable_address_without_a_token_needs_the_explicit_opt_out() {
        for open in ["0.0.0.0:50051", "[::]:50051", "192.168.1.7:50051"] {
            let e = check_exposure(&opts(open, None, false)).expect_err(open);
            let m = e.to_string();
            assert!(
                m.contains(open) && m.contains("MAGAIL_TOKEN") && m.contains("--insecure"),
                "{m}"
            );
            check_exposure(&opts(open, Some("t"), false)).expect("with a token");
            check_exposure(&opts(open, None, true)).expect("with --insecure");
        }
        for local in ["127.0.0.1:0", "[::1]:50051", "[::ffff:127.0.0.1]:9"] {
            check_exposure(&opts(local, None, false)).expect(local);
        }
    }
}

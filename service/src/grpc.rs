//! The `magail.v1.Learner` RPC handlers. They only touch [`Shared`] in short critical
//! sections; streams run in their own tasks with bounded channels, so a slow actor only slows
//! its own stream and training never waits on an RPC.

use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use magail_actor::Agent;
use magail_model::Policy;
use magail_model::snapshot::Snapshot;
use magail_proto::v1::learner_server::Learner;
use magail_proto::v1::{self, KlDivergences};
use magail_proto::{EvalLimits, MAX_SNAPSHOT_BYTES, PolicyRef, check_join, validate_evaluate};
use magail_sim::demo::reference_episode;
use magail_sim::{FrameInfo, Style};
use tokio::sync::mpsc;
use tokio_stream::StreamExt as _;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument as _;

use super::framing::{BodyEnd, FrameWatch};
use super::state::{ActorEntry, Shared, StreamGuard, lock};
use magail_learner::eval::{evaluate_counted, score};

/// Acknowledgements buffered per trajectory stream before the handler stops reading (and
/// HTTP/2 flow control pushes back on the actor).
const ACK_BUFFER: usize = 8;
/// Snapshot events buffered per watcher.
const WATCH_BUFFER: usize = 4;
/// Most trajectories an actor may have unacknowledged.
pub(crate) const MAX_IN_FLIGHT: u32 = 8;

type Stream<T> = Pin<Box<dyn tokio_stream::Stream<Item = Result<T, Status>> + Send>>;

#[derive(Clone, Debug)]
pub(crate) struct LearnerService {
    pub shared: Arc<Shared>,
}

/// The seed range of an actor: disjoint for ids below 2^23, top bit clear.
fn seed_base(run_seed: u64, actor_id: u64) -> u64 {
    ((actor_id & 0x7F_FFFF) << 40) | ((run_seed & 0xFFFF) << 24)
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn join(
        &self,
        req: Request<v1::JoinRequest>,
    ) -> Result<Response<v1::JoinResponse>, Status> {
        let t0 = Instant::now();
        let _span = tracing::info_span!("rpc", method = "Join").entered();
        let s = &self.shared;
        let req = req.into_inner();
        let spec = v1::TrajectorySpec {
            obs_dim: s.obs_dim as u32,
            action_dim: magail_proto::ACTION_DIM as u32,
            info_dim: magail_proto::INFO_DIM as u32,
            max_frames: s.max_frames as u64,
            latent_codes: s.latent_codes,
            info_names: FrameInfo::NAMES.iter().map(|n| (*n).to_owned()).collect(),
        };
        let frames = s.cfg.sim.episode_frames as u32;
        check_join(&req, &spec, frames, s.observation_kind).inspect_err(|e| {
            tracing::warn!(name = %req.actor_name, "refused an actor at join: {}", e.message());
        })?;
        let id = {
            let mut actors = lock(&s.actors);
            let reuse = req.rejoin_actor_id != 0
                && actors
                    .get(&req.rejoin_actor_id)
                    .is_some_and(|a| a.instance == req.instance && !a.left);
            if reuse {
                req.rejoin_actor_id
            } else {
                let live = actors.values().filter(|a| !a.left).count();
                if live >= s.max_actors {
                    return Err(Status::resource_exhausted(format!(
                        "this learner already has {live} actors (limit {})",
                        s.max_actors
                    )));
                }
                let id = s.next_actor.fetch_add(1, Ordering::Relaxed) + 1;
                actors.insert(
                    id,
                    ActorEntry {
                        name: req.actor_name.clone(),
                        instance: req.instance,
                        last_sequence: 0,
                        accepted: 0,
                        rejected: 0,
                        open_streams: 0,
                        snapshot_version: 0,
                        last_heard: Instant::now(),
                        left: false,
                    },
                );
                id
            }
        };
        tracing::info!(
            actor = id,
            "actor {:?} joined{}",
            req.actor_name,
            if id == req.rejoin_actor_id {
                " again with its old id"
            } else {
                ""
            }
        );
        let resp = v1::JoinResponse {
            actor_id: id,
            learner_instance: s.instance.clone(),
            current_version: s.version.load(Ordering::Relaxed),
            trajectory_spec: Some(spec),
            rollout: Some(v1::RolloutSpec {
                episode_frames: frames,
                observation_kind: s.observation_kind.into(),
                seed_base: seed_base(s.cfg.seed, id),
                sim_config_json: serde_json::to_string(&s.cfg.sim).unwrap_or_default(),
            }),
            max_in_flight: s.max_in_flight,
            max_message_bytes: s.max_message_bytes as u64,
        };
        s.observe_rpc("Join", t0.elapsed());
        Ok(Response::new(resp))
    }

    async fn leave(
        &self,
        req: Request<v1::LeaveRequest>,
    ) -> Result<Response<v1::LeaveResponse>, Status> {
        let t0 = Instant::now();
        let _span = tracing::info_span!("rpc", method = "Leave").entered();
        let req = req.into_inner();
        self.shared.release_reservations(req.actor_id);
        if let Some(a) = lock(&self.shared.actors).get_mut(&req.actor_id) {
            a.left = true;
            tracing::info!(
                actor = req.actor_id,
                "actor {:?} left: {}",
                a.name,
                req.reason
            );
        }
        self.shared.observe_rpc("Leave", t0.elapsed());
        Ok(Response::new(v1::LeaveResponse {}))
    }

    type StreamTrajectoriesStream = Stream<v1::TrajectoryAck>;

    async fn stream_trajectories(
        &self,
        req: Request<Streaming<v1::Trajectory>>,
    ) -> Result<Response<Self::StreamTrajectoriesStream>, Status> {
        let shared = Arc::clone(&self.shared);
        let slot = Arc::clone(&shared.stream_slots)
            .try_acquire_owned()
            .map_err(|_| {
                Status::resource_exhausted(format!(
                    "{} trajectory streams are open (the limit, 2 x --max-actors); try again later",
                    shared.max_streams
                ))
            })?;
        let framing = req.extensions().get::<FrameWatch>().cloned();
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(ACK_BUFFER);
        let span = tracing::info_span!("rpc", method = "StreamTrajectories");
        // Decoding (inside `inbound.next()`) and validation happen on the ingest runtime, so
        // they never delay health, Status or `/metrics` on this one.
        shared.ingest.clone().spawn(
            async move {
                let _slot = slot;
                let mut guard: Option<StreamGuard> = None;
                let mut actor = None;
                loop {
                    let msg = match inbound.next().await {
                        Some(Ok(msg)) => msg,
                        Some(Err(status)) => {
                            stream_ended(&shared, actor, framing.as_ref(), Some(&status));
                            let _ = tx.send(Err(status)).await;
                            break;
                        }
                        None => {
                            stream_ended(&shared, actor, framing.as_ref(), None);
                            break;
                        }
                    };
                    if guard.is_none() {
                        guard = Some(StreamGuard::open(&shared, msg.actor_id));
                        actor = Some(msg.actor_id);
                    }
                    let t0 = Instant::now();
                    let ack = shared.receive(msg);
                    shared.observe_rpc("StreamTrajectories", t0.elapsed());
                    if tx.send(Ok(ack)).await.is_err() {
                        break;
                    }
                }
                drop(guard);
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    type WatchSnapshotsStream = Stream<v1::SnapshotEvent>;

    async fn watch_snapshots(
        &self,
        req: Request<v1::WatchSnapshotsRequest>,
    ) -> Result<Response<Self::WatchSnapshotsStream>, Status> {
        let req = req.into_inner();
        let shared = Arc::clone(&self.shared);
        let mut rx = shared.broadcast.subscribe();
        let (tx, out) = mpsc::channel(WATCH_BUFFER);
        let span = tracing::info_span!("rpc", method = "WatchSnapshots", actor = req.actor_id);
        tokio::spawn(
            async move {
                let _guard = (req.actor_id != 0).then(|| StreamGuard::open(&shared, req.actor_id));
                let mut have = req.have_version;
                loop {
                    let state = rx.borrow_and_update().clone();
                    if let Some(snap) = state.snapshot.as_ref().filter(|s| s.version > have) {
                        let mut complete = true;
                        for chunk in &snap.chunks {
                            if rx.has_changed().unwrap_or(false) {
                                // Something newer (or a goodbye) arrived: the slow watcher skips
                                // to it; its assembler drops this partial snapshot.
                                complete = false;
                                break;
                            }
                            let n = chunk.data.len() as u64;
                            if tx.send(Ok(chunk.clone().into())).await.is_err() {
                                return;
                            }
                            shared
                                .counters
                                .snapshot_bytes_sent
                                .fetch_add(n, Ordering::Relaxed);
                        }
                        if complete {
                            have = snap.version;
                            lock(&shared.gauges)
                                .broadcast
                                .observe(snap.at.elapsed().as_secs_f64());
                            if let Some(a) = lock(&shared.actors).get_mut(&req.actor_id) {
                                a.snapshot_version = snap.version;
                            }
                        }
                        continue;
                    }
                    if let Some((reason, message)) = &state.goodbye {
                        let _ = tx
                            .send(Ok(v1::SnapshotEvent::goodbye(*reason, message.clone())))
                            .await;
                        return;
                    }
                    tokio::select! {
                        r = rx.changed() => if r.is_err() { return },
                        () = tx.closed() => return,
                    }
                }
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out),
        )))
    }

    async fn evaluate(
        &self,
        req: Request<v1::EvaluateRequest>,
    ) -> Result<Response<v1::EvaluateResponse>, Status> {
        let span = tracing::info_span!("rpc", method = "Evaluate");
        self.evaluate_inner(req).instrument(span).await
    }

    async fn status(
        &self,
        _: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::StatusResponse>, Status> {
        let t0 = Instant::now();
        let _span = tracing::debug_span!("rpc", method = "Status").entered();
        let r = self.shared.status();
        self.shared.observe_rpc("Status", t0.elapsed());
        Ok(Response::new(r))
    }

    async fn reserve_episodes(
        &self,
        req: Request<v1::ReserveRequest>,
    ) -> Result<Response<v1::ReserveResponse>, Status> {
        let t0 = Instant::now();
        let req = req.into_inner();
        let _span =
            tracing::debug_span!("rpc", method = "ReserveEpisodes", actor = req.actor_id).entered();
        let r = self
            .shared
            .reserve(req.actor_id, req.policy_version, req.episodes);
        tracing::debug!(
            "reserved {} of {} episode(s) of version {} ({} unreserved left)",
            r.granted,
            req.episodes,
            req.policy_version,
            r.unreserved
        );
        self.shared.observe_rpc("ReserveEpisodes", t0.elapsed());
        Ok(Response::new(r))
    }
}

impl LearnerService {
    async fn evaluate_inner(
        &self,
        req: Request<v1::EvaluateRequest>,
    ) -> Result<Response<v1::EvaluateResponse>, Status> {
        let t0 = Instant::now();
        let s = Arc::clone(&self.shared);
        let limits = EvalLimits {
            max_episodes: s.max_eval_episodes,
            max_frames: (s.cfg.sim.episode_frames as u32).max(500) * 4,
        };
        let spec = validate_evaluate(req.get_ref(), &limits)?;
        let permit = Arc::clone(&s.eval_slots).try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "{} evaluation(s) already running (the limit); try again later",
                s.eval_concurrency
            ))
        })?;
        let (version, policy): (u64, Option<Arc<Policy<f64>>>) = match &spec.policy {
            PolicyRef::Current => match lock(&s.policy).clone() {
                Some((v, p)) => (v, Some(p)),
                None => {
                    return Err(Status::unavailable(
                        "no policy yet: the learner is still pretraining",
                    ));
                }
            },
            PolicyRef::Version(v) => match lock(&s.policy).clone() {
                Some((cur, p)) if cur == *v => (cur, Some(p)),
                other => {
                    return Err(Status::not_found(format!(
                        "version {v} is not held (the current version is {}); evaluate a \
                         checkpoint instead",
                        other.map_or(0, |(c, _)| c)
                    )));
                }
            },
            PolicyRef::Checkpoint(_) => (0, None),
        };
        let shared = Arc::clone(&s);
        let result = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let (version, policy) = match (&spec.policy, policy) {
                (_, Some(p)) => (version, p),
                (PolicyRef::Checkpoint(rel), None) => load_checkpoint(&shared.run_dir, rel)?,
                _ => return Err(Status::internal("no policy resolved")),
            };
            let sim = spec
                .world
                .apply(&shared.cfg.evaluation_world())
                .map_err(|e| Status::invalid_argument(format!("world: {e}")))?;
            let track = if sim.all_layouts().eq(shared.cfg.sim.all_layouts()) {
                Arc::clone(&shared.track)
            } else {
                Arc::new(
                    sim.build_tracks()
                        .map_err(|e| Status::invalid_argument(format!("scenario: {e}")))?,
                )
            };
            let seeds: Vec<u64> = (0..u64::from(spec.episodes))
                .map(|i| spec.seed.wrapping_add(i))
                .collect();
            let styles: Vec<Style> = spec.expert.map_or(Style::ALL.to_vec(), |s| vec![s]);
            let started = Instant::now();
            shared.eval_pool.install(|| {
                let mut reference = Vec::with_capacity(seeds.len() * styles.len());
                for &seed in &seeds {
                    for &style in &styles {
                        let ep = reference_episode(&sim, &track, style, seed)
                            .map_err(|e| Status::internal(format!("expert episode: {e}")))?;
                        reference.push(ep.info);
                    }
                }
                let (report, frames) = evaluate_counted(
                    &format!("v{version}"),
                    Agent::Policy(policy.as_ref()),
                    shared.cfg.eval_actions,
                    &sim,
                    &track,
                    &seeds,
                    &reference,
                )
                .map_err(|e| Status::internal(format!("evaluation rollout: {e}")))?;
                let experts = score("experts", &reference, &reference);
                Ok(v1::EvaluateResponse {
                    policy_version: version,
                    episodes: spec.episodes,
                    frames,
                    kl: Some(KlDivergences::from_fn(|q| {
                        report.kl.get(q.name()).copied().filter(|v| v.is_finite())
                    })),
                    policy: Some(report.emergent.into()),
                    expert: Some(experts.emergent.into()),
                    seconds: started.elapsed().as_secs_f64(),
                    world: magail_sim::scenario::describe(&sim),
                })
            })
        })
        .await
        .map_err(|e| Status::internal(format!("evaluation task failed: {e}")))?;
        s.observe_rpc("Evaluate", t0.elapsed());
        if let Ok(r) = &result {
            tracing::info!(
                version = r.policy_version,
                "evaluated {} episodes ({} frames) in {:.1}s",
                r.episodes,
                r.frames,
                r.seconds
            );
        }
        result.map(Response::new)
    }
}

/// Logs and counts how a trajectory stream ended. Broken — counted in
/// `magail_trajectory_streams_broken_total` and said to drop an episode — only when a message
/// was cut off or tonic gave up on one (over the size limit, undecodable); a stream that ends
/// or loses its connection between episodes (an actor leaving, the learner's goodbye) is a
/// normal end.
fn stream_ended(
    shared: &Shared,
    actor: Option<u64>,
    framing: Option<&FrameWatch>,
    status: Option<&Status>,
) {
    let end = framing.map_or(BodyEnd::MidMessage, FrameWatch::end);
    let why = status.map_or_else(
        || "it ended inside a message".to_string(),
        |s| s.message().to_string(),
    );
    match (status, end) {
        (None, BodyEnd::BetweenMessages | BodyEnd::Open) | (Some(_), BodyEnd::BetweenMessages) => {
            match actor {
                Some(id) => tracing::info!(
                    actor = id,
                    "the trajectory stream of actor {id} ended between episodes; nothing was lost"
                ),
                None => tracing::debug!("a trajectory stream ended before its first episode"),
            }
            return;
        }
        _ => {}
    }
    // E.g. OUT_OF_RANGE for a message over the decoding limit, or the actor vanished
    // mid-message: its partial episode is simply gone.
    match actor {
        Some(id) => tracing::info!(
            actor = id,
            "the trajectory stream of actor {id} broke off ({why}); the episode it was in the middle of sending is dropped"
        ),
        None => tracing::info!("a trajectory stream broke off before its first episode ({why})"),
    }
    shared
        .counters
        .streams_broken
        .fetch_add(1, Ordering::Relaxed);
}

/// Loads a checkpoint under the run directory (path already checked to stay inside it).
fn load_checkpoint(run_dir: &Path, rel: &Path) -> Result<(u64, Arc<Policy<f64>>), Status> {
    let path = run_dir.join(rel);
    let meta = std::fs::metadata(&path)
        .map_err(|e| Status::not_found(format!("checkpoint {}: {e}", rel.display())))?;
    if !meta.is_file() || meta.len() > MAX_SNAPSHOT_BYTES {
        return Err(Status::invalid_argument(format!(
            "checkpoint {} is not a file of at most {MAX_SNAPSHOT_BYTES} bytes",
            rel.display()
        )));
    }
    let bytes = std::fs::read(&path)
        .map_err(|e| Status::not_found(format!("checkpoint {}: {e}", rel.display())))?;
    let snap = Snapshot::from_bytes(&bytes).map_err(|e| {
        Status::invalid_argument(format!("checkpoint {} is unusable: {e}", rel.display()))
    })?;
    let policy = snap.load_policy::<f64>().map_err(|e| {
        Status::invalid_argument(format!("checkpoint {} is unusable: {e}", rel.display()))
    })?;
    Ok((snap.version, Arc::new(policy)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_seed_ranges_are_disjoint_and_never_evaluation_seeds() {
        let a = seed_base(7, 1);
        let b = seed_base(7, 2);
        assert!(b - a >= 1 << 40);
        assert_eq!(seed_base(u64::MAX, 0x7F_FFFF) >> 63, 0);
    }
}

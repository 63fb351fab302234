//! The actor client against a stand-in learner on 127.0.0.1: a snapshot of the paper's sizes
//! (global memory 25 000 × 256 plus weights, ~27 MB in f32, 26 chunks) reaches two actors
//! intact and is loaded; a following snapshot with a corrupted chunk is refused and both keep
//! acting with the old one; the goodbye ends them cleanly.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use magail_actor::client::{self, ActorExit, ActorMetrics, ActorOptions};
use magail_model::Policy;
use magail_model::config::ModelConfig;
use magail_model::snapshot::Snapshot;
use magail_proto::v1::learner_server::{Learner, LearnerServer};
use magail_proto::v1::{self, GoodbyeReason};
use magail_proto::{Bytes, accepted_ack, chunk_snapshot};
use magail_sim::{FrameInfo, SimConfig};
use tokio_stream::StreamExt as _;
use tonic::{Request, Response, Status, Streaming};

type Stream<T> = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<T, Status>> + Send>>;

#[derive(Clone)]
struct StandIn {
    events: Arc<Vec<v1::SnapshotEvent>>,
    next_id: Arc<AtomicU64>,
    sim_json: String,
}

#[tonic::async_trait]
impl Learner for StandIn {
    async fn join(
        &self,
        _: Request<v1::JoinRequest>,
    ) -> Result<Response<v1::JoinResponse>, Status> {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        Ok(Response::new(v1::JoinResponse {
            actor_id: id,
            learner_instance: "stand-in".into(),
            current_version: 1,
            trajectory_spec: Some(v1::TrajectorySpec {
                obs_dim: magail_sim::N_FEATURES as u32,
                action_dim: 3,
                info_dim: magail_proto::INFO_DIM as u32,
                max_frames: 16,
                latent_codes: 0,
                info_names: FrameInfo::NAMES.iter().map(|s| s.to_string()).collect(),
            }),
            rollout: Some(v1::RolloutSpec {
                episode_frames: 16,
                observation_kind: "features".into(),
                seed_base: id << 40,
                sim_config_json: self.sim_json.clone(),
            }),
            max_in_flight: 4,
            max_message_bytes: 1 << 22,
        }))
    }

    async fn leave(
        &self,
        _: Request<v1::LeaveRequest>,
    ) -> Result<Response<v1::LeaveResponse>, Status> {
        Ok(Response::new(v1::LeaveResponse {}))
    }

    type StreamTrajectoriesStream = Stream<v1::TrajectoryAck>;
    async fn stream_trajectories(
        &self,
        req: Request<Streaming<v1::Trajectory>>,
    ) -> Result<Response<Self::StreamTrajectoriesStream>, Status> {
        let acks = req
            .into_inner()
            .map(|t| t.map(|t| accepted_ack(t.sequence, t.policy_version)));
        Ok(Response::new(Box::pin(acks)))
    }

    type WatchSnapshotsStream = Stream<v1::SnapshotEvent>;
    async fn watch_snapshots(
        &self,
        _: Request<v1::WatchSnapshotsRequest>,
    ) -> Result<Response<Self::WatchSnapshotsStream>, Status> {
        let events: Vec<Result<v1::SnapshotEvent, Status>> =
            self.events.iter().cloned().map(Ok).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(events))))
    }

    async fn evaluate(
        &self,
        _: Request<v1::EvaluateRequest>,
    ) -> Result<Response<v1::EvaluateResponse>, Status> {
        Err(Status::unimplemented("stand-in"))
    }

    async fn status(
        &self,
        _: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::StatusResponse>, Status> {
        Ok(Response::new(v1::StatusResponse::default()))
    }

    /// Like a learner from before ReserveEpisodes: the actors fall back to rolling out without
    /// reservations.
    async fn reserve_episodes(
        &self,
        _: Request<v1::ReserveRequest>,
    ) -> Result<Response<v1::ReserveResponse>, Status> {
        Err(Status::unimplemented("stand-in"))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_size_snapshot_reaches_two_actors_and_a_corrupt_one_is_refused() {
    let mut cfg = ModelConfig::paper();
    cfg.local_slots = 16;
    let policy = Policy::<f64>::new(&cfg);
    let good = Snapshot::from_policy(&policy, 1)
        .into_f32()
        .to_bytes()
        .unwrap();
    assert!(good.len() > 25_000 * 256 * 4, "{} bytes", good.len());
    let v1_chunks = chunk_snapshot(1, Bytes::from(good.clone())).unwrap();
    assert!(v1_chunks.len() > 24);
    let v2 = Snapshot::from_policy(&policy, 2)
        .into_f32()
        .to_bytes()
        .unwrap();
    let mut v2_chunks = chunk_snapshot(2, Bytes::from(v2)).unwrap();
    let mut data = v2_chunks[3].data.to_vec();
    data[100] ^= 0x40;
    v2_chunks[3].data = Bytes::from(data);
    let mut events: Vec<v1::SnapshotEvent> = v1_chunks.into_iter().map(Into::into).collect();
    events.extend(v2_chunks.into_iter().map(v1::SnapshotEvent::from));
    events.push(v1::SnapshotEvent::goodbye(
        GoodbyeReason::TrainingFinished,
        "done",
    ));
    let sim = SimConfig {
        episode_frames: 16,
        ..SimConfig::default()
    };
    let standin = StandIn {
        events: Arc::new(events),
        next_id: Arc::new(AtomicU64::new(0)),
        sim_json: serde_json::to_string(&sim).unwrap(),
    };

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(LearnerServer::new(standin))
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                async {
                    let _ = stop_rx.await;
                },
            ),
    );

    let mut actors = Vec::new();
    for k in 0..2 {
        let metrics = Arc::new(ActorMetrics::default());
        let (_stop, stop_rx) = tokio::sync::watch::channel(false);
        let opts = ActorOptions {
            learner: format!("http://{addr}"),
            name: format!("actor-{k}"),
            lockstep: 1,
            give_up_after: Some(Duration::from_secs(10)),
            seed: k,
            ..ActorOptions::default()
        };
        let m = Arc::clone(&metrics);
        actors.push((
            metrics,
            tokio::spawn(async move {
                let _keep = _stop;
                client::run(opts, m, stop_rx).await
            }),
        ));
    }
    for (metrics, task) in actors {
        let exit = tokio::time::timeout(Duration::from_secs(60), task)
            .await
            .expect("the actor ends within 60 s")
            .unwrap()
            .unwrap();
        assert_eq!(
            exit,
            ActorExit::Goodbye {
                reason: GoodbyeReason::TrainingFinished,
                message: "done".into()
            }
        );
        assert_eq!(metrics.snapshots_loaded.load(Ordering::Relaxed), 1);
        assert_eq!(metrics.snapshots_refused.load(Ordering::Relaxed), 1);
        assert_eq!(
            metrics.snapshot_version.load(Ordering::Relaxed),
            1,
            "the old snapshot is kept"
        );
        assert!(metrics.snapshot_bytes.load(Ordering::Relaxed) >= good.len() as u64);
    }
    stop_tx.send(()).unwrap();
    server.await.unwrap().unwrap();
}

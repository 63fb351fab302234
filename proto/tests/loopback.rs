//! The protocol over a real HTTP/2 connection on 127.0.0.1: a toy learner built only from
//! this crate's API (validation, acks, chunked broadcast, auth) plus health and reflection,
//! and a client doing what an actor does. The real learner and actor live in their crates;
//! this test pins down that the pieces fit and shows how they are meant to be used.
#![allow(clippy::unwrap_used)] // test-only helpers outside #[test] functions

use std::collections::HashSet;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use magail_proto::auth::{ClientAuth, ServerAuth};
use magail_proto::v1::learner_client::LearnerClient;
use magail_proto::v1::learner_server::{Learner, LearnerServer};
use magail_proto::v1::{self, RejectReason, snapshot_event};
use magail_proto::{
    ACTION_DIM, Ending, Expectations, FILE_DESCRIPTOR_SET, INFO_DIM, SERVICE_NAME,
    SnapshotAssembler, TrajectoryBuilder, TrajectoryHeader, accepted_ack, chunk_snapshot,
    max_trajectory_message_bytes, validate_trajectory,
};
use magail_sim::FrameInfo;
use tokio_stream::StreamExt as _;
use tonic::{Request, Response, Status, Streaming};

const OBS: usize = 9;
const VERSION: u64 = 4;
const TOKEN: &str = "loopback-token";

fn snapshot_bytes() -> Vec<u8> {
    (0..(5usize << 19)).map(|i| (i % 251) as u8).collect()
}

#[derive(Default)]
struct State {
    actors: Mutex<HashSet<u64>>,
    next_id: AtomicU64,
    accepted: AtomicU64,
}

#[derive(Clone, Default)]
struct ToyLearner(std::sync::Arc<State>);

impl std::ops::Deref for ToyLearner {
    type Target = State;
    fn deref(&self) -> &State {
        &self.0
    }
}

type Stream<T> = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for ToyLearner {
    async fn join(
        &self,
        req: Request<v1::JoinRequest>,
    ) -> Result<Response<v1::JoinResponse>, Status> {
        let caps = req.into_inner().capabilities.unwrap_or_default();
        if caps.obs_dim as usize != OBS {
            return Err(Status::failed_precondition(
                "obs_dim differs from this run's",
            ));
        }
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        self.actors.lock().unwrap().insert(id);
        Ok(Response::new(v1::JoinResponse {
            actor_id: id,
            current_version: VERSION,
            trajectory_spec: Some(v1::TrajectorySpec {
                obs_dim: OBS as u32,
                action_dim: ACTION_DIM as u32,
                info_dim: INFO_DIM as u32,
                max_frames: 50,
                latent_codes: 0,
                info_names: FrameInfo::NAMES.iter().map(|s| s.to_string()).collect(),
            }),
            max_in_flight: 4,
            max_message_bytes: max_trajectory_message_bytes(OBS, ACTION_DIM, 50) as u64,
            ..Default::default()
        }))
    }

    async fn leave(
        &self,
        req: Request<v1::LeaveRequest>,
    ) -> Result<Response<v1::LeaveResponse>, Status> {
        self.actors
            .lock()
            .unwrap()
            .remove(&req.into_inner().actor_id);
        Ok(Response::new(v1::LeaveResponse {}))
    }

    type StreamTrajectoriesStream = Stream<v1::TrajectoryAck>;
    async fn stream_trajectories(
        &self,
        req: Request<Streaming<v1::Trajectory>>,
    ) -> Result<Response<Self::StreamTrajectoriesStream>, Status> {
        let mut inbound = req.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let me = self.clone();
        tokio::spawn(async move {
            while let Some(item) = inbound.next().await {
                let msg = match item {
                    Ok(msg) => msg,
                    Err(status) => {
                        // E.g. OUT_OF_RANGE for a message over the decoding limit: tell the
                        // actor instead of ending the stream as if all were well.
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let sequence = msg.sequence;
                let known = me.actors.lock().unwrap().clone();
                let exp = Expectations {
                    obs_dim: OBS,
                    action_dim: ACTION_DIM,
                    max_frames: 50,
                    current_version: VERSION,
                    latent_codes: 0,
                    known_actors: &known,
                };
                let ack = match validate_trajectory(msg, &exp) {
                    Ok(_) => {
                        me.accepted.fetch_add(1, Ordering::Relaxed);
                        accepted_ack(sequence, VERSION)
                    }
                    Err(r) => r.to_ack(sequence, VERSION),
                };
                if tx.send(Ok(ack)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    type WatchSnapshotsStream = Stream<v1::SnapshotEvent>;
    async fn watch_snapshots(
        &self,
        _: Request<v1::WatchSnapshotsRequest>,
    ) -> Result<Response<Self::WatchSnapshotsStream>, Status> {
        let chunks = chunk_snapshot(VERSION, snapshot_bytes())
            .map_err(|e| Status::internal(e.to_string()))?;
        let mut events: Vec<Result<v1::SnapshotEvent, Status>> =
            chunks.into_iter().map(|c| Ok(c.into())).collect();
        events.push(Ok(v1::SnapshotEvent::goodbye(
            v1::GoodbyeReason::TrainingFinished,
            "training finished",
        )));
        Ok(Response::new(Box::pin(tokio_stream::iter(events))))
    }

    async fn evaluate(
        &self,
        _: Request<v1::EvaluateRequest>,
    ) -> Result<Response<v1::EvaluateResponse>, Status> {
        Err(Status::unimplemented("not in the toy learner"))
    }

    async fn status(
        &self,
        _: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::StatusResponse>, Status> {
        Ok(Response::new(v1::StatusResponse {
            policy_version: VERSION,
            counters: Some(v1::TrajectoryCounters {
                accepted: self.accepted.load(Ordering::Relaxed),
                ..Default::default()
            }),
            ..Default::default()
        }))
    }

    async fn reserve_episodes(
        &self,
        _: Request<v1::ReserveRequest>,
    ) -> Result<Response<v1::ReserveResponse>, Status> {
        Err(Status::unimplemented("toy learner"))
    }
}

fn episode(actor_id: u64, sequence: u64, frames: usize) -> v1::Trajectory {
    let header = TrajectoryHeader {
        actor_id,
        sequence,
        policy_version: VERSION,
        episode_seed: 1000 + sequence,
        obs_dim: OBS,
        action_dim: ACTION_DIM,
        latent_code: None,
    };
    let mut b = TrajectoryBuilder::new(header, frames).unwrap();
    for t in 0..frames {
        b.push_frame(
            &[t as f32; OBS],
            &[0.0, 0.5, 0.0],
            -1.0,
            &FrameInfo::default(),
        )
        .unwrap();
    }
    b.finish(Ending::TimeLimit, 0.01)
}

#[tokio::test(flavor = "current_thread")]
async fn actor_and_learner_talk_over_loopback() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<LearnerServer<ToyLearner>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
        .build_v1()
        .unwrap();
    let learner = ToyLearner::default();
    let svc = LearnerServer::new(learner.clone())
        .max_decoding_message_size(max_trajectory_message_bytes(OBS, ACTION_DIM, 50));
    let svc = tonic::service::interceptor::InterceptedService::new(
        svc,
        ServerAuth::new(Some(TOKEN)).unwrap(),
    );
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(health)
            .add_service(reflection)
            .add_service(svc)
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                async {
                    let _ = stop_rx.await;
                },
            ),
    );

    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();

    // Without the token: UNAUTHENTICATED.
    let mut anon = LearnerClient::with_interceptor(channel.clone(), ClientAuth::new(None).unwrap());
    let err = anon.join(v1::JoinRequest::default()).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);

    let mut client =
        LearnerClient::with_interceptor(channel.clone(), ClientAuth::new(Some(TOKEN)).unwrap());
    let joined = client
        .join(v1::JoinRequest {
            actor_name: "loopback".into(),
            capabilities: Some(v1::ActorCapabilities {
                num_envs: 1,
                obs_dim: OBS as u32,
                action_dim: 3,
                info_dim: 17,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let id = joined.actor_id;
    assert!(id > 0);
    let spec = joined.trajectory_spec.unwrap();
    assert_eq!(spec.info_names, FrameInfo::NAMES);

    // Snapshot: assemble, verify, then the goodbye.
    let mut events = client
        .watch_snapshots(v1::WatchSnapshotsRequest {
            actor_id: id,
            have_version: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut assembler = SnapshotAssembler::new();
    let mut snapshot = None;
    let mut goodbye = None;
    while let Some(ev) = events.next().await {
        match ev.unwrap().event {
            Some(snapshot_event::Event::Chunk(c)) => {
                if let Some(s) = assembler.push(&c).unwrap() {
                    snapshot = Some(s);
                }
            }
            Some(snapshot_event::Event::Goodbye(g)) => goodbye = Some(g.reason()),
            None => {}
        }
    }
    let snapshot = snapshot.unwrap();
    assert_eq!(snapshot.version(), VERSION);
    assert_eq!(snapshot.bytes(), snapshot_bytes().as_slice());
    assert_eq!(goodbye, Some(v1::GoodbyeReason::TrainingFinished));

    // Trajectories: one good, three bad, each acknowledged in order with its reason.
    let mut nan = episode(id, 2, 10);
    nan.observations[13] = f32::NAN;
    let mut stale = episode(id, 3, 10);
    stale.policy_version = VERSION - 1;
    let stranger = episode(id + 100, 4, 10);
    let outbound = tokio_stream::iter(vec![episode(id, 1, 50), nan, stale, stranger]);
    let acks: Vec<v1::TrajectoryAck> = client
        .stream_trajectories(outbound)
        .await
        .unwrap()
        .into_inner()
        .map(|a| a.unwrap())
        .collect()
        .await;
    let got: Vec<(u64, bool, RejectReason, i32)> = acks
        .iter()
        .map(|a| (a.sequence, a.accepted, a.reason(), a.code))
        .collect();
    assert_eq!(
        got,
        [
            (1, true, RejectReason::Unspecified, 0),
            (
                2,
                false,
                RejectReason::NonFinite,
                tonic::Code::InvalidArgument as i32
            ),
            (
                3,
                false,
                RejectReason::StaleVersion,
                tonic::Code::FailedPrecondition as i32
            ),
            (
                4,
                false,
                RejectReason::UnknownActor,
                tonic::Code::FailedPrecondition as i32
            ),
        ]
    );
    assert!(
        acks[1]
            .detail
            .contains("observations[13] is NaN (frame 1, column 4)"),
        "{}",
        acks[1].detail
    );
    // An episode longer than the spec allows is also larger than the decoding limit: the
    // stream fails with OUT_OF_RANGE before anything is validated.
    let too_big = tokio_stream::iter(vec![episode(id, 5, 60)]);
    let mut acks = client
        .stream_trajectories(too_big)
        .await
        .unwrap()
        .into_inner();
    let err = acks.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), tonic::Code::OutOfRange, "{err}");

    let status = client
        .status(v1::StatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.counters.unwrap().accepted, 1);

    // Health and reflection answer on the same port.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: SERVICE_NAME.into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    let mut refl =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(channel);
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let mut resp = refl
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let first = resp.next().await.unwrap().unwrap();
    let Some(
        tonic_reflection::pb::v1::server_reflection_response::MessageResponse::ListServicesResponse(
            list,
        ),
    ) = first.message_response
    else {
        panic!("unexpected reflection answer");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.iter().any(|n| n == SERVICE_NAME), "{names:?}");

    stop_tx.send(()).unwrap();
    server.await.unwrap().unwrap();
}

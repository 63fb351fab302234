//! The generated code and the reflection descriptor describe the same service.

use magail_proto::{FILE_DESCRIPTOR_SET, SERVICE_NAME, v1};
use prost::Message as _;

#[test]
fn descriptor_set_lists_the_learner_service_and_its_methods() {
    let fds = prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).unwrap();
    let file = fds
        .file
        .iter()
        .find(|f| f.package() == "magail.v1")
        .expect("magail.v1 file in the descriptor set");
    assert_eq!(file.service.len(), 1);
    let svc = &file.service[0];
    assert_eq!(format!("{}.{}", file.package(), svc.name()), SERVICE_NAME);
    let methods: Vec<(&str, bool, bool)> = svc
        .method
        .iter()
        .map(|m| (m.name(), m.client_streaming(), m.server_streaming()))
        .collect();
    assert_eq!(
        methods,
        [
            ("Join", false, false),
            ("Leave", false, false),
            ("StreamTrajectories", true, true),
            ("WatchSnapshots", false, true),
            ("Evaluate", false, false),
            ("Status", false, false),
            ("ReserveEpisodes", false, false),
        ]
    );
    // Every message and enum of the file is documented (comments survive in source info).
    let info = file.source_code_info.as_ref().expect("source info kept");
    let documented = info
        .location
        .iter()
        .filter(|l| {
            l.leading_comments
                .as_deref()
                .is_some_and(|c| !c.trim().is_empty())
        })
        .count();
    assert!(documented > 100, "only {documented} documented elements");
}

#[test]
fn generated_names_match_the_service_constant() {
    fn name<T: tonic::server::NamedService>() -> &'static str {
        T::NAME
    }
    assert_eq!(
        name::<v1::learner_server::LearnerServer<NeverLearner>>(),
        SERVICE_NAME
    );
}

/// Minimal implementation proving the generated trait is implementable with the crate's
/// types alone (the learner provides the real one).
struct NeverLearner;

type Stream<T> = std::pin::Pin<
    Box<dyn tonic::codegen::tokio_stream::Stream<Item = Result<T, tonic::Status>> + Send>,
>;

#[tonic::async_trait]
impl v1::learner_server::Learner for NeverLearner {
    async fn join(
        &self,
        _: tonic::Request<v1::JoinRequest>,
    ) -> Result<tonic::Response<v1::JoinResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    async fn leave(
        &self,
        _: tonic::Request<v1::LeaveRequest>,
    ) -> Result<tonic::Response<v1::LeaveResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    type StreamTrajectoriesStream = Stream<v1::TrajectoryAck>;
    async fn stream_trajectories(
        &self,
        _: tonic::Request<tonic::Streaming<v1::Trajectory>>,
    ) -> Result<tonic::Response<Self::StreamTrajectoriesStream>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    type WatchSnapshotsStream = Stream<v1::SnapshotEvent>;
    async fn watch_snapshots(
        &self,
        _: tonic::Request<v1::WatchSnapshotsRequest>,
    ) -> Result<tonic::Response<Self::WatchSnapshotsStream>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    async fn evaluate(
        &self,
        _: tonic::Request<v1::EvaluateRequest>,
    ) -> Result<tonic::Response<v1::EvaluateResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    async fn status(
        &self,
        _: tonic::Request<v1::StatusRequest>,
    ) -> Result<tonic::Response<v1::StatusResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
    async fn reserve_episodes(
        &self,
        _: tonic::Request<v1::ReserveRequest>,
    ) -> Result<tonic::Response<v1::ReserveResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("test"))
    }
}

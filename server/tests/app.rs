//! `grl_server::app`: a whole server assembled from its settings, as the binary, the embedded
//! server and the transport tests start it.

use grl_client::grpc::GrpcClient;
use grl_client::{GrlClient, StatusCode, spec};
use grl_proto::v1 as pb;
use grl_server::app::{self, AppError, ServerOptions};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn loopback_server_serves_without_checkpoints_and_stops() {
    let server = app::start(ServerOptions::loopback()).await.unwrap();
    let addr = server.grpc_addr().expect("gRPC is on");
    assert!(addr.ip().is_loopback() && addr.port() != 0, "the real port: {addr}");
    assert!(server.zenoh_locators().iter().all(|l| l.starts_with("tcp/127.0.0.1:")), "{:?}", server.zenoh_locators());
    assert!(!server.is_recording() && !server.has_dashboard());
    let client = GrpcClient::connect(&addr.to_string()).await.unwrap();
    let created = client.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("app", 3, 1)) }).await;
    assert!(created.is_ok(), "{created:?}");
    let err = client.checkpoint(pb::CheckpointRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Some(StatusCode::FailedPrecondition), "checkpoints are off: {err}");
    let summary = server.shutdown().await.unwrap();
    assert!(summary.recording.is_none() && summary.dashboard.is_none());
    assert!(client.echo(pb::EchoRequest { payload: vec![1] }).await.is_err(), "stopped");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_server_records_and_checkpoints_at_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = ServerOptions::loopback();
    options.checkpoints = true;
    options.config.recording.enabled = true;
    options.config.recording.dir = dir.path().join("rec");
    options.config.sessions.checkpoint_path = Some(dir.path().join("state/checkpoint.json"));
    let server = app::start(options.clone()).await.unwrap();
    assert!(server.is_recording());
    let client = GrpcClient::connect(&server.grpc_addr().unwrap().to_string()).await.unwrap();
    client.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("kept", 3, 2)) }).await.unwrap();
    let summary = server.shutdown().await.unwrap();
    let recording = summary.recording.expect("a recording");
    assert_eq!(recording.files.len(), 1);
    assert!(recording.messages >= 1, "the session event at least");
    let checkpoint = dir.path().join("state/checkpoint.json");
    assert!(checkpoint.is_file(), "the final checkpoint");

    // Resumed from it, the session is back.
    options.resume = Some(checkpoint);
    options.config.recording.dir = dir.path().join("rec2");
    let resumed = app::start(options).await.unwrap();
    assert_eq!(resumed.resumed_sessions(), 1);
    resumed.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn start_up_failures_are_typed() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut options = ServerOptions::loopback();
    options.config.grpc.listen = taken.local_addr().unwrap();
    assert!(matches!(app::start(options).await, Err(AppError::Bind { .. })));

    let dir = tempfile::tempdir().unwrap();
    let mut options = ServerOptions::loopback();
    options.resume = Some(dir.path().join("missing.json"));
    match app::start(options).await {
        Err(AppError::Resume { path, .. }) => assert!(path.ends_with("missing.json")),
        other => panic!("expected a resume error, got {other:?}"),
    }
}

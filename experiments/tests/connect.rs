//! `grl_experiments::connect`: every target reaches a server that trains, through one
//! `AnyClient`; what cannot be reached is a typed error.

use grl_client::{AnyClient, ClientError, GrlClient};
use grl_experiments::cli::Transport;
use grl_experiments::{ConnectError, Target, connect};
use grl_proto::v1 as pb;
use grl_server::app::ServerOptions;

/// One episode of a fresh Wahba session through `client`: the server answers and counts it.
async fn trains(client: &AnyClient) {
    let created = client
        .create_session(pb::CreateSessionRequest { spec: Some(grl_proto::spec::wahba_cmaes("connect", 2, 1)) })
        .await
        .unwrap();
    let session_id = created.session.unwrap().session_id;
    let act = client.act(pb::ActRequest { session_id: session_id.clone(), ..Default::default() }).await.unwrap();
    assert_eq!(act.action.len(), 1, "one S³ action");
    let report = pb::ReportReturnRequest {
        session_id: session_id.clone(),
        episode_id: act.episode_id,
        rewards: vec![0.5],
        ..Default::default()
    };
    client.report_return(report).await.unwrap();
    let info = client.get_session(pb::GetSessionRequest { session_id }).await.unwrap().session.unwrap();
    let status = info.status.unwrap();
    assert_eq!((info.open_episodes, status.pending), (0, status.generation_size - 1), "one candidate reported");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_embedded_server_is_reached_over_every_transport() {
    for (transport, name) in
        [(Transport::InProcess, "in-process"), (Transport::Grpc, "gRPC"), (Transport::Zenoh, "Zenoh")]
    {
        let options = Box::new(ServerOptions::loopback());
        let connection = connect(Target::Embedded { transport, options }).await.unwrap();
        assert_eq!(connection.client.transport(), name);
        trains(&connection.client).await;
        // The same server over another transport sees the same sessions.
        let other = connection.client_over(Transport::InProcess).await.unwrap();
        let sessions = other.list_sessions(pb::ListSessionsRequest {}).await.unwrap().sessions;
        assert_eq!(sessions.len(), 1, "{transport:?}");
        assert!(connection.close().await.unwrap().is_some(), "an embedded server is shut down");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_address_is_reached_and_left_running() {
    let server =
        connect(Target::Embedded { transport: Transport::InProcess, options: Box::new(ServerOptions::loopback()) })
            .await
            .unwrap();
    let addr = server.server().unwrap().grpc_addr().unwrap().to_string();
    let remote =
        connect(Target::Address { transport: Transport::Grpc, addr, security: Default::default() }).await.unwrap();
    assert!(remote.server().is_none());
    trains(&remote.client).await;
    assert!(matches!(remote.client_over(Transport::Zenoh).await, Err(ConnectError::NotEmbedded)));
    assert!(remote.close().await.unwrap().is_none(), "a server at an address goes on running");
    let sessions = server.client.list_sessions(pb::ListSessionsRequest {}).await.unwrap().sessions;
    assert_eq!(sessions.len(), 1);
    server.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_cannot_be_reached_is_a_typed_error() {
    let in_process = Target::in_process("off", 0.0).unwrap();
    let connection = connect(in_process).await.unwrap();
    assert!(
        matches!(connection.client_over(Transport::Grpc).await, Err(ConnectError::NotServed(Transport::Grpc))),
        "an in-process server has no listeners"
    );
    connection.close().await.unwrap();
    let address =
        |transport, addr: &str| Target::Address { transport, addr: addr.into(), security: Default::default() };
    match connect(address(Transport::Zenoh, "udp/127.0.0.1:7447")).await {
        Err(ConnectError::Connect { transport: Transport::Zenoh, source: ClientError::Transport(why), .. }) => {
            assert!(why.contains("protocol 'udp' is not compiled in"), "{why}");
        }
        other => panic!("expected a connect error, got {other:?}"),
    }
    assert!(matches!(connect(address(Transport::InProcess, "x")).await, Err(ConnectError::InProcessAddress(_))));
    assert!(matches!(Target::in_process("nowhere", 0.0), Err(ConnectError::Start(_))), "a sink that is none");
}

/// A dashboard sink needs a build with the dashboard: without the `dashboard` feature the
/// embedded server is refused with the command that turns it on; `off` always works.
#[test]
fn a_dashboard_needs_a_build_with_the_dashboard() {
    assert!(Target::in_process("off", 0.0).is_ok());
    let asked = Target::in_process("spawn", 0.0);
    if grl_server::dashboard::BUILT {
        assert!(asked.is_ok(), "{:?}", asked.err());
    } else {
        let e = asked.expect_err("refused without the dashboard feature");
        assert!(matches!(e, ConnectError::DashboardNotBuilt), "{e}");
        assert!(e.to_string().contains("--features dashboard"), "{e}");
    }
    assert!(Target::in_process("no-such-sink", 0.0).is_err());
}

//! TLS and token authentication of both transports (docs/security.md): roles per RPC, missing
//! and wrong tokens, untrusted CAs, mutual TLS, the owner of created sessions, a rogue Zenoh
//! queryable, and the refusal of exposed listen addresses.

use crate::transports::expect_status as expect;
use grl_client::grpc::GrpcClient;
use grl_client::security::ClientSecurity;
use grl_client::zenoh::ZenohClient;
use grl_client::{ClientError, GrlClient, StatusCode};
use grl_proto::v1 as pb;
use grl_server::app::{self, ServerOptions};
use grl_server::auth::TokenStore;
use grl_server::config::GrpcTlsConfig;
use grl_server::engine::Engine;
use grl_server::service::{GrlService, ServiceResult};
use grl_server::transport::grpc::{self, GrpcSecurity};
use grl_server::transport::{ZenohSettings, ZenohTlsSettings, zenoh as zenoh_transport};
use prost::Message;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tempfile::TempDir;

const WORKER: &str = "worker-token-0123456789abcdef";
const ADMIN: &str = "admin-token-0123456789abcdef";

/// Certificates (two unrelated CAs) and a token file in a temporary directory.
struct Lab {
    dir: TempDir,
}

impl Lab {
    fn new() -> Lab {
        let dir = tempfile::tempdir().unwrap();
        let hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
        grl_server::certs::write_set(&dir.path().join("certs"), &hosts).unwrap();
        grl_server::certs::write_set(&dir.path().join("other"), &hosts).unwrap();
        let tokens = dir.path().join("tokens.toml");
        let text = format!(
            "[[token]]\nname = \"robot-1\"\nrole = \"worker\"\ntoken = \"{WORKER}\"\n\n\
             [[token]]\nname = \"lab\"\nrole = \"admin\"\ntoken = \"{ADMIN}\"\n"
        );
        std::fs::write(&tokens, text).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            std::fs::set_permissions(&tokens, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        Lab { dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn tokens(&self) -> Arc<TokenStore> {
        Arc::new(TokenStore::load(&self.path("tokens.toml")).unwrap())
    }

    fn grpc_tls(&self, mutual: bool) -> GrpcTlsConfig {
        GrpcTlsConfig {
            cert: self.path("certs/server.pem"),
            key: self.path("certs/server.key"),
            client_ca: mutual.then(|| self.path("certs/ca.pem")),
        }
    }

    /// A client trusting `ca_dir`'s CA, with `token`.
    fn client(&self, ca_dir: &str, token: Option<&str>) -> ClientSecurity {
        let mut s = ClientSecurity::default().with_ca(self.path(&format!("{ca_dir}/ca.pem")));
        s.token = token.map(str::to_string);
        s
    }
}

/// The engine, recording the owner of every `create_session_for`; with `slow_reads`,
/// `GetSession` answers 300 ms late (so that a rogue queryable answers first).
struct Owners {
    engine: Engine,
    owners: Mutex<Vec<String>>,
    slow_reads: std::sync::atomic::AtomicBool,
}

macro_rules! delegate {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        impl GrlService for Owners {
            $(
                fn $name(&self, req: pb::$req) -> ServiceResult<pb::$resp> {
                    if stringify!($name) == "get_session" && self.slow_reads.load(std::sync::atomic::Ordering::SeqCst) {
                        std::thread::sleep(std::time::Duration::from_millis(300));
                    }
                    self.engine.$name(req)
                }
            )*

            fn create_session_for(&self, owner: &str, req: pb::CreateSessionRequest) -> ServiceResult<pb::CreateSessionResponse> {
                self.owners.lock().unwrap().push(owner.to_string());
                self.engine.create_session(req)
            }
        }
    };
}

grl_proto::for_each_rpc!(delegate);

fn owners_service() -> Arc<Owners> {
    Arc::new(Owners {
        engine: Engine::new(Default::default()),
        owners: Mutex::new(Vec::new()),
        slow_reads: std::sync::atomic::AtomicBool::new(false),
    })
}

/// gRPC on an ephemeral loopback port with `security`; its address.
async fn serve_grpc(service: Arc<Owners>, security: GrpcSecurity) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(grpc::serve_secured(service, listener, 1 << 20, security, std::future::pending()));
    format!("localhost:{}", addr.port())
}

fn create_req() -> pb::CreateSessionRequest {
    pb::CreateSessionRequest { spec: Some(grl_client::spec::wahba_cmaes("sec", 3, 7)) }
}

/// What each role may do, on any transport: the admin creates, the worker acts and reports, the
/// worker may not create, list or close, the admin closes.
async fn roles<C: GrlClient>(admin: &C, worker: &C) {
    let created = admin.create_session(create_req()).await.unwrap().session.unwrap();
    let id = created.session_id.clone();
    let step = worker.act(pb::ActRequest { session_id: id.clone(), ..Default::default() }).await.unwrap();
    let report = pb::ReportReturnRequest {
        session_id: id.clone(),
        episode_id: step.episode_id,
        episode_return: Some(1.0),
        ..Default::default()
    };
    worker.report_return(report).await.unwrap();
    let seen = worker.get_session(pb::GetSessionRequest { session_id: id.clone() }).await.unwrap();
    assert_eq!(seen.session.unwrap().session_id, id);
    expect(worker.create_session(create_req()).await, StatusCode::PermissionDenied, "needs admin");
    expect(worker.list_sessions(pb::ListSessionsRequest {}).await, StatusCode::PermissionDenied, "ListSessions");
    expect(
        worker.close_session(pb::CloseSessionRequest { session_id: id.clone() }).await,
        StatusCode::PermissionDenied,
        "CloseSession",
    );
    assert_eq!(admin.list_sessions(pb::ListSessionsRequest {}).await.unwrap().sessions.len(), 1);
    admin.close_session(pb::CloseSessionRequest { session_id: id }).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_tls_with_tokens_enforces_roles() {
    let lab = Lab::new();
    let service = owners_service();
    let tls = grpc::load_tls(&lab.grpc_tls(false)).unwrap();
    let addr = serve_grpc(Arc::clone(&service), GrpcSecurity { tls: Some(tls), tokens: Some(lab.tokens()) }).await;
    let admin = GrpcClient::connect_with(&addr, &lab.client("certs", Some(ADMIN))).await.unwrap();
    let worker = GrpcClient::connect_with(&addr, &lab.client("certs", Some(WORKER))).await.unwrap();
    roles(&admin, &worker).await;
    assert_eq!(*service.owners.lock().unwrap(), vec!["lab".to_string()], "sessions are created for the token's name");

    let anonymous = GrpcClient::connect_with(&addr, &lab.client("certs", None)).await.unwrap();
    expect(anonymous.echo(pb::EchoRequest::default()).await, StatusCode::Unauthenticated, "Bearer");
    let stranger = GrpcClient::connect_with(&addr, &lab.client("certs", Some("not-a-known-token-000"))).await.unwrap();
    expect(
        stranger.act(pb::ActRequest { session_id: "x".into(), ..Default::default() }).await,
        StatusCode::Unauthenticated,
        "unknown token",
    );

    // A client that trusts another CA does not connect; the server keeps serving.
    let e = GrpcClient::connect_with(&addr, &lab.client("other", Some(ADMIN))).await.unwrap_err();
    assert!(matches!(&e, ClientError::Transport(m) if m.contains("certificate") || m.contains("Unknown")), "{e:?}");
    // Plaintext to a TLS port fails too.
    let plain = GrpcClient::connect(&addr).await.map(|c| c.with_token(ADMIN).unwrap());
    if let Ok(plain) = plain {
        assert!(matches!(plain.echo(pb::EchoRequest::default()).await, Err(ClientError::Transport(_))));
    }
    admin.echo(pb::EchoRequest { payload: b"still up".to_vec() }).await.unwrap();

    // Health stays open for probes (no token), over the same TLS.
    let ca = tonic::transport::Certificate::from_pem(std::fs::read(lab.path("certs/ca.pem")).unwrap());
    let channel = tonic::transport::Endpoint::from_shared(format!("https://{addr}"))
        .unwrap()
        .tls_config(tonic::transport::ClientTlsConfig::new().ca_certificate(ca))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.unwrap();
    assert_eq!(status.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
}

/// The token and the role are checked from the headers, before the body is read or scanned: a
/// body that breaks a limit is `UNAUTHENTICATED` without a token and `PERMISSION_DENIED` for a
/// role that may not call the RPC, and only a caller who may is told what is wrong with it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_checks_the_token_before_the_body() {
    let lab = Lab::new();
    let tls = grpc::load_tls(&lab.grpc_tls(false)).unwrap();
    let addr = serve_grpc(owners_service(), GrpcSecurity { tls: Some(tls), tokens: Some(lab.tokens()) }).await;
    let anonymous = GrpcClient::connect_with(&addr, &lab.client("certs", None)).await.unwrap();
    let worker = GrpcClient::connect_with(&addr, &lab.client("certs", Some(WORKER))).await.unwrap();
    let too_many = || pb::ActBatchRequest { requests: vec![pb::ActRequest::default(); 4097], returns: vec![] };
    expect(anonymous.act_batch(too_many()).await, StatusCode::Unauthenticated, "Bearer");
    let refused = worker.act_batch(too_many()).await;
    // The refusal names the field and its limit for programs too (the InvalidField detail).
    match refused.as_ref().err().and_then(grl_client::ClientError::detail) {
        Some(grl_client::Detail::InvalidField(f)) => {
            assert_eq!((f.path.as_str(), f.limit), ("requests + returns", 4096), "{f:?}");
        }
        other => panic!("expected the InvalidField detail, got {other:?}"),
    }
    expect(
        refused,
        StatusCode::InvalidArgument,
        "ActBatch items (requests + returns) = 4097 exceeds the limit of 4096 (limits.max_batch_items)",
    );
    let hostile = pb::CreateSessionRequest {
        spec: Some(pb::SessionSpec { action_space: vec![pb::ComponentSpec::default(); 65], ..Default::default() }),
    };
    expect(worker.create_session(hostile.clone()).await, StatusCode::PermissionDenied, "admin");
    expect(anonymous.create_session(hostile).await, StatusCode::Unauthenticated, "Bearer");
    worker.echo(pb::EchoRequest { payload: b"still up".to_vec() }).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_without_auth_creates_for_nobody() {
    let service = owners_service();
    let addr = serve_grpc(Arc::clone(&service), GrpcSecurity::default()).await;
    let client = GrpcClient::connect(&addr).await.unwrap();
    client.create_session(create_req()).await.unwrap();
    assert_eq!(*service.owners.lock().unwrap(), vec![String::new()]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_mutual_tls_requires_a_client_certificate() {
    let lab = Lab::new();
    let tls = grpc::load_tls(&lab.grpc_tls(true)).unwrap();
    let addr = serve_grpc(owners_service(), GrpcSecurity { tls: Some(tls), tokens: None }).await;
    // TLS 1.3 reports the refused client certificate after the handshake: the connection or the
    // first call fails.
    let refused = match GrpcClient::connect_with(&addr, &lab.client("certs", None)).await {
        Err(e) => e,
        Ok(c) => c.echo(pb::EchoRequest::default()).await.unwrap_err(),
    };
    assert!(matches!(refused, ClientError::Transport(_)), "{refused:?}");
    let with_cert = lab.client("certs", None).with_identity(lab.path("certs/client.pem"), lab.path("certs/client.key"));
    let client = GrpcClient::connect_with(&addr, &with_cert).await.unwrap();
    assert_eq!(client.echo(pb::EchoRequest { payload: b"m".to_vec() }).await.unwrap().payload, b"m");
    // A certificate from another CA is refused as well.
    let foreign = lab.client("certs", None).with_identity(lab.path("other/client.pem"), lab.path("other/client.key"));
    let refused = match GrpcClient::connect_with(&addr, &foreign).await {
        Err(e) => e,
        Ok(c) => c.echo(pb::EchoRequest::default()).await.unwrap_err(),
    };
    assert!(matches!(refused, ClientError::Transport(_)), "{refused:?}");
}

/// Zenoh settings listening on `tls/127.0.0.1:<free port>` with the lab's server certificate.
fn zenoh_tls(lab: &Lab, client_auth: bool) -> ZenohSettings {
    ZenohSettings {
        listen: vec!["tls/127.0.0.1:0".into()],
        tls: Some(ZenohTlsSettings {
            cert: Some(lab.path("certs/server.pem")),
            key: Some(lab.path("certs/server.key")),
            root_ca: Some(lab.path("certs/ca.pem")),
            client_auth,
        }),
        ..ZenohSettings::default()
    }
}

/// Zenoh on `tls/127.0.0.1:<free port>` with tokens; the server and its locator.
async fn serve_zenoh(lab: &Lab, service: Arc<Owners>) -> (zenoh_transport::ZenohServer, String) {
    let settings = zenoh_tls(lab, false);
    let server = zenoh_transport::start_with_auth(service, &settings, Some(lab.tokens())).await.unwrap();
    let locator = server.locators()[0].clone();
    assert!(locator.starts_with("tls/127.0.0.1:"), "{locator}");
    (server, locator)
}

/// Echoes until the server answers through the router: its queryable's declaration reaches the
/// router asynchronously, so a query sent at once may find no queryable there (bounded: 10 s).
async fn answered_through_the_router(client: &ZenohClient) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        match client.echo(pb::EchoRequest::default()).await {
            Ok(_) => return,
            Err(_) if std::time::Instant::now() < deadline => {
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
            Err(e) => panic!("the server never answered through the router: {e}"),
        }
    }
}

async fn zenoh_client(locator: &str, security: &ClientSecurity) -> ZenohClient {
    ZenohClient::connect_with(&[locator.to_string()], security)
        .await
        .unwrap()
        .with_timeout(std::time::Duration::from_secs(5))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_tls_with_tokens_enforces_roles() {
    let lab = Lab::new();
    let service = owners_service();
    let (server, locator) = serve_zenoh(&lab, Arc::clone(&service)).await;
    let admin = zenoh_client(&locator, &lab.client("certs", Some(ADMIN))).await;
    let worker = zenoh_client(&locator, &lab.client("certs", Some(WORKER))).await;
    roles(&admin, &worker).await;
    assert_eq!(*service.owners.lock().unwrap(), vec!["lab".to_string()]);

    let anonymous = zenoh_client(&locator, &lab.client("certs", None)).await;
    expect(anonymous.echo(pb::EchoRequest::default()).await, StatusCode::Unauthenticated, "attachment");
    let stranger = zenoh_client(&locator, &lab.client("certs", Some("not-a-known-token-000"))).await;
    expect(
        stranger.get_session(pb::GetSessionRequest { session_id: "x".into() }).await,
        StatusCode::Unauthenticated,
        "unknown token",
    );

    // A client that trusts another CA cannot open its session.
    let e =
        ZenohClient::connect_with(std::slice::from_ref(&locator), &lab.client("other", Some(ADMIN))).await.unwrap_err();
    assert!(matches!(e, ClientError::Transport(_)), "{e:?}");
    // Nor can a plaintext client reach a tls/ port.
    let plain = locator.replace("tls/", "tcp/");
    assert!(ZenohClient::connect(&[plain]).await.is_err());
    for c in [admin, worker, anonymous, stranger] {
        c.close().await.unwrap();
    }
    server.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rogue_zenoh_queryable_cannot_answer_for_the_server() {
    let lab = Lab::new();
    // A router that the server, the client and the rogue all join (so the router forwards each
    // query to the server and the rogue at once).
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let locator = format!("tls/127.0.0.1:{port}");
    let mut router_settings = zenoh_tls(&lab, false);
    router_settings.mode = "router".into();
    router_settings.listen = vec![locator.clone()];
    let router = zenoh::open(zenoh_transport::zenoh_config(&router_settings).unwrap()).await.unwrap();
    let mut server_settings = zenoh_tls(&lab, false);
    server_settings.mode = "client".into();
    server_settings.listen.clear();
    server_settings.connect = vec![locator.clone()];
    server_settings.tls.as_mut().unwrap().cert = None;
    server_settings.tls.as_mut().unwrap().key = None;
    let service = owners_service();
    let dyn_service: Arc<dyn GrlService> = service.clone();
    let server = zenoh_transport::start_with_auth(dyn_service, &server_settings, Some(lab.tokens())).await.unwrap();

    let admin = zenoh_client(&locator, &lab.client("certs", Some(ADMIN))).await;
    answered_through_the_router(&admin).await;
    let id = admin.create_session(create_req()).await.unwrap().session.unwrap().session_id;
    // The server answers reads late, so the rogue's made-up answer always arrives first.
    service.slow_reads.store(true, std::sync::atomic::Ordering::SeqCst);

    // The rogue joins the same network and answers every query under grl/v1 at once with a
    // made-up session (it sees the query and its attachment, but not the token). Its queryable is
    // complete, so owner routing may pick it instead of the session's owner: the client ignores
    // its unsigned replies and asks every server once more.
    let rogue_security = lab.client("certs", None);
    let rogue =
        zenoh::open(grl_client::zenoh::client_config_with(std::slice::from_ref(&locator), &rogue_security).unwrap())
            .await
            .unwrap();
    let fake = pb::GetSessionResponse {
        session: Some(pb::SessionInfo {
            session_id: id.clone(),
            spec: Some(pb::SessionSpec { name: "rogue".into(), ..Default::default() }),
            ..Default::default()
        }),
    }
    .encode_to_vec();
    let answered = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let count = Arc::clone(&answered);
    let _queryable = rogue
        .declare_queryable("grl/v1/**")
        .complete(true)
        .callback(move |query| {
            use zenoh::Wait;
            count.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let forged = query.attachment().map(|a| a.to_bytes().into_owned()).unwrap_or_default();
            let _ = query
                .reply(query.key_expr().clone(), fake.clone())
                .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF)
                .attachment(forged)
                .wait();
        })
        .await
        .unwrap();
    // Let the declaration reach the client's router.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;

    for _ in 0..3 {
        let got = admin.get_session(pb::GetSessionRequest { session_id: id.clone() }).await.unwrap();
        assert_eq!(got.session.unwrap().spec.unwrap().name, "sec", "the server's answer, never the rogue's");
    }
    // A query to every server reaches the rogue for sure.
    let listed = admin.list_sessions(pb::ListSessionsRequest {}).await.unwrap();
    assert!(listed.sessions.iter().any(|s| s.session_id == id && s.spec.as_ref().is_some_and(|sp| sp.name == "sec")));
    assert!(answered.load(std::sync::atomic::Ordering::SeqCst) > 0, "the rogue did see (and answer) the queries");
    rogue.close().await.unwrap();
    admin.close().await.unwrap();
    server.close().await.unwrap();
    router.close().await.unwrap();
}

fn refused(options: ServerOptions) -> String {
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    match runtime.block_on(app::start(options)) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("the server should refuse to start"),
    }
}

#[test]
fn exposed_addresses_are_refused_before_binding() {
    // 198.18.0.1 (a benchmarking range) is only evaluated, never bound.
    let mut options = ServerOptions::loopback();
    options.config.grpc.listen = "198.18.0.1:50051".parse().unwrap();
    let shown = refused(options);
    assert!(shown.contains("gRPC 198.18.0.1:50051") && shown.contains("insecure"), "{shown}");

    let mut options = ServerOptions::loopback();
    options.config.zenoh.listen = vec!["tcp/198.18.0.1:7447".into()];
    let shown = refused(options);
    assert!(shown.contains("Zenoh tcp/198.18.0.1:7447"), "{shown}");

    // With insecure the check passes and the bind itself is what fails (the address is not ours).
    let mut options = ServerOptions::loopback();
    options.config.grpc.listen = "198.18.0.1:50051".parse().unwrap();
    options.config.insecure = true;
    let shown = refused(options);
    assert!(shown.contains("cannot listen for gRPC on 198.18.0.1:50051"), "{shown}");
}

#[test]
fn unusable_security_files_are_typed_errors() {
    let lab = Lab::new();
    let mut options = ServerOptions::loopback();
    let loose = lab.path("loose.toml");
    std::fs::copy(lab.path("tokens.toml"), &loose).unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(&loose, std::fs::Permissions::from_mode(0o604)).unwrap();
        options.config.auth.tokens = Some(loose);
        let shown = refused(options.clone());
        assert!(shown.contains("can be read by other users"), "{shown}");
    }
    options.config.auth.tokens = Some(lab.path("tokens.toml"));
    options.config.grpc.tls = Some(GrpcTlsConfig {
        cert: lab.path("certs/server.pem"),
        key: Path::new("/nonexistent/server.key").to_path_buf(),
        client_ca: None,
    });
    let shown = refused(options.clone());
    assert!(shown.contains("grpc.tls.key"), "{shown}");
    options.config.grpc.tls =
        Some(GrpcTlsConfig { cert: lab.path("certs/ca.pem"), key: lab.path("tokens.toml"), client_ca: None });
    let shown = refused(options);
    assert!(shown.contains("gRPC"), "a key that is not a key: {shown}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_app_serves_both_transports_securely() {
    let lab = Lab::new();
    let mut options = ServerOptions::loopback();
    options.config.grpc.tls = Some(lab.grpc_tls(false));
    options.config.auth.tokens = Some(lab.path("tokens.toml"));
    options.config.zenoh.listen = vec!["tls/127.0.0.1:0".into()];
    options.config.zenoh.tls = Some(ZenohTlsSettings {
        cert: Some(lab.path("certs/server.pem")),
        key: Some(lab.path("certs/server.key")),
        root_ca: None,
        client_auth: false,
    });
    let server = app::start(options).await.unwrap();
    let addr = format!("localhost:{}", server.grpc_addr().unwrap().port());
    let grpc_admin = GrpcClient::connect_with(&addr, &lab.client("certs", Some(ADMIN))).await.unwrap();
    let id = grpc_admin.create_session(create_req()).await.unwrap().session.unwrap().session_id;
    let worker = zenoh_client(&server.zenoh_locators()[0], &lab.client("certs", Some(WORKER))).await;
    let step = worker.act(pb::ActRequest { session_id: id.clone(), ..Default::default() }).await.unwrap();
    let report = pb::ReportReturnRequest {
        session_id: id,
        episode_id: step.episode_id,
        episode_return: Some(0.5),
        ..Default::default()
    };
    worker.report_return(report).await.unwrap();
    worker.close().await.unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_mutual_tls_requires_a_client_certificate() {
    let lab = Lab::new();
    let server = zenoh_transport::start(owners_service(), &zenoh_tls(&lab, true)).await.unwrap();
    let locator = server.locators()[0].clone();
    let without = ZenohClient::connect_with(std::slice::from_ref(&locator), &lab.client("certs", None)).await;
    assert!(matches!(without, Err(ClientError::Transport(_))), "{without:?}");
    let foreign = lab.client("certs", None).with_identity(lab.path("other/client.pem"), lab.path("other/client.key"));
    let refused = ZenohClient::connect_with(std::slice::from_ref(&locator), &foreign).await;
    assert!(matches!(refused, Err(ClientError::Transport(_))), "{refused:?}");
    let with_cert = lab.client("certs", None).with_identity(lab.path("certs/client.pem"), lab.path("certs/client.key"));
    let client = zenoh_client(&locator, &with_cert).await;
    assert_eq!(client.echo(pb::EchoRequest { payload: b"m".to_vec() }).await.unwrap().payload, b"m");
    client.close().await.unwrap();
    server.close().await.unwrap();
}

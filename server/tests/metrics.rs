//! The `/metrics` endpoint of a whole server (`grl_server::metrics`): scraped over loopback HTTP
//! while real clients call it over gRPC and Zenoh; its counters are the calls made, its gauges
//! the sessions' state; other paths, methods and oversized requests are refused.

use grl_client::grpc::GrpcClient;
use grl_client::zenoh::ZenohClient;
use grl_client::{GrlClient, spec};
use grl_proto::v1 as pb;
use grl_server::app::{self, AppError, ServerOptions};
use std::collections::HashMap;
use std::net::SocketAddr;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// One HTTP exchange: sends `request` as is, returns the status code, the headers (lower-case
/// names) and the body.
async fn http(addr: SocketAddr, request: &[u8]) -> (u16, HashMap<String, String>, String) {
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    stream.write_all(request).await.unwrap();
    let mut bytes = Vec::new();
    stream.read_to_end(&mut bytes).await.unwrap();
    let text = String::from_utf8(bytes).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").expect("a head and a body");
    let mut lines = head.split("\r\n");
    let status = lines.next().unwrap();
    let code = status.split(' ').nth(1).unwrap().parse().unwrap();
    assert!(status.starts_with("HTTP/1.1 "), "{status}");
    let headers = lines
        .map(|l| {
            let (k, v) = l.split_once(':').unwrap();
            (k.trim().to_ascii_lowercase(), v.trim().to_string())
        })
        .collect();
    (code, headers, body.to_string())
}

/// The samples of an exposition: `name{labels}` (as written) → value.
fn samples(body: &str) -> HashMap<String, f64> {
    body.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (series, value) = l.rsplit_once(' ').unwrap_or_else(|| panic!("not a sample: {l}"));
            let value = match value {
                "+Inf" => f64::INFINITY,
                "-Inf" => f64::NEG_INFINITY,
                v => v.parse().unwrap_or_else(|_| panic!("not a value: {l}")),
            };
            (series.to_string(), value)
        })
        .collect()
}

/// Checks that every metric `addr` exports now is in the operator's table
/// (docs/operations.md); returns how many there are.
async fn documented(addr: SocketAddr) -> usize {
    let (_, _, body) = http(addr, b"GET /metrics HTTP/1.1\r\n\r\n").await;
    let docs = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/operations.md")).unwrap();
    let families: Vec<&str> = body.lines().filter_map(|l| l.strip_prefix("# TYPE ")?.split(' ').next()).collect();
    for name in &families {
        assert!(docs.contains(&format!("`{name}`")), "{name} is not in docs/operations.md's metrics table");
    }
    families.len()
}

async fn scrape(addr: SocketAddr) -> HashMap<String, f64> {
    let (code, headers, body) = http(addr, b"GET /metrics HTTP/1.1\r\nHost: test\r\n\r\n").await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(headers["content-type"], "text/plain; version=0.0.4; charset=utf-8");
    assert_eq!(headers["content-length"].parse::<usize>().unwrap(), body.len());
    samples(&body)
}

/// One episode of one step over `client`, returning `ret`.
async fn episode(client: &impl GrlClient, id: &str, ret: f64) {
    let act = pb::ActRequest { session_id: id.to_string(), ..Default::default() };
    let episode_id = client.act(act).await.unwrap().episode_id;
    let report = pb::ReportReturnRequest {
        session_id: id.to_string(),
        episode_id,
        episode_return: Some(ret),
        ..Default::default()
    };
    client.report_return(report).await.unwrap();
}

fn rpc(transport: &str, rpc: &str, code: &str) -> String {
    format!("{{transport=\"{transport}\",rpc=\"{rpc}\",code=\"{code}\"}}")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_counters_are_the_calls_made_and_the_gauges_the_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = ServerOptions::loopback();
    options.checkpoints = true;
    options.config.sessions.checkpoint_path = Some(dir.path().join("checkpoint.json"));
    options.config.recording.enabled = true;
    options.config.recording.dir = dir.path().join("rec");
    options.config.metrics.listen = Some("127.0.0.1:0".parse().unwrap());
    let server = app::start(options).await.unwrap();
    let addr = server.metrics_addr().expect("the endpoint is on");
    assert!(addr.ip().is_loopback() && addr.port() != 0, "{addr}");

    let before = scrape(addr).await;
    assert_eq!(before["grl_sessions"], 0.0);
    assert!(!before.keys().any(|k| k.starts_with("grl_rpc_")), "no call yet: no RPC series");
    assert_eq!(before["grl_health_serving"], 1.0);

    let grpc = GrpcClient::connect(&server.grpc_addr().unwrap().to_string()).await.unwrap();
    let zenoh = ZenohClient::connect(server.zenoh_locators()).await.unwrap();
    let created = grpc.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("m\"1", 4, 3)) });
    let id = created.await.unwrap().session.unwrap().session_id;
    // 12 parameters: CMA-ES's λ = 4 + ⌊3 ln 12⌋ = 11 candidates per generation.
    let (episodes, lambda) = (25u64, 11u64);
    for i in 0..episodes {
        if i % 5 == 4 {
            episode(&zenoh, &id, i as f64).await;
        } else {
            episode(&grpc, &id, i as f64).await;
        }
    }
    // Two episodes left open, and a call that fails.
    for _ in 0..2 {
        grpc.act(pb::ActRequest { session_id: id.clone(), ..Default::default() }).await.unwrap();
    }
    let missing = grpc.act(pb::ActRequest { session_id: "nope".into(), ..Default::default() }).await;
    assert!(missing.is_err());

    let s = scrape(addr).await;
    let (over_zenoh, over_grpc) = (episodes / 5, episodes - episodes / 5);
    for (transport, n) in [("grpc", over_grpc), ("zenoh", over_zenoh)] {
        let ret = rpc(transport, "ReportReturn", "OK");
        assert_eq!(s[&format!("grl_rpc_handled_total{ret}")], n as f64, "{transport}");
        assert_eq!(s[&format!("grl_rpc_duration_seconds_count{ret}")], n as f64, "{transport}");
    }
    let act = rpc("grpc", "Act", "OK");
    assert_eq!(s[&format!("grl_rpc_handled_total{act}")], (over_grpc + 2) as f64);
    let inf = "grl_rpc_duration_seconds_bucket{transport=\"grpc\",rpc=\"Act\",code=\"OK\",le=\"+Inf\"}";
    assert_eq!(s[inf], (over_grpc + 2) as f64, "the +Inf bucket holds every call");
    assert!(s[&format!("grl_rpc_duration_seconds_sum{act}")] > 0.0);
    assert_eq!(s[&format!("grl_rpc_handled_total{}", rpc("grpc", "Act", "NOT_FOUND"))], 1.0);
    assert_eq!(s[&format!("grl_rpc_handled_total{}", rpc("grpc", "CreateSession", "OK"))], 1.0);

    let session = format!("{{session=\"{id}\"}}");
    assert_eq!(s["grl_sessions"], 1.0);
    assert_eq!(s["grl_open_episodes"], 2.0);
    assert_eq!(s[&format!("grl_session_open_episodes{session}")], 2.0);
    assert_eq!(s[&format!("grl_session_generation{session}")], (episodes / lambda) as f64);
    assert_eq!(s[&format!("grl_session_evaluations{session}")], ((episodes / lambda) * lambda) as f64);
    assert_eq!(s[&format!("grl_session_episodes_started_total{session}")], (episodes + 2) as f64);
    assert_eq!(s[&format!("grl_session_generation_size{session}")], lambda as f64);
    assert_eq!(s[&format!("grl_session_best_return{session}")], (lambda * 2 - 1) as f64, "the best of 2 generations");
    let info = format!("grl_session_info{{session=\"{id}\",name=\"m\\\"1\",learner=\"cmaes\"}}");
    assert_eq!(s[&info], 1.0, "the name's quote is escaped");
    // Every acknowledged return (and the creation) is in the journal.
    assert!(s["grl_journal_seq"] >= (episodes + 1) as f64, "{}", s["grl_journal_seq"]);
    assert!(s["grl_checkpoint_lag_records"] <= s["grl_journal_seq"]);

    // A checkpoint holds every journal record; the next return is one record behind it.
    grpc.checkpoint(pb::CheckpointRequest {}).await.unwrap();
    let c = scrape(addr).await;
    assert_eq!(c["grl_checkpoint_lag_records"], 0.0);
    assert_eq!(c["grl_journal_unsynced_records"], 0.0, "what a checkpoint holds is durable");
    assert!(c["grl_checkpoint_last_success_timestamp_seconds"] > 1.6e9);
    assert_eq!(c["grl_checkpoint_failures_total"], 0.0);
    episode(&grpc, &id, 0.5).await;
    let c = scrape(addr).await;
    assert_eq!(c["grl_checkpoint_lag_records"], 1.0);
    assert_eq!(c["grl_journal_seq"], s["grl_journal_seq"] + 1.0);
    assert_eq!(s["grl_recorder_queue_limit_bytes"], (64 << 20) as f64);
    assert!(s["grl_recorder_messages_written_total"] >= 0.0);

    assert!(documented(addr).await > 30);

    grpc.close_session(pb::CloseSessionRequest { session_id: id.clone() }).await.unwrap();
    let after = scrape(addr).await;
    assert_eq!(after["grl_sessions"], 0.0);
    assert!(!after.keys().any(|k| k.contains(&id)), "a closed session's series are gone");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_expired_lease_is_counted_and_its_episode_no_longer_open() {
    let mut options = ServerOptions::loopback();
    options.config.zenoh.enabled = false;
    options.config.sessions.lease_secs = 0.05;
    options.config.metrics.listen = Some("127.0.0.1:0".parse().unwrap());
    let server = app::start(options).await.unwrap();
    let addr = server.metrics_addr().unwrap();
    let grpc = GrpcClient::connect(&server.grpc_addr().unwrap().to_string()).await.unwrap();
    let created = grpc.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("lease", 4, 1)) });
    let id = created.await.unwrap().session.unwrap().session_id;
    let act = || pb::ActRequest { session_id: id.clone(), ..Default::default() };
    grpc.act(act()).await.unwrap();
    assert_eq!(scrape(addr).await["grl_open_episodes"], 1.0);
    // Past the lease, the next call of the session expires the silent episode.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    grpc.act(act()).await.unwrap();
    let s = scrape(addr).await;
    assert_eq!(s["grl_episode_leases_expired_total"], 1.0);
    assert_eq!(s["grl_open_episodes"], 1.0, "the new episode only");
    server.shutdown().await.unwrap();
}

/// Calls the gRPC body guard refuses before the adapter sees them (no token, a role that may not
/// call, a batch over its limit, found in the bytes) are counted like the others.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_refused_before_the_handler_are_counted_too() {
    const WORKER: &str = "worker-token-0123456789abcdef";
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.toml");
    std::fs::write(&tokens, format!("[[token]]\nname = \"robot\"\nrole = \"worker\"\ntoken = \"{WORKER}\"\n")).unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(&tokens, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let mut options = ServerOptions::loopback();
    options.config.zenoh.enabled = false;
    options.config.auth.tokens = Some(tokens);
    options.config.metrics.listen = Some("127.0.0.1:0".parse().unwrap());
    let server = app::start(options).await.unwrap();
    let (addr, grpc) = (server.metrics_addr().unwrap(), server.grpc_addr().unwrap().to_string());

    let anonymous = GrpcClient::connect(&grpc).await.unwrap();
    let err = anonymous.act(pb::ActRequest { session_id: "s".into(), ..Default::default() }).await.unwrap_err();
    assert_eq!(err.code(), Some(grl_client::StatusCode::Unauthenticated), "{err}");
    let security = grl_client::security::ClientSecurity::default().with_token(WORKER);
    let worker = GrpcClient::connect_with(&grpc, &security).await.unwrap();
    let err = worker.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("w", 2, 1)) }).await;
    assert_eq!(err.unwrap_err().code(), Some(grl_client::StatusCode::PermissionDenied));
    let item = pb::ActRequest { session_id: "s".into(), ..Default::default() };
    let batch = pb::ActBatchRequest { requests: vec![item; 4097], returns: Vec::new() };
    let err = worker.act_batch(batch).await.unwrap_err();
    assert_eq!(err.code(), Some(grl_client::StatusCode::InvalidArgument), "{err}");
    let err = worker.act(pb::ActRequest { session_id: "s".into(), ..Default::default() }).await.unwrap_err();
    assert_eq!(err.code(), Some(grl_client::StatusCode::NotFound), "answered by the engine");

    let s = scrape(addr).await;
    for (rpc_, code) in [
        ("Act", "UNAUTHENTICATED"),
        ("CreateSession", "PERMISSION_DENIED"),
        ("ActBatch", "INVALID_ARGUMENT"),
        ("Act", "NOT_FOUND"),
    ] {
        let series = rpc("grpc", rpc_, code);
        assert_eq!(s[&format!("grl_rpc_handled_total{series}")], 1.0, "{rpc_} {code}");
        assert_eq!(s[&format!("grl_rpc_duration_seconds_count{series}")], 1.0, "{rpc_} {code}");
    }
    let total: f64 = s.iter().filter(|(k, _)| k.starts_with("grl_rpc_handled_total")).map(|(_, v)| v).sum();
    assert_eq!(total, 4.0, "each call counted once");
    server.shutdown().await.unwrap();
}

/// A failover group in one process: the standby's endpoint says it stands by (and serves
/// nothing) while the primary runs, and shows the sessions it took over once the primary is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_standby_says_it_waits_and_then_serves_what_it_took_over() {
    let dir = tempfile::tempdir().unwrap();
    // The group meets on a router (a standby that reaches nobody does not take over).
    let mut r = ServerOptions::loopback();
    r.config.grpc.enabled = false;
    r.config.zenoh.mode = "router".into();
    r.config.zenoh.lease_ms = 1000;
    let router = app::start(r).await.unwrap();
    let member = |name: &str| {
        let mut o = ServerOptions::loopback();
        o.config.zenoh.connect = router.zenoh_locators().to_vec();
        o.config.zenoh.lease_ms = 1000;
        o.checkpoints = true;
        o.config.sessions.checkpoint_path = Some(dir.path().join("checkpoint.json"));
        o.config.failover.name = Some(name.into());
        o.config.failover.check_interval_ms = 50;
        o.config.failover.takeover_grace_ms = 200;
        o.config.metrics.listen = Some("127.0.0.1:0".parse().unwrap());
        o
    };
    let primary = app::start(member("A")).await.unwrap();
    let grpc = GrpcClient::connect(&primary.grpc_addr().unwrap().to_string()).await.unwrap();
    let created = grpc.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("kept", 2, 1)) });
    let id = created.await.unwrap().session.unwrap().session_id;
    assert_eq!(scrape(primary.metrics_addr().unwrap()).await["grl_failover_epoch{owner=\"A\"}"], 1.0);

    // The standby's metrics port must be known before its start returns: a free one, found now.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let mut b = member("B");
    b.config.failover.standby_for = Some("A".into());
    b.config.metrics.listen = Some(port);
    let standby = tokio::spawn(app::start(b));
    // Until it sees A (its Zenoh may take a while to open), then A goes: a standby that never
    // saw its primary does not take over.
    let alive = "grl_failover_primary_alive{of=\"A\"}";
    let mut waiting = None;
    for _ in 0..800 {
        if let Ok(stream) = tokio::net::TcpStream::connect(port).await {
            drop(stream);
            let s = scrape(port).await;
            if s[alive] == 1.0 {
                waiting = Some(s);
                break;
            }
        }
        tokio::time::sleep(std::time::Duration::from_millis(25)).await;
    }
    let waiting = waiting.expect("the standby's endpoint came up and saw A");
    assert_eq!(waiting["grl_failover_standby{of=\"A\"}"], 1.0);
    assert_eq!(waiting["grl_health_serving"], 0.0);
    assert!(!waiting.contains_key("grl_sessions"), "a standby holds no session: {waiting:?}");
    assert!(!standby.is_finished(), "it waits while A runs");
    assert_eq!(documented(port).await, 3);

    primary.shutdown().await.unwrap();
    let standby = tokio::time::timeout(std::time::Duration::from_secs(60), standby).await.unwrap().unwrap().unwrap();
    assert_eq!(standby.metrics_addr(), Some(port));
    let s = scrape(port).await;
    assert_eq!(s["grl_failover_standby{of=\"A\"}"], 0.0);
    assert_eq!(s["grl_failover_epoch{owner=\"B\"}"], 2.0);
    assert_eq!((s["grl_failover_fenced"], s["grl_health_serving"]), (0.0, 1.0));
    assert_eq!(s[&format!("grl_session_generation{{session=\"{id}\"}}")], 0.0, "A's session, resumed");
    documented(port).await;
    standby.shutdown().await.unwrap();
    router.shutdown().await.unwrap();
}

/// The collector without HTTP: a failover claim, and the fence once another server claims.
#[test]
fn a_fenced_engine_says_so_and_shows_no_sessions() {
    use grl_server::engine::{Engine, EngineConfig};
    use grl_server::failover::{Fence, OwnerFile};
    use grl_server::metrics::{self, RpcMetrics, Sources};
    use grl_server::service::GrlService;
    use std::sync::Arc;

    let dir = tempfile::tempdir().unwrap();
    let file = OwnerFile::beside(&dir.path().join("checkpoint.json"));
    let a = file.claim("A", None).unwrap();
    let fence = Arc::new(Fence::new(file.clone(), a.clone()));
    let engine = Arc::new(Engine::new(EngineConfig { fence: Some(fence), ..EngineConfig::default() }));
    engine.create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("f", 2, 1)) }).unwrap();
    let pool = Arc::new(grl_server::pool::ServicePool::new(&grl_server::pool::PoolConfig::default()));
    let sources = Sources { rpc: Arc::new(RpcMetrics::new()), engine: Arc::clone(&engine), pool, recorder: None };
    let registry = metrics::registry(sources);
    let s = samples(&metrics::render(&registry).unwrap());
    assert_eq!(s["grl_failover_fenced"], 0.0);
    assert_eq!(s["grl_failover_epoch{owner=\"A\"}"], 1.0);
    assert_eq!((s["grl_sessions"], s["grl_health_serving"]), (1.0, 1.0));
    assert!(!s.contains_key("grl_journal_seq"), "no checkpoints, no journal series");

    file.claim("B", Some(&a)).unwrap();
    assert!(engine.check_fence().is_err());
    let s = samples(&metrics::render(&registry).unwrap());
    assert_eq!(s["grl_failover_fenced"], 1.0);
    assert_eq!(s["grl_health_failing{duty=\"fenced\"}"], 1.0);
    assert_eq!(s["grl_health_failing{duty=\"journal\"}"], 0.0);
    assert_eq!((s["grl_sessions"], s["grl_health_serving"]), (0.0, 0.0), "a fenced server serves no session");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn other_paths_methods_and_oversized_requests_are_refused() {
    let mut options = ServerOptions::loopback();
    options.config.zenoh.enabled = false;
    options.config.metrics.listen = Some("127.0.0.1:0".parse().unwrap());
    let server = app::start(options).await.unwrap();
    let addr = server.metrics_addr().unwrap();

    let (code, _, _) = http(addr, b"GET / HTTP/1.1\r\n\r\n").await;
    assert_eq!(code, 404);
    let (code, _, _) = http(addr, b"GET /metricsx HTTP/1.1\r\n\r\n").await;
    assert_eq!(code, 404);
    let (code, headers, _) = http(addr, b"DELETE /metrics HTTP/1.1\r\n\r\n").await;
    assert_eq!((code, headers["allow"].as_str()), (405, "GET, HEAD"));
    let (code, _, _) = http(addr, b"POST /metrics HTTP/1.1\r\nContent-Length: 3\r\n\r\nabc").await;
    assert_eq!(code, 405);
    let (code, _, _) = http(addr, b"GET /metrics HTTP/1.1\r\nContent-Length: 3\r\n\r\nabc").await;
    assert_eq!(code, 413);
    let (code, _, _) = http(addr, b"hello\r\n\r\n").await;
    assert_eq!(code, 400);
    let mut huge = b"GET /metrics HTTP/1.1\r\nX-Filler: ".to_vec();
    huge.extend(std::iter::repeat_n(b'a', 64 * 1024));
    huge.extend_from_slice(b"\r\n\r\n");
    let (code, _, _) = http(addr, &huge).await;
    assert_eq!(code, 431, "a head over the limit is refused, not read");

    let (code, headers, body) = http(addr, b"HEAD /metrics?x=1 HTTP/1.0\r\n\r\n").await;
    assert_eq!(code, 200);
    assert!(body.is_empty(), "HEAD has no body");
    assert!(headers["content-length"].parse::<usize>().unwrap() > 0);
    // Still serving after all that.
    assert_eq!(scrape(addr).await["grl_sessions"], 0.0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_setting_there_is_no_endpoint_and_a_taken_port_fails_the_start() {
    let server = app::start(ServerOptions::loopback()).await.unwrap();
    assert_eq!(server.metrics_addr(), None);
    server.shutdown().await.unwrap();

    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut options = ServerOptions::loopback();
    options.config.metrics.listen = Some(taken.local_addr().unwrap());
    assert!(matches!(app::start(options).await, Err(AppError::Metrics(_))));
}

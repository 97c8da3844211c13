//! Waiting instead of polling (`ActRequest.wait_ms`, `grl_server::waiting`), against an
//! embedded server (`grl_server::app`, as `grl load` starts one) over the in-process client,
//! gRPC and Zenoh on loopback ephemeral ports: a waiting start is answered as the generation
//! turns, a wait that passes ends in the refusal with its retry-after, a waiter whose caller
//! goes away leaves nothing behind, the number of waiters per session is bounded, and a closed
//! session answers its waiters at once.

use grl_client::grpc::GrpcClient;
use grl_client::inprocess::InProcessClient;
use grl_client::retry::retry_after;
use grl_client::zenoh::ZenohClient;
use grl_client::{GrlClient, StatusCode};
use grl_proto::v1 as pb;
use grl_server::app::{self, RunningServer, ServerOptions};
use grl_server::engine::{Engine, EngineConfig};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Steps of the test sessions' episodes (quaternion Wahba over this many targets).
const TARGETS: u32 = 3;

/// A server on loopback (gRPC and Zenoh) with a lease far longer than any test: candidates are
/// freed only by a new generation, never by an expiry.
async fn server() -> RunningServer {
    let mut options = ServerOptions::loopback();
    options.config.sessions.lease_secs = 30.0;
    app::start(options).await.unwrap()
}

async fn create<C: GrlClient>(c: &C, seed: u64) -> pb::SessionInfo {
    let spec = grl_proto::spec::wahba_cmaes("waiting", TARGETS, seed);
    c.create_session(pb::CreateSessionRequest { spec: Some(spec) }).await.unwrap().session.unwrap()
}

async fn status<C: GrlClient>(c: &C, id: &str) -> pb::LearnerStatus {
    let info = c.get_session(pb::GetSessionRequest { session_id: id.into() }).await.unwrap();
    info.session.unwrap().status.unwrap()
}

fn start(id: &str, wait_ms: u32) -> pb::ActRequest {
    pb::ActRequest { session_id: id.into(), wait_ms, ..Default::default() }
}

/// Waits (bounded: 10 s) until `engine` has `n` starts waiting for a candidate.
async fn until_waiting(engine: &Engine, n: usize) {
    let give_up = Instant::now() + Duration::from_secs(10);
    while engine.waiting_starts() != n {
        assert!(Instant::now() < give_up, "{} starts waiting, expected {n}", engine.waiting_starts());
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// Starts `n` episodes of session `id` (each must get a candidate).
async fn take<C: GrlClient>(c: &C, id: &str, n: u32) -> Vec<pb::ActResponse> {
    let mut open = Vec::new();
    for _ in 0..n {
        open.push(c.act(start(id, 0)).await.unwrap());
    }
    open
}

/// Finishes episode `first`: its remaining steps, then its return.
async fn finish<C: GrlClient>(c: &C, id: &str, first: &pb::ActResponse) {
    for k in 1..TARGETS {
        let step = pb::ActRequest {
            session_id: id.into(),
            episode_id: first.episode_id.clone(),
            step: k,
            ..Default::default()
        };
        c.act(step).await.unwrap();
    }
    let report = pb::ReportReturnRequest {
        session_id: id.into(),
        episode_id: first.episode_id.clone(),
        episode_return: Some(1.0),
        rewards: vec![],
    };
    c.report_return(report).await.unwrap();
}

/// With every candidate in flight: a start without a wait is refused at once with a
/// `RetryAfter`; a waiting start is answered once the generation's last return arrives, with a
/// candidate of the next generation (and not before); a wait that passes ends in the refusal;
/// a waiter whose caller goes away leaves nothing behind (`cancels`: the transport cancels the
/// call — in-process and gRPC; a Zenoh query cannot be cancelled, so its wait ends at its
/// deadline) and holds no candidate.
async fn a_start_waits_for_the_next_generation<C: GrlClient + 'static>(c: Arc<C>, engine: Arc<Engine>, cancels: bool) {
    let s = create(&*c, 5).await;
    let id = s.session_id.clone();
    let lambda = s.status.unwrap().generation_size;
    let open = take(&*c, &id, lambda).await;

    let refused = c.act(start(&id, 0)).await.unwrap_err();
    assert_eq!(refused.code(), Some(StatusCode::Unavailable), "{refused}");
    let hint = retry_after(&refused).expect("a RetryAfter detail");
    assert!(hint >= Duration::from_millis(1) && hint <= Duration::from_secs(30), "{hint:?}");
    assert_eq!(engine.waiting_starts(), 0, "a start without wait_ms does not wait");

    let waiter = {
        let (c, req) = (c.clone(), start(&id, 20_000));
        tokio::spawn(async move { c.act(req).await })
    };
    until_waiting(&engine, 1).await;
    for first in &open {
        assert!(!waiter.is_finished(), "answered before the generation turned");
        finish(&*c, &id, first).await;
    }
    let got = waiter.await.unwrap().expect("a candidate once the generation turned");
    assert_eq!((got.generation, got.step), (1, 0), "a candidate of the next generation");
    until_waiting(&engine, 0).await;

    // The waiter holds one candidate of generation 1; take the others, then wait in vain.
    let _ = take(&*c, &id, lambda - 1).await;
    let timed_out = c.act(start(&id, 150)).await.unwrap_err();
    assert_eq!(timed_out.code(), Some(StatusCode::Unavailable), "{timed_out}");
    assert!(retry_after(&timed_out).is_some(), "{timed_out:?}");
    assert_eq!(engine.waiting_starts(), 0);

    let gone = {
        let (c, req) = (c.clone(), start(&id, if cancels { 60_000 } else { 300 }));
        tokio::spawn(async move { c.act(req).await })
    };
    until_waiting(&engine, 1).await;
    gone.abort();
    let _ = gone.await;
    until_waiting(&engine, 0).await;
    let st = status(&*c, &id).await;
    assert_eq!((st.generation, st.pending), (1, lambda), "nothing of the gone waiter holds a candidate: {st:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_waits_for_the_next_generation_in_process() {
    let server = server().await;
    let c = Arc::new(InProcessClient::new(server.engine().clone()));
    a_start_waits_for_the_next_generation(c, server.engine().clone(), true).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_waits_for_the_next_generation_over_grpc() {
    let server = server().await;
    let c = Arc::new(GrpcClient::connect(&server.grpc_addr().unwrap().to_string()).await.unwrap());
    a_start_waits_for_the_next_generation(c, server.engine().clone(), true).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_waits_for_the_next_generation_over_zenoh() {
    let server = server().await;
    let c = Arc::new(ZenohClient::connect(server.zenoh_locators()).await.unwrap());
    a_start_waits_for_the_next_generation(c, server.engine().clone(), false).await;
    server.shutdown().await.unwrap();
}

/// At most `limits.max_waiting_starts` starts of a session wait; one more is answered at once.
/// A closed session answers its waiting starts `NOT_FOUND` at once, not at their deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn waiting_starts_are_bounded_and_a_close_answers_them() {
    let limits = grl_server::limits::Limits { max_waiting_starts: 1, ..Default::default() };
    let engine = Arc::new(Engine::new(EngineConfig { limits, ..Default::default() }));
    let c = Arc::new(InProcessClient::new(engine.clone()));
    let s = create(&*c, 6).await;
    let id = s.session_id.clone();
    let lambda = s.status.unwrap().generation_size;
    let open = take(&*c, &id, lambda).await;
    let first = {
        let (c, req) = (c.clone(), start(&id, 20_000));
        tokio::spawn(async move { c.act(req).await })
    };
    until_waiting(&engine, 1).await;
    let second = c.act(start(&id, 20_000)).await.unwrap_err();
    assert_eq!(second.code(), Some(StatusCode::Unavailable), "{second}");
    assert_eq!(engine.waiting_starts(), 1, "the second start did not wait");
    for e in &open {
        finish(&*c, &id, e).await;
    }
    assert_eq!(first.await.unwrap().unwrap().generation, 1);

    let _ = take(&*c, &id, lambda - 1).await;
    let orphan = {
        let (c, req) = (c.clone(), start(&id, 60_000));
        tokio::spawn(async move { c.act(req).await })
    };
    until_waiting(&engine, 1).await;
    c.close_session(pb::CloseSessionRequest { session_id: id.clone() }).await.unwrap();
    let closed = tokio::time::timeout(Duration::from_secs(10), orphan).await.expect("answered").unwrap().unwrap_err();
    assert_eq!(closed.code(), Some(StatusCode::NotFound), "{closed}");
    assert_eq!(engine.waiting_starts(), 0);
}

/// The retry-after follows the session's episode times: after episodes that took at least
/// 200 ms, a start refused just after the next generation's starts is told to come back after
/// about that long (less the age of the youngest episode), and later a shorter time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_retry_after_follows_the_episode_times() {
    let engine = Arc::new(Engine::new(EngineConfig { lease: Duration::from_secs(30), ..Default::default() }));
    let c = InProcessClient::new(engine.clone());
    let s = create(&c, 7).await;
    let id = s.session_id.clone();
    let lambda = s.status.unwrap().generation_size;
    let open = take(&c, &id, lambda).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    for e in &open {
        finish(&c, &id, e).await;
    }
    // Every episode took at least 200 ms, so the mean m ≥ 0.2 s; the next generation's
    // youngest episode is younger than `since`, so the hint m − a is at least 200 ms − since.
    let begun = Instant::now();
    let _ = take(&c, &id, lambda).await;
    let fresh = retry_after(&c.act(start(&id, 0)).await.unwrap_err()).expect("a hint");
    let since = begun.elapsed();
    assert!(fresh + since >= Duration::from_millis(200), "m − a with m ≥ 200 ms: {fresh:?} (+ {since:?})");
    assert!(fresh <= Duration::from_secs(30), "within the lease: {fresh:?}");
    tokio::time::sleep(fresh + Duration::from_millis(50)).await;
    let overdue = retry_after(&c.act(start(&id, 0)).await.unwrap_err()).expect("a hint");
    assert!(
        overdue < fresh || fresh <= Duration::from_millis(1),
        "the youngest episode aged: {overdue:?} vs {fresh:?}"
    );
    assert!(overdue >= Duration::from_millis(1), "never below 1 ms: {overdue:?}");
}

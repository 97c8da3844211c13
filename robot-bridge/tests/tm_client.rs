//! The asynchronous TM clients against the emulator, and against fake servers that misbehave:
//! silent, closing, a bad checksum, a `CPERR`; connection errors and the backoff policy.

use crate::support::{LOCKSTEP, REALTIME, pose_error, ptp_script, start, start_joints, start_with, tilted, wire};
use grl_manifold::tm5;
use grl_robot_bridge::codec::CodecError;
use grl_robot_bridge::emulator::{DEFAULT_START_POSE, EmulatorConfig};
use grl_robot_bridge::messages::ProtocolError;
use grl_robot_bridge::tm_client::{
    ConnectOptions, EthernetSlaveClient, ListenNodeClient, RobotError, backoff_delay, connect_with_backoff,
};
use nalgebra::{Vector3, Vector6};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// Short timeouts so that failures show fast.
fn options() -> ConnectOptions {
    ConnectOptions {
        connect_timeout: Duration::from_secs(2),
        reply_timeout: Duration::from_millis(200),
        tag_poll: Duration::from_millis(50),
        backoff_initial: Duration::from_millis(5),
        backoff_max: Duration::from_millis(20),
        max_attempts: 3,
    }
}

/// Bounds a whole client call.
async fn bounded<T>(fut: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(5), fut).await.expect("the call returns in time")
}

async fn listen_client(addr: std::net::SocketAddr) -> ListenNodeClient {
    bounded(ListenNodeClient::connect(&addr.to_string(), &options())).await.expect("connect")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scripts_run_fail_by_line_and_are_refused_outside_the_node() {
    // Greeted on connecting (as some controllers may): the client takes it on the way.
    let running =
        start_with(EmulatorConfig { clock: LOCKSTEP, greet_on_connect: true, ..EmulatorConfig::default() }).await;
    let mut c = listen_client(running.listen_node_addr).await;
    assert_eq!(bounded(c.run_script("ChangeBase(\"RobotBase\")")).await.unwrap(), Vec::<u32>::new());
    assert_eq!(c.greeting(), Some("Listen1"), "the greeting was taken on the way");
    match bounded(c.run_script("ChangeBase(\"RobotBase\")\r\nFoo()\r\nQueueTag(1)")).await {
        Err(RobotError::Script { lines, .. }) => assert_eq!(lines, [2]),
        other => panic!("expected a script error on line 2, got {other:?}"),
    }
    assert_eq!(bounded(c.listen_node_status()).await.unwrap(), (true, "Listen1".to_string()));
    bounded(c.exit()).await.expect("ScriptExit() runs");
    assert_eq!(bounded(c.listen_node_status()).await.unwrap(), (false, String::new()));
    match bounded(c.run_script("ChangeBase(\"RobotBase\")")).await {
        Err(RobotError::Protocol(ProtocolError::NotInListenNode)) => {}
        other => panic!("expected F1, got {other:?}"),
    }
    assert!(matches!(bounded(c.stop()).await, Err(RobotError::Protocol(ProtocolError::NotInListenNode))));
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wait_tag_returns_after_a_move_and_reports_a_cleared_tag() {
    // Lockstep: the tag's push follows the OK at once.
    let running = start(LOCKSTEP).await;
    let mut c = listen_client(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [0.0, 1.0, 0.0], 3.0);
    bounded(c.run_script(&ptp_script(&target, 30, 100, 3))).await.unwrap();
    bounded(c.wait_tag(3, Duration::from_secs(2))).await.expect("the tag completes");
    let mut slave =
        bounded(EthernetSlaveClient::connect(&running.ethernet_slave_addr.to_string(), &options())).await.unwrap();
    let (d_mm, d_deg) = pose_error(&bounded(slave.tool_pose()).await.unwrap(), &target);
    assert!(d_mm < 0.01 && d_deg < 0.001);
    running.shutdown().await;

    // Realtime at 1 %: stopped before it ends, the tag is cleared.
    let running = start(REALTIME).await;
    let mut c = listen_client(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 5.0);
    bounded(c.run_script(&ptp_script(&target, 1, 200, 7))).await.unwrap();
    let early = bounded(c.wait_tag(7, Duration::from_millis(150))).await;
    assert!(matches!(early, Err(RobotError::Timeout { .. })), "a slow move is not done at once: {early:?}");
    bounded(c.stop()).await.expect("StopAndClearBuffer() runs");
    match bounded(c.wait_tag(7, Duration::from_secs(2))).await {
        Err(RobotError::TagCleared(7)) => {}
        other => panic!("expected TagCleared(7), got {other:?}"),
    }
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ethernet_slave_reads_the_pose_and_the_joints_and_refuses_unknown_items() {
    let running = start(LOCKSTEP).await;
    let mut slave =
        bounded(EthernetSlaveClient::connect(&running.ethernet_slave_addr.to_string(), &options())).await.unwrap();
    let pose = bounded(slave.tool_pose()).await.unwrap();
    assert_eq!(pose, DEFAULT_START_POSE);
    let joints = bounded(slave.joint_angles_deg()).await.unwrap();
    let q = Vector6::from_iterator(joints.iter().map(|d| d.to_radians()));
    assert!((q - start_joints(&DEFAULT_START_POSE)).norm() < 1e-9);
    let f = tm5::forward_pose(&q);
    let p_mm = Vector3::new(f[(0, 3)], f[(1, 3)], f[(2, 3)]) * 1000.0;
    assert!((p_mm - Vector3::from(pose.position_mm)).norm() < 0.01);
    match bounded(slave.read("Coord_Nowhere")).await {
        Err(RobotError::Svr { code, item, .. }) => assert_eq!((code.as_str(), item.as_str()), ("04", "Coord_Nowhere")),
        other => panic!("expected Svr 04, got {other:?}"),
    }
    // The connection is still usable after a refused item.
    assert_eq!(bounded(slave.tool_pose()).await.unwrap(), DEFAULT_START_POSE);
    running.shutdown().await;
}

/// What a fake server does with each connection.
#[derive(Clone, Copy)]
enum Fake {
    /// Reads and never answers.
    Silent,
    /// Reads the request and closes.
    Close,
    /// Answers the first script's reply with a wrong checksum.
    BadChecksum,
    /// Answers `CPERR 02`.
    Cperr02,
}

/// A fake controller on an ephemeral port; its task ends with the test's runtime.
async fn fake(kind: Fake) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    tokio::spawn(async move {
        while let Ok((mut stream, _)) = listener.accept().await {
            tokio::spawn(async move {
                let mut buf = [0u8; 1024];
                loop {
                    let Ok(n) = stream.read(&mut buf).await else { return };
                    if n == 0 {
                        return;
                    }
                    match kind {
                        Fake::Silent => {}
                        Fake::Close => return,
                        Fake::BadChecksum => {
                            let mut bytes = wire("TMSCT", "grl1,OK");
                            let cs = bytes.len() - 3;
                            bytes[cs] = if bytes[cs] == b'0' { b'1' } else { b'0' };
                            let _ = stream.write_all(&bytes).await;
                        }
                        Fake::Cperr02 => {
                            let _ = stream.write_all(&wire("CPERR", "02")).await;
                        }
                    }
                }
            });
        }
    });
    addr
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_server_times_out_within_the_reply_timeout() {
    let addr = fake(Fake::Silent).await;
    let mut c = bounded(ListenNodeClient::connect(&addr, &options())).await.unwrap();
    let t = Instant::now();
    let r = bounded(c.run_script("ChangeBase(\"RobotBase\")")).await;
    let took = t.elapsed();
    match &r {
        Err(e @ RobotError::Timeout { after, .. }) => {
            assert_eq!(*after, Duration::from_millis(200));
            assert!(e.is_connection_lost());
        }
        other => panic!("expected a timeout, got {other:?}"),
    }
    assert!(took >= Duration::from_millis(190) && took < Duration::from_millis(1500), "{took:?}");
    let mut slave = bounded(EthernetSlaveClient::connect(&addr, &options())).await.unwrap();
    assert!(matches!(bounded(slave.tool_pose()).await, Err(RobotError::Timeout { .. })));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_closed_connection_is_lost() {
    let addr = fake(Fake::Close).await;
    let mut c = bounded(ListenNodeClient::connect(&addr, &options())).await.unwrap();
    let r = bounded(c.run_script("ChangeBase(\"RobotBase\")")).await;
    match &r {
        Err(e @ (RobotError::Closed | RobotError::Io(_))) => assert!(e.is_connection_lost()),
        other => panic!("expected Closed or Io, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_checksum_is_a_codec_error_and_cperr_02_a_protocol_error() {
    let addr = fake(Fake::BadChecksum).await;
    let mut c = bounded(ListenNodeClient::connect(&addr, &options())).await.unwrap();
    match bounded(c.run_script("ChangeBase(\"RobotBase\")")).await {
        Err(e @ RobotError::Codec(CodecError::Checksum { .. })) => assert!(!e.is_connection_lost()),
        other => panic!("expected a checksum error, got {other:?}"),
    }
    let addr = fake(Fake::Cperr02).await;
    let mut c = bounded(ListenNodeClient::connect(&addr, &options())).await.unwrap();
    match bounded(c.run_script("ChangeBase(\"RobotBase\")")).await {
        Err(e @ RobotError::Protocol(ProtocolError::Checksum)) => assert!(!e.is_connection_lost()),
        other => panic!("expected CPERR 02, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connecting_nowhere_fails_and_backoff_tries_exactly_max_attempts() {
    let free = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().to_string()
    };
    match bounded(ListenNodeClient::connect(&free, &options())).await {
        Err(RobotError::Connect { addr, .. }) => assert_eq!(addr, free),
        other => panic!("expected a connect error, got {other:?}"),
    }
    let calls = Arc::new(AtomicU32::new(0));
    let counted = Arc::clone(&calls);
    let free2 = free.clone();
    let r = bounded(connect_with_backoff("nowhere", &options(), move || {
        counted.fetch_add(1, Ordering::SeqCst);
        let addr = free2.clone();
        async move { EthernetSlaveClient::connect(&addr, &options()).await }
    }))
    .await;
    assert!(matches!(r, Err(RobotError::Connect { .. })), "the last error is returned: {r:?}");
    assert_eq!(calls.load(Ordering::SeqCst), 3);

    // Success on the second attempt stops the retries.
    let calls = Arc::new(AtomicU32::new(0));
    let counted = Arc::clone(&calls);
    let r = bounded(connect_with_backoff("flaky", &options(), move || {
        let n = counted.fetch_add(1, Ordering::SeqCst);
        async move { if n == 0 { Err(RobotError::Closed) } else { Ok(n) } }
    }))
    .await;
    assert_eq!(r.unwrap(), 1);
    assert_eq!(calls.load(Ordering::SeqCst), 2);
}

#[test]
fn backoff_doubles_until_its_cap_and_jitter_scales_within_half_to_one() {
    let o = ConnectOptions {
        backoff_initial: Duration::from_millis(100),
        backoff_max: Duration::from_millis(1000),
        ..ConnectOptions::default()
    };
    let mut base = 100.0_f64;
    for attempt in 0..12 {
        let expected = base.min(1000.0);
        let full = backoff_delay(&o, attempt, 1.0).as_secs_f64() * 1000.0;
        assert!((full - expected).abs() < 1e-6, "attempt {attempt}: {full} ms, expected {expected} ms");
        for k in 0..=10 {
            let jitter = f64::from(k) / 10.0;
            let d = backoff_delay(&o, attempt, jitter).as_secs_f64() * 1000.0;
            assert!(d >= 0.5 * expected - 1e-6 && d <= expected + 1e-6, "attempt {attempt}, jitter {jitter}: {d}");
            assert!((d - expected * (0.5 + 0.5 * jitter)).abs() < 1e-3, "linear in the jitter");
        }
        base *= 2.0;
    }
    // Huge attempt numbers neither overflow nor exceed the cap.
    assert_eq!(backoff_delay(&o, u32::MAX, 1.0), Duration::from_millis(1000));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_connections_stop_runs_even_if_an_earlier_one_sent_the_same() {
    // Both clients start their ids from the same counter; the second one's StopAndClearBuffer()
    // must still clear what the first one queued (the bridge does this after a reconnection).
    let running = start(REALTIME).await;
    let mut first = listen_client(running.listen_node_addr).await;
    bounded(first.stop()).await.unwrap();
    let target = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 5.0);
    bounded(first.run_script(&ptp_script(&target, 1, 200, 9))).await.unwrap();
    drop(first);
    let mut second = listen_client(running.listen_node_addr).await;
    bounded(second.stop()).await.unwrap();
    match bounded(second.wait_tag(9, Duration::from_secs(1))).await {
        Err(RobotError::TagCleared(9)) => {}
        other => panic!("the second StopAndClearBuffer() did not clear tag 9: {other:?}"),
    }
    running.shutdown().await;
}

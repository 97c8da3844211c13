//! Owner-routed sessions end to end, with real engines: `grl bench --routing`'s set-up (a bare
//! Zenoh router, N servers as peers behind it, one session each, one client at the router) with
//! few calls. Every call must reach its session's owner and no other server.

use grl_experiments::routing::routing_row;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_call_reaches_its_sessions_owner_alone_with_four_servers() {
    let row = tokio::time::timeout(std::time::Duration::from_secs(60), routing_row(4, 40, 8))
        .await
        .expect("finished in time")
        .expect("the bench runs");
    assert_eq!(row.servers, 4);
    assert_eq!(row.calls, 40);
    // 40 calls, each answered by exactly one server: before owner routing every server
    // answered every call (4 per call).
    assert!(
        (row.deliveries_per_call - 1.0).abs() < 1e-12,
        "queries answered per call: {} (1 = the owner alone)",
        row.deliveries_per_call
    );
    assert!(row.p50 <= row.p99);
}

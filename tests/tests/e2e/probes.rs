//! Hostile probes of every limit against the real binary, over gRPC and Zenoh: the probe list of
//! `grl-client probe` (`grl_experiments::probe`), each answered with its typed code
//! (`INVALID_ARGUMENT` / `RESOURCE_EXHAUSTED`) and a message naming the field and the limit, and
//! after each one the server still trains a whole episode; at the end the health service still
//! reports SERVING. The server is started with small `limits.max_sessions` and
//! `limits.max_open_episodes` from its config file, so those two limits are reached quickly.

use grl_experiments::probe::{ProbeLimits, Wire, code_name, probes, run_probe, still_serves};
use grl_tests::{ServerProcess, bounded};
use std::time::Duration;
use tonic_health::ServingStatus;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_limit_is_a_typed_error_naming_it_over_grpc_and_zenoh() {
    let limits = ProbeLimits { max_sessions: 12, max_open_episodes: 6, ..ProbeLimits::default() };
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("server.toml");
    std::fs::write(
        &config,
        format!(
            "[limits]\nmax_sessions = {}\nmax_open_episodes = {}\n[grpc]\nmax_message_bytes = {}\n[zenoh]\nmax_message_bytes = {}\n",
            limits.max_sessions, limits.max_open_episodes, limits.max_message_bytes, limits.max_message_bytes
        ),
    )
    .unwrap();
    let server = ServerProcess::spawn(&["--config", config.to_str().unwrap(), "--no-record"]);
    bounded("the probes", Duration::from_secs(240), async {
        let wires = [Wire::grpc(server.grpc_addr(), &limits).await.unwrap(), Wire::Zenoh(server.zenoh().await)];
        let mut seen = 0;
        for wire in &wires {
            for probe in probes(&limits) {
                let outcome = run_probe(wire, &probe, &limits).await.unwrap();
                assert!(
                    outcome.is_expected(&probe),
                    "{} / {}: expected {} with {:?}, got {} '{}'\n{}",
                    wire.transport(),
                    probe.name,
                    code_name(Some(probe.code)),
                    probe.expect,
                    code_name(outcome.code),
                    outcome.message,
                    server.stderr()
                );
                still_serves(wire)
                    .await
                    .unwrap_or_else(|e| panic!("{} / {}: not serving afterwards: {e:#}", wire.transport(), probe.name));
                seen += 1;
            }
        }
        assert_eq!(seen, 2 * probes(&limits).len());
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr()))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let health = HealthClient::new(channel)
            .check(HealthCheckRequest { service: "grl.v1.GrlService".into() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(health.status, ServingStatus::Serving as i32, "{health:?}");
    })
    .await;
}

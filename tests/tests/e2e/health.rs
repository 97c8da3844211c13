//! What `grpcurl` would check, without grpcurl: the standard health service reports
//! `grl.v1.GrlService` SERVING; and a config file with an unknown key stops the binary at start.

use grl_tests::{EXIT_TIMEOUT, ServerProcess, bounded, run_server_to_exit};
use std::time::Duration;
use tonic_health::ServingStatus;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_grl_service_serving() {
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record"]);
    bounded("health check", Duration::from_secs(60), async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr()))
            .unwrap()
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .expect("connecting to the gRPC port");
        let mut health = HealthClient::new(channel);
        for service in ["grl.v1.GrlService", ""] {
            let resp = health
                .check(HealthCheckRequest { service: service.into() })
                .await
                .unwrap_or_else(|e| panic!("health check of '{service}': {e}"))
                .into_inner();
            assert_eq!(resp.status, ServingStatus::Serving as i32, "'{service}': {resp:?}");
        }
        let unknown = health.check(HealthCheckRequest { service: "grl.v1.NoSuchService".into() }).await;
        assert_eq!(unknown.map(|_| ()).unwrap_err().code(), tonic::Code::NotFound);
    })
    .await;
}

#[test]
fn unknown_config_key_fails_the_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (text, key) in [
        ("[sessions]\nlease_secs = 2.0\nlease_secz = 3.0\n", "lease_secz"),
        ("log = \"info\"\ncheckpoint_every = 1\n", "checkpoint_every"),
    ] {
        let config = dir.path().join(format!("{key}.toml"));
        std::fs::write(&config, text).unwrap();
        let args = [
            "--config",
            config.to_str().unwrap(),
            "--grpc-listen",
            "127.0.0.1:0",
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            "--no-record",
        ];
        let out = run_server_to_exit(&args, EXIT_TIMEOUT);
        assert!(!out.status.success(), "a config with `{key}` must not start: {out:?}");
        assert!(out.stderr.contains(key), "stderr does not name `{key}`: {out:?}");
        assert!(!out.stdout.contains("listening"), "it must fail before listening: {out:?}");
    }
}

#[test]
fn an_exposed_address_without_tls_and_tokens_is_refused_unless_insecure() {
    // 198.18.0.1 (a benchmarking range) is only evaluated by the check, never bound.
    let out = run_server_to_exit(&["--grpc-listen", "198.18.0.1:50051", "--no-zenoh", "--no-record"], EXIT_TIMEOUT);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(out.stderr.contains("gRPC 198.18.0.1:50051") && out.stderr.contains("--insecure"), "{out:?}");
    assert!(!out.stdout.contains("listening"), "{out:?}");
    // With --insecure the check passes; the bind is what fails, after the loud warning.
    let args = ["--grpc-listen", "198.18.0.1:50051", "--no-zenoh", "--no-record", "--insecure"];
    let out = run_server_to_exit(&args, EXIT_TIMEOUT);
    assert!(!out.status.success(), "{out:?}");
    assert!(out.stderr.contains("INSECURE") && out.stderr.contains("cannot listen for gRPC on 198.18.0.1"), "{out:?}");
}

#[test]
fn certs_and_token_subcommands_make_usable_files() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    let out = grl_tests::run_with_timeout(
        {
            let mut cmd = std::process::Command::new(grl_tests::server_binary());
            cmd.args(["certs", "--out", certs.to_str().unwrap(), "--host", "grl.lab.example", "--host", "10.0.0.5"]);
            cmd
        },
        EXIT_TIMEOUT,
    );
    assert!(out.status.success(), "{out:?}");
    for file in ["ca.pem", "ca.key", "server.pem", "server.key", "client.pem", "client.key"] {
        assert!(certs.join(file).is_file(), "{file}: {out:?}");
    }
    let mut cmd = std::process::Command::new(grl_tests::server_binary());
    cmd.arg("token");
    let out = grl_tests::run_with_timeout(cmd, EXIT_TIMEOUT);
    let token = out.stdout.trim();
    assert!(out.status.success() && token.len() == 64 && token.chars().all(|c| c.is_ascii_hexdigit()), "{out:?}");
}

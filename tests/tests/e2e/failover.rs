//! Failover on real network namespaces (`grl_tests::netns::Lab`; skipped without root): a
//! primary and a standby `grl-server` share a checkpoint directory (the "shared volume": both
//! namespaces see the machine's filesystem), a third server is the Zenoh router, and
//! `grl load` workers on two other hosts train one session through the router.
//!
//! - `the_standby_takes_over_when_the_primary_host_dies`: mid-run the primary's host loses its
//!   link and every process (a power cut: no TCP close reaches anyone). The standby sees the
//!   primary's liveliness token go, claims the owner file, resumes the checkpoint and its return
//!   journal, and serves; the same worker processes (one session each) train to the target
//!   generation with every
//!   acknowledged return counted and none twice (the load report's returns invariant, with the
//!   count before the cut read from the primary and the count after from the standby). The
//!   primary, restarted on its host with the same command line, finds the standby in the owner
//!   file, stands by for it and serves nothing; training through the router goes on.
//! - `a_primary_cut_off_from_the_network_is_fenced_and_exits`: the primary stays alive but is
//!   partitioned; the standby takes over; the primary (which still shares the disk) sees the
//!   claim and exits with status 3 without writing a checkpoint, while the worker trains on.

use super::multihost::{assert_returns_counted, errors, finish, lab, load_on, session_of};
use grl_tests::netns::Lab;
use grl_tests::{ChildProcess, grl_binary, server_binary};
use std::path::Path;
use std::time::{Duration, Instant};

/// A zenoh lease of 1 s on every server: a host that goes silent is dropped within about 1 s.
const LEASE_MS: &str = "1000";

/// `grl-server` on `host`: gRPC on `<addr>:50051`, Zenoh peer on `<addr>:7447` connected to the
/// router, the failover arguments `extra`, its own recording directory under `dir`.
fn failover_server(lab: &Lab, host: &str, router: &str, dir: &Path, extra: &[&str]) -> ChildProcess {
    let addr = lab.host(host).addr;
    let (grpc, zenoh) = (format!("{addr}:50051"), format!("tcp/{addr}:7447"));
    let record = dir.join(format!("recordings-{host}"));
    let checkpoint = dir.join("shared").join("checkpoint.json");
    let mut cmd = lab.command(host, &server_binary());
    cmd.args(["--grpc-listen", &grpc, "--insecure", "--lease", "2", "--log", "info,zenoh=warn"])
        .args(["--zenoh-mode", "peer", "--zenoh-listen", &zenoh, "--zenoh-connect", router])
        .args(["--zenoh-lease-ms", LEASE_MS, "--checkpoint-interval", "1"])
        .arg("--record-dir")
        .arg(&record)
        .arg("--checkpoint")
        .arg(&checkpoint)
        .args(extra)
        .current_dir(dir)
        .env_remove("GRL_SERVER_CONFIG");
    ChildProcess::start(cmd, None)
}

/// The router: a `grl-server` in router mode (it holds no session; it answers their calls
/// with `NOT_FOUND`, which clients ignore when the owner answers).
fn router(lab: &Lab, dir: &Path) -> (ChildProcess, String) {
    let endpoint = format!("tcp/{}:7447", lab.host("router").addr);
    let mut cmd = lab.command("router", &server_binary());
    cmd.args(["--no-grpc", "--insecure", "--no-record", "--log", "info,zenoh=warn"])
        .args(["--zenoh-mode", "router", "--zenoh-listen", &endpoint, "--zenoh-lease-ms", LEASE_MS])
        .arg("--checkpoint")
        .arg(dir.join("router-checkpoint.json"))
        .current_dir(dir)
        .env_remove("GRL_SERVER_CONFIG");
    let mut process = ChildProcess::start(cmd, None);
    process.wait_count("zenoh listening on", 1, Duration::from_secs(20));
    (process, endpoint)
}

/// `grl load` on `host` training `session` through the router until `generation`, with
/// retries (a call that fails in the transport or with UNAVAILABLE is tried again).
fn trainer(lab: &Lab, host: &str, router: &str, session: &str, generation: u64) -> (ChildProcess, String) {
    let args: Vec<String> = [
        "load",
        "--transport",
        "zenoh",
        "--zenoh-connect",
        router,
        "--session",
        session,
        "--workers",
        "6",
        "--think-ms",
        "20",
        "--tries",
        "12",
        "--until-generation",
        &generation.to_string(),
        "--duration",
        "120",
        "--json",
    ]
    .iter()
    .map(|s| (*s).to_string())
    .collect();
    let mut cmd = lab.command(host, &grl_binary());
    cmd.args(&args).env("RUST_LOG", "warn");
    (ChildProcess::start(cmd, None), format!("{args:?}"))
}

/// Creates a CMA-ES session on the primary over gRPC from `host` (one generation trained, so a
/// checkpoint exists) and returns its id.
fn create_session(lab: &Lab, host: &str, primary: &str) -> String {
    let server = format!("{primary}:50051");
    let report = load_on(
        lab,
        host,
        &["--server", &server, "--sessions", "1", "--learner", "cmaes", "--workers", "4", "--until-generation", "1"],
        Duration::from_secs(60),
    );
    assert_returns_counted(&report, "creating the session on the primary");
    session_of(&report).0
}

/// The load report's generation of its session.
fn generation(report: &serde_json::Value) -> u64 {
    session_of(report).1
}

/// A standby that saw its primary alive (it takes over only a primary it has seen).
fn standby_watching(lab: &Lab, router: &str, dir: &Path) -> ChildProcess {
    let mut standby = failover_server(lab, "standby", router, dir, &["--name", "B", "--standby-for", "A"]);
    standby.wait_count("server A is alive", 1, Duration::from_secs(30));
    assert_eq!(standby.count("gRPC listening"), 0, "a standby must not serve:\n{}", standby.output());
    standby
}

#[test]
fn the_standby_takes_over_when_the_primary_host_dies() {
    let Some(lab) = lab(&["router", "primary", "standby", "worker1", "worker2"]) else { return };
    let dir = tempfile::Builder::new().prefix("grl-failover-").tempdir().unwrap();
    let (mut router, router_ep) = router(&lab, dir.path());
    let mut primary = failover_server(&lab, "primary", &router_ep, dir.path(), &["--name", "A"]);
    primary.wait_count("gRPC listening", 1, Duration::from_secs(30));
    assert!(primary.count("serving as A (epoch 1)") >= 1, "{}", primary.output());
    let mut standby = standby_watching(&lab, &router_ep, dir.path());
    // One session per worker host (each load run checks its own session's returns).
    let primary_addr = lab.host("primary").addr.to_string();
    let (session, other) =
        (create_session(&lab, "worker1", &primary_addr), create_session(&lab, "worker2", &primary_addr));

    // Two worker hosts train the sessions through the router; 20 ms per step: a generation
    // takes a few hundred ms, so generation 40 is far beyond what is reached before the cut.
    let target = 40;
    let (mut w1, args1) = trainer(&lab, "worker1", &router_ep, &session, target);
    let (mut w2, args2) = trainer(&lab, "worker2", &router_ep, &other, target);
    std::thread::sleep(Duration::from_secs(3));
    // Power cut: the link first (no FIN reaches the router), then every process on the host.
    let cut = Instant::now();
    lab.set_link("primary", false).unwrap();
    lab.kill_host("primary").unwrap();
    let _ = primary.wait_timeout(Duration::from_secs(5));

    standby.wait_count("serving as B (epoch 2)", 1, Duration::from_secs(30));
    let took_over = cut.elapsed();
    assert!(standby.count("took over the sessions of server A") == 1, "{}", standby.output());
    let r1 = finish(&mut w1, "worker1", &args1, Duration::from_secs(150));
    let r2 = finish(&mut w2, "worker2", &args2, Duration::from_secs(150));
    for (report, what) in [(&r1, "worker1 through the failover"), (&r2, "worker2 through the failover")] {
        assert_returns_counted(report, what);
        assert!(generation(report) >= target, "{what}: generation {} < {target}: {report}", generation(report));
    }
    eprintln!(
        "the standby served {took_over:?} after the power cut; worker errors {:?} / {:?}",
        errors(&r1),
        errors(&r2)
    );

    // The primary comes back with the same command line: B owns the sessions, so A stands by.
    lab.set_link("primary", true).unwrap();
    // The port comes back up before traffic passes (a first connect can fail with "no route
    // to host", and a standby that cannot reach the router at start exits with an error).
    std::thread::sleep(Duration::from_secs(2));
    let mut again = failover_server(&lab, "primary", &router_ep, dir.path(), &["--name", "A"]);
    again.wait_count("starting as its standby", 1, Duration::from_secs(30));
    again.wait_count("server B is alive", 1, Duration::from_secs(30));
    let report = load_on(
        &lab,
        "worker2",
        &[
            "--transport",
            "zenoh",
            "--zenoh-connect",
            &router_ep,
            "--session",
            &session,
            "--workers",
            "4",
            "--tries",
            "12",
            "--until-generation",
            &(target + 3).to_string(),
        ],
        Duration::from_secs(60),
    );
    assert_returns_counted(&report, "training on with the old primary back as a standby");
    assert!(generation(&report) >= target + 3, "{report}");
    assert_eq!(again.count("gRPC listening"), 0, "the returned primary serves:\n{}", again.output());
    for p in [&mut again, &mut standby, &mut router] {
        p.signal("TERM");
        let status = p.wait_timeout(Duration::from_secs(20));
        assert_eq!(status.and_then(|s| s.code()), Some(0), "{}", p.output());
    }
}

#[test]
fn a_primary_cut_off_from_the_network_is_fenced_and_exits() {
    let Some(lab) = lab(&["router", "primary", "standby", "worker"]) else { return };
    let dir = tempfile::Builder::new().prefix("grl-fence-").tempdir().unwrap();
    let (mut router, router_ep) = router(&lab, dir.path());
    let mut primary = failover_server(&lab, "primary", &router_ep, dir.path(), &["--name", "A"]);
    primary.wait_count("gRPC listening", 1, Duration::from_secs(30));
    let mut standby = standby_watching(&lab, &router_ep, dir.path());
    let session = create_session(&lab, "worker", &lab.host("primary").addr.to_string());
    let target = 30;
    let (mut worker, args) = trainer(&lab, "worker", &router_ep, &session, target);
    std::thread::sleep(Duration::from_secs(2));

    // A partition: the primary runs on and shares the disk, but nobody reaches it.
    lab.set_link("primary", false).unwrap();
    standby.wait_count("serving as B (epoch 2)", 1, Duration::from_secs(30));
    let status = primary.wait_timeout(Duration::from_secs(20));
    assert_eq!(status.and_then(|s| s.code()), Some(3), "the fenced primary did not exit 3:\n{}", primary.output());
    assert!(primary.count("FENCED") >= 1, "{}", primary.output());
    assert_eq!(
        primary.count("final checkpoint written"),
        0,
        "a fenced primary wrote a checkpoint:\n{}",
        primary.output()
    );

    let report = finish(&mut worker, "worker", &args, Duration::from_secs(150));
    assert_returns_counted(&report, "a worker through the fencing");
    assert!(generation(&report) >= target, "{report}");
    let owner = std::fs::read_to_string(dir.path().join("shared").join("checkpoint.json.owner")).unwrap();
    assert!(owner.contains("\"owner\":\"B\"") && owner.contains("\"epoch\":2"), "{owner}");
    for p in [&mut standby, &mut router] {
        p.signal("TERM");
        let status = p.wait_timeout(Duration::from_secs(20));
        assert_eq!(status.and_then(|s| s.code()), Some(0), "{}", p.output());
    }
}

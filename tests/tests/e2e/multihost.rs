//! Several hosts on real network namespaces (`grl_tests::netns::Lab`: one namespace per host,
//! veths on a bridge, 198.18.0.0/24), real binaries on each, nothing on the machine's own
//! network. Skipped with a message where namespaces cannot be created (not root).
//!
//! - `sharded_sessions_train_through_a_router_from_other_hosts`: two servers — one in Zenoh
//!   router mode, one connected to it — each owning a session; workers on two other hosts train
//!   the sessions over gRPC (directly) and over Zenoh (through the router, also the session of
//!   the server they are not connected to); every run's returns invariant holds.
//! - `a_worker_cut_off_longer_than_the_lease_trains_on_after_the_link_heals`: a worker host's
//!   link down for twice the episode lease mid-run; its episodes expire on the server, the
//!   worker's calls fail while cut off, and after the link comes back the same worker process
//!   trains on to the target generation with the returns invariant intact.
//! - `workers_reach_a_server_across_two_linked_routers`: router 2 (one lab) connects to router 1
//!   (another); the worker joins router 1, the session's server is a peer of router 2.
//! - `the_robot_bridge_trains_through_a_router_on_another_host`: the robot bridge and the TM5
//!   emulator on a "robot" host, the Zenoh router on a second host, the session's server on a
//!   third; the bridge's transport is Zenoh, so each step crosses the router.

use grl_tests::netns::{Lab, LabError};
use grl_tests::{ChildProcess, ServerProcess, grl_binary, server_binary};
use std::time::{Duration, Instant};

/// The lab, or `None` (and a message) where namespaces are not available.
pub(super) fn lab(hosts: &[&str]) -> Option<Lab> {
    match Lab::create(hosts) {
        Ok(lab) => Some(lab),
        Err(LabError::Unavailable(why)) => {
            eprintln!("SKIPPED (multi-host test needs network namespaces): {why}");
            None
        }
        Err(e) => panic!("cannot build the test network: {e}"),
    }
}

/// `grl-server` on `host` with gRPC on `<addr>:50051`, a 2 s lease and Zenoh as `zenoh` says.
pub(super) fn server_on(lab: &Lab, host: &str, zenoh: &[&str]) -> ServerProcess {
    server_with_lease(lab, host, "2", zenoh)
}

/// `grl-server` on `host` with gRPC on `<addr>:50051`, an episode lease of `lease` seconds and
/// Zenoh as `zenoh` says.
pub(super) fn server_with_lease(lab: &Lab, host: &str, lease: &str, zenoh: &[&str]) -> ServerProcess {
    let grpc = format!("{}:50051", lab.host(host).addr);
    let mut args = vec!["--grpc-listen", grpc.as_str(), "--insecure", "--lease", lease, "--log", "info,zenoh=warn"];
    args.extend_from_slice(zenoh);
    ServerProcess::spawn_command(lab.command(host, &server_binary()), &args)
}

/// `grl load ARGS --json` on `host`, its report once it exits (bounded by `timeout`).
pub(super) fn load_on(lab: &Lab, host: &str, args: &[&str], timeout: Duration) -> serde_json::Value {
    let mut cmd = lab.command(host, &grl_binary());
    cmd.arg("load").args(args).arg("--json").env("RUST_LOG", "warn");
    let mut process = ChildProcess::start(cmd, None);
    finish(&mut process, host, &format!("{args:?}"), timeout)
}

/// Waits for a load process and returns its JSON report; panics with its output on failure.
pub(super) fn finish(process: &mut ChildProcess, host: &str, args: &str, timeout: Duration) -> serde_json::Value {
    let status = process.wait_timeout(timeout);
    let out = process.stdout();
    assert!(
        status.is_some_and(|s| s.success()),
        "grl load {args} on {host} failed ({status:?})\n{out}\n{}",
        process.stderr()
    );
    let line = out.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("no JSON report from {host} ({e}):\n{out}"))
}

/// The first session's id and generation reached in a load report.
pub(super) fn session_of(report: &serde_json::Value) -> (String, u64) {
    let s = &report["sessions"][0];
    (s["id"].as_str().expect("a session id").to_string(), s["generation_after"].as_u64().unwrap())
}

/// The returns invariant of a report holds (the server counted every acknowledged return).
pub(super) fn assert_returns_counted(report: &serde_json::Value, what: &str) {
    let returns = &report["returns_invariant"];
    assert_eq!(returns["ok"], true, "{what}: {report}");
    assert!(returns["acknowledged"].as_u64().unwrap() > 0, "{what}: nothing was reported: {report}");
}

/// Errors by code of one RPC in a load report.
pub(super) fn errors(report: &serde_json::Value) -> Vec<(String, String, u64)> {
    let mut out = Vec::new();
    for (rpc, stats) in report["rpcs"].as_object().unwrap() {
        for (code, n) in stats["errors"].as_object().unwrap() {
            out.push((rpc.clone(), code.clone(), n.as_u64().unwrap()));
        }
    }
    out
}

#[test]
fn sharded_sessions_train_through_a_router_from_other_hosts() {
    let Some(lab) = lab(&["router", "server", "worker1", "worker2"]) else { return };
    let router_ep = format!("tcp/{}:7447", lab.host("router").addr);
    let server_ep = format!("tcp/{}:7447", lab.host("server").addr);
    let mut primary = server_on(&lab, "router", &["--zenoh-mode", "router", "--zenoh-listen", &router_ep]);
    let mut second = server_on(
        &lab,
        "server",
        &["--zenoh-mode", "peer", "--zenoh-listen", &server_ep, "--zenoh-connect", &router_ep],
    );
    let timeout = Duration::from_secs(90);

    // Each worker host creates a session on one server over gRPC, across the network.
    let on_router = format!("{}:50051", lab.host("router").addr);
    let on_server = format!("{}:50051", lab.host("server").addr);
    let create = |host: &str, server: &str| {
        let report = load_on(
            &lab,
            host,
            &["--server", server, "--sessions", "1", "--workers", "4", "--until-generation", "1"],
            timeout,
        );
        assert_returns_counted(&report, &format!("gRPC from {host} to {server}"));
        session_of(&report)
    };
    let (a, _) = create("worker1", &on_router);
    let (b, _) = create("worker2", &on_server);

    // Over Zenoh through the router, each worker trains the session of the other host's server:
    // worker1 the second server's (router → peer), worker2 the router's own.
    let started = Instant::now();
    let zenoh_args = |session: &str| -> Vec<String> {
        ["--transport", "zenoh", "--zenoh-connect", &router_ep, "--session", session, "--workers", "8"]
            .iter()
            .map(|s| (*s).to_string())
            .chain(["--until-generation".to_string(), "6".to_string()])
            .collect()
    };
    let spawn = |host: &str, args: &[String]| {
        let mut cmd = lab.command(host, &grl_binary());
        cmd.arg("load").args(args).arg("--json").env("RUST_LOG", "warn");
        ChildProcess::start(cmd, None)
    };
    let (args1, args2) = (zenoh_args(&b), zenoh_args(&a));
    let (mut w1, mut w2) = (spawn("worker1", &args1), spawn("worker2", &args2));
    let r1 = finish(&mut w1, "worker1", &format!("{args1:?}"), timeout);
    let r2 = finish(&mut w2, "worker2", &format!("{args2:?}"), timeout);
    for (report, what) in [(&r1, "worker1 → router → second server"), (&r2, "worker2 → router")] {
        assert_returns_counted(report, what);
        let (_, generation) = session_of(report);
        assert!(generation >= 6, "{what}: the session reached generation {generation}, not 6: {report}");
        for (rpc, code, n) in errors(report) {
            assert!(rpc == "Act (start)" && code == "UNAVAILABLE", "{what}: {rpc} failed {n} times with {code}");
        }
    }
    eprintln!("two sessions trained through the router from two hosts in {:?}", started.elapsed());
    for server in [&mut second, &mut primary] {
        assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
    }
}

#[test]
fn a_worker_cut_off_longer_than_the_lease_trains_on_after_the_link_heals() {
    let Some(lab) = lab(&["server", "worker"]) else { return };
    let endpoint = format!("tcp/{}:7447", lab.host("server").addr);
    let mut server = server_on(&lab, "server", &["--zenoh-mode", "router", "--zenoh-listen", &endpoint]);
    // 20 ms per step: a generation takes a few hundred ms, so 40 generations cannot be reached
    // before the cut at 1.5 s; reaching them proves training went on after the heal.
    let args = [
        "--transport",
        "zenoh",
        "--zenoh-connect",
        &endpoint,
        "--sessions",
        "1",
        "--learner",
        "cmaes",
        "--workers",
        "8",
        "--think-ms",
        "20",
        "--until-generation",
        "40",
        "--duration",
        "120",
    ];
    let mut cmd = lab.command("worker", &grl_binary());
    cmd.arg("load").args(args).arg("--json").env("RUST_LOG", "warn");
    let mut worker = ChildProcess::start(cmd, None);
    std::thread::sleep(Duration::from_millis(1500));
    lab.set_link("worker", false).expect("cut the worker's link");
    // Twice the server's 2 s episode lease: every episode the worker had open expires.
    std::thread::sleep(Duration::from_secs(4));
    lab.set_link("worker", true).expect("restore the worker's link");
    let report = finish(&mut worker, "worker", &format!("{args:?}"), Duration::from_secs(150));
    assert_returns_counted(&report, "worker cut off and back");
    let (_, generation) = session_of(&report);
    assert!(generation >= 40, "the session reached generation {generation}, not 40: {report}");
    let failed: u64 = errors(&report)
        .iter()
        .filter(|(rpc, code, _)| !(rpc == "Act (start)" && code == "UNAVAILABLE"))
        .map(|e| e.2)
        .sum();
    assert!(failed > 0, "no call failed while the worker was cut off: {report}");
    eprintln!("cut off for 4 s: errors by RPC and code {:?}, generation {generation}", errors(&report));
    assert!(
        server.stderr().contains("expired after its lease"),
        "no episode expired on the server:\n{}",
        server.output()
    );
    assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
}

/// The robot bridge on its own host (with the TM5 emulator beside it, as on the robot's PC)
/// trains through a Zenoh router on a second host with the server on a third: the bridge's
/// transport is Zenoh, so every `Act` and `ReportReturn` crosses the router.
#[test]
fn the_robot_bridge_trains_through_a_router_on_another_host() {
    use grl_tests::{bridge_binary, emulator_binary};
    let Some(lab) = lab(&["router", "server", "robot"]) else { return };
    let router_ep = format!("tcp/{}:7447", lab.host("router").addr);
    let server_ep = format!("tcp/{}:7447", lab.host("server").addr);
    let mut router = server_on(&lab, "router", &["--zenoh-mode", "router", "--zenoh-listen", &router_ep]);
    let mut server = server_on(
        &lab,
        "server",
        &["--zenoh-mode", "peer", "--zenoh-listen", &server_ep, "--zenoh-connect", &router_ep],
    );
    let dir = tempfile::tempdir().unwrap();
    // The robot's own loopback (its namespace): the emulator's ports are its alone.
    let mut emulator = lab.command("robot", &emulator_binary());
    emulator
        .args(["--listen-node", "127.0.0.1:5890", "--ethernet-slave", "127.0.0.1:5891"])
        .args(["--zenoh-listen", "tcp/127.0.0.1:7448", "--time-scale", "8", "--camera-rate", "100"])
        .args(["--camera-latency", "0"])
        .current_dir(dir.path())
        .env("RUST_LOG", "info,zenoh=warn");
    let mut emulator = ChildProcess::start(emulator, None);
    emulator.wait_count("tm-emulator ready", 1, Duration::from_secs(60));
    let config = format!(
        "[robot]\nlisten_node = \"127.0.0.1:5890\"\nethernet_slave = \"127.0.0.1:5891\"\n\
         [server]\ntransport = \"zenoh\"\nzenoh = [\"{router_ep}\"]\n\
         [camera]\nzenoh = [\"tcp/127.0.0.1:7448\"]\nsettle_s = 0.02\n\
         [task]\nsteps = 4\n[learner]\nrollouts_per_generation = 5\n"
    );
    let config_path = dir.path().join("bridge.toml");
    std::fs::write(&config_path, config).unwrap();
    let episodes = 10;
    let mut bridge = lab.command("robot", &bridge_binary());
    bridge
        .arg("--config")
        .arg(&config_path)
        .args(["--episodes", &episodes.to_string()])
        .current_dir(dir.path())
        .env("RUST_LOG", "info,zenoh=warn");
    let mut bridge = ChildProcess::start(bridge, None);
    let status = bridge.wait_timeout(Duration::from_secs(120));
    assert_eq!(status.and_then(|s| s.code()), Some(0), "the bridge did not finish\n{}", bridge.output());
    assert!(bridge.count("episode: return") >= episodes, "{}", bridge.output());
    // The session lives on one of the two servers (a create reaches one per routing region);
    // its generations completed there: 10 episodes of 5 rollouts each = 2 generations.
    let generations =
        router.stderr().matches("generation complete").count() + server.stderr().matches("generation complete").count();
    assert!(generations >= 2, "{generations} generations completed\n{}\n{}", router.output(), server.output());
    drop(emulator);
    for s in [&mut server, &mut router] {
        assert_eq!(s.terminate().code(), Some(0), "{}", s.output());
    }
}

/// Two linked routers (one per "lab"): the worker joins router 1, the session's server is a peer
/// of router 2, router 2 connects to router 1; the worker trains the session across both.
#[test]
fn workers_reach_a_server_across_two_linked_routers() {
    let Some(lab) = lab(&["router1", "router2", "server", "worker"]) else { return };
    let ep = |host: &str| format!("tcp/{}:7447", lab.host(host).addr);
    let (r1, r2, s) = (ep("router1"), ep("router2"), ep("server"));
    let mut router1 = server_on(&lab, "router1", &["--zenoh-mode", "router", "--zenoh-listen", &r1]);
    let mut router2 =
        server_on(&lab, "router2", &["--zenoh-mode", "router", "--zenoh-listen", &r2, "--zenoh-connect", &r1]);
    let mut server = server_on(&lab, "server", &["--zenoh-mode", "peer", "--zenoh-listen", &s, "--zenoh-connect", &r2]);
    let on_server = format!("{}:50051", lab.host("server").addr);
    let created = load_on(
        &lab,
        "worker",
        &["--server", &on_server, "--sessions", "1", "--workers", "4", "--until-generation", "1"],
        Duration::from_secs(60),
    );
    let (session, _) = session_of(&created);
    let report = load_on(
        &lab,
        "worker",
        &[
            "--transport",
            "zenoh",
            "--zenoh-connect",
            &r1,
            "--session",
            &session,
            "--workers",
            "8",
            "--until-generation",
            "6",
        ],
        Duration::from_secs(90),
    );
    assert_returns_counted(&report, "worker → router 1 → router 2 → server");
    assert!(session_of(&report).1 >= 6, "{report}");
    for (rpc, code, n) in errors(&report) {
        assert!(rpc == "Act (start)" && code == "UNAVAILABLE", "{rpc} failed {n} times with {code}: {report}");
    }
    for p in [&mut server, &mut router2, &mut router1] {
        assert_eq!(p.terminate().code(), Some(0), "{}", p.output());
    }
}

//! Hostile probes of every limit against the real binary, over gRPC and Zenoh: the probe list of
//! `grl-client probe` (`grl_experiments::probe`), each answered with its typed code
//! (`INVALID_ARGUMENT` / `RESOURCE_EXHAUSTED`) and a message naming the field and the limit, and
//! after each one the server still trains a whole episode; at the end the health service still
//! reports SERVING. The server is started with small `limits.max_sessions` and
//! `limits.max_open_episodes` from its config file, so those two limits are reached quickly.
//!
//! The listeners under floods of connections:
//!
//! - `idle_connections_do_not_lock_new_zenoh_clients_out`: 101, then 2000, idle TCP connections
//!   held open to the Zenoh port; a new Zenoh client connects and is answered at its first try, a
//!   worker connected before keeps being answered, and the server closes the idle connections
//!   once their accept timeout passes.
//! - `at_the_open_file_limit_the_grpc_accept_loop_waits_and_recovers`: the binary run with an
//!   open-file limit of 64 (soft = hard) and 100 connections to its gRPC port: it warns once, uses
//!   little CPU while it cannot accept, and serves a new client once the connections close.
//! - `the_server_raises_its_open_file_limit_to_the_hard_limit`: started with soft 256 < hard, its
//!   `/proc/<pid>/limits` shows soft = hard and it logs the raise.

use grl_client::GrlClient;
use grl_client::zenoh::ZenohClient;
use grl_experiments::probe::{ProbeLimits, Wire, code_name, probes, run_probe, still_serves};
use grl_proto::v1 as pb;
use grl_tests::{ServerProcess, bounded, server_binary};
use std::io::Read;
use std::net::TcpStream;
use std::os::unix::process::CommandExt;
use std::process::Command;
use std::time::{Duration, Instant};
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

/// `count` TCP connections to `addr` that send nothing (connected in the kernel; the server may
/// or may not have accepted them yet).
fn idle_connections(addr: &str, count: usize) -> Vec<TcpStream> {
    (0..count)
        .map(|i| TcpStream::connect(addr).unwrap_or_else(|e| panic!("idle connection {i} of {count} to {addr}: {e}")))
        .collect()
}

/// Waits, at most `timeout` per connection, until the server has closed every connection of
/// `idle` (a read sees the end of the stream or a reset); panics naming one that stays open.
fn wait_closed_by_server(idle: Vec<TcpStream>, timeout: Duration) {
    let count = idle.len();
    for (i, mut s) in idle.into_iter().enumerate() {
        s.set_read_timeout(Some(timeout)).unwrap();
        let mut byte = [0u8; 1];
        match s.read(&mut byte) {
            Ok(0) => {}
            Ok(_) => panic!("idle connection {i} of {count}: the server sent data to a node that never said hello"),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                panic!("idle connection {i} of {count} still open {timeout:?} after the flood")
            }
            Err(_) => {} // reset: closed as well
        }
    }
}

/// An `Echo` over `client` (one try, the client's timeout), panicking with `what`.
async fn echo(client: &ZenohClient, what: &str) {
    let r = client.echo(pb::EchoRequest { payload: b"still here".to_vec() }).await;
    assert_eq!(r.unwrap_or_else(|e| panic!("{what}: {e}")).payload, b"still here".to_vec(), "{what}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_do_not_lock_new_zenoh_clients_out() {
    // 2000 connections are 2000 descriptors of this process (and 2000 of the server, which
    // raises its own limit): take what the hard limit allows.
    let _ = grl_server::fdlimit::raise_to_hard();
    let (soft, _) = grl_server::fdlimit::current().unwrap();
    assert!(soft >= 2300, "this test holds 2000 connections; the open-file limit here is {soft} (ulimit -n)");
    let server = ServerProcess::spawn(&["--no-record"]);
    let endpoint = server.zenoh_endpoint().to_string();
    let addr = endpoint.strip_prefix("tcp/").expect("a tcp/ endpoint").to_string();
    bounded("the floods", Duration::from_secs(180), async {
        let worker = server.zenoh().await;
        for count in [101, 2000] {
            let idle = {
                let addr = addr.clone();
                tokio::task::spawn_blocking(move || idle_connections(&addr, count)).await.unwrap()
            };
            // One try, no retry loop: a client that is turned away fails here.
            let newcomer = ZenohClient::connect(std::slice::from_ref(&endpoint))
                .await
                .unwrap_or_else(|e| panic!("with {count} idle connections held, a new client cannot connect: {e}"))
                .with_timeout(Duration::from_secs(10));
            echo(&newcomer, &format!("a new client's Echo with {count} idle connections held")).await;
            echo(&worker, &format!("a connected worker's Echo with {count} idle connections held")).await;
            drop(newcomer);
            // `[zenoh] accept_timeout_ms` (3 s): the server drops the connections that never
            // finished the handshake, which frees their places.
            tokio::task::spawn_blocking(move || wait_closed_by_server(idle, Duration::from_secs(30))).await.unwrap();
        }
        echo(&worker, "the worker after the floods").await;
    })
    .await;
}

/// `cmd` with `RLIMIT_NOFILE` set to `soft` / `hard` in the child, before it runs.
fn with_nofile_limit(mut cmd: Command, soft: libc::rlim_t, hard: libc::rlim_t) -> Command {
    let limit = libc::rlimit { rlim_cur: soft, rlim_max: hard };
    // SAFETY: `setrlimit` is async-signal-safe; the closure touches only its own copy of `limit`.
    unsafe {
        cmd.pre_exec(move || {
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raw const limit) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    cmd
}

/// User + system CPU time of process `pid` so far, in clock ticks (`/proc/<pid>/stat`).
fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command name, which is in parentheses and may hold spaces: the state
    // is field 3, utime and stime fields 14 and 15.
    let after = &stat[stat.rfind(')').expect("a /proc stat line") + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
}

/// Waits, at most `timeout`, until the server's stderr contains `needle`.
fn wait_stderr(server: &ServerProcess, needle: &str, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while !server.stderr().contains(needle) {
        assert!(Instant::now() < deadline, "no '{needle}' on stderr within {timeout:?}\n{}", server.output());
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn at_the_open_file_limit_the_grpc_accept_loop_waits_and_recovers() {
    const LIMIT: u64 = 64;
    const WARNING: &str = "cannot accept connections";
    let mut cmd = with_nofile_limit(Command::new(server_binary()), LIMIT, LIMIT);
    cmd.env("RUST_LOG", "info,zenoh=warn");
    let server = ServerProcess::spawn_command(cmd, &["--no-zenoh", "--no-record"]);
    let addr = server.grpc_addr().to_string();
    // More connections than descriptors: the kernel completes them (the rest wait in the listen
    // backlog), the server accepts until EMFILE.
    let flood = idle_connections(&addr, 100);
    wait_stderr(&server, WARNING, Duration::from_secs(30));

    // While it cannot accept, the listener stays readable; a loop that retries at once spins. A
    // behavioural bound, far above a waiting loop's cost and far below a spinning one's.
    // SAFETY: `sysconf` only reads a constant of the system.
    let ticks_per_second = u64::try_from(unsafe { libc::sysconf(libc::_SC_CLK_TCK) }).unwrap();
    let interval = Duration::from_secs(3);
    let (before, started) = (cpu_ticks(server.pid()), Instant::now());
    std::thread::sleep(interval);
    let (used, elapsed) = (cpu_ticks(server.pid()) - before, started.elapsed());
    let share = used as f64 / ticks_per_second as f64 / elapsed.as_secs_f64();
    eprintln!("at the open-file limit: {used} ticks in {elapsed:?} = {:.1} % of a core", 100.0 * share);
    assert!(
        share < 0.2,
        "the server used {:.0} % of a core while it could not accept\n{}",
        100.0 * share,
        server.output()
    );
    assert_eq!(server.stderr().matches(WARNING).count(), 1, "one warning per episode\n{}", server.output());

    drop(flood);
    wait_stderr(&server, "accepting connections again", Duration::from_secs(30));
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    runtime.block_on(bounded("a gRPC call after the flood", Duration::from_secs(60), async {
        let client = server.grpc().await;
        let r = client.echo(pb::EchoRequest { payload: b"back".to_vec() }).await.expect("Echo after the flood");
        assert_eq!(r.payload, b"back".to_vec());
    }));
}

#[test]
fn the_server_raises_its_open_file_limit_to_the_hard_limit() {
    let (_, hard) = grl_server::fdlimit::current().unwrap();
    let (soft, hard) = (256, hard.min(8192));
    assert!(hard > soft, "the hard open-file limit here ({hard}) leaves nothing to raise to");
    let server = ServerProcess::spawn_command(
        with_nofile_limit(Command::new(server_binary()), soft, hard),
        &["--no-zenoh", "--no-record"],
    );
    let limits = std::fs::read_to_string(format!("/proc/{}/limits", server.pid())).unwrap();
    let line = limits.lines().find(|l| l.starts_with("Max open files")).expect("a Max open files line");
    let values: Vec<&str> = line.trim_start_matches("Max open files").split_whitespace().collect();
    assert_eq!(values[..2], [hard.to_string(), hard.to_string()], "{line}");
    wait_stderr(&server, &format!("open-file limit raised from {soft} to {hard}"), Duration::from_secs(10));
}

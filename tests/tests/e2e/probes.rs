//! Hostile probes of every limit against the real binary, over gRPC and Zenoh: the probe list of
//! `grl probe` (`grl_experiments::probe`), each answered with its typed code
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

/// The peak resident memory of process `pid` since the last [`reset_peak`], in bytes
/// (`/proc/<pid>/status` `VmHWM`).
fn peak_bytes(pid: u32) -> u64 {
    status_kib(pid, "VmHWM:") * 1024
}

/// The resident memory of process `pid` now, in bytes (`VmRSS`).
fn rss_bytes(pid: u32) -> u64 {
    status_kib(pid, "VmRSS:") * 1024
}

fn status_kib(pid: u32, key: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("{key} in {status}"));
    line[key.len()..].trim().trim_end_matches("kB").trim().parse().unwrap()
}

/// Resets the peak of process `pid` to its resident memory now (`clear_refs` 5), and returns it.
fn reset_peak(pid: u32) -> u64 {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
    rss_bytes(pid)
}

/// What a hostile request may raise the server's peak memory by: 8× its size, plus a fixed
/// allowance for what any call moves (allocator arenas of the threads it runs on, buffers).
fn bound(wire: usize) -> u64 {
    8 * wire as u64 + 16 * MIB
}

const MIB: u64 = 1 << 20;

/// Two million empty elements in one repeated field: 4 MB on the wire, hundreds of MiB once
/// prost has decoded them. The server refuses each shape before decoding it, with the field and
/// its limit named, and its peak memory rises by at most 8× the request's size (plus a fixed
/// slack) — over gRPC for `ActBatch`, `Act` (on a session that does not exist: the point limit
/// comes before the lookup) and `CreateSession`, over Zenoh for `ActBatch`, and over gRPC with
/// tokens on for a caller without one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_shapes_cost_at_most_eight_times_their_size() {
    use grl_proto::v1::{self as pb, grl_service_client::GrlServiceClient};
    use prost::Message;
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.toml");
    std::fs::write(&tokens, "[[token]]\nname = \"lab\"\nrole = \"admin\"\ntoken = \"0123456789abcdef0123\"\n").unwrap();
    std::fs::set_permissions(&tokens, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let guarded = ServerProcess::spawn(&["--no-record", "--no-zenoh", "--tokens", tokens.to_str().unwrap()]);
    const N: usize = 2_000_000;
    bounded("the hostile shapes", Duration::from_secs(240), async {
        let connect = |addr: String| async move {
            let channel =
                tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
            GrlServiceClient::new(channel).max_encoding_message_size(usize::MAX).max_decoding_message_size(usize::MAX)
        };
        // Each case on a fresh server (memory that an earlier case freed and the allocator kept
        // would hide a later one's cost), warmed up: the paths the hostile call takes have run.
        let fresh = |args: &'static [&'static str]| async move {
            let server = ServerProcess::spawn(args);
            let mut grpc = connect(server.grpc_addr().to_string()).await;
            let _ = grpc.echo(pb::EchoRequest { payload: vec![1; 1 << 20] }).await;
            (server, grpc)
        };
        let mut anonymous = connect(guarded.grpc_addr().to_string()).await;
        let _ = anonymous.echo(pb::EchoRequest { payload: vec![1; 1 << 20] }).await;
        use grl_client::GrlClient as _;

        let batch = pb::ActBatchRequest { requests: vec![pb::ActRequest::default(); N], returns: vec![] };
        let act = pb::ActRequest {
            session_id: "no-such-session".into(),
            state: vec![pb::ManifoldPoint::default(); N],
            ..Default::default()
        };
        let create = pb::CreateSessionRequest {
            spec: Some(pb::SessionSpec { action_space: vec![pb::ComponentSpec::default(); N], ..Default::default() }),
        };
        let check = |what: &str,
                     pid: u32,
                     before: u64,
                     wire: usize,
                     code: tonic::Code,
                     got: tonic::Code,
                     message: &str,
                     expect: &str| {
            let rise = peak_bytes(pid).saturating_sub(before);
            println!(
                "{what}: {wire} bytes on the wire, peak +{:.1} MiB (bound {:.1} MiB)",
                rise as f64 / MIB as f64,
                bound(wire) as f64 / MIB as f64
            );
            assert_eq!(got, code, "{what}: {message}");
            assert!(message.contains(expect), "{what}: '{message}' should name '{expect}'");
            assert!(rise <= bound(wire), "{what}: the peak rose by {rise} bytes, more than 8 × {wire} + 16 MiB");
        };
        const GRPC: &[&str] = &["--no-record", "--no-zenoh"];
        let (server, mut grpc) = fresh(GRPC).await;
        let pid = server.pid();
        let before = reset_peak(pid);
        let e = grpc.act_batch(batch.clone()).await.unwrap_err();
        check(
            "gRPC ActBatch",
            pid,
            before,
            batch.encoded_len(),
            tonic::Code::InvalidArgument,
            e.code(),
            e.message(),
            &format!("ActBatch items (requests + returns) = {N} exceeds the limit of 4096 (limits.max_batch_items)"),
        );

        let (server, mut grpc) = fresh(GRPC).await;
        let pid = server.pid();
        let before = reset_peak(pid);
        let e = grpc.act(act.clone()).await.unwrap_err();
        check(
            "gRPC Act",
            pid,
            before,
            act.encoded_len(),
            tonic::Code::InvalidArgument,
            e.code(),
            e.message(),
            &format!("state = {N} points exceeds the limit of 64 (limits.max_state_points)"),
        );

        let (server, mut grpc) = fresh(GRPC).await;
        let pid = server.pid();
        let before = reset_peak(pid);
        let e = grpc.create_session(create.clone()).await.unwrap_err();
        check(
            "gRPC CreateSession",
            pid,
            before,
            create.encoded_len(),
            tonic::Code::InvalidArgument,
            e.code(),
            e.message(),
            &format!("spec.action_space needs 1..=64 components, got {N}"),
        );

        let (server, _) = fresh(&["--no-record"]).await;
        let zenoh = server.zenoh().await;
        zenoh.echo(pb::EchoRequest { payload: vec![1; 1 << 20] }).await.unwrap();
        let pid = server.pid();
        let before = reset_peak(pid);
        let e = zenoh.act_batch(batch.clone()).await.unwrap_err();
        let message = e.to_string();
        let code = tonic::Code::from_i32(grl_tests::error_code::<()>(Err(e)) as i32);
        check(
            "Zenoh ActBatch",
            pid,
            before,
            batch.encoded_len(),
            tonic::Code::InvalidArgument,
            code,
            &message,
            "ActBatch items (requests + returns)",
        );

        // Eight at once (on eight connections): within the body budget, refused each before
        // decoding; the peak stays within the 32 MiB budget plus the slack.
        zenoh.echo(pb::EchoRequest { payload: b"after".to_vec() }).await.unwrap();
        let (server, _) = fresh(GRPC).await;
        let pid = server.pid();
        let before = reset_peak(pid);
        let mut eight = tokio::task::JoinSet::new();
        for _ in 0..8 {
            let (addr, batch) = (server.grpc_addr().to_string(), batch.clone());
            eight.spawn(async move { connect(addr).await.act_batch(batch).await.unwrap_err().code() });
        }
        while let Some(code) = eight.join_next().await {
            let code = code.unwrap();
            assert!(matches!(code, tonic::Code::InvalidArgument | tonic::Code::ResourceExhausted), "{code:?}");
        }
        let rise = peak_bytes(pid).saturating_sub(before);
        println!("8 × gRPC ActBatch at once: peak +{:.1} MiB", rise as f64 / MIB as f64);
        assert!(rise <= 32 * MIB + 16 * MIB, "eight hostile batches at once raised the peak by {rise} bytes");

        let pid = guarded.pid();
        let before = reset_peak(pid);
        let e = anonymous.act_batch(batch.clone()).await.unwrap_err();
        check(
            "gRPC ActBatch without a token",
            pid,
            before,
            batch.encoded_len(),
            tonic::Code::Unauthenticated,
            e.code(),
            e.message(),
            "",
        );

        // Both still serve.
        grpc.echo(pb::EchoRequest { payload: b"after".to_vec() }).await.unwrap();
        zenoh.echo(pb::EchoRequest { payload: b"after".to_vec() }).await.unwrap();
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

/// A request body that sends `first` and then nothing, ever (the stream stays open).
struct Stalled(Option<tonic::codegen::Bytes>);

impl http_body::Body for Stalled {
    type Data = tonic::codegen::Bytes;
    type Error = std::convert::Infallible;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        _cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        match self.0.take() {
            Some(b) => std::task::Poll::Ready(Some(Ok(http_body::Frame::data(b)))),
            None => std::task::Poll::Pending,
        }
    }
}

/// 64 streams that each send all but the last byte of a 4 MiB request and then go silent hold at
/// most 64 MiB of the server's memory (the server-wide budget for bodies being received: the
/// streams beyond it are refused `RESOURCE_EXHAUSTED` at once), and every one is answered —
/// those within the budget `DEADLINE_EXCEEDED` once the body timeout has passed. The server
/// serves throughout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_streams_hold_a_bounded_budget_and_time_out() {
    use tonic::codegen::Service as _;
    const STREAMS: usize = 64;
    let server = ServerProcess::spawn(&["--no-record", "--no-zenoh"]);
    let pid = server.pid();
    bounded("the silent streams", Duration::from_secs(180), async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr()))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut client = grl_proto::v1::grl_service_client::GrlServiceClient::new(channel.clone());
        client.echo(grl_proto::v1::EchoRequest { payload: vec![1; 1 << 20] }).await.unwrap();
        let before = reset_peak(pid);
        // A message of 4 MiB − 5 bytes (the default limit, with its 5-byte prefix), all but its
        // last byte sent.
        let len = (4usize << 20) - 5;
        let mut frame = vec![0u8; 5 + len - 1];
        frame[1..5].copy_from_slice(&(len as u32).to_be_bytes());
        let frame = tonic::codegen::Bytes::from(frame);
        let mut answers = tokio::task::JoinSet::new();
        for _ in 0..STREAMS {
            let mut channel = channel.clone();
            let body = tonic::body::Body::new(Stalled(Some(frame.clone())));
            let request = tonic::codegen::http::Request::builder()
                .method("POST")
                .uri(format!("http://{}/grl.v1.GrlService/Echo", server.grpc_addr()))
                .header("content-type", "application/grpc")
                .header("te", "trailers")
                .body(body)
                .unwrap();
            std::future::poll_fn(|cx| channel.poll_ready(cx)).await.unwrap();
            let call = channel.call(request);
            answers.spawn(async move {
                let response = call.await.unwrap();
                let code = response.headers().get("grpc-status").map(|v| v.to_str().unwrap().to_string());
                let message = response.headers().get("grpc-message").map(|v| v.to_str().unwrap().to_string());
                (code, message)
            });
        }
        // Let the streams send what the server takes: until its memory stops growing.
        let mut last = rss_bytes(pid);
        let mut steady = 0;
        while steady < 8 {
            tokio::time::sleep(Duration::from_millis(250)).await;
            let now = rss_bytes(pid);
            steady = if now.abs_diff(last) < MIB { steady + 1 } else { 0 };
            last = now;
        }
        let rise = peak_bytes(pid).saturating_sub(before);
        println!("{STREAMS} silent streams: peak +{:.1} MiB", rise as f64 / MIB as f64);
        assert!(rise <= 64 * MIB, "{STREAMS} silent streams raised the peak by {rise} bytes, more than 64 MiB");
        // Meanwhile small calls go through (on a new connection: they draw from their own budget).
        let second = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr()))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut other = grl_proto::v1::grl_service_client::GrlServiceClient::new(second);
        other.echo(grl_proto::v1::EchoRequest { payload: b"still here".to_vec() }).await.unwrap();
        // Every stream is answered: refused from the budget, or timed out.
        let (mut refused, mut timed_out) = (0, 0);
        while let Some(answer) = answers.join_next().await {
            let (code, message) = answer.unwrap();
            match code.as_deref() {
                Some("8") => refused += 1,
                Some("4") => timed_out += 1,
                other => panic!("a silent stream was answered {other:?} {message:?}"),
            }
        }
        println!("{refused} refused (RESOURCE_EXHAUSTED), {timed_out} timed out (DEADLINE_EXCEEDED)");
        assert!(refused > 0 && timed_out > 0, "{refused} refused, {timed_out} timed out");
        assert!(peak_bytes(pid).saturating_sub(before) <= 64 * MIB);
        other.echo(grl_proto::v1::EchoRequest { payload: b"after".to_vec() }).await.unwrap();
    })
    .await;
}

//! Hosts behind a long, lossy link (`grl_tests::wan::WanLink`: user-space delay and loss on
//! every frame between two bridges of a `grl_tests::netns::Lab`), and a Zenoh router that
//! restarts. Real binaries on each host; skipped with a message where namespaces or TAP devices
//! cannot be made (not root).
//!
//! - `the_link_adds_twice_its_delay_to_every_round_trip` and
//!   `the_link_drops_the_configured_fraction_of_packets`: the impairment itself, measured with
//!   TCP and UDP sockets made inside the hosts' namespaces.
//! - `training_across_a_100_ms_lossy_link_loses_nothing_and_counts_nothing_twice`: workers on two
//!   hosts behind a 100 ms round trip with 1 % loss train over gRPC and Zenoh to the target
//!   generation; exactly the acknowledged returns are counted, every acknowledged call is in the
//!   recording, and no call failed (TCP rode out the loss).
//! - `training_through_a_restarted_router_completes_with_bounded_retries`: the Zenoh router
//!   between a worker and the server is SIGKILLed mid-run and restarted on the same address; the
//!   worker (with `--tries`) and the server reconnect and training completes with both
//!   invariants intact.
//! - `act_throughput_across_a_5_ms_link` (ignored: a benchmark, run explicitly): the table of
//!   docs/deployment.md.

use super::multihost::{assert_returns_counted, errors, finish, lab, load_on, server_with_lease, session_of};
use grl_tests::netns::{Lab, LabError};
use grl_tests::wan::{Impairment, WanLink, run_in};
use grl_tests::{ChildProcess, grl_binary, run_with_timeout};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

/// The link, or `None` (and a message) where TAP devices cannot be made.
fn wan(lab: &Lab, far: &[&str], impairment: Impairment) -> Option<WanLink> {
    match WanLink::split(lab, far, impairment) {
        Ok(link) => Some(link),
        Err(LabError::Unavailable(why)) => {
            eprintln!("SKIPPED (the WAN link needs TAP devices): {why}");
            None
        }
        Err(e) => panic!("cannot build the WAN link: {e}"),
    }
}

#[test]
fn the_link_adds_twice_its_delay_to_every_round_trip() {
    let Some(lab) = lab(&["near", "far"]) else { return };
    let delay = Duration::from_millis(20);
    let Some(link) = wan(&lab, &["far"], Impairment { delay, jitter: Duration::ZERO, loss: 0.0, seed: 1 }) else {
        return;
    };
    let (near, far) = (lab.host("near").clone(), lab.host("far").clone());
    let listener = run_in(&far.namespace, || TcpListener::bind((far.addr, 0))).unwrap().expect("listen on far");
    let port = listener.local_addr().unwrap().port();
    let echo = std::thread::spawn(move || -> std::io::Result<()> {
        let (mut s, _) = listener.accept()?;
        s.set_nodelay(true)?;
        let mut b = [0u8; 1];
        while s.read(&mut b)? == 1 {
            s.write_all(&b)?;
        }
        Ok(())
    });
    let started = Instant::now();
    let mut stream =
        run_in(&near.namespace, || TcpStream::connect_timeout(&(far.addr, port).into(), Duration::from_secs(10)))
            .unwrap()
            .expect("connect across the link");
    let connect = started.elapsed();
    stream.set_nodelay(true).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut rtts = Vec::new();
    for i in 0..10u8 {
        let t = Instant::now();
        stream.write_all(&[i]).unwrap();
        let mut b = [0u8; 1];
        stream.read_exact(&mut b).unwrap();
        assert_eq!(b[0], i, "the echo answers what was sent");
        rtts.push(t.elapsed());
    }
    drop(stream);
    echo.join().unwrap().expect("the echo server");
    rtts.sort();
    // Each direction holds every frame for at least `delay`: no exchange can be faster than
    // 2·delay (the connect also waits for ARP across the link).
    assert!(connect >= 2 * delay, "connected in {connect:?}, under 2 × {delay:?}");
    assert!(rtts[0] >= 2 * delay, "a round trip took {:?}, under 2 × {delay:?}: {rtts:?}", rtts[0]);
    let stats = link.stats();
    for (d, s) in stats.iter().enumerate() {
        assert!(s.frames > 10 && s.lost == 0 && s.overflowed == 0, "direction {d}: {s:?}");
    }
    eprintln!(
        "link of 2 × {delay:?}: connect {connect:?}, round trip min {:?} median {:?} max {:?}; {stats:?}",
        rtts[0], rtts[5], rtts[9]
    );
}

#[test]
fn the_link_drops_the_configured_fraction_of_packets() {
    let Some(lab) = lab(&["near", "far"]) else { return };
    let loss = 0.05;
    let Some(link) =
        wan(&lab, &["far"], Impairment { delay: Duration::from_millis(2), jitter: Duration::ZERO, loss, seed: 7 })
    else {
        return;
    };
    let (near, far) = (lab.host("near").clone(), lab.host("far").clone());
    let receiver = run_in(&far.namespace, || UdpSocket::bind((far.addr, 0))).unwrap().expect("bind on far");
    let to = receiver.local_addr().unwrap();
    let sender = run_in(&near.namespace, || UdpSocket::bind((near.addr, 0))).unwrap().expect("bind on near");
    sender.connect(to).unwrap();
    const PROBES: u32 = 4000;
    const WARMUP: u32 = u32::MAX;
    receiver.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
    let (seen_tx, seen_rx) = std::sync::mpsc::channel::<u32>();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reader = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            loop {
                match receiver.recv(&mut buf) {
                    Ok(n) if n >= 4 => {
                        let _ = seen_tx.send(u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]));
                    }
                    Ok(_) => {}
                    Err(_) if stop.load(std::sync::atomic::Ordering::Relaxed) => return,
                    Err(_) => {}
                }
            }
        })
    };
    // Resolve the far host's address first (ARP crosses the lossy link too): warm-up datagrams
    // until one arrives.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        sender.send(&WARMUP.to_le_bytes()).unwrap();
        if seen_rx.recv_timeout(Duration::from_millis(50)) == Ok(WARMUP) {
            break;
        }
        assert!(Instant::now() < deadline, "no warm-up datagram crossed the link in 10 s: {:?}", link.stats());
    }
    let mut payload = [0u8; 32];
    for seq in 0..PROBES {
        payload[..4].copy_from_slice(&seq.to_le_bytes());
        sender.send(&payload).unwrap();
        if seq % 20 == 19 {
            // Paced (about 20 000 datagrams/s), so that no socket buffer overflows.
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    reader.join().unwrap();
    let mut received = vec![0u32; PROBES as usize];
    for seq in seen_rx.try_iter().filter(|s| *s < PROBES) {
        received[seq as usize] += 1;
    }
    assert!(received.iter().all(|n| *n <= 1), "a datagram arrived twice");
    let lost = received.iter().filter(|n| **n == 0).count() as f64;
    // Binomial(PROBES, loss): mean N·p = 200, σ = √(N·p·(1−p)) ≈ 13.8; ±5σ fails a correct link
    // with probability below 10⁻⁶.
    let (mean, sigma) = (f64::from(PROBES) * loss, (f64::from(PROBES) * loss * (1.0 - loss)).sqrt());
    let stats = link.stats();
    eprintln!(
        "{lost} of {PROBES} datagrams lost ({:.2} %, configured {:.0} %, 5σ band {:.0}..={:.0}); link {stats:?}",
        100.0 * lost / f64::from(PROBES),
        100.0 * loss,
        mean - 5.0 * sigma,
        mean + 5.0 * sigma
    );
    assert!((lost - mean).abs() <= 5.0 * sigma, "{lost} lost, expected {mean} ± 5 × {sigma:.1}");
    // Every probe lost was dropped by the link (which also counts warm-ups, ARP and IPv6 frames),
    // not by a full queue or socket buffer.
    assert!(stats[0].lost as f64 >= lost && stats[0].overflowed == 0, "{stats:?}");
}

#[test]
fn training_across_a_100_ms_lossy_link_loses_nothing_and_counts_nothing_twice() {
    let Some(lab) = lab(&["server", "worker1", "worker2"]) else { return };
    let impairment = Impairment::rtt(Duration::from_millis(100)).with_loss(0.01);
    let Some(link) = wan(&lab, &["worker1", "worker2"], Impairment { seed: 3, ..impairment }) else { return };
    let endpoint = format!("tcp/{}:7447", lab.host("server").addr);
    // A lease far above an episode's duration even with retransmissions, so no episode expires.
    let mut server = server_with_lease(&lab, "server", "10", &["--zenoh-mode", "router", "--zenoh-listen", &endpoint]);
    let grpc = format!("{}:50051", lab.host("server").addr);
    let recording = server.record_dir().display().to_string();
    let common = format!(
        "--sessions 1 --learner cmaes --workers 12 --until-generation 4 --duration 60 --recording {recording} \
         --recording-wait 15"
    );
    let spawn = |host: &str, transport: &[&str]| {
        let args: Vec<&str> = transport.iter().copied().chain(common.split_whitespace()).collect();
        let mut cmd = lab.command(host, &grl_binary());
        cmd.arg("load").args(&args).arg("--json").env("RUST_LOG", "warn");
        (ChildProcess::start(cmd, None), format!("{args:?}"))
    };
    let started = Instant::now();
    let (mut w1, a1) = spawn("worker1", &["--server", &grpc]);
    let (mut w2, a2) = spawn("worker2", &["--transport", "zenoh", "--zenoh-connect", &endpoint]);
    let r1 = finish(&mut w1, "worker1", &a1, Duration::from_secs(120));
    let r2 = finish(&mut w2, "worker2", &a2, Duration::from_secs(120));
    let stats = link.stats();
    for (report, what) in [(&r1, "gRPC across the link"), (&r2, "Zenoh across the link")] {
        assert_returns_counted(report, what);
        let returns = &report["returns_invariant"];
        assert_eq!(returns["counted"], returns["acknowledged"], "{what}: counted ≠ acknowledged: {report}");
        assert_eq!(report["recording_invariant"]["ok"], true, "{what}: {report}");
        let (_, generation) = session_of(report);
        assert!(generation >= 4, "{what}: the session reached generation {generation}, not 4: {report}");
        for (rpc, code, n) in errors(report) {
            assert!(rpc == "Act (start)" && code == "UNAVAILABLE", "{what}: {rpc} failed {n} times with {code}");
        }
        let p50 = report["rpcs"]["Act (step)"]["p50_us"].as_f64().unwrap();
        assert!(p50 >= 100_000.0, "{what}: a step's median round trip {p50} µs, under the link's 100 ms");
    }
    assert!(stats[0].lost + stats[1].lost > 0, "the link dropped nothing: {stats:?}");
    eprintln!(
        "two sessions trained across 100 ms / 1 % in {:?}: gRPC {} returns, Zenoh {} returns; link {stats:?}",
        started.elapsed(),
        r1["returns_invariant"]["acknowledged"],
        r2["returns_invariant"]["acknowledged"]
    );
    drop(link);
    assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
}

#[test]
fn training_through_a_restarted_router_completes_with_bounded_retries() {
    let Some(lab) = lab(&["router", "server", "worker"]) else { return };
    let router_ep = format!("tcp/{}:7447", lab.host("router").addr);
    let server_ep = format!("tcp/{}:7447", lab.host("server").addr);
    let router_args = ["--zenoh-mode", "router", "--zenoh-listen", router_ep.as_str()];
    let mut router = server_with_lease(&lab, "router", "2", &router_args);
    let mut server = server_with_lease(
        &lab,
        "server",
        "2",
        &["--zenoh-mode", "peer", "--zenoh-listen", &server_ep, "--zenoh-connect", &router_ep],
    );
    // The session lives on the server (created over gRPC, directly); the worker reaches it only
    // through the router.
    let grpc = format!("{}:50051", lab.host("server").addr);
    let created = load_on(
        &lab,
        "worker",
        &["--server", &grpc, "--sessions", "1", "--learner", "cmaes", "--workers", "4", "--until-generation", "1"],
        Duration::from_secs(60),
    );
    let (session, _) = session_of(&created);
    let recording = server.record_dir().display().to_string();
    // 20 ms per step: 40 generations take several seconds, far more than the 1.5 s before the
    // router dies; reaching them proves training went on through the restarted router.
    let args: Vec<String> = format!(
        "--transport zenoh --zenoh-connect {router_ep} --session {session} --workers 8 --think-ms 20 \
         --until-generation 40 --duration 100 --tries 11 --recording {recording}"
    )
    .split_whitespace()
    .map(String::from)
    .collect();
    let mut cmd = lab.command("worker", &grl_binary());
    cmd.arg("load").args(&args).arg("--json").env("RUST_LOG", "warn,grl_client::retry=debug");
    let mut worker = ChildProcess::start(cmd, None);
    std::thread::sleep(Duration::from_millis(1500));
    router.kill_hard();
    std::thread::sleep(Duration::from_secs(1));
    let restarted = Instant::now();
    router = server_with_lease(&lab, "router", "2", &router_args);
    let report = finish(&mut worker, "worker", &format!("{args:?}"), Duration::from_secs(150));
    assert_returns_counted(&report, "through the restarted router");
    assert_eq!(report["recording_invariant"]["ok"], true, "{report}");
    let (_, generation) = session_of(&report);
    assert!(generation >= 40, "the session reached generation {generation}, not 40: {report}");
    // Retries after `UNAVAILABLE` (every candidate in flight) are routine; those after a
    // transport error are the router's absence.
    let stderr = worker.stderr();
    let retried = stderr.lines().filter(|l| l.contains("retrying") && l.contains("transport:")).count();
    assert!(retried > 0, "no call was retried after a transport error while the router was down:\n{stderr}");
    eprintln!(
        "router restarted; training done {:?} later; {retried} retries after transport errors; failed calls {:?}; returns {}",
        restarted.elapsed(),
        errors(&report),
        report["returns_invariant"]
    );
    for p in [&mut server, &mut router] {
        assert_eq!(p.terminate().code(), Some(0), "{}", p.output());
    }
}

/// The benchmark of docs/deployment.md ("Across a link with delay"): `grl bench
/// --scaling 1,8,64` from one host to a server on another, first on the plain lab network,
/// then with 5 ms added to every round trip. `GRL_BENCH_SECONDS` sets the seconds per row
/// (default 5).
#[test]
#[ignore = "a benchmark of about five minutes; run explicitly (docs/deployment.md)"]
fn act_throughput_across_a_5_ms_link() {
    let Some(lab) = lab(&["server", "worker"]) else { return };
    let endpoint = format!("tcp/{}:7447", lab.host("server").addr);
    let mut server = server_with_lease(
        &lab,
        "server",
        "30",
        &["--zenoh-mode", "router", "--zenoh-listen", &endpoint, "--no-record"],
    );
    let grpc = format!("{}:50051", lab.host("server").addr);
    let seconds = std::env::var("GRL_BENCH_SECONDS").unwrap_or_else(|_| "5".into());
    let bench = || {
        let mut cmd = lab.command("worker", &grl_binary());
        cmd.args(["bench", "--scaling", "1,8,64", "--batch", "16", "--seconds", &seconds])
            .args(["--grpc", &grpc, "--zenoh", &endpoint])
            .env("RUST_LOG", "warn");
        let out = run_with_timeout(cmd, Duration::from_secs(900));
        assert!(out.status.success(), "grl bench failed:\n{}\n{}", out.stdout, out.stderr);
        out.stdout
    };
    let direct = bench();
    println!("\nno added delay (veth + bridge):\n{direct}");
    let Some(link) = wan(&lab, &["worker"], Impairment::rtt(Duration::from_millis(5))) else { return };
    let delayed = bench();
    println!("\n5 ms added round trip (user-space link):\n{delayed}\nlink {:?}", link.stats());
    drop(link);
    assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
}

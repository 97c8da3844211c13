//! The robot bridge as a black box: real `grl-server`, `tm-emulator` and `grl-robot-bridge`
//! binaries on loopback; the camera, the server and the robot are taken away mid-run and come
//! back, and the bridge must stop the motion, report nothing for the abandoned episodes, and
//! finish its training with exactly the returns it acknowledged.

use grl_client::GrlClient;
use grl_proto::v1 as pb;
use grl_tests::{ChildProcess, ServerProcess, bounded, bridge_binary, emulator_binary, free_port};
use std::path::Path;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(60);
const EPISODE: &str = "episode: return";
const ABANDONED: &str = "episode abandoned";

struct Ports {
    listen_node: u16,
    slave: u16,
    zenoh: u16,
}

/// The realtime clock ×8 with a 100 Hz camera without latency: quick episodes with time to
/// break things in between.
const REALTIME: &[&str] = &["--time-scale", "8", "--camera-rate", "100", "--camera-latency", "0"];

/// A `tm-emulator` on `ports`, with `clock` (and camera) flags, once it is ready.
fn emulator(ports: &Ports, dir: &Path, clock: &[&str]) -> ChildProcess {
    let mut args: Vec<String> = vec![
        "--listen-node".into(),
        format!("127.0.0.1:{}", ports.listen_node),
        "--ethernet-slave".into(),
        format!("127.0.0.1:{}", ports.slave),
        "--zenoh-listen".into(),
        format!("tcp/127.0.0.1:{}", ports.zenoh),
    ];
    args.extend(clock.iter().map(ToString::to_string));
    let mut emu = ChildProcess::spawn(&emulator_binary(), &args, dir);
    emu.wait_count("tm-emulator ready", 1, WAIT);
    emu
}

/// Asks the emulator's control queryable `op` with `payload`.
async fn control(zenoh_port: u16, op: &str, payload: &str) {
    let config = grl_client::zenoh::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).expect("config");
    let session = zenoh::open(config).await.expect("zenoh session to the emulator");
    let replies = session
        .get(format!("grl/robot/tm5/emulator/{op}"))
        .payload(payload.to_string())
        .timeout(Duration::from_secs(5))
        .await
        .expect("control query");
    let reply = bounded("control reply", Duration::from_secs(10), replies.recv_async()).await.expect("a reply");
    assert!(reply.result().is_ok(), "control {op} {payload} refused");
    let _ = session.close().await;
}

#[test]
fn the_bridge_stops_abandons_and_recovers_when_camera_server_or_robot_is_lost() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let grpc_port = free_port();
    let grpc = format!("127.0.0.1:{grpc_port}");
    let mut server = ServerProcess::spawn(&["--grpc-listen", &grpc, "--no-zenoh", "--no-record", "--lease", "2"]);
    let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
    let mut emu = emulator(&ports, dir.path(), REALTIME);

    let config = format!(
        "[robot]\nlisten_node = \"127.0.0.1:{}\"\nethernet_slave = \"127.0.0.1:{}\"\nreply_timeout_s = 1.0\n\
         move_timeout_s = 5.0\n[server]\ngrpc = \"{grpc}\"\n[camera]\nzenoh = [\"tcp/127.0.0.1:{}\"]\nsettle_s = 0.02\n\
         timeout_s = 0.5\n[task]\nsteps = 4\n[learner]\nrollouts_per_generation = 5\n[record]\nsteps = \"steps.jsonl\"\n",
        ports.listen_node, ports.slave, ports.zenoh
    );
    let config_path = dir.path().join("bridge.toml");
    std::fs::write(&config_path, config).expect("write the config");
    let episodes = 20;
    let args =
        vec!["--config".to_string(), config_path.display().to_string(), "--episodes".into(), episodes.to_string()];
    let mut bridge = ChildProcess::spawn(&bridge_binary(), &args, dir.path());
    bridge.wait_count(EPISODE, 3, WAIT);

    // 1. The camera stops: the episode is abandoned, the motion stopped, and training resumes
    //    when it is back.
    rt.block_on(control(ports.zenoh, "camera", "off"));
    bridge.wait_count(ABANDONED, 1, WAIT);
    assert!(bridge.stderr().contains("camera"), "the abandon names the camera\n{}", bridge.output());
    emu.wait_count("script StopAndClearBuffer() received", 1, WAIT);
    let done = bridge.count(EPISODE);
    rt.block_on(control(ports.zenoh, "camera", "on"));
    bridge.wait_count(EPISODE, done + 2, WAIT);

    // 2. The server goes away (SIGTERM: its final checkpoint holds every acknowledged return)
    //    and comes back on the same port, resuming.
    let checkpoint = dir.path().join("checkpoint.json");
    server.terminate();
    std::fs::copy(server.default_checkpoint(), &checkpoint).expect("the server's checkpoint");
    drop(server);
    bridge.wait_count(ABANDONED, 2, WAIT);
    // The emulator's log line may come a moment after the bridge's (two processes).
    emu.wait_count("script StopAndClearBuffer() received", 2, WAIT);
    let resume = checkpoint.display().to_string();
    let server = ServerProcess::spawn(&[
        "--grpc-listen",
        &grpc,
        "--no-zenoh",
        "--no-record",
        "--lease",
        "2",
        "--resume",
        &resume,
    ]);
    let done = bridge.count(EPISODE);
    bridge.wait_count(EPISODE, done + 2, WAIT);

    // 3. The robot goes away (the controller dies) and comes back on the same ports.
    emu.kill_hard();
    bridge.wait_count(ABANDONED, 3, WAIT);
    let emu2 = emulator(&ports, dir.path(), REALTIME);
    let done = bridge.count(EPISODE);
    bridge.wait_count(EPISODE, done + 2, WAIT);

    // The run completes with every episode it was asked for.
    let status = bridge.wait_timeout(Duration::from_secs(180)).expect("the bridge finishes");
    assert!(status.success(), "bridge exit {status}\n{}", bridge.output());
    assert_eq!(bridge.count(EPISODE), episodes, "completed episodes\n{}", bridge.output());

    // Nothing false was reported: the server holds exactly the acknowledged returns (once the
    // abandoned episodes' leases have expired). An abandon racing a report's acknowledgement
    // (the server counted it, the answer was lost with the connection) would show as one more.
    std::thread::sleep(Duration::from_secs(3));
    let info = rt.block_on(async {
        let client = server.grpc().await;
        let sessions = client.list_sessions(pb::ListSessionsRequest {}).await.expect("list sessions").sessions;
        assert_eq!(sessions.len(), 1, "one session");
        sessions.into_iter().next().expect("one")
    });
    let s = info.status.expect("status");
    let reported = s.generation * u64::from(s.generation_size) + u64::from(s.generation_size - s.pending)
        - u64::from(info.open_episodes);
    assert!(
        reported == episodes as u64 || reported == episodes as u64 + 1,
        "the server counted {reported} returns, the bridge acknowledged {episodes} (status {s:?}, open {})",
        info.open_episodes
    );
    drop(emu2);
}

#[test]
fn ctrl_c_stops_the_motion_and_leaves_the_listen_node() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record"]);
    let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
    let mut emu = emulator(&ports, dir.path(), REALTIME);
    let config = format!(
        "[robot]\nlisten_node = \"127.0.0.1:{}\"\nethernet_slave = \"127.0.0.1:{}\"\n[server]\ngrpc = \"{}\"\n\
         [camera]\nzenoh = [\"tcp/127.0.0.1:{}\"]\nsettle_s = 0.02\n",
        ports.listen_node,
        ports.slave,
        server.grpc_addr(),
        ports.zenoh
    );
    let config_path = dir.path().join("bridge.toml");
    std::fs::write(&config_path, config).expect("write the config");
    let args = vec!["--config".to_string(), config_path.display().to_string(), "--episodes".into(), "1000".into()];
    let mut bridge = ChildProcess::spawn(&bridge_binary(), &args, dir.path());
    bridge.wait_count(EPISODE, 2, WAIT);
    bridge.signal("INT");
    let status = bridge.wait_timeout(Duration::from_secs(30)).expect("the bridge exits after Ctrl-C");
    assert_eq!(status.code(), Some(130), "exit code after Ctrl-C\n{}", bridge.output());
    emu.wait_count("script StopAndClearBuffer() received", 1, WAIT);
    emu.wait_count("script ScriptExit() received", 1, WAIT);
    // The emulator's flow left the Listen node.
    let state = rt.block_on(async {
        let config = grl_client::zenoh::client_config(&[format!("tcp/127.0.0.1:{}", ports.zenoh)]).expect("config");
        let session = zenoh::open(config).await.expect("zenoh");
        let replies = session.get("grl/robot/tm5/emulator/state").timeout(Duration::from_secs(5)).await.expect("query");
        let reply = bounded("state", Duration::from_secs(10), replies.recv_async()).await.expect("a reply");
        let bytes = reply.result().expect("state").payload().to_bytes().into_owned();
        serde_json::from_slice::<serde_json::Value>(&bytes).expect("JSON state")
    });
    assert_eq!(state["listen_active"], serde_json::Value::Bool(false), "state {state}");
    assert_eq!(state["moving"], serde_json::Value::Bool(false), "state {state}");
    // Nothing was reported for the interrupted episode: completed episodes = returns received.
    let info = rt.block_on(async {
        let client = server.grpc().await;
        client
            .list_sessions(pb::ListSessionsRequest {})
            .await
            .expect("list")
            .sessions
            .into_iter()
            .next()
            .expect("one session")
    });
    let s = info.status.expect("status");
    let reported = s.generation * u64::from(s.generation_size) + u64::from(s.generation_size - s.pending)
        - u64::from(info.open_episodes);
    let completed = bridge.count(EPISODE) as u64;
    assert!(
        reported == completed || reported == completed + 1,
        "server counted {reported}, bridge completed {completed}"
    );
}

/// `greedy policy <when>: success S %, mean return R over N episodes` → (S, R).
fn greedy_line(out: &str, when: &str) -> (f64, f64) {
    let prefix = format!("greedy policy {when}: success ");
    let line =
        out.lines().find_map(|l| l.strip_prefix(&prefix)).unwrap_or_else(|| panic!("no '{prefix}' line in\n{out}"));
    let (success, rest) = line.split_once(" %, mean return ").expect("the summary format");
    let ret = rest.split_whitespace().next().expect("a return");
    (success.parse().expect("success %"), ret.parse().expect("a mean return"))
}

#[test]
fn power_learns_ball_in_a_hole_through_the_real_binaries_over_5_seeds() {
    let dir = tempfile::tempdir().expect("temp dir");
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record"]);
    let seeds = 0..5u64;
    // Five robots at once: each seed its own emulator (lockstep clock: deterministic) and bridge.
    let mut runs = Vec::new();
    for seed in seeds.clone() {
        let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
        let seed_flag = seed.to_string();
        let emu = emulator(&ports, dir.path(), &["--clock", "lockstep", "--camera-rate", "200", "--seed", &seed_flag]);
        let config = format!(
            "[robot]\nlisten_node = \"127.0.0.1:{}\"\nethernet_slave = \"127.0.0.1:{}\"\n[server]\ngrpc = \"{}\"\n\
             [camera]\nzenoh = [\"tcp/127.0.0.1:{}\"]\nsettle_s = 0.0\n[learner]\nalgorithm = \"power\"\nseed = {seed}\n",
            ports.listen_node,
            ports.slave,
            server.grpc_addr(),
            ports.zenoh
        );
        let path = dir.path().join(format!("bridge-{seed}.toml"));
        std::fs::write(&path, config).expect("write the config");
        let args = vec![
            "--config".to_string(),
            path.display().to_string(),
            "--episodes".into(),
            "300".into(),
            "--evaluate".into(),
            "2".into(),
        ];
        let bridge = ChildProcess::spawn(&bridge_binary(), &args, dir.path());
        runs.push((emu, bridge));
    }
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for (_emu, bridge) in &mut runs {
        let status = bridge.wait_timeout(Duration::from_secs(300)).expect("the bridge finishes");
        assert!(status.success(), "bridge exit {status}\n{}", bridge.output());
        before.push(greedy_line(&bridge.stdout(), "before training"));
        after.push(greedy_line(&bridge.stdout(), "after training"));
    }
    let mean = |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| v.iter().map(f).sum::<f64>() / v.len() as f64;
    let (s0, r0) = (mean(&before, |x| x.0), mean(&before, |x| x.1));
    let (s1, r1) = (mean(&after, |x| x.0), mean(&after, |x| x.1));
    eprintln!("greedy over 5 seeds: success {s0:.0} % → {s1:.0} %, return {r0:.3} → {r1:.3}");
    assert!(s1 >= s0 + 40.0, "success {s0} % → {s1} % (before {before:?}, after {after:?})");
    assert!(r1 >= r0 + 0.3, "mean return {r0} → {r1} (before {before:?}, after {after:?})");
}

// ---------------------------------------------------------------------------------------------
// The ROS 2 arm backend: `tm-emulator --ros2` is a ROS 2 arm (targets as PoseStamped, the pose
// on /tf) over Zenoh with rmw_zenoh's keys; the bridge's ROS 2 session connects to its peer on
// an ephemeral loopback port.

/// The bridge configuration of the ROS 2 backend against the emulator on `ports`.
fn ros2_config(ports: &Ports, grpc: &str, extra: &str) -> String {
    format!(
        "[robot]\nbackend = \"ros2\"\nmove_timeout_s = 5.0\n[server]\ngrpc = \"{grpc}\"\n\
         [camera]\nzenoh = [\"tcp/127.0.0.1:{z}\"]\nsettle_s = 0.02\n\
         [ros2]\nzenoh = [\"tcp/127.0.0.1:{z}\"]\ndomain_id = 5\nstale_s = 0.5\n{extra}",
        z = ports.zenoh
    )
}

const ROS2_ARM: &[&str] = &["--ros2", "--ros2-domain-id", "5"];

fn with_ros2<'a>(clock: &[&'a str]) -> Vec<&'a str> {
    let mut args = clock.to_vec();
    args.extend_from_slice(ROS2_ARM);
    args
}

#[test]
fn power_learns_ball_in_a_hole_on_the_ros2_arm_simulator() {
    let dir = tempfile::tempdir().expect("temp dir");
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record"]);
    let mut runs = Vec::new();
    for seed in 0..3u64 {
        let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
        let seed_flag = seed.to_string();
        let emu = emulator(
            &ports,
            dir.path(),
            &with_ros2(&["--clock", "lockstep", "--camera-rate", "200", "--seed", &seed_flag]),
        );
        let config = ros2_config(
            &ports,
            server.grpc_addr(),
            &format!("[learner]\nalgorithm = \"power\"\nseed = {seed}\n[record]\nsteps = \"\"\n"),
        )
        .replace("settle_s = 0.02", "settle_s = 0.0");
        let path = dir.path().join(format!("bridge-ros2-{seed}.toml"));
        std::fs::write(&path, config).expect("write the config");
        let args = vec![
            "--config".to_string(),
            path.display().to_string(),
            "--episodes".into(),
            "300".into(),
            "--evaluate".into(),
            "2".into(),
        ];
        runs.push((emu, ChildProcess::spawn(&bridge_binary(), &args, dir.path())));
    }
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for (_emu, bridge) in &mut runs {
        let status = bridge.wait_timeout(Duration::from_secs(400)).expect("the bridge finishes");
        assert!(status.success(), "bridge exit {status}\n{}", bridge.output());
        assert!(bridge.stderr().contains("ROS 2 arm backend"), "{}", bridge.output());
        before.push(greedy_line(&bridge.stdout(), "before training"));
        after.push(greedy_line(&bridge.stdout(), "after training"));
    }
    let mean = |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| v.iter().map(f).sum::<f64>() / v.len() as f64;
    let (s0, r0) = (mean(&before, |x| x.0), mean(&before, |x| x.1));
    let (s1, r1) = (mean(&after, |x| x.0), mean(&after, |x| x.1));
    eprintln!("ROS 2 arm, greedy over 3 seeds: success {s0:.0} % → {s1:.0} %, return {r0:.3} → {r1:.3}");
    assert!(s1 >= s0 + 40.0, "success {s0} % → {s1} % (before {before:?}, after {after:?})");
    assert!(r1 >= r0 + 0.3, "mean return {r0} → {r1} (before {before:?}, after {after:?})");
}

#[test]
fn the_ros2_backend_abandons_and_recovers_when_the_pose_goes_stale_or_the_arm_dies() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record", "--lease", "2"]);
    let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
    let mut emu = emulator(&ports, dir.path(), &with_ros2(REALTIME));
    let config = ros2_config(&ports, server.grpc_addr(), "[task]\nsteps = 4\n[learner]\nrollouts_per_generation = 5\n");
    let config_path = dir.path().join("bridge.toml");
    std::fs::write(&config_path, config).expect("write the config");
    let episodes = 12;
    let args =
        vec!["--config".to_string(), config_path.display().to_string(), "--episodes".into(), episodes.to_string()];
    let mut bridge = ChildProcess::spawn(&bridge_binary(), &args, dir.path());
    bridge.wait_count(EPISODE, 2, WAIT);

    // 1. The pose goes stale (the arm stops reporting it): abandoned as a lost arm, then resumed.
    rt.block_on(control(ports.zenoh, "feedback", "off"));
    bridge.wait_count(ABANDONED, 1, WAIT);
    assert!(bridge.stderr().contains("no pose reading"), "the abandon names the stale pose\n{}", bridge.output());
    let done = bridge.count(EPISODE);
    rt.block_on(control(ports.zenoh, "feedback", "on"));
    bridge.wait_count(EPISODE, done + 2, WAIT);

    // 2. The arm dies and comes back (a fresh simulator on the same ports).
    emu.kill_hard();
    bridge.wait_count(ABANDONED, 2, WAIT);
    let emu2 = emulator(&ports, dir.path(), &with_ros2(REALTIME));
    let done = bridge.count(EPISODE);
    bridge.wait_count(EPISODE, done + 2, WAIT);

    let status = bridge.wait_timeout(Duration::from_secs(180)).expect("the bridge finishes");
    assert!(status.success(), "bridge exit {status}\n{}", bridge.output());
    assert_eq!(bridge.count(EPISODE), episodes, "completed episodes\n{}", bridge.output());
    std::thread::sleep(Duration::from_secs(3));
    let info = rt.block_on(async {
        let client = server.grpc().await;
        client.list_sessions(pb::ListSessionsRequest {}).await.expect("list").sessions.into_iter().next().expect("one")
    });
    let s = info.status.expect("status");
    let reported = s.generation * u64::from(s.generation_size) + u64::from(s.generation_size - s.pending)
        - u64::from(info.open_episodes);
    assert!(
        reported == episodes as u64 || reported == episodes as u64 + 1,
        "the server counted {reported} returns, the bridge acknowledged {episodes}"
    );
    drop(emu2);
}

#[test]
fn ctrl_c_holds_the_ros2_arm_and_reports_nothing_more() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let server = ServerProcess::spawn(&["--no-zenoh", "--no-record"]);
    let ports = Ports { listen_node: free_port(), slave: free_port(), zenoh: free_port() };
    let mut emu = emulator(&ports, dir.path(), &with_ros2(REALTIME));
    let config_path = dir.path().join("bridge.toml");
    std::fs::write(&config_path, ros2_config(&ports, server.grpc_addr(), "")).expect("write the config");
    let args = vec!["--config".to_string(), config_path.display().to_string(), "--episodes".into(), "1000".into()];
    let mut bridge = ChildProcess::spawn(&bridge_binary(), &args, dir.path());
    bridge.wait_count(EPISODE, 2, WAIT);
    let targets = emu.count("ROS 2 target received");
    bridge.signal("INT");
    let status = bridge.wait_timeout(Duration::from_secs(30)).expect("the bridge exits after Ctrl-C");
    assert_eq!(status.code(), Some(130), "exit code after Ctrl-C\n{}", bridge.output());
    assert!(bridge.stderr().contains("holding at the last pose sent"), "{}", bridge.output());
    // The hold reached the arm, and the arm stands still.
    emu.wait_count("ROS 2 target received", targets + 1, WAIT);
    let state = rt.block_on(async {
        let config = grl_client::zenoh::client_config(&[format!("tcp/127.0.0.1:{}", ports.zenoh)]).expect("config");
        let session = zenoh::open(config).await.expect("zenoh");
        // Let the hold's motion (if any) end: the state is read until the arm stops, bounded.
        for _ in 0..50 {
            let replies = session.get("grl/robot/tm5/emulator/state").timeout(Duration::from_secs(5)).await.expect("q");
            let reply = bounded("state", Duration::from_secs(10), replies.recv_async()).await.expect("a reply");
            let bytes = reply.result().expect("state").payload().to_bytes().into_owned();
            let state = serde_json::from_slice::<serde_json::Value>(&bytes).expect("JSON state");
            if state["moving"] == serde_json::Value::Bool(false) {
                return state;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        panic!("the arm kept moving after Ctrl-C");
    });
    assert_eq!(state["listen_active"], serde_json::Value::Bool(true), "no fault: {state}");
    let info = rt.block_on(async {
        let client = server.grpc().await;
        client.list_sessions(pb::ListSessionsRequest {}).await.expect("list").sessions.into_iter().next().expect("one")
    });
    let s = info.status.expect("status");
    let reported = s.generation * u64::from(s.generation_size) + u64::from(s.generation_size - s.pending)
        - u64::from(info.open_episodes);
    let completed = bridge.count(EPISODE) as u64;
    assert!(
        reported == completed || reported == completed + 1,
        "server counted {reported}, bridge completed {completed}"
    );
}

//! The ROS 2 arm backend against the emulator's ROS 2 arm simulator, over Zenoh on 127.0.0.1
//! (the simulator's peer listens on an ephemeral port, the bridge's session connects to it): a
//! fake server answers nasty quaternions and every pose the simulated controller was commanded
//! is checked against the envelope with plain arithmetic; the pose going stale (the simulator's
//! feedback stopped, or the simulator gone) is a loss with nothing sent outside the envelope;
//! Ctrl-C holds the arm at the last pose sent; the graph's liveliness tokens are there.

use crate::safety::{FakeServer, actions, assert_consistent, assert_on_the_wire_inside};
use crate::support::{LOCKSTEP, control, start_with, zenoh_session};
use grl_robot_bridge::bridge::{Bridge, EpisodeError, Lost, Policy};
use grl_robot_bridge::camera::{Camera, ball_key};
use grl_robot_bridge::config::{Backend, BridgeConfig, OnViolationSetting};
use grl_robot_bridge::emulator::{EmulatorConfig, Ros2Sim, RunningEmulator};
use grl_robot_bridge::pose::TmPose;
use grl_robot_bridge::ros2_node::Node;
use grl_robot_bridge::ros2_robot::{ArmError, ArmSettings, Feedback, Ros2Arm};
use grl_ros2::keys::KeyLayout;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::Ordering;
use std::time::Duration;

const DOMAIN: u32 = 7;

async fn simulator() -> RunningEmulator {
    start_with(EmulatorConfig {
        clock: LOCKSTEP,
        ros2: Some(Ros2Sim { layout: KeyLayout::RmwZenoh { domain_id: DOMAIN }, ..Ros2Sim::default() }),
        ..EmulatorConfig::default()
    })
    .await
}

fn config_for(running: &RunningEmulator) -> BridgeConfig {
    let mut config = BridgeConfig::default();
    config.robot.backend = Backend::Ros2;
    config.robot.move_timeout_s = 2.0;
    config.ros2.zenoh.clone_from(&running.zenoh_locators);
    config.ros2.domain_id = DOMAIN;
    config.camera.settle_s = 0.0;
    config.task.steps = 5;
    config.record.steps = String::new();
    config
}

fn settings(config: &BridgeConfig, feedback: Feedback) -> ArmSettings {
    ArmSettings {
        command_topic: config.ros2.command_topic.clone(),
        feedback,
        base_frame: config.ros2.base_frame.clone(),
        tool_frame: config.ros2.tool_frame.clone(),
        stale: Duration::from_secs_f64(config.ros2.stale_s),
        move_timeout: Duration::from_secs_f64(config.robot.move_timeout_s),
    }
}

async fn arm_bridge(
    config: &BridgeConfig,
    session: &zenoh::Session,
    feedback: Feedback,
) -> (Bridge<FakeServer, Ros2Arm>, tokio::sync::watch::Sender<bool>) {
    let camera = Camera::subscribe(session, &ball_key("tm5")).await.expect("subscribe");
    let node = Node::open(session.clone(), config.ros2.key_layout(), "/", "grl_bridge").await.expect("node");
    let arm = Ros2Arm::open(node, settings(config, feedback)).await.expect("the arm backend");
    let home = config.home().unwrap().orientation().unwrap();
    let (interrupt, interrupted) = tokio::sync::watch::channel(false);
    let bridge = Bridge::with_backend(FakeServer::new(home), config.clone(), arm, camera, session.clone(), interrupted)
        .await
        .expect("the bridge starts at the simulator's pose");
    (bridge, interrupt)
}

async fn nasty_episodes(feedback: Feedback, on_violation: OnViolationSetting, seed: u64) {
    let running = simulator().await;
    let session = zenoh_session(&running).await;
    let mut config = config_for(&running);
    config.envelope.on_violation = on_violation;
    let start_pose = TmPose::from_values(running.true_state().pose);
    let (mut bridge, _interrupt) = arm_bridge(&config, &session, feedback).await;
    let home = config.home().unwrap().orientation().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut clamped, mut refused) = (0, 0);
    for episode in 0..3 {
        bridge.client().queue(&actions(&mut rng, &home, config.task.steps as usize));
        tokio::time::timeout(Duration::from_secs(10), bridge.reset()).await.expect("reset in time").expect("reset");
        let before = running.commanded_poses().len();
        let outcome = tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
            .await
            .expect("an episode ends in time")
            .unwrap_or_else(|e| panic!("episode {episode}: {e}"));
        let reports = bridge.client().reports.lock().unwrap().clone();
        assert_consistent(&outcome, config.task.steps, reports.last().unwrap());
        let sent = running.commanded_poses().len() - before;
        assert_eq!(sent, (config.task.steps - outcome.refused_steps) as usize, "one target per step not refused");
        clamped += outcome.clamped_steps;
        refused += outcome.refused_steps;
    }
    assert!(clamped + refused > 0, "the nasty actions hit the envelope");
    let commanded = running.commanded_poses();
    assert_on_the_wire_inside(&config, &start_pose, &commanded);
    let last = TmPose::from_values(running.true_state().pose);
    let (d_mm, d_deg) = crate::support::pose_error(commanded.last().unwrap(), &last);
    assert!(d_mm < 1e-6 && d_deg < 1e-6, "the arm is at the last target: {d_mm} mm, {d_deg}°");
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clamped_targets_never_leave_the_envelope_over_ros2_with_tf_feedback() {
    nasty_episodes(Feedback::Tf, OnViolationSetting::Clamp, 3).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_targets_are_not_sent_over_ros2_with_a_pose_topic() {
    nasty_episodes(Feedback::Pose("/tool_pose".into()), OnViolationSetting::Refuse, 11).await;
}

/// The pose goes stale (the simulator stops publishing it): the episode fails as a lost robot,
/// nothing reported, every target sent is inside the envelope; when the pose is back the bridge
/// recovers and the next episode completes. Then the simulator goes away entirely: the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stale_pose_is_a_loss_and_the_bridge_recovers_when_it_is_back() {
    let running = simulator().await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let start_pose = TmPose::from_values(running.true_state().pose);
    let (mut bridge, _interrupt) = arm_bridge(&config, &session, Feedback::Tf).await;
    tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("in time")
        .expect("a first episode");
    assert_eq!(control(&session, "feedback", "off").await.as_deref(), Ok("feedback off"));
    let failed = tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("the stale pose is noticed in time");
    match &failed {
        Err(e @ EpisodeError::Ros2(ArmError::Stale { .. })) => assert_eq!(e.lost(), Some(Lost::Robot)),
        other => panic!("expected a stale pose, got {other:?}"),
    }
    assert_eq!(bridge.client().reports.lock().unwrap().len(), 1, "nothing reported for the failed episode");
    // Still stale: recovery keeps waiting (and gives up after its bounded attempts, not here).
    assert_eq!(control(&session, "feedback", "on").await.as_deref(), Ok("feedback on"));
    assert!(
        tokio::time::timeout(Duration::from_secs(20), bridge.recover(Lost::Robot)).await.expect("in time"),
        "the pose is back"
    );
    tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("in time")
        .expect("an episode after the recovery");
    assert_eq!(bridge.client().reports.lock().unwrap().len(), 2);
    assert_on_the_wire_inside(&config, &start_pose, &running.commanded_poses());
    // The simulator goes away: a stale pose again.
    running.shutdown().await;
    let failed = tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("the loss is noticed in time");
    assert!(matches!(failed, Err(EpisodeError::Ros2(ArmError::Stale { .. }))), "{failed:?}");
    drop(bridge);
    session.close().await.expect("close");
}

/// Ctrl-C while the bridge waits for a lost server: `Interrupted`, nothing reported, and the
/// last target the arm got is the hold at the last pose sent (the arm stands still there).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_over_ros2_holds_the_arm_at_the_last_pose_sent() {
    let running = simulator().await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let (mut bridge, interrupt) = arm_bridge(&config, &session, Feedback::Tf).await;
    tokio::time::timeout(Duration::from_secs(10), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("in time")
        .expect("an episode");
    let sent_before = running.commanded_poses().len();
    bridge.client().gone.store(true, Ordering::SeqCst);
    let ctrl_c = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(600)).await;
        interrupt.send(true).expect("the bridge listens");
        interrupt
    });
    let result = tokio::time::timeout(Duration::from_secs(10), bridge.train("fake", 3, |_| {}))
        .await
        .expect("train ends in time");
    assert!(matches!(result, Err(EpisodeError::Interrupted)), "{result:?}");
    assert_eq!(bridge.client().reports.lock().unwrap().len(), 1, "nothing reported after the first");
    // The hold reaches the simulator asynchronously: wait (bounded) for it.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    while running.commanded_poses().len() == sent_before && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let commanded = running.commanded_poses();
    assert!(commanded.len() > sent_before, "a hold was sent");
    let (d_mm, d_deg) = crate::support::pose_error(commanded.last().unwrap(), bridge.current().pose());
    assert!(d_mm < 1e-9 && d_deg < 1e-9, "the hold is the last pose sent");
    assert!(!running.true_state().moving);
    drop(ctrl_c.await.expect("the Ctrl-C task"));
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// `ros2 node list` / `ros2 topic list` under rmw_zenoh read the liveliness tokens: the
/// simulator's node with its subscription and publishers, the bridge's with its command
/// publisher and its `/tf` subscription, each in the exact form of the rmw_zenoh design.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_graph_shows_both_nodes_and_their_topics() {
    use grl_ros2::Message;
    use grl_ros2::msgs::geometry_msgs::PoseStamped;
    let running = simulator().await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let (bridge, _interrupt) = arm_bridge(&config, &session, Feedback::Tf).await;
    let replies =
        session.liveliness().get(format!("@ros2_lv/{DOMAIN}/**")).timeout(Duration::from_secs(3)).await.expect("get");
    let mut tokens = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            tokens.push(s.key_expr().as_str().to_string());
        }
    }
    let hash = PoseStamped::type_hash().to_string();
    let has = |kind: &str, node: &str, suffix: &str| {
        tokens.iter().any(|t| t.contains(&format!("/{kind}/%/%/{node}")) && t.ends_with(suffix))
    };
    assert!(has("NN", "tm5_arm", "/NN/%/%/tm5_arm"), "{tokens:#?}");
    assert!(has("NN", "grl_bridge", "/NN/%/%/grl_bridge"), "{tokens:#?}");
    let cmd = format!("/%target_pose/geometry_msgs::msg::dds_::PoseStamped_/{hash}/::,1:,:,:,,");
    assert!(has("MP", "grl_bridge", &cmd), "the bridge publishes targets: {tokens:#?}");
    assert!(has("MS", "tm5_arm", &cmd), "the simulator subscribes to them: {tokens:#?}");
    assert!(tokens.iter().any(|t| t.contains("/MP/%/%/tm5_arm/%joint_states/sensor_msgs::msg::dds_::JointState_/")));
    assert!(tokens.iter().any(|t| t.contains("/MS/%/%/grl_bridge/%tf/tf2_msgs::msg::dds_::TFMessage_/")));
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// The loop's futures stay `Send` with either backend (the experiment runs bridges on spawned
/// tasks): a compile-time check.
#[allow(dead_code)]
fn the_episode_loop_is_send_with_both_backends(
    tm5: &mut Bridge<FakeServer, grl_robot_bridge::robot::Tm5>,
    ros2: &mut Bridge<FakeServer, Ros2Arm>,
) {
    fn send<T: Send>(_: &T) {}
    send(&tm5.train("s", 1, |_| {}));
    send(&ros2.train("s", 1, |_| {}));
    send(&ros2.reset());
}

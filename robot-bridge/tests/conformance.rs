//! The emulator over TCP as a driver other than ours meets it: two connections that number their
//! scripts from the same id, blocking tags and timeouts, joint and line motion in time, pause
//! and resume, `LEN` in hexadecimal. Times are checked against rules computed here.

use crate::support::{LOCKSTEP, ptp_time};
use crate::support::{
    REALTIME, Raw, WAIT, frame, joints_of, pose_error, ptp_script, start, start_joints, tilted, wire,
};
use grl_robot_bridge::codec::checksum;
use grl_robot_bridge::emulator::DEFAULT_START_POSE;
use grl_robot_bridge::pose::TmPose;
use std::time::{Duration, Instant};

/// The script of a `PTP("CPP", …)` in techmanpy's form (the pose as one array), then a tag.
fn ptp_array(pose: &TmPose, speed: u32, tag: u8) -> String {
    let v = pose.values().map(|x| format!("{x}"));
    format!("PTP(\"CPP\",{{{}}},{speed},100,0,false)\r\nQueueTag({tag})", v.join(","))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_connections_numbering_from_the_same_id_both_move_the_arm() {
    let running = start(LOCKSTEP).await;
    let first = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 3.0);
    let second = tilted(&DEFAULT_START_POSE, [0.0, 1.0, 0.0], 3.0);
    let mut a = Raw::connect(running.listen_node_addr).await;
    let to_first = wire("TMSCT", &format!("SCTpy0,{}", ptp_array(&first, 50, 1)));
    assert_eq!(a.ask(&to_first, 2).await, [frame("TMSCT", "SCTpy0,OK"), frame("TMSTA", "01,01,true")]);
    let to_second = wire("TMSCT", &format!("SCTpy1,{}", ptp_array(&second, 50, 2)));
    assert_eq!(a.ask(&to_second, 2).await, [frame("TMSCT", "SCTpy1,OK"), frame("TMSTA", "01,02,true")]);
    assert!(pose_error(&TmPose::from_values(running.true_state().pose), &second).0 < 1e-6);
    drop(a);
    // A new client, its first script byte for byte the first client's first: it runs.
    let mut b = Raw::connect(running.listen_node_addr).await;
    assert_eq!(b.ask(&to_first, 2).await, [frame("TMSCT", "SCTpy0,OK"), frame("TMSTA", "01,01,true")]);
    let (mm, deg) = pose_error(&TmPose::from_values(running.true_state().pose), &first);
    assert!(mm < 1e-6 && deg < 1e-6, "the arm went back to the first pose: {mm} mm {deg}°");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wait_queue_tag_times_out_while_the_motion_goes_on_and_answers_only_its_client() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let mut other = Raw::connect(running.listen_node_addr).await;
    let slow = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 8.0);
    let q0 = start_joints(&DEFAULT_START_POSE);
    let move_s = ptp_time(&q0, &joints_of(&slow, &q0), 2.0, 100.0);
    assert!(move_s > 1.5, "a move longer than the timeout: {move_s} s");
    let sent = Instant::now();
    node.write(&wire("TMSCT", &format!("w1,{}\r\nWaitQueueTag(3,500)", ptp_script(&slow, 2, 100, 3)))).await;
    assert_eq!(node.read_within(1, WAIT).await, [frame("TMSCT", "w1,OK")]);
    let took = sent.elapsed().as_secs_f64();
    assert!((0.45..1.5).contains(&took), "WaitQueueTag(3, 500) answered after {took} s");
    assert_eq!(node.ask(&wire("TMSTA", "01,3"), 1).await, [frame("TMSTA", "01,03,false")], "the tag is not done");
    let state = running.true_state();
    assert!(state.moving, "the motion goes on after the timeout");
    let (mm_from_start, deg_from_start) = pose_error(&TmPose::from_values(state.pose), &DEFAULT_START_POSE);
    assert!(mm_from_start > 0.0 || deg_from_start > 0.01, "the arm has moved");
    other.assert_silent(Duration::from_millis(100)).await;
    assert_eq!(node.ask(&wire("TMSCT", "s,StopAndClearBuffer()"), 1).await, [frame("TMSCT", "s,OK")]);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queue_tag_with_wait_answers_when_the_motion_is_done_and_a_resend_gets_one_reply() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [0.0, 1.0, 0.0], 4.0);
    let q0 = start_joints(&DEFAULT_START_POSE);
    let move_s = ptp_time(&q0, &joints_of(&target, &q0), 10.0, 100.0);
    let v = target.values().map(|x| format!("{x}"));
    let request = wire("TMSCT", &format!("q1,PTP(\"CPP\",{},10,100,0,false)\r\nQueueTag(2,1)", v.join(",")));
    let sent = Instant::now();
    node.write(&request).await;
    node.assert_silent(Duration::from_millis(100)).await;
    // The client resends (no answer yet): absorbed, not run twice.
    node.write(&request).await;
    let mut got = node.read_within(2, WAIT + Duration::from_secs_f64(2.0 * move_s)).await;
    let took = sent.elapsed().as_secs_f64();
    got.sort();
    assert_eq!(got, [frame("TMSCT", "q1,OK"), frame("TMSTA", "01,02,true")]);
    assert!(took >= 0.9 * move_s, "the reply came after {took} s, the move takes {move_s} s");
    let (mm, deg) = pose_error(&TmPose::from_values(running.true_state().pose), &target);
    assert!(mm < 1e-6 && deg < 1e-6, "at the target when the reply comes");
    node.assert_silent(Duration::from_millis(300)).await;
    assert_eq!(running.commanded_poses().len(), 1, "the resend did not move the arm again");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_ptp_reaches_its_joints_and_a_line_in_mm_per_s_takes_distance_over_speed() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let q0 = start_joints(&DEFAULT_START_POSE).map(f64::to_degrees);
    let joints: [f64; 6] = std::array::from_fn(|j| q0[j] + if j == 0 { 3.0 } else { 0.0 });
    let text = format!("j1,PTP(\"JPP\",{},50,100,0,false)\r\nQueueTag(1)", joints.map(|x| x.to_string()).join(","));
    assert_eq!(node.ask(&wire("TMSCT", &text), 2).await, [frame("TMSCT", "j1,OK"), frame("TMSTA", "01,01,true")]);
    let state = running.true_state();
    for (j, (got, want)) in state.joints_deg.iter().zip(joints).enumerate() {
        assert!((got - want).abs() < 1e-9, "joint {j}: {got} vs {want}");
    }
    // 30 mm straight down at 100 mm/s, no ramp: 0.3 s.
    let from = TmPose::from_values(state.pose);
    let mut to = from;
    to.position_mm[2] -= 30.0;
    let v = to.values().map(|x| format!("{x}"));
    let sent = Instant::now();
    let text = format!("l1,Line(\"CAP\",{{{}}},100,0,0,false)\r\nQueueTag(2)", v.join(","));
    assert_eq!(node.ask(&wire("TMSCT", &text), 1).await, [frame("TMSCT", "l1,OK")]);
    // Half-way in time, the tool is half-way along the line (constant speed).
    tokio::time::sleep(Duration::from_millis(150)).await;
    let mid = TmPose::from_values(running.true_state().pose);
    let down = from.position_mm[2] - mid.position_mm[2];
    assert!((5.0..25.0).contains(&down), "{down} mm down after ~0.15 s of 0.3 s");
    assert!((mid.position_mm[0] - from.position_mm[0]).abs() < 1e-6, "on the straight line");
    assert_eq!(node.read_within(1, WAIT).await, [frame("TMSTA", "01,02,true")]);
    let took = sent.elapsed().as_secs_f64();
    assert!(took >= 0.27, "the line took {took} s, it takes 0.3 s");
    assert!(pose_error(&TmPose::from_values(running.true_state().pose), &to).0 < 1e-6);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pause_holds_the_arm_and_resume_finishes_the_move() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let mut operator = Raw::connect(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 6.0);
    assert_eq!(
        node.ask(&wire("TMSCT", &format!("m,{}", ptp_script(&target, 5, 100, 4))), 1).await,
        [frame("TMSCT", "m,OK")]
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(operator.ask(&wire("TMSCT", "p,Pause()"), 1).await, [frame("TMSCT", "p,OK")]);
    let held = running.true_state().pose;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(running.true_state().pose, held, "paused: the arm holds");
    assert!(pose_error(&TmPose::from_values(held), &target).1 > 0.1, "paused before the goal");
    assert_eq!(operator.ask(&wire("TMSCT", "r,Resume()"), 1).await, [frame("TMSCT", "r,OK")]);
    assert_eq!(node.read_within(1, WAIT + WAIT).await, [frame("TMSTA", "01,04,true")]);
    assert!(pose_error(&TmPose::from_values(running.true_state().pose), &target).1 < 1e-6);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_length_written_in_hexadecimal_is_read() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let body = "TMSCT,0x19,1,ChangeBase(\"RobotBase\"),";
    let packet = format!("${body}*{:02X}\r\n", checksum(body.as_bytes()));
    assert_eq!(node.ask(packet.as_bytes(), 1).await, ["$TMSCT,4,1,OK,*5C"]);
    running.shutdown().await;
}

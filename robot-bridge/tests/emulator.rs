//! The emulator over real TCP, byte for byte: the manual's exchanges, the port split, stream
//! splitting, leaving and re-entering the Listen node, and motion in time (lockstep and wall
//! clock) against the trapezoid rule computed here.

use crate::support::{
    LOCKSTEP, REALTIME, Raw, WAIT, control, frame, joints_of, pose_error, ptp_script, ptp_time, start, start_joints,
    tilted, wire, zenoh_session,
};
use grl_manifold::tm5;
use grl_robot_bridge::codec::checksum;
use grl_robot_bridge::emulator::DEFAULT_START_POSE;
use grl_robot_bridge::messages::SvrReply;
use grl_robot_bridge::pose::TmPose;
use nalgebra::{Matrix3, Vector3, Vector6};
use std::time::{Duration, Instant};

const GREETING: &str = "$TMSCT,9,0,Listen1,*4C";
const STATUS_00: &[u8] = b"$TMSTA,2,00,*41\r\n";
const ACTIVE: &str = "$TMSTA,15,00,true,Listen1,*79";
const INACTIVE: &str = "$TMSTA,9,00,false,,*37";
const F1: &str = "$CPERR,2,F1,*3F";

/// Reads `item` on the Ethernet Slave as numbers.
async fn read_item(slave: &mut Raw, item: &str) -> Vec<f64> {
    let reply = slave.ask(&wire("TMSVR", &format!("r,12,{item}")), 1).await.remove(0);
    let packet = grl_robot_bridge::codec::decode_all(format!("{reply}\r\n").as_bytes()).remove(0).expect("a packet");
    match SvrReply::from_packet(&packet).expect("a TMSVR reply") {
        SvrReply::Value { id, item: got, values } => {
            assert_eq!((id.as_str(), got.as_str()), ("r", item));
            values
        }
        other => panic!("{item}: {other:?}"),
    }
}

async fn read_pose(slave: &mut Raw) -> TmPose {
    TmPose::from_values(read_item(slave, "Coord_Robot_Tool").await.try_into().expect("six values"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_manuals_exchanges_byte_for_byte_and_the_port_split() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    // Not greeted on connecting: the controller greets when the flow enters the node.
    node.assert_silent(Duration::from_millis(100)).await;
    let change_base = b"$TMSCT,25,1,ChangeBase(\"RobotBase\"),*08\r\n";
    assert_eq!(node.ask(change_base, 1).await, ["$TMSCT,4,1,OK,*5C"]);
    assert_eq!(node.ask(b"$TMSCT,25,1,ChangeBase(\"RobotBase\"),*09\r\n", 1).await, ["$CPERR,2,02,*4A"]);
    assert_eq!(node.ask(STATUS_00, 1).await, [ACTIVE]);
    assert_eq!(node.ask(b"$TMSTA,5,01,15,*6F\r\n", 1).await, ["$TMSTA,10,01,15,none,*7D"]);
    // TMSVR belongs on the Ethernet Slave: a header error on the Listen node.
    let svr = b"$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22\r\n";
    assert_eq!(node.ask(svr, 1).await, [frame("CPERR", "03")]);

    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let [x, y, z, a, b, c] = DEFAULT_START_POSE.values();
    let expected = format!("SVRpy0,12,Coord_Robot_Tool={{{x},{y},{z},{a},{b},{c}}}");
    assert_eq!(expected, "SVRpy0,12,Coord_Robot_Tool={400,-120,400,180,0,90}");
    let reply = slave.ask(svr, 1).await;
    assert_eq!(reply, [frame("TMSVR", &expected)]);
    assert_eq!(reply[0], format!("$TMSVR,{},{expected},*{:02X}", expected.len(), checksum_of(&reply[0])));
    // Scripts and status belong on the Listen node: header errors on the Ethernet Slave.
    assert_eq!(slave.ask(change_base, 1).await, [frame("CPERR", "03")]);
    assert_eq!(slave.ask(STATUS_00, 1).await, [frame("CPERR", "03")]);

    assert_eq!(node.ask(b"$TMSCT,15,99,ScriptExit(),*57\r\n", 1).await, ["$TMSCT,5,99,OK,*6C"]);
    assert_eq!(node.ask(STATUS_00, 1).await, [INACTIVE]);
    assert_eq!(node.ask(&wire("TMSCT", "100,ChangeBase(\"RobotBase\")"), 1).await, [F1]);
    node.assert_silent(Duration::from_millis(100)).await;
    running.shutdown().await;
}

/// The XOR of the bytes between `$` and `*` of a packet as text.
fn checksum_of(packet: &str) -> u8 {
    let star = packet.rfind('*').expect("a '*'");
    checksum(&packet.as_bytes()[1..star])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_angles_reproduce_the_tool_pose_by_forward_kinematics() {
    let running = start(LOCKSTEP).await;
    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let joints = read_item(&mut slave, "Joint_Angle").await;
    assert_eq!(joints.len(), 6);
    let q = Vector6::from_iterator(joints.iter().map(|d| d.to_radians()));
    for (j, (lo, hi)) in tm5::JOINT_LIMITS.iter().enumerate() {
        assert!((*lo..=*hi).contains(&q[j]), "joint {j} = {} rad within its limits", q[j]);
    }
    let frame = tm5::forward_pose(&q);
    let p_mm = Vector3::new(frame[(0, 3)], frame[(1, 3)], frame[(2, 3)]) * 1000.0;
    let pose = read_pose(&mut slave).await;
    assert!((p_mm - Vector3::from(pose.position_mm)).norm() < 0.01, "{p_mm:?} vs {pose:?}");
    // The orientation agrees too: the rotation between them is below 0.001°.
    let r: Matrix3<f64> = frame.fixed_view::<3, 3>(0, 0).into_owned();
    let cos = (((pose.rotation().transpose() * r).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    assert!(cos.acos().to_degrees() < 1e-3);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_packet_split_over_writes_gets_one_reply_and_two_in_one_write_get_two() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let script = wire("TMSCT", "s7,ChangeBase(\"RobotBase\")");
    for piece in script.chunks(4) {
        node.write(piece).await;
        tokio::time::sleep(Duration::from_millis(3)).await;
    }
    assert_eq!(node.read(1).await, [frame("TMSCT", "s7,OK")]);
    node.assert_silent(Duration::from_millis(150)).await;

    let mut both = STATUS_00.to_vec();
    both.extend(wire("TMSTA", "01,3"));
    assert_eq!(node.ask(&both, 2).await, [ACTIVE.to_string(), frame("TMSTA", "01,03,none")]);
    node.assert_silent(Duration::from_millis(150)).await;
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_script_exit_scripts_are_refused_until_enter() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    assert_eq!(node.ask(&wire("TMSCT", "e1,ScriptExit()"), 1).await, [frame("TMSCT", "e1,OK")]);
    assert_eq!(node.ask(&wire("TMSCT", "e2,ChangeBase(\"RobotBase\")"), 1).await, [F1]);
    // A client connecting now is not greeted: the flow is not in the node.
    let mut late = Raw::connect(running.listen_node_addr).await;
    late.assert_silent(Duration::from_millis(150)).await;
    assert!(!running.true_state().listen_active);

    assert_eq!(control(&session, "enter", "").await, Ok("entered the Listen node".to_string()));
    assert_eq!(node.read_one().await, GREETING, "the greeting is pushed on re-entering");
    assert_eq!(late.read_one().await, GREETING);
    // A client connecting while the flow is in the node is not greeted.
    let mut later = Raw::connect(running.listen_node_addr).await;
    later.assert_silent(Duration::from_millis(100)).await;
    assert_eq!(node.ask(&wire("TMSCT", "e3,ChangeBase(\"RobotBase\")"), 1).await, [frame("TMSCT", "e3,OK")]);
    assert_eq!(node.ask(STATUS_00, 1).await, [ACTIVE]);
    assert!(control(&session, "nonsense", "").await.is_err(), "an unknown control is an error reply");
    session.close().await.expect("close");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ptp_in_lockstep_ends_at_the_pose_sent_after_the_trapezoid_time() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let start_pose = DEFAULT_START_POSE;
    let mut target = tilted(&start_pose, [0.6, 0.8, 0.0], 4.0);
    target.position_mm[0] += 3.0;
    let (speed, accel) = (20, 150);
    let t0 = running.true_state().time_s;

    let script = ptp_script(&target, speed, accel, 1);
    let push = format!("$TMSTA,10,01,01,true,*{:02X}", checksum(b"TMSTA,10,01,01,true,"));
    assert_eq!(push, frame("TMSTA", "01,01,true"));
    let replies = node.ask(&wire("TMSCT", &format!("m1,{script}")), 2).await;
    assert_eq!(replies, [frame("TMSCT", "m1,OK"), push], "the OK first, then the tag's push");

    let got = read_pose(&mut slave).await;
    let (d_mm, d_deg) = pose_error(&got, &target);
    assert!(d_mm < 0.01 && d_deg < 0.001, "read back {got:?} for {target:?}: {d_mm} mm, {d_deg}°");
    assert_eq!(running.commanded_poses(), vec![target]);

    let q0 = start_joints(&start_pose);
    let q1 = joints_of(&target, &q0);
    let move_s = ptp_time(&q0, &q1, f64::from(speed), f64::from(accel));
    assert!(move_s > 0.05, "a real move: {move_s} s");
    let elapsed = running.true_state().time_s - t0;
    assert!((elapsed - (move_s + 0.3)).abs() < 1e-9, "{elapsed} s, expected {move_s} + 0.3 s");
    assert_eq!(node.ask(&wire("TMSTA", "01,1"), 1).await, [frame("TMSTA", "01,01,true")]);
    // The joints read back are the IK solution of the pose sent.
    let joints = read_item(&mut slave, "Joint_Angle").await;
    for j in 0..6 {
        assert!((joints[j].to_radians() - q1[j]).abs() < 1e-6, "joint {j}");
    }
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_realtime_the_tag_completes_no_earlier_than_the_move_time() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 5.0);
    let (speed, accel) = (8, 100);
    let q0 = start_joints(&DEFAULT_START_POSE);
    let move_s = ptp_time(&q0, &joints_of(&target, &q0), f64::from(speed), f64::from(accel));
    assert!((0.2..3.0).contains(&move_s), "a move of a fraction of a second: {move_s}");

    let sent = Instant::now();
    let reply = node.ask(&wire("TMSCT", &format!("r1,{}", ptp_script(&target, speed, accel, 2))), 1).await;
    assert_eq!(reply, [frame("TMSCT", "r1,OK")], "the OK comes as soon as the motion is queued");
    assert_eq!(node.ask(&wire("TMSTA", "01,2"), 1).await, [frame("TMSTA", "01,02,false")], "pending while moving");
    let push = node.read_within(1, WAIT + Duration::from_secs_f64(2.0 * move_s)).await;
    let took = sent.elapsed().as_secs_f64();
    assert_eq!(push, [frame("TMSTA", "01,02,true")]);
    assert!(took >= 0.9 * move_s, "the tag came after {took} s, the move takes {move_s} s");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreachable_pose_faults_the_project_and_its_tag_never_completes() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let mut far = DEFAULT_START_POSE;
    far.position_mm[0] = 2000.0;
    let script = ptp_script(&far, 20, 200, 4);
    assert_eq!(node.ask(&wire("TMSCT", &format!("u1,{script}")), 1).await, [frame("TMSCT", "u1,OK")]);
    assert_eq!(node.ask(STATUS_00, 1).await, [INACTIVE], "the flow left the Listen node");
    let tag = node.ask(&wire("TMSTA", "01,4"), 1).await.remove(0);
    assert!(
        [frame("TMSTA", "01,04,none"), frame("TMSTA", "01,04,false")].contains(&tag),
        "the tag never completes: {tag}"
    );
    assert_eq!(node.ask(&wire("TMSCT", "u2,ChangeBase(\"RobotBase\")"), 1).await, [F1]);
    node.assert_silent(Duration::from_millis(150)).await;
    // The arm did not move.
    let state = running.true_state();
    for (a, b) in state.pose.iter().zip(DEFAULT_START_POSE.values()) {
        assert!((a - b).abs() < 1e-9, "{:?}", state.pose);
    }
    assert_eq!(running.commanded_poses(), vec![far], "what was sent is recorded, reachable or not");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_and_clear_buffer_clears_a_queued_motion_and_stops_the_arm() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let first = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 5.0);
    let second = tilted(&first, [0.0, 1.0, 0.0], 5.0);
    let text = format!("{}\r\n{}", ptp_script(&first, 1, 200, 5), ptp_script(&second, 1, 200, 6));
    assert_eq!(node.ask(&wire("TMSCT", &format!("q1,{text}")), 1).await, [frame("TMSCT", "q1,OK")]);
    tokio::time::sleep(Duration::from_millis(150)).await;
    assert_eq!(node.ask(&wire("TMSTA", "01,5"), 1).await, [frame("TMSTA", "01,05,false")]);
    assert!(running.true_state().moving);
    assert_eq!(node.ask(&wire("TMSCT", "q2,StopAndClearBuffer()"), 1).await, [frame("TMSCT", "q2,OK")]);
    for tag in [5, 6] {
        let reply = node.ask(&wire("TMSTA", &format!("01,{tag}")), 1).await;
        assert_eq!(reply, [frame("TMSTA", &format!("01,{tag:02},none"))], "tag {tag} forgotten");
    }
    // The arm stops where it is: no motion left and the pose holds.
    tokio::time::sleep(Duration::from_millis(50)).await;
    let stopped = running.true_state();
    assert!(!stopped.moving, "nothing runs after StopAndClearBuffer()");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let later = running.true_state();
    for (a, b) in stopped.pose.iter().zip(later.pose) {
        assert!((a - b).abs() < 1e-9, "the arm kept moving: {:?} → {:?}", stopped.pose, later.pose);
    }
    node.assert_silent(Duration::from_millis(100)).await;
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wait_queue_tag_holds_the_reply_until_the_move_is_done() {
    let running = start(REALTIME).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [0.0, 1.0, 0.0], 4.0);
    let (speed, accel) = (8, 100);
    let q0 = start_joints(&DEFAULT_START_POSE);
    let move_s = ptp_time(&q0, &joints_of(&target, &q0), f64::from(speed), f64::from(accel));
    let script = format!("{}\r\nWaitQueueTag(5,-1)", ptp_script(&target, speed, accel, 5));
    let sent = Instant::now();
    node.write(&wire("TMSCT", &format!("w1,{script}"))).await;
    // The tag's push and the held reply, in that order, not before the move has ended.
    let got = node.read_within(2, WAIT + Duration::from_secs_f64(2.0 * move_s)).await;
    let took = sent.elapsed().as_secs_f64();
    assert_eq!(got, [frame("TMSTA", "01,05,true"), frame("TMSCT", "w1,OK")]);
    assert!(took >= 0.9 * move_s, "the reply came after {took} s, the move takes {move_s} s");
    // A wait on a tag that is already done returns at once.
    assert_eq!(node.ask(&wire("TMSCT", "w2,WaitQueueTag(5)"), 1).await, [frame("TMSCT", "w2,OK")]);
    // StopAndClearBuffer() releases a waiting script.
    let slow = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 3.0);
    let script = format!("{}\r\nWaitQueueTag(6)", ptp_script(&slow, 1, 100, 6));
    node.write(&wire("TMSCT", &format!("w3,{script}"))).await;
    node.assert_silent(Duration::from_millis(200)).await;
    let mut other = Raw::connect(running.listen_node_addr).await;
    assert_eq!(other.ask(&wire("TMSCT", "s1,StopAndClearBuffer()"), 1).await, [frame("TMSCT", "s1,OK")]);
    assert_eq!(node.read_one().await, frame("TMSCT", "w3,OK"), "the waiting client gets its reply");
    other.assert_silent(Duration::from_millis(100)).await;
    running.shutdown().await;
}

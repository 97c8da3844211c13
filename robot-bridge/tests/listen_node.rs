//! The controller state machine, packet by packet, against the replies of Techman's manual.

use grl_manifold::UnitQuat;
use grl_robot_bridge::codec::{Header, Packet, decode_all};
use grl_robot_bridge::envelope::{Envelope, EnvelopeConfig, OnViolation};
use grl_robot_bridge::listen_node::{ListenNode, Motion};
use grl_robot_bridge::pose::TmPose;
use grl_robot_bridge::script::{self, MotionSettings};

fn send(node: &mut ListenNode, text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for p in decode_all(format!("{text}\r\n").as_bytes()) {
        out.extend(node.handle(1, p).iter().map(ToString::to_string));
    }
    out
}

fn node() -> ListenNode {
    ListenNode::new("Listen1", TmPose::from_values([417.5, -122.3, 343.9, 180.0, 0.0, 90.0]))
}

#[test]
fn the_manuals_exchanges() {
    let mut n = node();
    assert_eq!(n.greeting().to_string(), "$TMSCT,9,0,Listen1,*4C");
    assert_eq!(send(&mut n, "$TMSCT,25,1,ChangeBase(\"RobotBase\"),*08"), ["$TMSCT,4,1,OK,*5C"]);
    assert_eq!(send(&mut n, "$TMSCT,25,1,ChangeBase(\"RobotBase\"),*09"), ["$CPERR,2,02,*4A"]);
    assert_eq!(send(&mut n, "$TMSTA,2,00,*41"), ["$TMSTA,15,00,true,Listen1,*79"]);
    assert_eq!(send(&mut n, "$TMSTA,5,01,15,*6F"), ["$TMSTA,10,01,15,none,*7D"]);
    // TMSVR is the Ethernet Slave's (tests/ethernet_slave.rs): a header error here.
    assert_eq!(send(&mut n, "$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22"), ["$CPERR,2,03,*4B"]);
    assert_eq!(send(&mut n, "$TMSCT,15,99,ScriptExit(),*57"), ["$TMSCT,5,99,OK,*6C"]);
    assert!(!n.is_active());
    // Outside the node: F1 for scripts, status still answered.
    let again = Packet::new(Header::Tmsct, "100,ChangeBase(\"RobotBase\")").to_string();
    assert_eq!(send(&mut n, &again), ["$CPERR,2,F1,*3F"]);
    assert_eq!(send(&mut n, "$TMSTA,2,00,*41"), ["$TMSTA,9,00,false,,*37"]);
}

#[test]
fn errors_name_their_lines_and_run_nothing() {
    let mut n = node();
    let p = Packet::new(Header::Tmsct, "4,QueueTag(1)\r\nFly()\r\nPTP(\"CPP\",1,2,3,4,5)");
    let reply = n.handle(1, Ok(p));
    assert_eq!(reply[0].data, "4,ERROR;2;3");
    assert!(n.queued().is_empty(), "nothing of a failed script runs");
    // Unknown TMSTA sub-command: CPERR 04; a CPERR or a TMSVR sent to the Listen node: 03.
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsta, "07")))[0].to_string(), "$CPERR,2,04,*4C");
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Cperr, "00")))[0].data, "03");
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsvr, "a,12,Nope")))[0].data, "03");
}

#[test]
fn a_step_script_moves_the_tool_and_completes_its_tag() {
    let home = TmPose::from_values([0.0, 0.0, 0.0, 180.0, 0.0, 90.0]).orientation().unwrap();
    let env = Envelope::new(EnvelopeConfig { home, ..crate::envelope::config(OnViolation::Clamp) }).unwrap();
    let start = env.home_at([417.5, -122.3, 343.9]).unwrap();
    let tilt = UnitQuat::from_axis_angle([1.0, 0.0, 0.0], 0.05).unwrap().mul(start.orientation());
    let target = TmPose::from_position_orientation(start.position_mm() / 1000.0, &tilt);
    let checked = env.check(&start, &target, 0.5).unwrap();
    let text = script::step(&checked.pose, 2, &MotionSettings::default()).unwrap();
    let mut n = node();
    let reply = n.handle(1, Ok(Packet::new(Header::Tmsct, format!("s1,{text}"))));
    assert_eq!(reply[0].data, "s1,OK");
    assert_eq!(n.queued().len(), 2);
    assert!(matches!(n.queued()[1], Motion::Tag(2)));
    assert_eq!(
        n.handle(1, Ok(Packet::new(Header::Tmsta, "01,2")))[0].data,
        "01,02,false",
        "pending until the move ends"
    );
    // The same id and script sent again after its reply runs again (drivers reuse fixed ids),
    // from another connection too.
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsct, format!("s1,{text}"))))[0].data, "s1,OK");
    assert_eq!(n.handle(2, Ok(Packet::new(Header::Tmsct, format!("s1,{text}"))))[0].data, "s1,OK");
    assert_eq!(n.queued().len(), 6);
    for _ in 0..4 {
        n.pop_motion();
    }
    let pushed = n.complete_motions();
    assert_eq!(pushed, vec![Packet::new(Header::Tmsta, "01,02,true")], "pushed as the manual's `01,01,true`");
    assert_eq!(
        grl_robot_bridge::messages::StatusReply::from_packet(&pushed[0]).unwrap(),
        grl_robot_bridge::messages::StatusReply::QueueTag { tag: 2, state: grl_robot_bridge::messages::TagState::Done }
    );
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsta, "01,2")))[0].data, "01,02,true");
    // The tool is where the script said, to the printed precision (0.0001 mm, 0.00001°).
    let now = n.pose().values();
    for (a, b) in now.iter().zip(checked.pose.pose().values()) {
        assert!((a - b).abs() < 1e-4, "{now:?}");
    }
    // StopAndClearBuffer empties the queue and forgets pending tags.
    n.handle(1, Ok(Packet::new(Header::Tmsct, format!("s2,{text}"))));
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsct, format!("s3,{}", script::STOP))))[0].data, "s3,OK");
    assert!(n.queued().is_empty());
    assert_eq!(n.handle(1, Ok(Packet::new(Header::Tmsta, "01,2")))[0].data, "01,02,none");
}

#[test]
fn move_ptp_offsets_in_the_base_and_in_the_tool_frame() {
    use grl_robot_bridge::pose::rotation_from_rxyz;
    let start = TmPose::from_values([400.0, -120.0, 400.0, 180.0, 0.0, 90.0]);
    // Base: +5 mm in x, rotation about the base z applied on the left.
    let mut n = ListenNode::new("Listen1", start);
    let r = n.handle(1, Ok(Packet::new(Header::Tmsct, "m1,Move_PTP(\"CPP\",5,0,0,0,0,30,20,200,0,false)")));
    assert_eq!(r[0].data, "m1,OK");
    n.complete_motions();
    let p = n.pose();
    assert!((p.position_mm[0] - 405.0).abs() < 1e-9 && (p.position_mm[2] - 400.0).abs() < 1e-9);
    let want = rotation_from_rxyz(0.0, 0.0, 30f64.to_radians()) * start.rotation();
    assert!((p.rotation() - want).norm() < 1e-9, "{} vs {want}", p.rotation());
    // Tool: +10 mm along the tool's z, which points down at Rx = 180°: the base z drops by 10.
    let mut n = ListenNode::new("Listen1", start);
    let r = n.handle(1, Ok(Packet::new(Header::Tmsct, "m2,Move_PTP(\"TPP\",0,0,10,0,0,90,20,200,0,false)")));
    assert_eq!(r[0].data, "m2,OK");
    n.complete_motions();
    let p = n.pose();
    assert!((p.position_mm[2] - 390.0).abs() < 1e-9, "{:?}", p.position_mm);
    assert!((p.position_mm[0] - 400.0).abs() < 1e-9 && (p.position_mm[1] + 120.0).abs() < 1e-9);
    let want = start.rotation() * rotation_from_rxyz(0.0, 0.0, 90f64.to_radians());
    assert!((p.rotation() - want).norm() < 1e-9);
    // A missing argument is not run.
    let r = n.handle(1, Ok(Packet::new(Header::Tmsct, "m4,Move_PTP(\"CPP\",0,0,10,0,0,20,200,0,false)")));
    assert_eq!(r[0].data, "m4,ERROR;1");
}

#[test]
fn pvt_batches_queue_their_points_and_points_need_pvt_mode() {
    let mut n = node();
    let batch = "PVTEnter(1)\r\nPVTPoint(417.5,-122.3,340,180,0,90,0,0,-5,0,0,0,0.5)\r\n\
                 PVTPoint(417.5,-122.3,335,180,2,90,0,0,0,0,0,0,0.4)\r\nPVTExit()\r\nQueueTag(3)";
    let r = n.handle(1, Ok(Packet::new(Header::Tmsct, format!("p1,{batch}"))));
    assert_eq!(r[0].data, "p1,OK");
    assert_eq!(n.queued().len(), 3, "two points and a tag");
    assert!(matches!(n.queued()[0], Motion::Timed { duration_s, .. } if (duration_s - 0.5).abs() < 1e-12));
    let pushed = n.complete_motions();
    assert_eq!(pushed, vec![Packet::new(Header::Tmsta, "01,03,true")]);
    assert_eq!(n.pose().values(), [417.5, -122.3, 335.0, 180.0, 2.0, 90.0]);
    // A point outside PVT mode, joint PVT, a zero duration, a PTP inside PVT: not run.
    for (id, text, line) in [
        ("p2", "PVTPoint(1,2,3,180,0,90,0,0,0,0,0,0,0.5)", 1),
        ("p3", "PVTEnter(2)", 1),
        ("p4", "PVTEnter(1)\r\nPVTPoint(1,2,3,180,0,90,0,0,0,0,0,0,0)\r\nPVTExit()", 2),
        ("p5", "PVTEnter(1)\r\nPTP(\"CPP\",1,2,3,180,0,90,20,200,0,false)\r\nPVTExit()", 2),
    ] {
        let r = n.handle(1, Ok(Packet::new(Header::Tmsct, format!("{id},{text}"))));
        assert_eq!(r[0].data, format!("{id},ERROR;{line}"), "{text}");
    }
    assert!(n.queued().is_empty(), "nothing of a refused script is queued");
}

fn script(n: &mut ListenNode, conn: u64, id: &str, text: &str) -> Vec<String> {
    n.handle(conn, Ok(Packet::new(Header::Tmsct, format!("{id},{text}")))).iter().map(|p| p.data.clone()).collect()
}

fn outbox(n: &mut ListenNode) -> Vec<(u64, String)> {
    n.take_outbox().into_iter().map(|(c, p)| (c, p.data)).collect()
}

#[test]
fn drivers_argument_forms_scalars_arrays_and_joint_targets() {
    // techmanpy writes six values as one array; tmr_ros2 as six scalars: the same motion.
    let mut n = node();
    for (id, text) in [
        ("a1", "PTP(\"CPP\",{400,-120,400,180,0,90},20,200,0,true)"),
        ("a2", "PTP(\"CPP\",400,-120,400,180,0,90,20,200,0,true)"),
        ("a3", "PTP(\"CPP\",{400,-120,400,180,0,90},20,200,0,true,{0,2,4})"),
        ("a4", "Line(\"CAP\",{400,-120,390,180,0,90},100,200,0,true)"),
        ("a5", "Line(\"CPR\",400,-120,390,180,0,90,50,200,5,false)"),
        ("a6", "PLine(\"CAP\",{400,-120,380,180,0,90},150,200,0)"),
        ("a7", "Move_Line(\"TAP\",{0,0,5,0,0,0},100,200,0,false)"),
        ("a8", "ChangeTCP({0,0,100,0,0,0},1.5,{0,0,0,0,0,0,0,0,0})\r\nChangeLoad(1.2)\r\nChangeBase({0,0,0,0,0,0})"),
    ] {
        assert_eq!(script(&mut n, 1, id, text), [format!("{id},OK")], "{text}");
    }
    assert_eq!(n.queued().len(), 7, "seven motions, three no-ops");
    assert_eq!(n.queued()[0], n.queued()[1], "array and scalar forms are the same move");
    // Refused: a PLine in joint angles (not described by the sources), a circle, a bad pose
    // configuration, a speed of 0 %, a mm/s speed in a percent format, a PTP("TPP").
    for (id, text) in [
        ("b1", "PLine(\"JAP\",{0,0,90,0,90,0},100,200,0)"),
        ("b2", "Circle(\"CAP\",{1,2,3,4,5,6},{1,2,3,4,5,6},100,200,0,360,false)"),
        ("b3", "PTP(\"CPP\",{400,-120,400,180,0,90},20,200,0,true,{0,2})"),
        ("b4", "PTP(\"JPP\",{0,0,90,0,90,0},0,200,0,false)"),
        ("b5", "Line(\"CPP\",{400,-120,390,180,0,90},150,200,0,true)"),
        ("b6", "PTP(\"TPP\",{400,-120,400,180,0,90},20,200,0,true)"),
        ("b7", "PTP(\"CPP\",{400,-120,400,180,0},20,200,0,true)"),
    ] {
        assert_eq!(script(&mut n, 1, id, text), [format!("{id},ERROR;1")], "{text}");
    }
    // A joint PTP: the joints are the target, the tool pose is their forward kinematics.
    let mut n = node();
    let joints = [10.0, -20.0, 100.0, -10.0, 90.0, 5.0];
    assert_eq!(script(&mut n, 1, "j1", "PTP(\"JPP\",10,-20,100,-10,90,5,50,100,0,false)\r\nQueueTag(4)"), ["j1,OK"]);
    n.complete_motions();
    assert_eq!(n.joints_deg(), Some(joints));
    let q = nalgebra::Vector6::from_iterator(joints.iter().map(|d: &f64| d.to_radians()));
    let frame = grl_manifold::tm5::forward_pose(&q);
    let p = n.pose().position_mm;
    assert!((p[0] - frame[(0, 3)] * 1000.0).abs() < 1e-9 && (p[2] - frame[(2, 3)] * 1000.0).abs() < 1e-9);
    // Joint-relative: degrees added to each joint.
    assert_eq!(script(&mut n, 1, "j2", "Move_PTP(\"JPP\",{5,0,0,0,0,-5},50,100,0,false)"), ["j2,OK"]);
    n.complete_motions();
    assert_eq!(n.joints_deg(), Some([15.0, -20.0, 100.0, -10.0, 90.0, 0.0]));
}

#[test]
fn queue_tag_with_wait_and_wait_queue_tag_hold_the_reply_on_their_connection() {
    let mut n = node();
    let ptp = "PTP(\"CPP\",{400,-120,390,180,0,90},20,200,0,false)";
    // QueueTag(n, 1): no reply until the tag is done; a script sent meanwhile waits behind it.
    assert!(script(&mut n, 1, "q1", &format!("{ptp}\r\nQueueTag(3,1)")).is_empty());
    assert!(script(&mut n, 2, "q2", "ChangeBase(\"RobotBase\")").is_empty(), "buffered behind the held script");
    assert_eq!(n.buffered_scripts(), 2);
    // Priority commands run at once even so.
    assert_eq!(script(&mut n, 2, "p1", "Pause()"), ["p1,OK"]);
    assert!(n.is_paused());
    assert_eq!(script(&mut n, 2, "p2", "Resume()"), ["p2,OK"]);
    // The identical packet resent on the same connection while pending is absorbed.
    assert!(script(&mut n, 1, "q1", &format!("{ptp}\r\nQueueTag(3,1)")).is_empty());
    assert_eq!(n.queued().len(), 2, "not queued twice");
    n.complete_motions();
    assert_eq!(outbox(&mut n), [(1, "q1,OK".to_string()), (2, "q2,OK".to_string())], "each to its own connection");
    assert_eq!(n.buffered_scripts(), 0);

    // WaitQueueTag(n, 500): the reply after 0.5 s of emulated time while the tag is pending.
    n.set_time(10.0);
    assert!(script(&mut n, 1, "w1", &format!("{ptp}\r\nQueueTag(4)\r\nWaitQueueTag(4,500)")).is_empty());
    n.set_time(10.49);
    assert!(outbox(&mut n).is_empty());
    n.set_time(10.5);
    assert_eq!(outbox(&mut n), [(1, "w1,OK".to_string())]);
    let tag4 = n.handle(1, Ok(Packet::new(Header::Tmsta, "01,4")));
    assert_eq!(tag4[0].data, "01,04,false", "timed out, the motion goes on");
    assert_eq!(n.queued().len(), 2);
    // Lines after a wait run only when the wait ends: the second PTP is queued after the tag.
    assert!(script(&mut n, 1, "w2", &format!("WaitQueueTag(4)\r\n{ptp}")).is_empty());
    assert_eq!(n.queued().len(), 2);
    assert!(matches!(n.pop_motion(), Some(Motion::To(_))));
    assert_eq!(n.pop_motion(), Some(Motion::Tag(4)));
    n.complete_tag(4);
    assert_eq!(outbox(&mut n), [(1, "w2,OK".to_string())]);
    assert_eq!(n.queued().len(), 1, "the PTP after the wait is queued now");
}

#[test]
fn stop_modes_end_scripts_as_asked_and_script_exit_lets_queued_motion_finish() {
    let ptp = "PTP(\"CPP\",{400,-120,390,180,0,90},20,200,0,false)";
    let held = format!("{ptp}\r\nQueueTag(1,1)\r\n{ptp}");
    // 0: the motion is cleared, the held script goes on (its next PTP is queued).
    let mut n = node();
    assert!(script(&mut n, 1, "h", &held).is_empty());
    assert_eq!(script(&mut n, 2, "s", "StopAndClearBuffer(0)"), ["s,OK"]);
    assert_eq!(outbox(&mut n), [(1, "h,OK".to_string())]);
    assert_eq!(n.queued().len(), 1, "the rest of the script ran");
    // 1: the held script ends where it is; a buffered one still runs.
    let mut n = node();
    assert!(script(&mut n, 1, "h", &held).is_empty());
    assert!(script(&mut n, 1, "b", "ChangeBase(\"RobotBase\")").is_empty());
    assert_eq!(script(&mut n, 2, "s", "StopAndClearBuffer(1)"), ["s,OK"]);
    assert_eq!(outbox(&mut n), [(1, "h,OK".to_string()), (1, "b,OK".to_string())]);
    assert!(n.queued().is_empty());
    // 2: the buffered scripts are dropped too (never run: ERROR).
    let mut n = node();
    assert!(script(&mut n, 1, "h", &held).is_empty());
    assert!(script(&mut n, 1, "b", ptp).is_empty());
    assert_eq!(script(&mut n, 2, "s", "StopAndClearBuffer(2)"), ["s,OK"]);
    assert_eq!(outbox(&mut n), [(1, "h,OK".to_string()), (1, "b,ERROR;1".to_string())]);
    assert!(n.queued().is_empty(), "nothing of the dropped script was queued");
    // ScriptExit(1): out of the node at once, the queued motion stays to finish.
    let mut n = node();
    assert_eq!(script(&mut n, 1, "m", &format!("{ptp}\r\nQueueTag(2)")), ["m,OK"]);
    assert_eq!(script(&mut n, 1, "x", "ScriptExit(1)"), ["x,OK"]);
    assert!(!n.is_active());
    assert_eq!(n.exit_path(), Some(true));
    assert_eq!(n.queued().len(), 2);
    assert_eq!(script(&mut n, 1, "y", ptp), ["F1"], "scripts refused outside the node");
    assert_eq!(n.complete_motions(), vec![Packet::new(Header::Tmsta, "01,02,true")]);
    // Unknown modes are errors.
    let mut n = node();
    assert_eq!(script(&mut n, 1, "e", "StopAndClearBuffer(3)"), ["e,ERROR;1"]);
    assert_eq!(script(&mut n, 1, "f", "ScriptExit(2)"), ["f,ERROR;1"]);
}

#[test]
fn pvt_mode_lasts_across_packets_of_one_connection_and_joint_pvt_moves_the_joints() {
    let mut n = node();
    assert_eq!(script(&mut n, 1, "v1", "PVTEnter(1)"), ["v1,OK"]);
    assert_eq!(script(&mut n, 1, "v2", "PVTPoint({400,-120,395,180,0,90},{0,0,-10,0,0,0},0.5)"), ["v2,OK"]);
    // Another connection is not in PVT mode.
    assert_eq!(script(&mut n, 2, "v2", "PVTPoint({400,-120,395,180,0,90},{0,0,-10,0,0,0},0.5)"), ["v2,ERROR;1"]);
    assert_eq!(script(&mut n, 1, "v3", "PVTPoint(400,-120,390,180,0,90,0,0,0,0,0,0,0.5)"), ["v3,OK"]);
    assert_eq!(script(&mut n, 1, "v4", "PVTExit()\r\nQueueTag(1)"), ["v4,OK"]);
    assert_eq!(script(&mut n, 1, "v5", "PVTPoint(400,-120,390,180,0,90,0,0,0,0,0,0,0.5)"), ["v5,ERROR;1"]);
    n.complete_motions();
    assert_eq!(n.pose().values(), [400.0, -120.0, 390.0, 180.0, 0.0, 90.0]);
    let joint_pvt = "PVTEnter(0)\r\nPVTPoint(0,10,90,0,90,0,0,0,0,0,0,0,0.5)\r\nPVTPoint(0,20,80,0,90,0,0,0,0,0,0,0,0.5)\r\nPVTExit()";
    assert_eq!(script(&mut n, 1, "v6", joint_pvt), ["v6,OK"]);
    n.complete_motions();
    assert_eq!(n.joints_deg(), Some([0.0, 20.0, 80.0, 0.0, 90.0, 0.0]));
}

#[test]
fn queue_tag_status_writes_the_tag_in_two_digits() {
    let mut n = node();
    assert_eq!(script(&mut n, 1, "t", "QueueTag(8)"), ["t,OK"]);
    let status = |n: &mut ListenNode, q: &str| n.handle(1, Ok(Packet::new(Header::Tmsta, q)))[0].data.clone();
    assert_eq!(status(&mut n, "01,8"), "01,08,false");
    n.complete_motions();
    assert_eq!(status(&mut n, "01,08"), "01,08,true");
    assert_eq!(status(&mut n, "01,12"), "01,12,none");
}

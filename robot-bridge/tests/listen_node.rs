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
        out.extend(node.handle(p).iter().map(ToString::to_string));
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
    let reply = n.handle(Ok(p));
    assert_eq!(reply[0].data, "4,ERROR;2;3");
    assert!(n.queued().is_empty(), "nothing of a failed script runs");
    // Unknown TMSTA sub-command: CPERR 04; a CPERR or a TMSVR sent to the Listen node: 03.
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsta, "07")))[0].to_string(), "$CPERR,2,04,*4C");
    assert_eq!(n.handle(Ok(Packet::new(Header::Cperr, "00")))[0].data, "03");
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsvr, "a,12,Nope")))[0].data, "03");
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
    let reply = n.handle(Ok(Packet::new(Header::Tmsct, format!("s1,{text}"))));
    assert_eq!(reply[0].data, "s1,OK");
    assert_eq!(n.queued().len(), 2);
    assert!(matches!(n.queued()[1], Motion::Tag(2)));
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsta, "01,2")))[0].data, "01,2,false", "pending until the move ends");
    // A resend of the same request is answered again without queueing twice.
    let resent = n.handle(Ok(Packet::new(Header::Tmsct, format!("s1,{text}"))));
    assert_eq!(resent, reply);
    assert_eq!(n.queued().len(), 2);
    let pushed = n.complete_motions();
    assert_eq!(pushed, vec![Packet::new(Header::Tmsta, "01,02,true")], "pushed as the manual's `01,01,true`");
    assert_eq!(
        grl_robot_bridge::messages::StatusReply::from_packet(&pushed[0]).unwrap(),
        grl_robot_bridge::messages::StatusReply::QueueTag { tag: 2, state: grl_robot_bridge::messages::TagState::Done }
    );
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsta, "01,2")))[0].data, "01,2,true");
    // The tool is where the script said, to the printed precision (0.0001 mm, 0.00001°).
    let now = n.pose().values();
    for (a, b) in now.iter().zip(checked.pose.pose().values()) {
        assert!((a - b).abs() < 1e-4, "{now:?}");
    }
    // StopAndClearBuffer empties the queue and forgets pending tags.
    n.handle(Ok(Packet::new(Header::Tmsct, format!("s2,{text}"))));
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsct, format!("s3,{}", script::STOP))))[0].data, "s3,OK");
    assert!(n.queued().is_empty());
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsta, "01,2")))[0].data, "01,2,none");
}

#[test]
fn move_ptp_offsets_in_the_base_and_in_the_tool_frame() {
    use grl_robot_bridge::pose::rotation_from_rxyz;
    let start = TmPose::from_values([400.0, -120.0, 400.0, 180.0, 0.0, 90.0]);
    // Base: +5 mm in x, rotation about the base z applied on the left.
    let mut n = ListenNode::new("Listen1", start);
    let r = n.handle(Ok(Packet::new(Header::Tmsct, "m1,Move_PTP(\"CPP\",5,0,0,0,0,30,20,200,0,false)")));
    assert_eq!(r[0].data, "m1,OK");
    n.complete_motions();
    let p = n.pose();
    assert!((p.position_mm[0] - 405.0).abs() < 1e-9 && (p.position_mm[2] - 400.0).abs() < 1e-9);
    let want = rotation_from_rxyz(0.0, 0.0, 30f64.to_radians()) * start.rotation();
    assert!((p.rotation() - want).norm() < 1e-9, "{} vs {want}", p.rotation());
    // Tool: +10 mm along the tool's z, which points down at Rx = 180°: the base z drops by 10.
    let mut n = ListenNode::new("Listen1", start);
    let r = n.handle(Ok(Packet::new(Header::Tmsct, "m2,Move_PTP(\"TPP\",0,0,10,0,0,90,20,200,0,false)")));
    assert_eq!(r[0].data, "m2,OK");
    n.complete_motions();
    let p = n.pose();
    assert!((p.position_mm[2] - 390.0).abs() < 1e-9, "{:?}", p.position_mm);
    assert!((p.position_mm[0] - 400.0).abs() < 1e-9 && (p.position_mm[1] + 120.0).abs() < 1e-9);
    let want = start.rotation() * rotation_from_rxyz(0.0, 0.0, 90f64.to_radians());
    assert!((p.rotation() - want).norm() < 1e-9);
    // Joint-relative moves and a missing argument are not run.
    let r = n.handle(Ok(Packet::new(Header::Tmsct, "m3,Move_PTP(\"JPP\",0,0,10,0,0,90,20,200,0,false)")));
    assert_eq!(r[0].data, "m3,ERROR;1");
    let r = n.handle(Ok(Packet::new(Header::Tmsct, "m4,Move_PTP(\"CPP\",0,0,10,0,0,20,200,0,false)")));
    assert_eq!(r[0].data, "m4,ERROR;1");
}

#[test]
fn pvt_batches_queue_their_points_and_points_need_pvt_mode() {
    let mut n = node();
    let batch = "PVTEnter(1)\r\nPVTPoint(417.5,-122.3,340,180,0,90,0,0,-5,0,0,0,0.5)\r\n\
                 PVTPoint(417.5,-122.3,335,180,2,90,0,0,0,0,0,0,0.4)\r\nPVTExit()\r\nQueueTag(3)";
    let r = n.handle(Ok(Packet::new(Header::Tmsct, format!("p1,{batch}"))));
    assert_eq!(r[0].data, "p1,OK");
    assert_eq!(n.queued().len(), 3, "two points and a tag");
    assert!(matches!(n.queued()[0], Motion::Timed { duration_s, .. } if (duration_s - 0.5).abs() < 1e-12));
    let pushed = n.complete_motions();
    assert_eq!(pushed, vec![Packet::new(Header::Tmsta, "01,03,true")]);
    assert_eq!(n.pose().values(), [417.5, -122.3, 335.0, 180.0, 2.0, 90.0]);
    // A point outside PVT mode, joint PVT, a zero duration, a PTP inside PVT: not run.
    for (id, text, line) in [
        ("p2", "PVTPoint(1,2,3,180,0,90,0,0,0,0,0,0,0.5)", 1),
        ("p3", "PVTEnter(0)", 1),
        ("p4", "PVTEnter(1)\r\nPVTPoint(1,2,3,180,0,90,0,0,0,0,0,0,0)\r\nPVTExit()", 2),
        ("p5", "PVTEnter(1)\r\nPTP(\"CPP\",1,2,3,180,0,90,20,200,0,false)\r\nPVTExit()", 2),
    ] {
        let r = n.handle(Ok(Packet::new(Header::Tmsct, format!("{id},{text}"))));
        assert_eq!(r[0].data, format!("{id},ERROR;{line}"), "{text}");
    }
    assert!(n.queued().is_empty(), "nothing of a refused script is queued");
}

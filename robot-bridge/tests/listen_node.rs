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
    assert_eq!(
        send(&mut n, "$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22"),
        ["$TMSVR,56,SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90},*39"]
    );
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
    // Unknown TMSTA sub-command: CPERR 04; a CPERR sent to the controller: 03; unknown item.
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsta, "07")))[0].to_string(), "$CPERR,2,04,*4C");
    assert_eq!(n.handle(Ok(Packet::new(Header::Cperr, "00")))[0].data, "03");
    assert_eq!(n.handle(Ok(Packet::new(Header::Tmsvr, "a,12,Nope")))[0].data, "a,0,04,NotExist");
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

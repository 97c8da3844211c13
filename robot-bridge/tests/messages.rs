//! The messages inside packets, against the manual's packets and both ways.

use grl_robot_bridge::codec::{Header, Packet, decode_all};
use grl_robot_bridge::messages::{
    MessageError, ProtocolError, Script, ScriptOutcome, ScriptReply, StatusReply, StatusRequest, SvrRead, SvrReply,
    TagState,
};

fn packet(text: &str) -> Packet {
    decode_all(format!("{text}\r\n").as_bytes()).remove(0).unwrap()
}

#[test]
fn scripts_and_replies() {
    let s = Script::new("1", "ChangeBase(\"RobotBase\")").unwrap();
    assert_eq!(s.to_packet().to_string(), "$TMSCT,25,1,ChangeBase(\"RobotBase\"),*08");
    assert_eq!(Script::from_packet(&s.to_packet()).unwrap(), s);
    // Several lines in one script.
    let multi = Script::new("7", "PVTEnter(1)\r\nPVTExit()\r\nQueueTag(1)").unwrap();
    assert_eq!(Script::from_packet(&packet(&multi.to_packet().to_string())).unwrap(), multi);
    assert!(matches!(Script::new("a,b", "x"), Err(MessageError::BadId(_))));
    assert!(matches!(Script::new("", "x"), Err(MessageError::BadId(_))));

    let ok = ScriptReply::from_packet(&packet("$TMSCT,4,1,OK,*5C")).unwrap();
    assert_eq!(ok, ScriptReply { id: "1".into(), outcome: ScriptOutcome::Ok { warnings: vec![] } });
    let warn = ScriptReply::from_packet(&packet("$TMSCT,8,2,OK;2;3,*52")).unwrap();
    assert_eq!(warn.outcome, ScriptOutcome::Ok { warnings: vec![2, 3] });
    let err = ScriptReply::from_packet(&packet("$TMSCT,9,4,ERROR;1,*02")).unwrap();
    assert_eq!(err.outcome, ScriptOutcome::Error { lines: vec![1] });
    for r in [ok, warn, err] {
        assert_eq!(ScriptReply::from_packet(&r.to_packet()).unwrap(), r);
    }
    assert_eq!(
        ScriptReply::from_packet(&packet("$TMSCT,9,0,Listen1,*4C")).err().map(|e| e.to_string()).unwrap_or_default(),
        "malformed TMSCT DATA '0,Listen1': the status is neither OK nor ERROR",
        "the unprompted Listen1 greeting is not a reply"
    );
}

#[test]
fn status_requests_and_replies() {
    assert_eq!(StatusRequest::ListenNode.to_packet().to_string(), "$TMSTA,2,00,*41");
    assert_eq!(StatusRequest::QueueTag(15).to_packet().to_string(), "$TMSTA,5,01,15,*6F");
    assert_eq!(StatusRequest::from_packet(&packet("$TMSTA,5,01,15,*6F")).unwrap(), StatusRequest::QueueTag(15));
    assert!(StatusRequest::from_packet(&Packet::new(Header::Tmsta, "07")).is_err(), "unknown sub-command");

    let active = StatusReply::from_packet(&packet("$TMSTA,15,00,true,Listen1,*79")).unwrap();
    assert_eq!(active, StatusReply::ListenNode { active: true, message: "Listen1".into() });
    let inactive = StatusReply::from_packet(&packet("$TMSTA,9,00,false,,*37")).unwrap();
    assert_eq!(inactive, StatusReply::ListenNode { active: false, message: String::new() });
    let none = StatusReply::from_packet(&packet("$TMSTA,10,01,15,none,*7D")).unwrap();
    assert_eq!(none, StatusReply::QueueTag { tag: 15, state: TagState::Unknown });
    let pushed = StatusReply::from_packet(&packet("$TMSTA,10,01,01,true,*64")).unwrap();
    assert_eq!(pushed, StatusReply::QueueTag { tag: 1, state: TagState::Done });
    for r in [active, inactive, none, pushed, StatusReply::User { code: 90, text: "1,2".into() }] {
        assert_eq!(StatusReply::from_packet(&r.to_packet()).unwrap(), r);
    }
    assert_eq!(
        StatusReply::ListenNode { active: true, message: "Listen1".into() }.to_packet().to_string(),
        "$TMSTA,15,00,true,Listen1,*79"
    );
}

#[test]
fn protocol_errors() {
    assert_eq!(ProtocolError::from_packet(&packet("$CPERR,2,02,*4A")).unwrap(), ProtocolError::Checksum);
    assert_eq!(ProtocolError::from_packet(&packet("$CPERR,2,F1,*3F")).unwrap(), ProtocolError::NotInListenNode);
    assert_eq!(ProtocolError::Checksum.to_packet().to_string(), "$CPERR,2,02,*4A");
    assert!(ProtocolError::from_packet(&Packet::new(Header::Cperr, "77")).is_err());
    assert!(matches!(
        ProtocolError::from_packet(&Packet::new(Header::Tmsct, "02")),
        Err(MessageError::WrongHeader { expected: Header::Cperr, got: Header::Tmsct })
    ));
}

#[test]
fn ethernet_slave_reads() {
    let read = SvrRead { id: "SVRpy0".into(), item: "Coord_Robot_Tool".into() };
    assert_eq!(read.to_packet().to_string(), "$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22");
    assert_eq!(SvrRead::from_packet(&read.to_packet()).unwrap(), Some(read));
    let reply =
        SvrReply::from_packet(&packet("$TMSVR,56,SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90},*39"))
            .unwrap();
    assert_eq!(
        reply,
        SvrReply::Value {
            id: "SVRpy0".into(),
            item: "Coord_Robot_Tool".into(),
            values: vec![417.5, -122.3, 343.9, 180.0, 0.0, 90.0]
        }
    );
    assert_eq!(reply.to_packet().to_string(), "$TMSVR,56,SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90},*39");
    let ok = SvrReply::from_packet(&packet("$TMSVR,10,T9,0,00,OK,*16")).unwrap();
    assert_eq!(ok, SvrReply::Response { id: "T9".into(), code: "00".into(), text: "OK".into() });
    assert!(SvrReply::from_packet(&Packet::new(Header::Tmsvr, "a,12,X={1,nan}")).is_err());
    assert!(SvrReply::from_packet(&Packet::new(Header::Tmsvr, "a,12,X={1,two}")).is_err());
}

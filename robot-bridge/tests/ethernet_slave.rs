//! The emulator's Ethernet Slave (port 5891) over real TCP: the manual's bytes where it gives
//! them (checksums computed by `codec::checksum`), multi-item reads, JSON, writes read back,
//! the response codes, and the robot's state as the items report it.

use crate::support::{LOCKSTEP, Raw, control, frame, ptp_script, start, wire, zenoh_session};
use grl_robot_bridge::codec::checksum;
use grl_robot_bridge::emulator::DEFAULT_START_POSE;
use grl_robot_bridge::pose::TmPose;

/// `$TMSVR,<LEN>,<data>,*<CS>` with the checksum from the library's `checksum`.
fn svr(data: &str) -> String {
    let body = format!("TMSVR,{},{data},", data.len());
    format!("${body}*{:02X}", checksum(body.as_bytes()))
}

/// The one reply's DATA to `data` sent on the slave.
async fn ask(slave: &mut Raw, data: &str) -> String {
    slave.write(&wire("TMSVR", data)).await;
    let packet = slave.read_packet().await;
    assert_eq!(packet.to_string(), svr(&packet.data), "framed as the manual frames it");
    assert_eq!(packet.header, grl_robot_bridge::codec::Header::Tmsvr);
    packet.data
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_manuals_bytes_read_and_write() {
    let running = start(LOCKSTEP).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    // Move the tool to the manual's pose; the move ends at the pose sent exactly.
    let pose = TmPose::from_values([417.5, -122.3, 343.9, 180.0, 0.0, 90.0]);
    let replies = node.ask(&wire("TMSCT", &format!("m,{}", ptp_script(&pose, 50, 100, 1))), 2).await;
    assert_eq!(replies[0], frame("TMSCT", "m,OK"));

    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let read = b"$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22\r\n";
    assert_eq!(svr("SVRpy0,12,Coord_Robot_Tool"), "$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22");
    assert_eq!(slave.ask(read, 1).await, ["$TMSVR,56,SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90},*39"]);
    // A write, answered with the manual's OK.
    assert_eq!(slave.ask(&wire("TMSVR", "T9,2,Ctrl_DO3=1"), 1).await, ["$TMSVR,10,T9,0,00,OK,*16"]);
    assert_eq!(ask(&mut slave, "r,12,Ctrl_DO3").await, "r,12,Ctrl_DO3=1");
    assert_eq!(ask(&mut slave, "T9,2,Ctrl_DO3=false").await, "T9,0,00,OK");
    assert_eq!(ask(&mut slave, "r,12,Ctrl_DO3").await, "r,12,Ctrl_DO3=0");
    // The outputs belong to the controller: another client reads what this one wrote.
    assert_eq!(ask(&mut slave, "w,2,End_DO1=true").await, "w,0,00,OK");
    let mut other = Raw::connect(running.ethernet_slave_addr).await;
    assert_eq!(ask(&mut other, "o,12,End_DO1").await, "o,12,End_DO1=1");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn several_items_in_one_read_and_in_json() {
    let running = start(LOCKSTEP).await;
    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let [x, y, z, a, b, c] = DEFAULT_START_POSE.values();
    let pose = format!("{{{x},{y},{z},{a},{b},{c}}}");
    assert_eq!(pose, "{400,-120,400,180,0,90}");
    let reply = ask(&mut slave, "m,12,Robot_Model\r\nCoord_Robot_Tool\r\nCoord_Robot_Flange\r\nProject_Run").await;
    assert_eq!(
        reply,
        format!(
            "m,12,Robot_Model=\"TM5-900\"\r\nCoord_Robot_Tool={pose}\r\nCoord_Robot_Flange={pose}\r\nProject_Run=true"
        )
    );
    let reply =
        ask(&mut slave, "s,12,Robot_Error\r\nError_Code\r\nRobot_Link\r\nESTOP\r\nMA_Mode\r\nProject_Speed").await;
    assert_eq!(
        reply,
        "s,12,Robot_Error=false\r\nError_Code=0\r\nRobot_Link=true\r\nESTOP=false\r\nMA_Mode=1\r\nProject_Speed=100"
    );

    let reply = ask(&mut slave, "j,13,Coord_Base_Tool\r\nJoint_Angle\r\nProject_Pause").await;
    let json = reply.strip_prefix("j,3,").expect("a mode-3 reply");
    let v: serde_json::Value = serde_json::from_str(json).expect("JSON");
    let list = v.as_array().expect("an array");
    assert_eq!(list.len(), 3);
    assert_eq!(list[0]["Item"], "Coord_Base_Tool");
    let got: Vec<f64> = list[0]["Value"].as_array().unwrap().iter().map(|n| n.as_f64().unwrap()).collect();
    assert_eq!(got, DEFAULT_START_POSE.values());
    assert_eq!(list[1]["Item"], "Joint_Angle");
    let joints = list[1]["Value"].as_array().expect("joints");
    assert_eq!(joints.len(), 6);
    assert!(joints.iter().all(|j| j.as_f64().is_some_and(f64::is_finite)));
    assert_eq!(list[2], serde_json::json!({"Item": "Project_Pause", "Value": false}));
    // The same read asked as JSON, and a JSON write read back.
    let reply = ask(&mut slave, r#"k,13,[{"Item":"Robot_Model"}]"#).await;
    assert_eq!(reply, r#"k,3,[{"Item":"Robot_Model","Value":"TM5-900"}]"#);
    assert_eq!(ask(&mut slave, r#"w,3,[{"Item":"Ctrl_DO15","Value":1}]"#).await, "w,0,00,OK");
    assert_eq!(ask(&mut slave, "r,12,Ctrl_DO15").await, "r,12,Ctrl_DO15=1");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_response_codes() {
    let running = start(LOCKSTEP).await;
    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    assert_eq!(ask(&mut slave, "a,2,Coord_Robot_Tool={1,2,3,4,5,6}").await, "a,0,05,ReadOnly;Coord_Robot_Tool");
    assert_eq!(ask(&mut slave, "a,2,Robot_Model=\"TM12\"").await, "a,0,05,ReadOnly;Robot_Model");
    assert_eq!(ask(&mut slave, "a,2,Ctrl_DO3=7").await, "a,0,07,ValueError;Ctrl_DO3");
    assert_eq!(ask(&mut slave, "a,2,Ctrl_DO3=1\r\nNo_Such_Item=1").await, "a,0,04,NotExist;No_Such_Item");
    assert_eq!(ask(&mut slave, "a,12,Ctrl_DO3").await, "a,12,Ctrl_DO3=0", "a refused write writes nothing");
    assert_eq!(ask(&mut slave, "a,12,Coord_Nowhere").await, "a,0,04,NotExist;Coord_Nowhere");
    assert_eq!(ask(&mut slave, "a,2,Ctrl_DO3").await, "a,0,03,InvalidData;a line is not item=value");
    assert_eq!(ask(&mut slave, "b,11,Coord_Robot_Tool").await, "b,0,01,NotSupport");
    assert_eq!(ask(&mut slave, "b,1,Coord_Robot_Tool").await, "b,0,01,NotSupport");
    assert_eq!(ask(&mut slave, "b,42,Coord_Robot_Tool").await, "b,0,01,NotSupport");
    let many = vec!["ESTOP"; 65].join("\r\n");
    assert_eq!(ask(&mut slave, &format!("c,12,{many}")).await, "c,0,03,InvalidData;more than 64 items");
    // The port split is kept: scripts and status on the slave are header errors.
    assert_eq!(slave.ask(&wire("TMSCT", "1,ScriptExit()"), 1).await, [frame("CPERR", "03")]);
    assert_eq!(slave.ask(b"$TMSTA,2,00,*41\r\n", 1).await, [frame("CPERR", "03")]);
    assert_eq!(slave.ask(&wire("TMSVR", "no-mode"), 1).await, [frame("CPERR", "04")]);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn project_run_and_robot_error_follow_the_flow() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let mut node = Raw::connect(running.listen_node_addr).await;
    let mut slave = Raw::connect(running.ethernet_slave_addr).await;
    let state = "s,12,Project_Run\r\nRobot_Error\r\nError_Code";
    assert_eq!(ask(&mut slave, state).await, "s,12,Project_Run=true\r\nRobot_Error=false\r\nError_Code=0");
    assert_eq!(node.ask(&wire("TMSCT", "e1,ScriptExit()"), 1).await, [frame("TMSCT", "e1,OK")]);
    assert_eq!(ask(&mut slave, state).await, "s,12,Project_Run=false\r\nRobot_Error=false\r\nError_Code=0");

    assert_eq!(control(&session, "enter", "").await, Ok("entered the Listen node".to_string()));
    assert_eq!(node.read_one().await, "$TMSCT,9,0,Listen1,*4C", "greeted on entering the node");
    assert_eq!(ask(&mut slave, state).await, "s,12,Project_Run=true\r\nRobot_Error=false\r\nError_Code=0");
    // An unreachable pose stops the project on an error, until it is started again.
    let mut far = DEFAULT_START_POSE;
    far.position_mm[0] = 2000.0;
    let script = ptp_script(&far, 20, 200, 4);
    assert_eq!(node.ask(&wire("TMSCT", &format!("u1,{script}")), 1).await, [frame("TMSCT", "u1,OK")]);
    assert_eq!(ask(&mut slave, state).await, "s,12,Project_Run=false\r\nRobot_Error=true\r\nError_Code=1");
    assert_eq!(control(&session, "enter", "").await, Ok("entered the Listen node".to_string()));
    assert_eq!(ask(&mut slave, state).await, "s,12,Project_Run=true\r\nRobot_Error=false\r\nError_Code=0");
    session.close().await.expect("close");
    running.shutdown().await;
}

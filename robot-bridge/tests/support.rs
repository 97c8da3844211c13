//! Shared setup of the tests over TCP and Zenoh: an emulator on ephemeral ports, a raw TCP
//! client that writes exact bytes and reads whole `\r\n`-terminated packets, framing written out
//! by hand, the control queries, and the trapezoid time rule of a `PTP` written independently.

use grl_manifold::tm5;
use grl_robot_bridge::codec::checksum;
use grl_robot_bridge::emulator::{self, Clock, EmulatorConfig, RunningEmulator};
use grl_robot_bridge::pose::TmPose;
use nalgebra::Vector6;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// The longest any single wait of a test may take.
pub const WAIT: Duration = Duration::from_secs(3);

/// The lockstep clock with a 0.3 s dwell.
pub const LOCKSTEP: Clock = Clock::Lockstep { dwell_s: 0.3 };
/// Wall time.
pub const REALTIME: Clock = Clock::Realtime { time_scale: 1.0 };

/// An emulator on 127.0.0.1 with ephemeral ports.
pub async fn start(clock: Clock) -> RunningEmulator {
    start_with(EmulatorConfig { clock, ..EmulatorConfig::default() }).await
}

/// An emulator with `config` on 127.0.0.1 with ephemeral ports.
pub async fn start_with(config: EmulatorConfig) -> RunningEmulator {
    let config = EmulatorConfig {
        listen_node_addr: "127.0.0.1:0".into(),
        ethernet_slave_addr: "127.0.0.1:0".into(),
        zenoh_listen: vec!["tcp/127.0.0.1:0".into()],
        ..config
    };
    tokio::time::timeout(Duration::from_secs(5), emulator::start(config))
        .await
        .expect("the emulator starts in time")
        .expect("the emulator starts")
}

/// `$HEADER,LEN,DATA,*CS` (without `\r\n`), LEN and CS computed here.
pub fn frame(header: &str, data: &str) -> String {
    let body = format!("{header},{},{data},", data.len());
    format!("${body}*{:02X}", checksum(body.as_bytes()))
}

/// [`frame`] with the final `\r\n`, as bytes.
pub fn wire(header: &str, data: &str) -> Vec<u8> {
    format!("{}\r\n", frame(header, data)).into_bytes()
}

/// A raw TCP client: exact bytes out, whole packets (as text, without `\r\n`) in.
pub struct Raw {
    stream: TcpStream,
    buf: Vec<u8>,
}

impl Raw {
    /// Connects to `addr`.
    pub async fn connect(addr: std::net::SocketAddr) -> Raw {
        let stream =
            tokio::time::timeout(WAIT, TcpStream::connect(addr)).await.expect("connect in time").expect("connect");
        stream.set_nodelay(true).expect("nodelay");
        Raw { stream, buf: Vec::new() }
    }

    /// Writes `bytes` in one write.
    pub async fn write(&mut self, bytes: &[u8]) {
        self.stream.write_all(bytes).await.expect("write");
    }

    fn take_packet(&mut self) -> Option<String> {
        let end = self.buf.windows(2).position(|w| w == b"\r\n")?;
        let p = String::from_utf8(self.buf[..end].to_vec()).expect("UTF-8 from the emulator");
        self.buf.drain(..end + 2);
        Some(p)
    }

    /// The next `n` packets, failing the test if they do not all come within `within`.
    pub async fn read_within(&mut self, n: usize, within: Duration) -> Vec<String> {
        let deadline = tokio::time::Instant::now() + within;
        let mut out = Vec::new();
        let mut chunk = [0u8; 4096];
        while out.len() < n {
            if let Some(p) = self.take_packet() {
                out.push(p);
                continue;
            }
            let read = tokio::time::timeout_at(deadline, self.stream.read(&mut chunk))
                .await
                .unwrap_or_else(|_| panic!("only {} of {n} packets within {within:?}: {out:?}", out.len()));
            let k = read.expect("read");
            assert!(k > 0, "the emulator closed the connection after {out:?}");
            self.buf.extend_from_slice(&chunk[..k]);
        }
        out
    }

    /// The next packet decoded by its `LEN` (its `DATA` may hold `\r\n`, as a multi-item
    /// Ethernet Slave reply does), asserting its bytes are its canonical encoding.
    pub async fn read_packet(&mut self) -> grl_robot_bridge::codec::Packet {
        let deadline = tokio::time::Instant::now() + WAIT;
        let mut chunk = [0u8; 4096];
        loop {
            let mut decoder = grl_robot_bridge::codec::Decoder::default();
            decoder.push(&self.buf);
            if let Some(p) = decoder.next_packet() {
                let p = p.expect("a well-formed packet");
                let bytes = p.encode();
                assert_eq!(self.buf[..bytes.len()], bytes[..], "the packet's bytes are its encoding");
                self.buf.drain(..bytes.len());
                return p;
            }
            let read = tokio::time::timeout_at(deadline, self.stream.read(&mut chunk))
                .await
                .unwrap_or_else(|_| panic!("no whole packet within {WAIT:?}"));
            let k = read.expect("read");
            assert!(k > 0, "the emulator closed the connection");
            self.buf.extend_from_slice(&chunk[..k]);
        }
    }

    /// The next `n` packets within [`WAIT`].
    pub async fn read(&mut self, n: usize) -> Vec<String> {
        self.read_within(n, WAIT).await
    }

    /// The one next packet.
    pub async fn read_one(&mut self) -> String {
        self.read(1).await.remove(0)
    }

    /// Writes a request and returns the `n` packets that answer it.
    pub async fn ask(&mut self, request: &[u8], n: usize) -> Vec<String> {
        self.write(request).await;
        self.read(n).await
    }

    /// Asserts that nothing (not even a partial packet) arrives for `quiet`.
    pub async fn assert_silent(&mut self, quiet: Duration) {
        assert!(self.buf.is_empty(), "bytes left over: {:?}", String::from_utf8_lossy(&self.buf));
        let mut chunk = [0u8; 256];
        if let Ok(r) = tokio::time::timeout(quiet, self.stream.read(&mut chunk)).await {
            let k = r.expect("read");
            panic!("unexpected bytes: {:?}", String::from_utf8_lossy(&chunk[..k]));
        }
    }
}

/// A Zenoh client session to the emulator.
pub async fn zenoh_session(running: &RunningEmulator) -> zenoh::Session {
    let config = grl_client::zenoh::client_config(&running.zenoh_locators).expect("zenoh client config");
    tokio::time::timeout(WAIT, zenoh::open(config)).await.expect("zenoh opens in time").expect("zenoh opens")
}

/// A control query `grl/robot/tm5/emulator/<op>`: the reply's text, or its error's.
pub async fn control(session: &zenoh::Session, op: &str, payload: &str) -> Result<String, String> {
    let key = format!("grl/robot/tm5/emulator/{op}");
    let replies = session.get(key.as_str()).payload(payload.to_string()).timeout(WAIT).await.expect("get");
    let reply = tokio::time::timeout(WAIT, replies.recv_async()).await.expect("a reply in time").expect("a reply");
    match reply.result() {
        Ok(sample) => Ok(String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned()),
        Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
    }
}

/// The joints the emulator starts from: the start pose solved from the TM5's home.
pub fn start_joints(start: &TmPose) -> Vector6<f64> {
    tm5::inverse_pose(&start.position_m(), &start.rotation(), &Vector6::from_column_slice(&tm5::HOME))
        .expect("the start pose is reachable")
}

/// The duration of a synchronised `PTP` from joints `from` to `to` at `speed_percent` with
/// acceleration time `accel_ms`: each joint `T_j = d_j/v_j + t_a` if it reaches its top speed
/// (`d_j ≥ v_j t_a`), else `2√(d_j t_a / v_j)`; the move takes the slowest joint's time.
pub fn ptp_time(from: &Vector6<f64>, to: &Vector6<f64>, speed_percent: f64, accel_ms: f64) -> f64 {
    let t_a = accel_ms / 1000.0;
    let mut longest = 0.0_f64;
    for j in 0..6 {
        let d = (to[j] - from[j]).abs();
        let v = speed_percent / 100.0 * tm5::MAX_JOINT_SPEED[j];
        let t = if d == 0.0 {
            0.0
        } else if d >= v * t_a {
            d / v + t_a
        } else {
            2.0 * (d * t_a / v).sqrt()
        };
        longest = longest.max(t);
    }
    longest
}

/// A pose tilted by `deg` about the base x axis (applied on the left) from `from`, same position.
pub fn tilted(from: &TmPose, axis: [f64; 3], deg: f64) -> TmPose {
    let q = grl_manifold::UnitQuat::from_axis_angle(axis, deg.to_radians())
        .expect("axis")
        .mul(&from.orientation().expect("finite"));
    TmPose::from_position_orientation(from.position_m(), &q)
}

/// `PTP("CPP", …)` to `pose` (values in Rust's round-trip form, so the commanded pose is `pose`
/// exactly) followed by `QueueTag(tag)`.
pub fn ptp_script(pose: &TmPose, speed_percent: u32, accel_ms: u32, tag: u8) -> String {
    let v = pose.values().map(|x| format!("{x}"));
    format!("PTP(\"CPP\",{},{speed_percent},{accel_ms},0,false)\r\nQueueTag({tag})", v.join(","))
}

/// The joints a `PTP` to `to` from joints `from` ends at (the IK warm-started from `from`).
pub fn joints_of(to: &TmPose, from: &Vector6<f64>) -> Vector6<f64> {
    tm5::inverse_pose(&to.position_m(), &to.rotation(), from).expect("reachable")
}

/// Position distance (mm) and rotation angle (°) between two poses.
pub fn pose_error(a: &TmPose, b: &TmPose) -> (f64, f64) {
    let d = (a.position_m() - b.position_m()).norm() * 1000.0;
    let r = grl_robot_bridge::envelope::rotation_angle_deg(&a.orientation().unwrap(), &b.orientation().unwrap());
    (d, r)
}

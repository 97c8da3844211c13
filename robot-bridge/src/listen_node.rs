//! The controller side of the protocol, as a state machine without I/O: what a TM5 in a running
//! Listen node answers to each packet, and what its motion queue does. The `tm-emulator` will
//! put it behind TCP (ports 5890 / 5891) with the TM5-900's kinematics and time; tests drive it
//! packet by packet.
//!
//! What it answers, as the controller does (Techman's manual and drivers):
//! - `TMSCT <id>,<script>` inside the Listen node: `<id>,OK` once every line is queued or run,
//!   `<id>,ERROR;l;…` (nothing run) when a line is not a command it knows; outside the node
//!   `CPERR F1`. The id is echoed exactly; a request repeated with the same id and script gets
//!   the same reply without running again (clients resend what got no answer).
//! - `TMSTA 00`: `00,true,<node>` / `00,false,`; `TMSTA 01,<tag>`: `01,<tag>,true|false|none`;
//!   another sub-command: `CPERR 04`. When a tag completes, `01,<tag>,true` is pushed unprompted.
//! - `TMSVR`: `CPERR 03` — the Ethernet Slave ([`crate::ethernet_slave`]) answers it, on its port.
//! - A packet the codec refuses: `CPERR 01`/`02`/`03`/`04` ([`crate::codec::CodecError::cperr`]).
//!
//! Scripts it runs: `PTP("CPP", …)`, `Line("CPP", …)`, `Move_PTP("CPP"|"TPP", …)` (relative),
//! `PVTEnter(1)` / `PVTPoint(…)` / `PVTExit()` (Cartesian PVT), `QueueTag(n)`,
//! `WaitQueueTag(n[, timeout_ms])` (the script's reply waits until tag n is done or the queue is
//! cleared; the timeout is accepted and not emulated), `ChangeBase`, `StopAndClearBuffer()`,
//! `ScriptExit()`.
//!
//! Motions are queued in order; [`ListenNode::complete_motions`] runs the whole queue at once,
//! while the emulator takes them one by one ([`ListenNode::pop_motion`]) and gives each its time.
//! `StopAndClearBuffer()` empties the queue at once; `ScriptExit()` leaves the Listen node.

use crate::codec::{CodecError, Header, Packet};
use crate::messages::{ProtocolError, Script, ScriptOutcome, ScriptReply, StatusReply, StatusRequest, TagState};
use crate::pose::TmPose;
use crate::script::MAX_QUEUE_TAG;
use std::collections::{HashMap, VecDeque};

/// How a move is interpolated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// `PTP`: in joint space.
    Joint,
    /// `Line`: a straight line of the tool.
    Line,
}

/// A move to a Cartesian pose, as written in the script.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// The target pose.
    pub pose: TmPose,
    /// `PTP` or `Line`.
    pub path: Path,
    /// Speed in percent of the maximum (`PTP`) — for `Line("CPP")` also a percentage.
    pub speed_percent: f64,
    /// Time to reach that speed, in milliseconds.
    pub accel_ms: f64,
}

/// The frame a relative move's offsets are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// `"CPP"`: the robot base (offsets added in the base, rotation applied on the left).
    Base,
    /// `"TPP"`: the tool (offsets along the tool's axes, rotation applied on the right).
    Tool,
}

/// `Move_PTP("CPP"|"TPP", dx, dy, dz, dRx, dRy, dRz, speed %, accel ms, blend %, precise)`: a
/// point-to-point move by an offset from where the tool is when the move starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeMove {
    /// Base or tool.
    pub frame: Frame,
    /// `dx, dy, dz` (mm), `dRx, dRy, dRz` (degrees, `R = Rz·Ry·Rx`).
    pub delta: [f64; 6],
    /// Speed in percent.
    pub speed_percent: f64,
    /// Acceleration time (ms).
    pub accel_ms: f64,
}

impl RelativeMove {
    /// The pose this move reaches from `from`: in the base, `p' = p + d`, `R' = R_d·R`; in the
    /// tool, `p' = p + R·d`, `R' = R·R_d`.
    #[must_use]
    pub fn target(&self, from: &TmPose) -> TmPose {
        let [dx, dy, dz, a, b, c] = self.delta;
        let d = nalgebra::Vector3::new(dx, dy, dz);
        let rd = crate::pose::rotation_from_rxyz(a.to_radians(), b.to_radians(), c.to_radians());
        let r = from.rotation();
        let p = nalgebra::Vector3::from(from.position_mm);
        let (p, r) = match self.frame {
            Frame::Base => (p + d, rd * r),
            Frame::Tool => (p + r * d, r * rd),
        };
        let [x, y, z] = crate::pose::rxyz_from_rotation(&r).map(f64::to_degrees);
        TmPose { position_mm: [p.x, p.y, p.z], rotation_deg: [x, y, z] }
    }

    /// As an absolute move from `from`.
    #[must_use]
    pub fn resolve(&self, from: &TmPose) -> Move {
        Move { pose: self.target(from), path: Path::Joint, speed_percent: self.speed_percent, accel_ms: self.accel_ms }
    }
}

/// One queued motion.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Move to a pose (`PTP("CPP", …)` or `Line("CPP", …)`).
    To(Move),
    /// Move by an offset (`Move_PTP`).
    Relative(RelativeMove),
    /// A PVT point (`PVTPoint(x, y, z, Rx, Ry, Rz, vx, …, vRz, duration)` inside
    /// `PVTEnter(1)` … `PVTExit()`): reach the pose in exactly `duration_s`, the tool moving on a
    /// straight line with its orientation slerped (the velocities are accepted and not used).
    Timed {
        /// The pose.
        pose: TmPose,
        /// Seconds.
        duration_s: f64,
    },
    /// Mark the point of the queue that `QueueTag(n)` names.
    Tag(u8),
}

/// A parsed script line.
#[derive(Debug, Clone, PartialEq)]
enum Command {
    Motion(Motion),
    Stop,
    Exit,
    /// `WaitQueueTag(tag[, timeout_ms])`: the script's reply waits until the tag is done.
    Wait(u8),
    /// Accepted and without effect here (e.g. `ChangeBase("RobotBase")`).
    NoOp,
}

/// Most replies remembered for de-duplicating resent requests.
const MAX_REMEMBERED: usize = 64;

/// The controller's state (see the module docs).
#[derive(Debug, Clone)]
pub struct ListenNode {
    name: String,
    active: bool,
    pose: TmPose,
    joints_deg: Option<[f64; 6]>,
    queue: VecDeque<Motion>,
    tags: HashMap<u8, TagState>,
    replies: VecDeque<(String, String, Packet)>,
    halted: bool,
    held: Vec<(u8, Packet)>,
    released: Vec<Packet>,
}

impl ListenNode {
    /// A controller in the Listen node `name` (e.g. `Listen1`) with the tool at `pose`.
    #[must_use]
    pub fn new(name: impl Into<String>, pose: TmPose) -> ListenNode {
        ListenNode {
            name: name.into(),
            active: true,
            pose,
            joints_deg: None,
            queue: VecDeque::new(),
            tags: HashMap::new(),
            replies: VecDeque::new(),
            halted: false,
            held: Vec::new(),
            released: Vec::new(),
        }
    }

    /// The greeting the controller sends unprompted on entering the node: `0,<node>`.
    #[must_use]
    pub fn greeting(&self) -> Packet {
        Packet::new(Header::Tmsct, format!("0,{}", self.name))
    }

    /// Whether the flow is in the Listen node.
    #[must_use]
    pub fn is_active(&self) -> bool {
        self.active
    }

    /// Enters the Listen node again (after `ScriptExit()`): the operator restarted the flow.
    pub fn enter(&mut self) {
        self.active = true;
    }

    /// The tool pose now.
    #[must_use]
    pub fn pose(&self) -> &TmPose {
        &self.pose
    }

    /// Sets where the arm is (the emulator, as a motion runs): the tool pose and, if known, the
    /// joint angles in degrees (then `Joint_Angle` can be read).
    pub fn set_state(&mut self, pose: TmPose, joints_deg: Option<[f64; 6]>) {
        self.pose = pose;
        self.joints_deg = joints_deg;
    }

    /// The joint angles in degrees, if known ([`ListenNode::set_state`]).
    #[must_use]
    pub fn joints_deg(&self) -> Option<[f64; 6]> {
        self.joints_deg
    }

    /// Takes the next queued motion, to run it (a [`Motion::Tag`] is done by
    /// [`ListenNode::complete_tag`]).
    pub fn pop_motion(&mut self) -> Option<Motion> {
        self.queue.pop_front()
    }

    /// Marks queue tag `tag` done; the push `01,<tag>,true` to send (tag in two digits, as the
    /// manual's push for tag 1: `01,01,true`).
    pub fn complete_tag(&mut self, tag: u8) -> Packet {
        self.tags.insert(tag, TagState::Done);
        self.release(|t| t == tag);
        Packet::new(Header::Tmsta, format!("01,{tag:02},true"))
    }

    /// Moves the held replies of the tags `which` picks to the released ones.
    fn release(&mut self, which: impl Fn(u8) -> bool) {
        let (go, stay): (Vec<_>, Vec<_>) = std::mem::take(&mut self.held).into_iter().partition(|(t, _)| which(*t));
        self.held = stay;
        self.released.extend(go.into_iter().map(|(_, p)| p));
    }

    /// The replies of scripts that waited in `WaitQueueTag` and may be sent now (their tag is
    /// done, or the queue was cleared). Clients tell replies apart by id, so the emulator sends
    /// them to every client of the Listen node.
    pub fn take_released(&mut self) -> Vec<Packet> {
        std::mem::take(&mut self.released)
    }

    /// A motion failed (e.g. an unreachable pose): the project stops with an error, as TMflow's
    /// does — the queue is cleared and the flow leaves the Listen node.
    pub fn fault(&mut self) {
        self.clear_queue();
        self.active = false;
    }

    fn clear_queue(&mut self) {
        self.halted = true;
        self.queue.clear();
        for state in self.tags.values_mut() {
            if *state == TagState::Pending {
                *state = TagState::Unknown;
            }
        }
        // WaitQueueTag on a cleared tag returns (with -1, "no such tag").
        self.release(|_| true);
    }

    /// Whether the motion was halted — `StopAndClearBuffer()`, `ScriptExit()` or a fault — since
    /// the last call: the move being run must stop where the arm is (the emulator's world asks
    /// before it advances the arm; the queue itself is already empty).
    pub fn take_halt(&mut self) -> bool {
        std::mem::take(&mut self.halted)
    }

    /// Motions waiting.
    #[must_use]
    pub fn queued(&self) -> &VecDeque<Motion> {
        &self.queue
    }

    /// The answer to one decoded packet (or to a codec error).
    pub fn handle(&mut self, packet: Result<Packet, CodecError>) -> Vec<Packet> {
        let p = match packet {
            Ok(p) => p,
            Err(e) => return vec![Packet::new(Header::Cperr, e.cperr())],
        };
        match p.header {
            Header::Tmsct => self.script(&p).into_iter().collect(),
            Header::Tmsta => vec![self.status(&p)],
            Header::Tmsvr | Header::Cperr => vec![ProtocolError::Header.to_packet()],
        }
    }

    /// The reply to a script, `None` while it waits in `WaitQueueTag` (then it comes out of
    /// [`ListenNode::take_released`]).
    fn script(&mut self, p: &Packet) -> Option<Packet> {
        let Ok(script) = Script::from_packet(p) else { return Some(ProtocolError::Data.to_packet()) };
        if let Some((_, _, reply)) = self.replies.iter().find(|(id, s, _)| *id == script.id && *s == script.script) {
            return Some(reply.clone());
        }
        // Outside the Listen node every script is refused, the immediate commands too.
        if !self.active {
            return Some(ProtocolError::NotInListenNode.to_packet());
        }
        let mut commands = Vec::new();
        let mut bad = Vec::new();
        let mut pvt = false;
        for (i, line) in script.script.split("\r\n").enumerate() {
            match parse_line(line, &mut pvt) {
                Some(c) => commands.push(c),
                None => bad.push(u32::try_from(i + 1).unwrap_or(u32::MAX)),
            }
        }
        let mut wait = None;
        let outcome = if bad.is_empty() {
            for c in commands {
                match c {
                    Command::Motion(m) => self.queue.push_back(m),
                    Command::Stop => self.clear_queue(),
                    Command::Exit => {
                        self.clear_queue();
                        self.active = false;
                    }
                    Command::Wait(t) => wait = Some(t),
                    Command::NoOp => {}
                }
            }
            for m in &self.queue {
                if let Motion::Tag(t) = m {
                    self.tags.insert(*t, TagState::Pending);
                }
            }
            ScriptOutcome::Ok { warnings: vec![] }
        } else {
            ScriptOutcome::Error { lines: bad }
        };
        let reply = ScriptReply { id: script.id.clone(), outcome }.to_packet();
        self.replies.push_back((script.id, script.script, reply.clone()));
        if self.replies.len() > MAX_REMEMBERED {
            self.replies.pop_front();
        }
        match wait {
            Some(t) if self.tags.get(&t) == Some(&TagState::Pending) => {
                self.held.push((t, reply));
                None
            }
            _ => Some(reply),
        }
    }

    fn status(&self, p: &Packet) -> Packet {
        match StatusRequest::from_packet(p) {
            Ok(StatusRequest::ListenNode) => {
                StatusReply::ListenNode { active: self.active, message: self.name.clone() }.to_packet()
            }
            Ok(StatusRequest::QueueTag(tag)) => {
                let state =
                    u8::try_from(tag).ok().and_then(|t| self.tags.get(&t)).copied().unwrap_or(TagState::Unknown);
                StatusReply::QueueTag { tag, state }.to_packet()
            }
            Err(_) => ProtocolError::Data.to_packet(),
        }
    }

    /// Runs every queued motion: the tool ends at the last pose, each tag completes in order, and
    /// the pushes `01,<tag>,true` (tag in two digits) are returned.
    pub fn complete_motions(&mut self) -> Vec<Packet> {
        let mut pushed = Vec::new();
        while let Some(m) = self.pop_motion() {
            match m {
                Motion::To(m) => self.pose = m.pose,
                Motion::Relative(m) => self.pose = m.target(&self.pose),
                Motion::Timed { pose, .. } => self.pose = pose,
                Motion::Tag(t) => {
                    pushed.push(self.complete_tag(t));
                    pushed.extend(self.take_released());
                }
            }
        }
        pushed
    }
}

/// Speed, acceleration, blend and precise of a motion line (`args[7..11]` of 11), checked.
fn motion_tail(args: &[&str]) -> Option<(f64, f64)> {
    let v: Vec<f64> = args[7..10].iter().map(|a| a.parse().ok()).collect::<Option<_>>()?;
    let (speed_percent, accel_ms, blend) = (v[0], v[1], v[2]);
    let ok = speed_percent > 0.0
        && speed_percent <= 100.0
        && accel_ms.is_finite()
        && accel_ms >= 0.0
        && (0.0..=100.0).contains(&blend)
        && matches!(args[10], "true" | "false");
    ok.then_some((speed_percent, accel_ms))
}

/// Six finite numbers.
fn six(args: &[&str]) -> Option<[f64; 6]> {
    let v: Vec<f64> = args.iter().take(6).map(|a| a.parse().ok()).collect::<Option<_>>()?;
    let v: [f64; 6] = v.try_into().ok()?;
    v.iter().all(|x| x.is_finite()).then_some(v)
}

/// Longest PVT segment accepted (s).
const MAX_PVT_SEGMENT_S: f64 = 60.0;

/// One script line as a command, `None` for a line this controller does not know; `pvt` is
/// whether the script is between `PVTEnter(1)` and `PVTExit()`.
fn parse_line(line: &str, pvt: &mut bool) -> Option<Command> {
    let line = line.trim();
    if line.is_empty() {
        return Some(Command::NoOp);
    }
    let (name, args) = line.strip_suffix(')')?.split_once('(')?;
    let args: Vec<&str> = if args.trim().is_empty() { vec![] } else { args.split(',').map(str::trim).collect() };
    match name.trim() {
        "PTP" | "Line" if !*pvt => {
            // PTP("CPP", x, y, z, Rx, Ry, Rz, speed %, accel ms, blend %, disable precise)
            if args.first() != Some(&"\"CPP\"") || args.len() != 11 {
                return None;
            }
            let pose = TmPose::from_values(six(&args[1..7])?);
            let (speed_percent, accel_ms) = motion_tail(&args)?;
            let path = if name.trim() == "PTP" { Path::Joint } else { Path::Line };
            Some(Command::Motion(Motion::To(Move { pose, path, speed_percent, accel_ms })))
        }
        "Move_PTP" if !*pvt => {
            let frame = match args.first() {
                Some(&"\"CPP\"") => Frame::Base,
                Some(&"\"TPP\"") => Frame::Tool,
                _ => return None,
            };
            if args.len() != 11 {
                return None;
            }
            let delta = six(&args[1..7])?;
            let (speed_percent, accel_ms) = motion_tail(&args)?;
            Some(Command::Motion(Motion::Relative(RelativeMove { frame, delta, speed_percent, accel_ms })))
        }
        "PVTEnter" if !*pvt && args == ["1"] => {
            *pvt = true;
            Some(Command::NoOp)
        }
        "PVTExit" if *pvt && args.is_empty() => {
            *pvt = false;
            Some(Command::NoOp)
        }
        "PVTPoint" if *pvt && args.len() == 13 => {
            let pose = TmPose::from_values(six(&args[0..6])?);
            six(&args[6..12])?;
            let duration_s: f64 = args[12].parse().ok()?;
            (duration_s > 0.0 && duration_s <= MAX_PVT_SEGMENT_S)
                .then_some(Command::Motion(Motion::Timed { pose, duration_s }))
        }
        "QueueTag" => {
            let tag: u8 = args.first()?.parse().ok()?;
            (1..=MAX_QUEUE_TAG).contains(&tag).then_some(Command::Motion(Motion::Tag(tag)))
        }
        "StopAndClearBuffer" if args.is_empty() => Some(Command::Stop),
        "ScriptExit" if args.is_empty() => Some(Command::Exit),
        "WaitQueueTag" if !*pvt && (1..=2).contains(&args.len()) => {
            let tag: u8 = args[0].parse().ok()?;
            if let Some(timeout) = args.get(1) {
                timeout.parse::<i64>().ok()?;
            }
            (1..=MAX_QUEUE_TAG).contains(&tag).then_some(Command::Wait(tag))
        }
        "ChangeBase" => Some(Command::NoOp),
        _ => None,
    }
}

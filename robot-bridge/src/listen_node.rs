//! The controller side of the protocol, as a state machine without I/O: what a TM5 in a running
//! Listen node answers to each packet, how it runs scripts, and what its motion queue does. The
//! `tm-emulator` puts it behind TCP (ports 5890 / 5891) with the TM5-900's kinematics and time;
//! tests drive it packet by packet.
//!
//! What it answers, as the controller does (Techman's manual as the public drivers summarise it;
//! `docs/robot-bridge.md` has the conformance table with the source of each behaviour):
//! - `TMSCT <id>,<script>` inside the Listen node: the script's lines are parsed first
//!   ([`crate::script_language`]); a line it does not know answers `<id>,ERROR;l;…` at once and
//!   nothing runs. Otherwise the script *runs*: motions are queued, and the reply `<id>,OK` is
//!   sent when the script has run to its end — at once, unless a line holds it
//!   (`QueueTag(n, 1)`, `WaitQueueTag(n[, timeout])`); then the reply comes when the tag
//!   completes, the timeout passes or the queue is cleared. Scripts run one at a time in the
//!   order they arrived: a script sent while another is held waits in the *script buffer*.
//!   Outside the node: `CPERR F1`.
//! - **Priority commands** (`StopAndClearBuffer([0|1|2])`, `ScriptExit([0|1])`, `Pause()`,
//!   `Resume()`) in a script of their own run at once, even while another script is held.
//! - Replies go to the connection that sent the script ([`ConnId`]); queue-tag pushes
//!   (`01,<tag>,true`) to every connection of the node.
//! - **Script ids are per connection, and only pending ones are remembered**: the identical packet
//!   resent on the same connection while its script is held or buffered is absorbed (it is not
//!   run twice and gets one reply; techmanpy resends a request it has no answer to). Once
//!   answered, the same id and script run again when sent again — the vendor's ROS driver reuses
//!   fixed ids (`Tag`, `PTPJ`, `PvtTraj`) for every call — and a new connection that reuses ids
//!   (every techmanpy connection numbers from `SCTpy0`) is a new client: its scripts run. The
//!   sources do not say that a controller de-duplicates at all; absorbing a pending resend is the
//!   one case where running it twice would move the arm twice for one request.
//! - `TMSTA 00`: `00,true,<node>` / `00,false,`; `TMSTA 01,<tag>`: `01,<tag>,true|false|none`
//!   with the tag in two digits (as the push and the manual's example: `01,08,true`); another
//!   sub-command: `CPERR 04`.
//! - `TMSVR`: `CPERR 03` — the Ethernet Slave ([`crate::ethernet_slave`]) answers it, on its port.
//! - A packet the codec refuses: `CPERR 01`/`02`/`03`/`04` ([`crate::codec::CodecError::cperr`]).
//!
//! Motions are queued in order; [`ListenNode::complete_motions`] runs the whole queue at once,
//! while the emulator takes them one by one ([`ListenNode::pop_motion`]) and gives each its time,
//! telling the node the emulated time ([`ListenNode::set_time`]) so that waits time out.

use crate::codec::{CodecError, Header, Packet};
use crate::messages::{ProtocolError, Script, ScriptOutcome, ScriptReply, StatusReply, StatusRequest, TagState};
use crate::pose::TmPose;
pub use crate::script_language::{Command, Frame, Motion, Move, Path, RelativeMove, Speed, StopMode, Target};
use std::collections::{HashMap, VecDeque};

/// Identifies a client connection of the Listen node.
pub type ConnId = u64;

/// Most scripts the script buffer holds (one running, the rest waiting); more are refused.
pub const MAX_BUFFERED_SCRIPTS: usize = 64;

/// What the node keeps per connection.
#[derive(Debug, Clone, Default)]
struct Connection {
    /// The PVT mode the connection's next script starts in (`Some(true)`: Cartesian).
    pvt: Option<bool>,
    /// `(id, script)` of the connection's scripts that are held or buffered (bounded by the
    /// script buffer).
    pending: Vec<(String, String)>,
}

/// Why a script is held.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Hold {
    tag: u8,
    deadline_s: Option<f64>,
}

/// A script in the buffer: the first one runs, the others wait.
#[derive(Debug, Clone)]
struct BufferedScript {
    conn: ConnId,
    id: String,
    commands: Vec<Command>,
    next: usize,
    hold: Option<Hold>,
}

/// The controller's state (see the module docs).
#[derive(Debug, Clone)]
pub struct ListenNode {
    name: String,
    active: bool,
    /// A motion fault stopped the project (until [`ListenNode::enter`]).
    faulted: bool,
    paused: bool,
    exit_pass: Option<bool>,
    pose: TmPose,
    joints_deg: Option<[f64; 6]>,
    queue: VecDeque<Motion>,
    tags: HashMap<u8, TagState>,
    halted: bool,
    now_s: f64,
    connections: HashMap<ConnId, Connection>,
    scripts: VecDeque<BufferedScript>,
    outbox: Vec<(ConnId, Packet)>,
}

impl ListenNode {
    /// A controller in the Listen node `name` (e.g. `Listen1`) with the tool at `pose`.
    #[must_use]
    pub fn new(name: impl Into<String>, pose: TmPose) -> ListenNode {
        ListenNode {
            name: name.into(),
            active: true,
            faulted: false,
            paused: false,
            exit_pass: None,
            pose,
            joints_deg: None,
            queue: VecDeque::new(),
            tags: HashMap::new(),
            halted: false,
            now_s: 0.0,
            connections: HashMap::new(),
            scripts: VecDeque::new(),
            outbox: Vec::new(),
        }
    }

    /// The packet the controller sends unprompted on entering the node: `0,<node>`.
    #[must_use]
    pub fn greeting(&self) -> Packet {
        Packet::new(Header::Tmsct, format!("0,{}", self.name))
    }

    /// Whether the flow is in the Listen node.
    #[must_use]
    pub fn is_active(&self) -> bool {
        self.active
    }

    /// Whether a motion fault stopped the project (and the flow has not entered the node since).
    #[must_use]
    pub fn is_faulted(&self) -> bool {
        self.faulted
    }

    /// Whether the project is paused (`Pause()`): the motion holds where it is.
    #[must_use]
    pub fn is_paused(&self) -> bool {
        self.paused
    }

    /// The path the flow left the node by (`ScriptExit(1)`: `Some(true)`, pass), if it did.
    #[must_use]
    pub fn exit_path(&self) -> Option<bool> {
        self.exit_pass
    }

    /// Enters the Listen node again (after `ScriptExit()` or a fault): the operator restarted
    /// the flow.
    pub fn enter(&mut self) {
        self.active = true;
        self.faulted = false;
        self.paused = false;
        self.exit_pass = None;
    }

    /// The tool pose now.
    #[must_use]
    pub fn pose(&self) -> &TmPose {
        &self.pose
    }

    /// The joint angles now (degrees), when known.
    #[must_use]
    pub fn joints_deg(&self) -> Option<[f64; 6]> {
        self.joints_deg
    }

    /// Sets where the arm is (the emulator, as a motion runs): the tool pose and, if known, the
    /// joint angles in degrees.
    pub fn set_state(&mut self, pose: TmPose, joints_deg: Option<[f64; 6]>) {
        self.pose = pose;
        self.joints_deg = joints_deg;
    }

    /// Tells the node the emulated time (s): held scripts whose timeout passed go on.
    pub fn set_time(&mut self, now_s: f64) {
        self.now_s = now_s;
        self.run_scripts();
    }

    /// A client connected.
    pub fn connect(&mut self, conn: ConnId) {
        self.connections.entry(conn).or_default();
    }

    /// A client left: what the node remembered of it is forgotten (its scripts still run).
    pub fn disconnect(&mut self, conn: ConnId) {
        self.connections.remove(&conn);
    }

    /// Takes the next queued motion, to run it (a [`Motion::Tag`] is done by
    /// [`ListenNode::complete_tag`]).
    pub fn pop_motion(&mut self) -> Option<Motion> {
        self.queue.pop_front()
    }

    /// Marks queue tag `tag` done; the push `01,<tag>,true` to send to every client (tag in two
    /// digits, as the manual's push for tag 1: `01,01,true`). Scripts held on it go on.
    pub fn complete_tag(&mut self, tag: u8) -> Packet {
        self.tags.insert(tag, TagState::Done);
        self.run_scripts();
        StatusReply::QueueTag { tag: u32::from(tag), state: TagState::Done }.to_packet()
    }

    /// The replies of scripts that finished after their packet was answered (held by a wait, or
    /// buffered behind a held script), each with the connection to send it to.
    pub fn take_outbox(&mut self) -> Vec<(ConnId, Packet)> {
        std::mem::take(&mut self.outbox)
    }

    /// A motion failed (e.g. an unreachable pose): the project stops with an error, as TMflow's
    /// does — the queue is cleared, the scripts end and the flow leaves the Listen node.
    pub fn fault(&mut self) {
        self.clear_queue();
        self.end_scripts();
        self.active = false;
        self.faulted = true;
    }

    fn clear_queue(&mut self) {
        self.halted = true;
        self.queue.clear();
        for state in self.tags.values_mut() {
            if *state == TagState::Pending {
                *state = TagState::Unknown;
            }
        }
    }

    /// Ends the running script (its reply `OK`: it ran up to where it was ended) and drops the
    /// buffered ones.
    fn end_scripts(&mut self) {
        if let Some(s) = self.scripts.pop_front() {
            self.finish(s.conn, &s.id, ScriptOutcome::Ok { warnings: vec![] });
        }
        self.drop_buffered();
    }

    /// Whether the motion was halted — `StopAndClearBuffer()` or a fault — since the last call:
    /// the move being run must stop where the arm is (the emulator's world asks before it
    /// advances the arm; the queue itself is already empty).
    pub fn take_halt(&mut self) -> bool {
        std::mem::take(&mut self.halted)
    }

    /// Motions waiting.
    #[must_use]
    pub fn queued(&self) -> &VecDeque<Motion> {
        &self.queue
    }

    /// Scripts in the buffer (the running one first).
    #[must_use]
    pub fn buffered_scripts(&self) -> usize {
        self.scripts.len()
    }

    /// The answer to one decoded packet (or to a codec error) from connection `conn`.
    pub fn handle(&mut self, conn: ConnId, packet: Result<Packet, CodecError>) -> Vec<Packet> {
        let p = match packet {
            Ok(p) => p,
            Err(e) => return vec![Packet::new(Header::Cperr, e.cperr())],
        };
        match p.header {
            Header::Tmsct => self.script(conn, &p).into_iter().collect(),
            Header::Tmsta => vec![self.status(&p)],
            Header::Tmsvr | Header::Cperr => vec![ProtocolError::Header.to_packet()],
        }
    }

    /// The reply to a script, `None` while it is held or buffered (then it comes out of
    /// [`ListenNode::take_outbox`]).
    fn script(&mut self, conn: ConnId, p: &Packet) -> Option<Packet> {
        let Ok(script) = Script::from_packet(p) else { return Some(ProtocolError::Data.to_packet()) };
        let connection = self.connections.entry(conn).or_default();
        if connection.pending.iter().any(|(id, s)| *id == script.id && *s == script.script) {
            // A resend of a pending script: absorbed, the one reply comes when the script ends.
            return None;
        }
        // Outside the Listen node every script is refused, the priority commands too.
        if !self.active {
            return Some(ProtocolError::NotInListenNode.to_packet());
        }
        let mut pvt = connection.pvt;
        let commands = match crate::script_language::parse_script(&script.script, &mut pvt) {
            Ok(c) => c,
            Err(lines) => {
                return Some(ScriptReply { id: script.id, outcome: ScriptOutcome::Error { lines } }.to_packet());
            }
        };
        let priority = !commands.is_empty() && commands.iter().all(Command::is_priority);
        if !priority && self.scripts.len() >= MAX_BUFFERED_SCRIPTS {
            tracing::warn!(id = %script.id, "script buffer full: script refused");
            return Some(ScriptReply { id: script.id, outcome: ScriptOutcome::Error { lines: vec![1] } }.to_packet());
        }
        if let Some(c) = self.connections.get_mut(&conn) {
            c.pvt = pvt;
        }
        if priority {
            for c in commands {
                self.priority(c);
            }
            self.run_scripts();
            return Some(ScriptReply { id: script.id, outcome: ScriptOutcome::Ok { warnings: vec![] } }.to_packet());
        }
        if let Some(c) = self.connections.get_mut(&conn) {
            c.pending.push((script.id.clone(), script.script.clone()));
        }
        self.scripts.push_back(BufferedScript { conn, id: script.id.clone(), commands, next: 0, hold: None });
        self.run_scripts();
        // Finished at once: its reply is the answer to this packet.
        let at = self.outbox.iter().rposition(|(c, r)| *c == conn && reply_id(r) == Some(script.id.as_str()))?;
        Some(self.outbox.remove(at).1)
    }

    /// Sends a script's reply to its connection (it is no longer pending there).
    fn finish(&mut self, conn: ConnId, id: &str, outcome: ScriptOutcome) {
        if let Some(c) = self.connections.get_mut(&conn)
            && let Some(at) = c.pending.iter().position(|(i, _)| i == id)
        {
            c.pending.remove(at);
        }
        self.outbox.push((conn, ScriptReply { id: id.to_string(), outcome }.to_packet()));
    }

    /// A priority command in a packet of its own: the running script is the buffer's first.
    fn priority(&mut self, c: Command) {
        match c {
            Command::Stop(mode) => {
                self.clear_queue();
                if mode != StopMode::Motion
                    && let Some(s) = self.scripts.pop_front()
                {
                    // Ended where it was held: it ran up to there.
                    self.finish(s.conn, &s.id, ScriptOutcome::Ok { warnings: vec![] });
                }
                if mode == StopMode::All {
                    self.drop_buffered();
                }
            }
            Command::Exit { pass } => {
                if let Some(s) = self.scripts.pop_front() {
                    self.finish(s.conn, &s.id, ScriptOutcome::Ok { warnings: vec![] });
                }
                self.leave(pass);
            }
            Command::Pause => self.paused = true,
            Command::Resume => self.paused = false,
            _ => {}
        }
    }

    /// Runs the buffered scripts as far as they go: the first until it is held or ends, then
    /// the next.
    fn run_scripts(&mut self) {
        while let Some(mut s) = self.scripts.pop_front() {
            if let Some(h) = s.hold {
                let pending = self.tags.get(&h.tag) == Some(&TagState::Pending);
                let timed_out = h.deadline_s.is_some_and(|d| self.now_s >= d);
                if pending && !timed_out {
                    self.scripts.push_front(s);
                    return;
                }
                s.hold = None;
            }
            let mut ended = false;
            while s.hold.is_none() && !ended && s.next < s.commands.len() {
                let c = s.commands[s.next].clone();
                s.next += 1;
                match c {
                    Command::Motion(m) => self.push_motion(m),
                    Command::TagAndWait(t) => {
                        self.push_motion(Motion::Tag(t));
                        s.hold = Some(Hold { tag: t, deadline_s: None });
                    }
                    Command::Wait { tag, timeout_ms } => {
                        if self.tags.get(&tag) == Some(&TagState::Pending) && timeout_ms != Some(0) {
                            #[allow(clippy::cast_precision_loss)]
                            let deadline_s = timeout_ms.map(|ms| self.now_s + ms as f64 / 1000.0);
                            s.hold = Some(Hold { tag, deadline_s });
                        }
                    }
                    // Inside an ordinary script, the priority commands act when the script
                    // reaches them; this script is the running one (not in the buffer now).
                    Command::Stop(mode) => {
                        self.clear_queue();
                        ended = mode != StopMode::Motion;
                        if mode == StopMode::All {
                            self.drop_buffered();
                        }
                    }
                    Command::Exit { pass } => {
                        self.leave(pass);
                        ended = true;
                    }
                    Command::Pause => self.paused = true,
                    Command::Resume => self.paused = false,
                    Command::PvtEnter { .. } | Command::PvtExit | Command::NoOp => {}
                }
            }
            if s.hold.is_some() && !ended {
                self.scripts.push_front(s);
                return;
            }
            self.finish(s.conn, &s.id, ScriptOutcome::Ok { warnings: vec![] });
        }
    }

    /// Drops the scripts waiting in the buffer (never run: `ERROR;1`).
    fn drop_buffered(&mut self) {
        for s in std::mem::take(&mut self.scripts) {
            self.finish(s.conn, &s.id, ScriptOutcome::Error { lines: vec![1] });
        }
    }

    /// `ScriptExit`: the buffered scripts are dropped and new ones refused at once; the motion
    /// already queued finishes.
    fn leave(&mut self, pass: bool) {
        self.drop_buffered();
        self.active = false;
        self.paused = false;
        self.exit_pass = Some(pass);
    }

    fn push_motion(&mut self, m: Motion) {
        if let Motion::Tag(t) = m {
            self.tags.insert(t, TagState::Pending);
        }
        self.queue.push_back(m);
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

    /// Runs every queued motion at once: the tool ends at the last target (joint targets through
    /// the TM5-900's forward kinematics), each tag completes in order, and the pushes
    /// `01,<tag>,true` are returned.
    pub fn complete_motions(&mut self) -> Vec<Packet> {
        let mut pushed = Vec::new();
        while let Some(m) = self.pop_motion() {
            let target = match m {
                Motion::To(m) => m.target,
                Motion::Relative(r) => r.resolve(&self.pose, &self.joints_deg.unwrap_or_default()).target,
                Motion::Timed { target, .. } => target,
                Motion::Tag(t) => {
                    pushed.push(self.complete_tag(t));
                    continue;
                }
            };
            match target {
                Target::Pose(pose) => self.pose = pose,
                Target::Joints(j) => {
                    let q = nalgebra::Vector6::from_iterator(j.iter().map(|d| d.to_radians()));
                    let frame = grl_manifold::tm5::forward_pose(&q);
                    let p = nalgebra::Vector3::new(frame[(0, 3)], frame[(1, 3)], frame[(2, 3)]);
                    let r = frame.fixed_view::<3, 3>(0, 0).into_owned();
                    let [a, b, c] = crate::pose::rxyz_from_rotation(&r).map(f64::to_degrees);
                    self.pose =
                        TmPose { position_mm: [p.x * 1000.0, p.y * 1000.0, p.z * 1000.0], rotation_deg: [a, b, c] };
                    self.joints_deg = Some(j);
                }
            }
        }
        pushed
    }
}

/// The id of a `TMSCT` reply.
fn reply_id(p: &Packet) -> Option<&str> {
    p.data.split_once(',').map(|(id, _)| id)
}

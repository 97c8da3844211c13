//! The part of TMflow's script language a TM driver sends to the Listen node, parsed line by
//! line into [`Command`]s — what the emulator's controller ([`crate::listen_node`]) runs.
//!
//! Arguments are written as the drivers write them (Techman's *Expression Editor* manual as
//! summarised by the official ROS 2 driver `tmr_ros2` (`tm_command.cpp`) and by `techmanpy`
//! 1.2): numbers, `true`/`false`, strings in double quotes, and arrays in braces. Wherever a
//! function takes six values (a pose, joint angles, an offset, a velocity) they may be six
//! scalars (`tmr_ros2`) or one `float[]` of six (`techmanpy`: `PTP("CPP",{x,y,z,rx,ry,rz},…)`).
//! Units: mm, degrees, speed in percent or mm/s as the format string says, acceleration time in
//! ms, PVT durations in seconds (TMflow ≥ 1.82).
//!
//! | function | what it queues or does |
//! |---|---|
//! | `PTP("CPP", pose, speed %, accel ms, blend %, precise[, int[] config])` | joint-interpolated move to a tool pose (the pose configuration is checked and not used: the IK takes the solution nearest the current joints) |
//! | `PTP("JPP", joints, speed %, accel ms, blend %, precise)` | joint-interpolated move to joint angles |
//! | `Move_PTP("CPP"\|"TPP"\|"JPP", offset, speed %, accel ms, blend %, precise)` | the same, relative in the base, the tool or the joints |
//! | `Line("CPP"\|"CAP"\|"CPR"\|"CAR", pose, speed, accel ms, blend, precise)` | straight line; 2nd letter `P` speed in %, `A` in mm/s; 3rd `P` blend in %, `R` radius in mm |
//! | `Move_Line("CPP"\|"TPP"\|"CAP"\|"TAP"\|…R, offset, …)` | the same, relative in the base (`C`) or the tool (`T`) |
//! | `PLine("CAP", pose, mm/s, accel ms, blend %)`, `Move_PLine("CAP"\|"TAP", …)` | a path motion at a constant tool speed, modelled as a straight line (the `JAP` forms are not described by the sources: refused) |
//! | `PVTEnter(1\|0)`, `PVTPoint(pos, vel, s)`, `PVTExit()` | Cartesian (1) or joint (0) PVT points, each reached in its duration; the mode persists across packets of one connection |
//! | `QueueTag(n[, wait])` | tag n (1..=15) completes when the motions before it end; `wait = 1` holds the script there |
//! | `WaitQueueTag(n[, timeout ms])` | holds the script until tag n completes, or the timeout (−1: none) |
//! | `StopAndClearBuffer([0\|1\|2])`, `ScriptExit([0\|1])`, `Pause()`, `Resume()` | priority commands (see [`Command`]) |
//! | `ChangeBase(…)`, `ChangeTCP(…)`, `ChangeLoad(…)` | checked and accepted without effect (the emulator's base is the robot base and its TCP the flange) |
//!
//! `PVTPause()` / `PVTResume()` are taken as `Pause()` / `Resume()`. Anything else — `Circle`,
//! variables, `IO[…]`, `ListenSend` — is refused (`ERROR;<line>`), as a controller refuses a line
//! it cannot compile.

use crate::pose::TmPose;

/// Queue tags a controller knows: 1..=15.
pub const MAX_TAG: u8 = 15;
/// Longest PVT segment accepted (s).
pub const MAX_PVT_SEGMENT_S: f64 = 60.0;

/// What a motion goes to: a tool pose, or joint angles (degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// A tool pose in the robot base (mm, degrees).
    Pose(TmPose),
    /// Joint angles (degrees).
    Joints([f64; 6]),
}

/// How a move is interpolated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// `PTP`: the joints move together.
    Joint,
    /// `Line` / `PLine`: the tool moves on a straight line, its orientation slerped.
    Line,
}

/// A move's speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// Percent of the robot's maximum (`PTP`, `Line("CP…")`).
    Percent(f64),
    /// Tool speed in mm/s (`Line("CA…")`, `PLine`).
    MmPerS(f64),
}

/// A move to a target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// Where to.
    pub target: Target,
    /// Joint or straight line.
    pub path: Path,
    /// How fast.
    pub speed: Speed,
    /// Time to reach that speed, in milliseconds.
    pub accel_ms: f64,
}

/// The frame a relative move's offsets are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// `"C…"`: the robot base (offsets added in the base, the rotation applied on the left).
    Base,
    /// `"T…"`: the tool (offsets along the tool's axes, the rotation applied on the right).
    Tool,
    /// `"JPP"`: joint angles (degrees added to each joint).
    Joints,
}

/// A move by an offset from where the arm is when the move starts (`Move_PTP`, `Move_Line`,
/// `Move_PLine`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeMove {
    /// Base, tool or joints.
    pub frame: Frame,
    /// `dx, dy, dz` (mm), `dRx, dRy, dRz` (degrees, `R = Rz·Ry·Rx`), or six joint offsets (degrees).
    pub delta: [f64; 6],
    /// Joint or straight line.
    pub path: Path,
    /// How fast.
    pub speed: Speed,
    /// Acceleration time (ms).
    pub accel_ms: f64,
}

impl RelativeMove {
    /// The pose this move reaches from `from` (for a base or tool offset): in the base
    /// `p' = p + d`, `R' = R_d·R`; in the tool `p' = p + R·d`, `R' = R·R_d`. `None` for a joint
    /// offset.
    #[must_use]
    pub fn target_pose(&self, from: &TmPose) -> Option<TmPose> {
        let [dx, dy, dz, a, b, c] = self.delta;
        let d = nalgebra::Vector3::new(dx, dy, dz);
        let rd = crate::pose::rotation_from_rxyz(a.to_radians(), b.to_radians(), c.to_radians());
        let r = from.rotation();
        let p = nalgebra::Vector3::from(from.position_mm);
        let (p, r) = match self.frame {
            Frame::Base => (p + d, rd * r),
            Frame::Tool => (p + r * d, r * rd),
            Frame::Joints => return None,
        };
        let [x, y, z] = crate::pose::rxyz_from_rotation(&r).map(f64::to_degrees);
        Some(TmPose { position_mm: [p.x, p.y, p.z], rotation_deg: [x, y, z] })
    }

    /// As an absolute move from the tool pose `from` and the joints `joints_deg`.
    #[must_use]
    pub fn resolve(&self, from: &TmPose, joints_deg: &[f64; 6]) -> Move {
        let target = match self.target_pose(from) {
            Some(pose) => Target::Pose(pose),
            None => Target::Joints(std::array::from_fn(|j| joints_deg[j] + self.delta[j])),
        };
        Move { target, path: self.path, speed: self.speed, accel_ms: self.accel_ms }
    }
}

/// One queued motion.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Move to a target.
    To(Move),
    /// Move by an offset.
    Relative(RelativeMove),
    /// A PVT point: reach the target in exactly `duration_s` (a pose: the tool on a straight
    /// line, its orientation slerped; joints: the joints linearly). The point's velocities are
    /// checked and not used.
    Timed {
        /// The pose or joint angles.
        target: Target,
        /// Seconds.
        duration_s: f64,
    },
    /// The point of the queue that `QueueTag(n)` names.
    Tag(u8),
}

/// `StopAndClearBuffer(mode)`: what is dropped besides the motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopMode {
    /// `0` (and no argument): stop and clear the motion buffer; the script that runs goes on.
    Motion,
    /// `1`: also end the script that runs.
    Script,
    /// `2`: also drop every buffered script.
    All,
}

/// A parsed script line.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Queue a motion.
    Motion(Motion),
    /// `QueueTag(n, 1)`: queue tag n and hold the script until it completes.
    TagAndWait(u8),
    /// `WaitQueueTag(n[, timeout_ms])`: hold the script until tag n completes or the timeout
    /// passes (`None`: no timeout).
    Wait {
        /// The tag.
        tag: u8,
        /// Milliseconds, `None` for −1.
        timeout_ms: Option<u64>,
    },
    /// `PVTEnter(1)` (Cartesian, `true`) or `PVTEnter(0)` (joints).
    PvtEnter {
        /// Cartesian points.
        cartesian: bool,
    },
    /// `PVTExit()`.
    PvtExit,
    /// Priority: `StopAndClearBuffer([0|1|2])` — the motion stops where the arm is.
    Stop(StopMode),
    /// Priority: `ScriptExit([0|1])` — leave the Listen node by its fail (0) or pass (1) path;
    /// new scripts are refused at once, motion already queued finishes.
    Exit {
        /// The pass path (`1`).
        pass: bool,
    },
    /// Priority: `Pause()` — the project pauses; the motion holds where it is.
    Pause,
    /// Priority: `Resume()`.
    Resume,
    /// Accepted and without effect here (`ChangeBase`, `ChangeTCP`, `ChangeLoad`, empty lines).
    NoOp,
}

impl Command {
    /// Whether this is one of the commands a controller runs at once, even while a script
    /// blocks.
    #[must_use]
    pub fn is_priority(&self) -> bool {
        matches!(self, Command::Stop(_) | Command::Exit { .. } | Command::Pause | Command::Resume)
    }
}

/// One argument as written.
#[derive(Debug, Clone, PartialEq)]
enum Arg {
    Num(f64),
    Bool(bool),
    Str(String),
    Array(Vec<f64>),
}

/// Splits `a, "b,c", {1,2}` at the commas outside quotes and braces; `None` for unbalanced
/// quotes or braces.
fn split_args(s: &str) -> Option<Vec<&str>> {
    let mut out = Vec::new();
    let (mut depth, mut quoted, mut start) = (0usize, false, 0usize);
    for (i, c) in s.char_indices() {
        match c {
            '"' => quoted = !quoted,
            '{' if !quoted => depth += 1,
            '}' if !quoted => depth = depth.checked_sub(1)?,
            ',' if !quoted && depth == 0 => {
                out.push(s[start..i].trim());
                start = i + 1;
            }
            _ => {}
        }
    }
    if quoted || depth != 0 {
        return None;
    }
    let last = s[start..].trim();
    if !(out.is_empty() && last.is_empty()) {
        out.push(last);
    }
    Some(out)
}

fn number(s: &str) -> Option<f64> {
    s.parse::<f64>().ok().filter(|x| x.is_finite())
}

fn arg(s: &str) -> Option<Arg> {
    if let Some(inner) = s.strip_prefix('"') {
        return inner.strip_suffix('"').filter(|t| !t.contains('"')).map(|t| Arg::Str(t.to_string()));
    }
    if let Some(inner) = s.strip_prefix('{') {
        let inner = inner.strip_suffix('}')?;
        if inner.trim().is_empty() {
            return Some(Arg::Array(vec![]));
        }
        return inner.split(',').map(|x| number(x.trim())).collect::<Option<Vec<_>>>().map(Arg::Array);
    }
    match s {
        "true" => Some(Arg::Bool(true)),
        "false" => Some(Arg::Bool(false)),
        _ => number(s).map(Arg::Num),
    }
}

/// The arguments as a cursor.
struct Args {
    args: Vec<Arg>,
    at: usize,
}

impl Args {
    fn next(&mut self) -> Option<&Arg> {
        let a = self.args.get(self.at);
        self.at += 1;
        a
    }

    fn num(&mut self) -> Option<f64> {
        match self.next()? {
            Arg::Num(x) => Some(*x),
            _ => None,
        }
    }

    fn int(&mut self) -> Option<i64> {
        let x = self.num()?;
        #[allow(clippy::cast_possible_truncation)]
        (x.fract() == 0.0 && x.abs() < 1e15).then_some(x as i64)
    }

    fn boolean(&mut self) -> Option<bool> {
        match self.next()? {
            Arg::Bool(b) => Some(*b),
            _ => None,
        }
    }

    fn string(&mut self) -> Option<String> {
        match self.next()? {
            Arg::Str(s) => Some(s.clone()),
            _ => None,
        }
    }

    /// Six values: one array of six, or six numbers.
    fn six(&mut self) -> Option<[f64; 6]> {
        if let Some(Arg::Array(v)) = self.args.get(self.at) {
            self.at += 1;
            return v.as_slice().try_into().ok();
        }
        let mut out = [0.0; 6];
        for x in &mut out {
            *x = self.num()?;
        }
        Some(out)
    }

    /// A name (`Some(true)`) or six values (`Some(false)`).
    fn name_or_six(&mut self) -> Option<bool> {
        if let Some(Arg::Str(_)) = self.args.get(self.at) {
            self.at += 1;
            Some(true)
        } else {
            self.six().map(|_| false)
        }
    }

    fn has_more(&self) -> bool {
        self.at < self.args.len()
    }

    /// `Some(())` when every argument was used.
    fn end(&self) -> Option<()> {
        (!self.has_more()).then_some(())
    }
}

fn percent(x: f64) -> Option<f64> {
    (x > 0.0 && x <= 100.0).then_some(x)
}

fn accel(x: f64) -> Option<f64> {
    (x >= 0.0).then_some(x)
}

fn tag(x: i64) -> Option<u8> {
    u8::try_from(x).ok().filter(|t| (1..=MAX_TAG).contains(t))
}

/// The tail `speed, accel, blend[, precise]` of a PTP/Line: speed checked as `speed_is_mm_s`
/// says, blend as `blend_is_radius` says.
fn tail(a: &mut Args, speed_is_mm_s: bool, blend_is_radius: bool, precise: bool) -> Option<(Speed, f64)> {
    let s = a.num()?;
    let speed = if speed_is_mm_s { (s > 0.0).then_some(Speed::MmPerS(s))? } else { Speed::Percent(percent(s)?) };
    let accel_ms = accel(a.num()?)?;
    let blend = a.num()?;
    let blend_ok = if blend_is_radius { blend >= 0.0 } else { (0.0..=100.0).contains(&blend) };
    if !blend_ok {
        return None;
    }
    if precise {
        a.boolean()?;
    }
    Some((speed, accel_ms))
}

/// A Line format: `C|T`, then `P|A` (speed % or mm/s), then `P|R` (blend % or radius).
fn line_format(f: &str, relative: bool) -> Option<(Frame, bool, bool)> {
    let b = f.as_bytes();
    if b.len() != 3 {
        return None;
    }
    let frame = match b[0] {
        b'C' => Frame::Base,
        b'T' if relative => Frame::Tool,
        _ => return None,
    };
    let mm_s = match b[1] {
        b'P' => false,
        b'A' => true,
        _ => return None,
    };
    let radius = match b[2] {
        b'P' => false,
        b'R' => true,
        _ => return None,
    };
    Some((frame, mm_s, radius))
}

/// A straight-line motion (`Line`, `PLine` and their `Move_` forms): to the pose `six`, or by the
/// offset `six` in `frame` when `relative`.
fn line_motion(relative: bool, frame: Frame, six: [f64; 6], speed: Speed, accel_ms: f64) -> Command {
    Command::Motion(if relative {
        Motion::Relative(RelativeMove { frame, delta: six, path: Path::Line, speed, accel_ms })
    } else {
        Motion::To(Move { target: Target::Pose(TmPose::from_values(six)), path: Path::Line, speed, accel_ms })
    })
}

/// One script line as a command; `None` for a line this controller does not know or whose
/// arguments are wrong. `pvt` is whether the line is inside `PVTEnter(…)`…`PVTExit()` and in
/// which mode (`Some(true)`: Cartesian); the caller keeps it across lines and packets.
#[must_use]
pub fn parse_line(line: &str, pvt: Option<bool>) -> Option<Command> {
    let line = line.trim();
    if line.is_empty() {
        return Some(Command::NoOp);
    }
    let (name, inner) = line.strip_suffix(')')?.split_once('(')?;
    let args = split_args(inner)?.into_iter().map(arg).collect::<Option<Vec<_>>>()?;
    let mut a = Args { args, at: 0 };
    let name = name.trim();
    let in_pvt = pvt.is_some();
    let command = match name {
        "PTP" if !in_pvt => {
            let format = a.string()?;
            let six = a.six()?;
            let (speed, accel_ms) = tail(&mut a, false, false, true)?;
            let target = match format.as_str() {
                "CPP" => {
                    if a.has_more() {
                        // The pose configuration: int[] of three, e.g. {0,2,4}.
                        match a.next()? {
                            Arg::Array(c) if c.len() == 3 && c.iter().all(|x| x.fract() == 0.0 && *x >= 0.0) => {}
                            _ => return None,
                        }
                    }
                    Target::Pose(TmPose::from_values(six))
                }
                "JPP" => Target::Joints(six),
                _ => return None,
            };
            a.end()?;
            Command::Motion(Motion::To(Move { target, path: Path::Joint, speed, accel_ms }))
        }
        "Move_PTP" if !in_pvt => {
            let frame = match a.string()?.as_str() {
                "CPP" => Frame::Base,
                "TPP" => Frame::Tool,
                "JPP" => Frame::Joints,
                _ => return None,
            };
            let delta = a.six()?;
            let (speed, accel_ms) = tail(&mut a, false, false, true)?;
            a.end()?;
            Command::Motion(Motion::Relative(RelativeMove { frame, delta, path: Path::Joint, speed, accel_ms }))
        }
        "Line" | "Move_Line" if !in_pvt => {
            let relative = name == "Move_Line";
            let (frame, mm_s, radius) = line_format(&a.string()?, relative)?;
            let six = a.six()?;
            let (speed, accel_ms) = tail(&mut a, mm_s, radius, true)?;
            a.end()?;
            line_motion(relative, frame, six, speed, accel_ms)
        }
        "PLine" | "Move_PLine" if !in_pvt => {
            let relative = name == "Move_PLine";
            let frame = match a.string()?.as_str() {
                "CAP" => Frame::Base,
                "TAP" if relative => Frame::Tool,
                _ => return None,
            };
            let six = a.six()?;
            let (speed, accel_ms) = tail(&mut a, true, false, false)?;
            a.end()?;
            line_motion(relative, frame, six, speed, accel_ms)
        }
        "PVTEnter" if !in_pvt => {
            let cartesian = match a.int()? {
                1 => true,
                0 => false,
                _ => return None,
            };
            a.end()?;
            Command::PvtEnter { cartesian }
        }
        "PVTExit" if in_pvt => {
            a.end()?;
            Command::PvtExit
        }
        "PVTPoint" => {
            let cartesian = pvt?;
            let position = a.six()?;
            a.six()?;
            let duration_s = a.num()?;
            a.end()?;
            if !(duration_s > 0.0 && duration_s <= MAX_PVT_SEGMENT_S) {
                return None;
            }
            let target = if cartesian { Target::Pose(TmPose::from_values(position)) } else { Target::Joints(position) };
            Command::Motion(Motion::Timed { target, duration_s })
        }
        "PVTPause" if in_pvt => {
            a.end()?;
            Command::Pause
        }
        "PVTResume" if in_pvt => {
            a.end()?;
            Command::Resume
        }
        "QueueTag" => {
            let t = tag(a.int()?)?;
            let wait = if a.has_more() { a.int()? } else { 0 };
            a.end()?;
            match wait {
                0 => Command::Motion(Motion::Tag(t)),
                1 => Command::TagAndWait(t),
                _ => return None,
            }
        }
        "WaitQueueTag" => {
            let t = tag(a.int()?)?;
            let timeout = if a.has_more() { a.int()? } else { -1 };
            a.end()?;
            let timeout_ms = match timeout {
                -1 => None,
                t if t >= 0 => Some(u64::try_from(t).ok()?),
                _ => return None,
            };
            Command::Wait { tag: t, timeout_ms }
        }
        "StopAndClearBuffer" => {
            let mode = if a.has_more() { a.int()? } else { 0 };
            a.end()?;
            Command::Stop(match mode {
                0 => StopMode::Motion,
                1 => StopMode::Script,
                2 => StopMode::All,
                _ => return None,
            })
        }
        "ScriptExit" => {
            let path = if a.has_more() { a.int()? } else { 0 };
            a.end()?;
            match path {
                0 => Command::Exit { pass: false },
                1 => Command::Exit { pass: true },
                _ => return None,
            }
        }
        "Pause" => {
            a.end()?;
            Command::Pause
        }
        "Resume" => {
            a.end()?;
            Command::Resume
        }
        "ChangeBase" => {
            // A base by name, or its pose.
            a.name_or_six()?;
            a.end()?;
            Command::NoOp
        }
        "ChangeTCP" => {
            // A TCP by name, or its pose [, weight kg [, inertia (float[9])]].
            if !a.name_or_six()? {
                if a.has_more() {
                    (a.num()? >= 0.0).then_some(())?;
                }
                if a.has_more() {
                    match a.next()? {
                        Arg::Array(v) if v.len() == 9 => {}
                        _ => return None,
                    }
                }
            }
            a.end()?;
            Command::NoOp
        }
        "ChangeLoad" => {
            (a.num()? >= 0.0).then_some(())?;
            a.end()?;
            Command::NoOp
        }
        _ => return None,
    };
    Some(command)
}

/// Parses a whole script: the commands, or the 1-based numbers of the lines that fail. `pvt` is
/// the PVT mode when the script starts; it is updated to the mode at its end only when every
/// line parsed.
///
/// # Errors
/// The numbers of the lines that do not parse.
pub fn parse_script(script: &str, pvt: &mut Option<bool>) -> Result<Vec<Command>, Vec<u32>> {
    let mut mode = *pvt;
    let mut commands = Vec::new();
    let mut bad = Vec::new();
    for (i, line) in script.split("\r\n").enumerate() {
        match parse_line(line, mode) {
            Some(c) => {
                match c {
                    Command::PvtEnter { cartesian } => mode = Some(cartesian),
                    Command::PvtExit => mode = None,
                    _ => {}
                }
                commands.push(c);
            }
            None => bad.push(u32::try_from(i + 1).unwrap_or(u32::MAX)),
        }
    }
    if bad.is_empty() {
        *pvt = mode;
        Ok(commands)
    } else {
        Err(bad)
    }
}

//! The controller's Ethernet Slave (port 5891, header `TMSVR`) as a state machine without I/O:
//! what a TM5 answers to each `TMSVR` packet, given what the robot is doing
//! ([`SlaveSnapshot`], filled by the emulator from its world) and the digital outputs written
//! to it, which it keeps.
//!
//! Sources: Techman's Ethernet Slave manual as the public drivers implement it — the Python
//! driver techmanpy 1.2 (`packets/tmsvr_packet.py`, `clients/tmsvr_client.py`) and Techman's
//! ROS 2 driver tmr_ros2 (`tm_packet.h`/`.cpp`: the modes; `tm_robot_state.cpp`: the item
//! names a driver reads).
//!
//! - A packet's `DATA` is `<id>,<mode>,<content>` ([`SvrMode`]); every reply echoes the id.
//!   `DATA` without an id and a mode is a `CPERR 04` (there is no id to answer with).
//! - **String read** (mode 12): the content is item names separated by `\r\n` (several = one
//!   multi-item read). The reply is mode 12 with `item=value` lines separated by `\r\n`, in the
//!   order asked: numbers in Rust's shortest round-trip form with integers bare (`180`),
//!   arrays in braces (`{417.5,-122.3,343.9,180,0,90}`), booleans `true`/`false`, strings in
//!   double quotes — what techmanpy's `_decode_value` reads.
//! - **String write** (mode 2): `item=value` lines; when all are written, mode 0 `00,OK`.
//! - **JSON** (mode 13 read, mode 3 write and reply): a JSON array of objects
//!   `[{"Item":"Coord_Robot_Tool","Value":[400,-120,400,180,0,90]}]`. A mode-13 read takes
//!   item names as in mode 12, or a JSON array of `{"Item":…}`. *This JSON shape is the
//!   emulator's model and is not verified on a controller* (neither driver speaks JSON).
//! - **Binary** (modes 1 and 11) carries bytes that are not UTF-8, which the codec's `DATA`
//!   cannot hold: mode 0 `01,NotSupport`, as is any other mode number (mode 0 sent *to* the
//!   controller included).
//! - **Errors** are mode 0 `<code>,<text>;<errdata>` ([`SvrCode`], [`SlaveError`]): an item
//!   that does not exist `04,NotExist;<item>`, a write to an item that exists and is not
//!   writable `05,ReadOnly;<item>`, a value of the wrong type or size `07,ValueError;<item>`,
//!   content that is not `item=value` / item names / the JSON shape `03,InvalidData;<why>`.
//!   The first error of a request is answered and nothing of it is written (all or nothing —
//!   the emulator's choice; what a controller does with half-valid writes is not documented).
//!   `02 WritePermission` (every client may write here) and `06 ModeError` (the emulated
//!   controller is always in auto mode, `MA_Mode` = [`MA_MODE_AUTO`]) are never answered.
//! - Bounds: at most [`MAX_ITEMS`] items per request (else `03,InvalidData`); an item echoed in
//!   errdata is cut to [`MAX_ERRDATA_BYTES`]; line lengths are bounded by the codec.
//!
//! The items ([`Item`]), read-only unless said. All but `Coord_Base_Tool` and `Robot_Model`
//! are in tmr_ros2's item map; those two come from a summary of the manual's item list and are
//! unverified.
//!
//! | item | type | emulator value |
//! |---|---|---|
//! | `Coord_Robot_Tool` | float\[6\] (mm, °) | the tool pose |
//! | `Coord_Robot_Flange` | float\[6\] | the tool pose: the emulated tool frame *is* the flange |
//! | `Coord_Base_Tool` | float\[6\] | the tool pose: the base is the robot base |
//! | `Joint_Angle` | float\[6\] (°) | the joints |
//! | `Robot_Model` | string | [`ROBOT_MODEL`] |
//! | `Project_Run` | bool | the flow is in the Listen node |
//! | `Project_Pause` | bool | whether paused (`Pause()` until `Resume()`) |
//! | `Robot_Error` | bool | the project stopped on an error (a motion fault) |
//! | `Error_Code` | int | 0, or [`MOTION_FAULT_ERROR_CODE`] after a motion fault |
//! | `Robot_Link` | bool | `true` |
//! | `ESTOP` | bool | `false` |
//! | `MA_Mode` | int | [`MA_MODE_AUTO`] |
//! | `Project_Speed` | int (%) | [`PROJECT_SPEED_PERCENT`] |
//! | `Ctrl_DO0`…`Ctrl_DO15`, `End_DO0`…`End_DO3` | int 0/1, **writable** (0/1 or `true`/`false`) | as last written, 0 at start |

use crate::codec::{Header, Packet};
use crate::messages::{ProtocolError, SvrCode, SvrMode, check_id, format_number};
use crate::pose::TmPose;

/// `Robot_Model`.
pub const ROBOT_MODEL: &str = "TM5-900";
/// Most items one request may name or write.
pub const MAX_ITEMS: usize = 64;
/// Longest item name echoed in an error's errdata (bytes; cut on a character boundary).
pub const MAX_ERRDATA_BYTES: usize = 128;
/// `MA_Mode`: 1, taken here to mean auto mode — the emulator's pick: tmr_ros2 reads the item as
/// an int without naming its values.
pub const MA_MODE_AUTO: i64 = 1;
/// `Project_Speed` (%): the emulator runs at full project speed.
pub const PROJECT_SPEED_PERCENT: i64 = 100;
/// `Error_Code` after a motion fault. The emulator's own number, not one of Techman's error
/// codes (a controller reports the code of its error table).
pub const MOTION_FAULT_ERROR_CODE: i64 = 1;
/// Controller digital outputs `Ctrl_DO0`…
pub const CTRL_DO_COUNT: u8 = 16;
/// End-module digital outputs `End_DO0`…
pub const END_DO_COUNT: u8 = 4;

/// What the robot is doing, as the Ethernet Slave reports it: the emulator fills it from its
/// world (under the world's lock) for each packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSnapshot {
    /// The tool pose in the robot base (mm, degrees).
    pub tool_pose: TmPose,
    /// The joint angles (degrees).
    pub joints_deg: [f64; 6],
    /// Whether the project runs (in the emulator: the flow is in the Listen node).
    pub project_running: bool,
    /// Whether the project is paused.
    pub paused: bool,
    /// Whether the project stopped on an error (a motion fault), until it is started again.
    pub faulted: bool,
    /// Emulated seconds (no item reads it yet; for time-derived items such as speeds).
    pub time_s: f64,
}

/// An Ethernet Slave item the emulator knows (see the module docs for the values).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Item {
    /// `Coord_Robot_Tool`.
    CoordRobotTool,
    /// `Coord_Robot_Flange`.
    CoordRobotFlange,
    /// `Coord_Base_Tool`.
    CoordBaseTool,
    /// `Joint_Angle`.
    JointAngle,
    /// `Robot_Model`.
    RobotModel,
    /// `Project_Run`.
    ProjectRun,
    /// `Project_Pause`.
    ProjectPause,
    /// `Robot_Error`.
    RobotError,
    /// `Error_Code`.
    ErrorCode,
    /// `Robot_Link`.
    RobotLink,
    /// `ESTOP`.
    Estop,
    /// `MA_Mode`.
    MaMode,
    /// `Project_Speed`.
    ProjectSpeed,
    /// `Ctrl_DO<n>`, n < [`CTRL_DO_COUNT`].
    CtrlDo(u8),
    /// `End_DO<n>`, n < [`END_DO_COUNT`].
    EndDo(u8),
}

const FIXED: [(&str, Item); 13] = [
    ("Coord_Robot_Tool", Item::CoordRobotTool),
    ("Coord_Robot_Flange", Item::CoordRobotFlange),
    ("Coord_Base_Tool", Item::CoordBaseTool),
    ("Joint_Angle", Item::JointAngle),
    ("Robot_Model", Item::RobotModel),
    ("Project_Run", Item::ProjectRun),
    ("Project_Pause", Item::ProjectPause),
    ("Robot_Error", Item::RobotError),
    ("Error_Code", Item::ErrorCode),
    ("Robot_Link", Item::RobotLink),
    ("ESTOP", Item::Estop),
    ("MA_Mode", Item::MaMode),
    ("Project_Speed", Item::ProjectSpeed),
];

/// `n` of `<prefix><n>` for `n < count`, written without a leading zero.
fn numbered(name: &str, prefix: &str, count: u8) -> Option<u8> {
    let digits = name.strip_prefix(prefix)?;
    let decimal = digits.bytes().all(|b| b.is_ascii_digit());
    if !decimal || digits.is_empty() || digits.len() > 2 || (digits.len() > 1 && digits.starts_with('0')) {
        return None;
    }
    let n: u8 = digits.parse().ok()?;
    (n < count).then_some(n)
}

impl Item {
    /// The item named `name` (names are case-sensitive, as tmr_ros2 writes them).
    #[must_use]
    pub fn parse(name: &str) -> Option<Item> {
        if let Some((_, item)) = FIXED.iter().find(|(n, _)| *n == name) {
            return Some(*item);
        }
        numbered(name, "Ctrl_DO", CTRL_DO_COUNT)
            .map(Item::CtrlDo)
            .or_else(|| numbered(name, "End_DO", END_DO_COUNT).map(Item::EndDo))
    }

    /// The name, e.g. `Coord_Robot_Tool`.
    #[must_use]
    pub fn name(self) -> String {
        match self {
            Item::CtrlDo(n) => format!("Ctrl_DO{n}"),
            Item::EndDo(n) => format!("End_DO{n}"),
            fixed => FIXED.iter().find(|(_, i)| *i == fixed).map(|(n, _)| (*n).to_string()).unwrap_or_default(),
        }
    }

    /// Whether a client may write it (the digital outputs only).
    #[must_use]
    pub fn is_writable(self) -> bool {
        matches!(self, Item::CtrlDo(_) | Item::EndDo(_))
    }
}

/// An item's value as the Ethernet Slave writes it.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `true` / `false`.
    Bool(bool),
    /// An integer.
    Int(i64),
    /// A float array, `{a,b,…}`.
    Floats(Vec<f64>),
    /// A string, `"…"`.
    Text(String),
}

impl Value {
    /// In string mode (see the module docs).
    #[must_use]
    pub fn to_tm_string(&self) -> String {
        match self {
            Value::Bool(b) => b.to_string(),
            Value::Int(i) => i.to_string(),
            Value::Floats(v) => {
                let v: Vec<String> = v.iter().map(|x| format_number(*x)).collect();
                format!("{{{}}}", v.join(","))
            }
            Value::Text(s) => format!("\"{s}\""),
        }
    }

    /// As JSON: integers-valued floats as integers (as in string mode), a non-finite one `null`.
    #[must_use]
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match self {
            Value::Bool(b) => J::Bool(*b),
            Value::Int(i) => J::from(*i),
            Value::Floats(v) => J::Array(v.iter().map(|x| json_number(*x)).collect()),
            Value::Text(s) => J::String(s.clone()),
        }
    }
}

fn json_number(x: f64) -> serde_json::Value {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        #[allow(clippy::cast_possible_truncation)]
        serde_json::Value::from(x as i64)
    } else {
        serde_json::Number::from_f64(x).map_or(serde_json::Value::Null, serde_json::Value::Number)
    }
}

/// Why a request is refused: each is one response code ([`SlaveError::code`]) with its
/// errdata ([`SlaveError::errdata`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SlaveError {
    /// `01 NotSupport`: binary modes 1/11, or a mode number that is none of 2, 3, 12, 13.
    #[error("TMSVR mode '{0}' is not supported")]
    NotSupport(String),
    /// `03 InvalidData`: the content is not in the mode's format.
    #[error("invalid TMSVR content: {0}")]
    InvalidData(&'static str),
    /// `04 NotExist`: no such item.
    #[error("no Ethernet Slave item '{0}'")]
    NotExist(String),
    /// `05 ReadOnly`: the item exists and may not be written.
    #[error("Ethernet Slave item '{0}' is read-only")]
    ReadOnly(String),
    /// `07 ValueError`: the value does not fit the item's type or size.
    #[error("Ethernet Slave item '{0}' cannot take that value")]
    ValueError(String),
}

/// `s` cut to at most [`MAX_ERRDATA_BYTES`] on a character boundary.
fn cut(s: &str) -> String {
    let mut end = s.len().min(MAX_ERRDATA_BYTES);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

impl SlaveError {
    /// The response code.
    #[must_use]
    pub fn code(&self) -> SvrCode {
        match self {
            SlaveError::NotSupport(_) => SvrCode::NotSupport,
            SlaveError::InvalidData(_) => SvrCode::InvalidData,
            SlaveError::NotExist(_) => SvrCode::NotExist,
            SlaveError::ReadOnly(_) => SvrCode::ReadOnly,
            SlaveError::ValueError(_) => SvrCode::ValueError,
        }
    }

    /// What follows the text after `;`: the item (cut to [`MAX_ERRDATA_BYTES`]), the reason for
    /// `InvalidData`, nothing for `NotSupport`.
    #[must_use]
    pub fn errdata(&self) -> Option<String> {
        match self {
            SlaveError::NotSupport(_) => None,
            SlaveError::InvalidData(why) => Some((*why).to_string()),
            SlaveError::NotExist(item) | SlaveError::ReadOnly(item) | SlaveError::ValueError(item) => Some(cut(item)),
        }
    }
}

/// A written value, checked for syntax only (its type is checked against the item's).
#[derive(Debug, Clone, PartialEq)]
enum Written {
    Bool(bool),
    Int(i64),
    /// Any other well-formed value: a float, an array, a string.
    Other,
}

/// A value in string mode: `true`/`false`, an integer, a finite float, `{…}`, `"…"`.
fn written_from_str(v: &str) -> Result<Written, SlaveError> {
    let v = v.trim();
    match v {
        "true" => return Ok(Written::Bool(true)),
        "false" => return Ok(Written::Bool(false)),
        _ => {}
    }
    if let Ok(i) = v.parse::<i64>() {
        return Ok(Written::Int(i));
    }
    let quoted = v.len() >= 2 && v.starts_with('"') && v.ends_with('"');
    let braced = v.starts_with('{') && v.ends_with('}');
    if quoted || braced || v.parse::<f64>().is_ok_and(f64::is_finite) {
        Ok(Written::Other)
    } else {
        Err(SlaveError::InvalidData("a value is not a number, boolean, string or {array}"))
    }
}

fn written_from_json(v: &serde_json::Value) -> Written {
    match v {
        serde_json::Value::Bool(b) => Written::Bool(*b),
        serde_json::Value::Number(n) => n.as_i64().map_or(Written::Other, Written::Int),
        _ => Written::Other,
    }
}

/// One write, checked: the item exists and is writable, the value fits.
fn check_write(name: &str, value: &Written) -> Result<(Item, bool), SlaveError> {
    let item = Item::parse(name).ok_or_else(|| SlaveError::NotExist(name.to_string()))?;
    if !item.is_writable() {
        return Err(SlaveError::ReadOnly(name.to_string()));
    }
    // A digital output takes 0/1 or a boolean.
    match value {
        Written::Bool(b) => Ok((item, *b)),
        Written::Int(0) => Ok((item, false)),
        Written::Int(1) => Ok((item, true)),
        _ => Err(SlaveError::ValueError(name.to_string())),
    }
}

/// Item names separated by `\r\n` (empty lines skipped), at least one, at most [`MAX_ITEMS`].
fn names(content: &str) -> Result<Vec<&str>, SlaveError> {
    let mut out = Vec::new();
    for name in content.split("\r\n").filter(|n| !n.is_empty()) {
        if out.len() == MAX_ITEMS {
            return Err(SlaveError::InvalidData("more than 64 items"));
        }
        out.push(name);
    }
    if out.is_empty() { Err(SlaveError::InvalidData("no item named")) } else { Ok(out) }
}

/// A JSON array of at most [`MAX_ITEMS`] objects.
fn json_objects(content: &str) -> Result<Vec<serde_json::Map<String, serde_json::Value>>, SlaveError> {
    let v: serde_json::Value =
        serde_json::from_str(content).map_err(|_| SlaveError::InvalidData("the content is not JSON"))?;
    let serde_json::Value::Array(list) = v else {
        return Err(SlaveError::InvalidData("the JSON content is not an array"));
    };
    if list.len() > MAX_ITEMS {
        return Err(SlaveError::InvalidData("more than 64 items"));
    }
    if list.is_empty() {
        return Err(SlaveError::InvalidData("no item named"));
    }
    list.into_iter()
        .map(|o| match o {
            serde_json::Value::Object(m) => Ok(m),
            _ => Err(SlaveError::InvalidData("a JSON element is not an object")),
        })
        .collect()
}

fn json_item(o: &serde_json::Map<String, serde_json::Value>) -> Result<String, SlaveError> {
    match o.get("Item") {
        Some(serde_json::Value::String(s)) => Ok(s.clone()),
        _ => Err(SlaveError::InvalidData("a JSON element has no string \"Item\"")),
    }
}

/// The Ethernet Slave (see the module docs): the digital outputs written to it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EthernetSlave {
    ctrl_do: [bool; CTRL_DO_COUNT as usize],
    end_do: [bool; END_DO_COUNT as usize],
}

impl EthernetSlave {
    /// A slave with every output at 0.
    #[must_use]
    pub fn new() -> EthernetSlave {
        EthernetSlave::default()
    }

    /// The state of a digital output (`None` for an item that is not one).
    #[must_use]
    pub fn output(&self, item: Item) -> Option<bool> {
        match item {
            Item::CtrlDo(n) => self.ctrl_do.get(usize::from(n)).copied(),
            Item::EndDo(n) => self.end_do.get(usize::from(n)).copied(),
            _ => None,
        }
    }

    fn set_output(&mut self, item: Item, on: bool) {
        let slot = match item {
            Item::CtrlDo(n) => self.ctrl_do.get_mut(usize::from(n)),
            Item::EndDo(n) => self.end_do.get_mut(usize::from(n)),
            _ => None,
        };
        if let Some(s) = slot {
            *s = on;
        }
    }

    /// An item's value now.
    #[must_use]
    pub fn read(&self, item: Item, robot: &SlaveSnapshot) -> Value {
        match item {
            Item::CoordRobotTool | Item::CoordRobotFlange | Item::CoordBaseTool => {
                Value::Floats(robot.tool_pose.values().to_vec())
            }
            Item::JointAngle => Value::Floats(robot.joints_deg.to_vec()),
            Item::RobotModel => Value::Text(ROBOT_MODEL.to_string()),
            Item::ProjectRun => Value::Bool(robot.project_running),
            Item::ProjectPause => Value::Bool(robot.paused),
            Item::RobotError => Value::Bool(robot.faulted),
            Item::ErrorCode => Value::Int(if robot.faulted { MOTION_FAULT_ERROR_CODE } else { 0 }),
            Item::RobotLink => Value::Bool(true),
            Item::Estop => Value::Bool(false),
            Item::MaMode => Value::Int(MA_MODE_AUTO),
            Item::ProjectSpeed => Value::Int(PROJECT_SPEED_PERCENT),
            Item::CtrlDo(_) | Item::EndDo(_) => Value::Int(i64::from(self.output(item).unwrap_or(false))),
        }
    }

    /// The reply to one `TMSVR` packet: a value reply, or a mode-0 response. Another header, or
    /// `DATA` without an id and a mode, is a `CPERR` (`03`, `04`).
    pub fn answer(&mut self, packet: &Packet, robot: &SlaveSnapshot) -> Packet {
        if packet.header != Header::Tmsvr {
            return ProtocolError::Header.to_packet();
        }
        let mut fields = packet.data.splitn(3, ',');
        let (Some(id), Some(mode)) = (fields.next(), fields.next()) else {
            return ProtocolError::Data.to_packet();
        };
        if check_id(id).is_err() {
            return ProtocolError::Data.to_packet();
        }
        let content = fields.next().unwrap_or_default();
        let reply = match SvrMode::parse(mode) {
            Some(SvrMode::ReadString) => self.read_string(content, robot).map(|c| format!("{id},12,{c}")),
            Some(SvrMode::ReadJson) => self.read_json(content, robot).map(|c| format!("{id},3,{c}")),
            Some(SvrMode::String) => self.write_string(content).map(|()| ok(id)),
            Some(SvrMode::Json) => self.write_json(content).map(|()| ok(id)),
            Some(SvrMode::Binary | SvrMode::ReadBinary | SvrMode::Response) | None => {
                Err(SlaveError::NotSupport(cut(mode)))
            }
        };
        let data = reply.unwrap_or_else(|e| format!("{id},0,{}", e.code().content(e.errdata().as_deref())));
        Packet::new(Header::Tmsvr, data)
    }

    fn lookup(name: &str) -> Result<Item, SlaveError> {
        Item::parse(name).ok_or_else(|| SlaveError::NotExist(name.to_string()))
    }

    /// Mode 12: `item=value` lines.
    fn read_string(&self, content: &str, robot: &SlaveSnapshot) -> Result<String, SlaveError> {
        let lines: Vec<String> = names(content)?
            .into_iter()
            .map(|n| Self::lookup(n).map(|item| format!("{n}={}", self.read(item, robot).to_tm_string())))
            .collect::<Result<_, _>>()?;
        Ok(lines.join("\r\n"))
    }

    /// Mode 13: names as in mode 12, or `[{"Item":…},…]`; the reply's JSON array.
    fn read_json(&self, content: &str, robot: &SlaveSnapshot) -> Result<String, SlaveError> {
        let asked: Vec<String> = if content.trim_start().starts_with('[') {
            json_objects(content)?.iter().map(json_item).collect::<Result<_, _>>()?
        } else {
            names(content)?.into_iter().map(str::to_string).collect()
        };
        let out: Vec<serde_json::Value> = asked
            .into_iter()
            .map(|n| {
                let value = self.read(Self::lookup(&n)?, robot).to_json();
                Ok(serde_json::json!({ "Item": n, "Value": value }))
            })
            .collect::<Result<_, SlaveError>>()?;
        Ok(serde_json::Value::Array(out).to_string())
    }

    /// Mode 2: `item=value` lines, all checked before any is written.
    fn write_string(&mut self, content: &str) -> Result<(), SlaveError> {
        let mut writes = Vec::new();
        for line in content.split("\r\n").filter(|l| !l.is_empty()) {
            if writes.len() == MAX_ITEMS {
                return Err(SlaveError::InvalidData("more than 64 items"));
            }
            let (name, value) = line.split_once('=').ok_or(SlaveError::InvalidData("a line is not item=value"))?;
            if name.is_empty() || value.trim().is_empty() {
                return Err(SlaveError::InvalidData("a line is not item=value"));
            }
            writes.push(check_write(name, &written_from_str(value)?)?);
        }
        if writes.is_empty() {
            return Err(SlaveError::InvalidData("no item named"));
        }
        self.apply(&writes);
        Ok(())
    }

    /// Mode 3: `[{"Item":…,"Value":…},…]`, all checked before any is written.
    fn write_json(&mut self, content: &str) -> Result<(), SlaveError> {
        let writes = json_objects(content)?
            .iter()
            .map(|o| {
                let name = json_item(o)?;
                let value = o.get("Value").ok_or(SlaveError::InvalidData("a JSON element has no \"Value\""))?;
                check_write(&name, &written_from_json(value))
            })
            .collect::<Result<Vec<_>, _>>()?;
        self.apply(&writes);
        Ok(())
    }

    fn apply(&mut self, writes: &[(Item, bool)]) {
        for (item, on) in writes {
            self.set_output(*item, *on);
        }
    }
}

fn ok(id: &str) -> String {
    format!("{id},0,{}", SvrCode::Ok.content(None))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> SlaveSnapshot {
        SlaveSnapshot {
            tool_pose: TmPose::from_values([417.5, -122.3, 343.9, 180.0, 0.0, 90.0]),
            joints_deg: [0.0, -10.5, 90.0, 0.0, 90.0, 0.0],
            project_running: true,
            paused: false,
            faulted: false,
            time_s: 0.0,
        }
    }

    fn ask(s: &mut EthernetSlave, data: &str) -> String {
        s.answer(&Packet::new(Header::Tmsvr, data), &robot()).data
    }

    #[test]
    fn names_round_trip_and_outputs_are_bounded() {
        for (name, _) in FIXED {
            assert_eq!(Item::parse(name).map(Item::name).as_deref(), Some(name));
        }
        assert_eq!(Item::parse("Ctrl_DO15"), Some(Item::CtrlDo(15)));
        assert_eq!(Item::parse("End_DO3"), Some(Item::EndDo(3)));
        for bad in ["Ctrl_DO16", "Ctrl_DO03", "Ctrl_DO", "End_DO4", "ctrl_do1", "Ctrl_DO+1", "Coord_Robot_Tool "] {
            assert_eq!(Item::parse(bad), None, "{bad}");
        }
    }

    #[test]
    fn reads_in_string_mode() {
        let mut s = EthernetSlave::new();
        assert_eq!(
            ask(&mut s, "SVRpy0,12,Coord_Robot_Tool"),
            "SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90}"
        );
        assert_eq!(
            ask(&mut s, "a,12,Robot_Model\r\nProject_Run\r\nError_Code\r\nJoint_Angle"),
            "a,12,Robot_Model=\"TM5-900\"\r\nProject_Run=true\r\nError_Code=0\r\nJoint_Angle={0,-10.5,90,0,90,0}"
        );
        assert_eq!(ask(&mut s, "a,12,Nope"), "a,0,04,NotExist;Nope");
        assert_eq!(ask(&mut s, "a,12,"), "a,0,03,InvalidData;no item named");
        let many = vec!["ESTOP"; MAX_ITEMS + 1].join("\r\n");
        assert_eq!(ask(&mut s, &format!("a,12,{many}")), "a,0,03,InvalidData;more than 64 items");
        let long = "X".repeat(1000);
        assert_eq!(ask(&mut s, &format!("a,12,{long}")), format!("a,0,04,NotExist;{}", &long[..MAX_ERRDATA_BYTES]));
    }

    #[test]
    fn a_fault_sets_robot_error_and_error_code() {
        let s = EthernetSlave::new();
        let r = SlaveSnapshot { faulted: true, project_running: false, ..robot() };
        assert_eq!(s.read(Item::RobotError, &r), Value::Bool(true));
        assert_eq!(s.read(Item::ErrorCode, &r), Value::Int(MOTION_FAULT_ERROR_CODE));
        assert_eq!(s.read(Item::ProjectRun, &r), Value::Bool(false));
    }

    #[test]
    fn writes_are_all_or_nothing_and_typed() {
        let mut s = EthernetSlave::new();
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO3=1\r\nEnd_DO0=true"), "w,0,00,OK");
        assert_eq!(s.output(Item::CtrlDo(3)), Some(true));
        assert_eq!(s.output(Item::EndDo(0)), Some(true));
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO4=1\r\nCoord_Robot_Tool={1,2,3,4,5,6}"), "w,0,05,ReadOnly;Coord_Robot_Tool");
        assert_eq!(s.output(Item::CtrlDo(4)), Some(false), "nothing of a refused write is written");
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO4=2"), "w,0,07,ValueError;Ctrl_DO4");
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO4=\"on\""), "w,0,07,ValueError;Ctrl_DO4");
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO4=1.5"), "w,0,07,ValueError;Ctrl_DO4");
        assert_eq!(
            ask(&mut s, "w,2,Ctrl_DO4=on"),
            "w,0,03,InvalidData;a value is not a number, boolean, string or {array}"
        );
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO4"), "w,0,03,InvalidData;a line is not item=value");
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO99=1"), "w,0,04,NotExist;Ctrl_DO99");
        assert_eq!(ask(&mut s, "w,2,Ctrl_DO3=false"), "w,0,00,OK");
        assert_eq!(ask(&mut s, "r,12,Ctrl_DO3\r\nEnd_DO0"), "r,12,Ctrl_DO3=0\r\nEnd_DO0=1");
    }

    #[test]
    fn json_reads_and_writes() {
        let mut s = EthernetSlave::new();
        assert_eq!(
            ask(&mut s, "j,13,Coord_Robot_Tool\r\nESTOP"),
            r#"j,3,[{"Item":"Coord_Robot_Tool","Value":[417.5,-122.3,343.9,180,0,90]},{"Item":"ESTOP","Value":false}]"#
        );
        assert_eq!(ask(&mut s, r#"j,13,[{"Item":"MA_Mode"}]"#), r#"j,3,[{"Item":"MA_Mode","Value":1}]"#);
        assert_eq!(ask(&mut s, r#"j,3,[{"Item":"End_DO2","Value":true}]"#), "j,0,00,OK");
        assert_eq!(s.output(Item::EndDo(2)), Some(true));
        assert_eq!(ask(&mut s, r#"j,3,[{"Item":"End_DO2","Value":[1]}]"#), "j,0,07,ValueError;End_DO2");
        assert_eq!(ask(&mut s, r#"j,3,[{"Item":"ESTOP","Value":true}]"#), "j,0,05,ReadOnly;ESTOP");
        assert_eq!(ask(&mut s, r#"j,3,{"Item":"End_DO2"}"#), "j,0,03,InvalidData;the JSON content is not an array");
        assert_eq!(ask(&mut s, "j,3,[{"), "j,0,03,InvalidData;the content is not JSON");
        assert_eq!(ask(&mut s, r#"j,13,[{"Item":7}]"#), "j,0,03,InvalidData;a JSON element has no string \"Item\"");
    }

    #[test]
    fn modes_it_does_not_speak_and_broken_packets() {
        let mut s = EthernetSlave::new();
        for mode in ["1", "11", "0", "4", "012", "x", ""] {
            assert_eq!(ask(&mut s, &format!("b,{mode},Coord_Robot_Tool")), "b,0,01,NotSupport", "mode {mode}");
        }
        assert_eq!(ask(&mut s, "no-mode"), "04");
        assert_eq!(ask(&mut s, ",12,ESTOP"), "04");
        assert_eq!(s.answer(&Packet::new(Header::Tmsct, "1,ScriptExit()"), &robot()).header, Header::Cperr);
    }
}

//! What the packets carry: scripts and their replies (`TMSCT`), status requests and replies
//! (`TMSTA`), protocol errors (`CPERR`) and Ethernet Slave reads, writes and responses (`TMSVR`,
//! [`SvrMode`], [`SvrCode`]), each parsed from and written to a packet's `DATA` with typed
//! errors.

use crate::codec::{Header, Packet};
use std::fmt;

/// Why a packet's `DATA` is not the message expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MessageError {
    /// The packet has another header.
    #[error("expected a {expected} packet, got {got}")]
    WrongHeader {
        /// The header wanted.
        expected: Header,
        /// The header received.
        got: Header,
    },
    /// The fields are not as the protocol writes them.
    #[error("malformed {header} DATA '{data}': {why}")]
    Malformed {
        /// The packet's header.
        header: Header,
        /// The DATA.
        data: String,
        /// What is wrong.
        why: &'static str,
    },
    /// An id is empty or holds a comma (ids are echoed verbatim and end at the first comma).
    #[error("id '{0}' must be non-empty and hold no comma")]
    BadId(String),
}

fn expect(p: &Packet, header: Header) -> Result<(), MessageError> {
    if p.header == header { Ok(()) } else { Err(MessageError::WrongHeader { expected: header, got: p.header }) }
}

fn malformed(p: &Packet, why: &'static str) -> MessageError {
    MessageError::Malformed { header: p.header, data: p.data.clone(), why }
}

/// Checks an id: non-empty, no comma, no line break.
///
/// # Errors
/// [`MessageError::BadId`].
pub fn check_id(id: &str) -> Result<(), MessageError> {
    if id.is_empty() || id.contains([',', '\r', '\n']) { Err(MessageError::BadId(id.to_string())) } else { Ok(()) }
}

// ---------------------------------------------------------------------------------------------
// TMSCT

/// A script for the Listen node: `DATA = <id>,<script>`, script lines separated by `\r\n`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Script {
    /// Echoed in the reply.
    pub id: String,
    /// The script text.
    pub script: String,
}

impl Script {
    /// A script with this id.
    ///
    /// # Errors
    /// [`MessageError::BadId`].
    pub fn new(id: impl Into<String>, script: impl Into<String>) -> Result<Script, MessageError> {
        let id = id.into();
        check_id(&id)?;
        Ok(Script { id, script: script.into() })
    }

    /// The packet.
    #[must_use]
    pub fn to_packet(&self) -> Packet {
        Packet::new(Header::Tmsct, format!("{},{}", self.id, self.script))
    }

    /// From a `TMSCT` request.
    ///
    /// # Errors
    /// Another header, or no comma after the id.
    pub fn from_packet(p: &Packet) -> Result<Script, MessageError> {
        expect(p, Header::Tmsct)?;
        let (id, script) = p.data.split_once(',').ok_or_else(|| malformed(p, "no comma after the id"))?;
        check_id(id)?;
        Ok(Script { id: id.to_string(), script: script.to_string() })
    }
}

/// How the controller ran a script.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ScriptOutcome {
    /// `OK`, or `OK;2;3`: ran, with warnings on these lines (1-based).
    Ok {
        /// Lines with warnings.
        warnings: Vec<u32>,
    },
    /// `ERROR;1`: not run, errors on these lines.
    Error {
        /// Lines with errors.
        lines: Vec<u32>,
    },
}

/// The reply to a script: `DATA = <id>,OK[;l;…]` or `<id>,ERROR;l[;…]` (sent when the script has
/// been executed — for motion, queued), or the unprompted `0,Listen1` on entering the node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScriptReply {
    /// The request's id, echoed.
    pub id: String,
    /// What happened.
    pub outcome: ScriptOutcome,
}

fn lines(list: &[u32]) -> String {
    list.iter().map(|l| format!(";{l}")).collect()
}

impl ScriptReply {
    /// The packet.
    #[must_use]
    pub fn to_packet(&self) -> Packet {
        let text = match &self.outcome {
            ScriptOutcome::Ok { warnings } => format!("OK{}", lines(warnings)),
            ScriptOutcome::Error { lines: l } => format!("ERROR{}", lines(l)),
        };
        Packet::new(Header::Tmsct, format!("{},{text}", self.id))
    }

    /// From a `TMSCT` reply.
    ///
    /// # Errors
    /// Another header, or a status other than `OK[;…]` / `ERROR;…`.
    pub fn from_packet(p: &Packet) -> Result<ScriptReply, MessageError> {
        expect(p, Header::Tmsct)?;
        let (id, status) = p.data.split_once(',').ok_or_else(|| malformed(p, "no comma after the id"))?;
        let mut parts = status.split(';');
        let word = parts.next().unwrap_or_default();
        let numbers: Result<Vec<u32>, _> = parts.map(str::parse).collect();
        let numbers = numbers.map_err(|_| malformed(p, "a line number is not a number"))?;
        let outcome = match word {
            "OK" => ScriptOutcome::Ok { warnings: numbers },
            "ERROR" => ScriptOutcome::Error { lines: numbers },
            _ => return Err(malformed(p, "the status is neither OK nor ERROR")),
        };
        Ok(ScriptReply { id: id.to_string(), outcome })
    }
}

// ---------------------------------------------------------------------------------------------
// TMSTA

/// A status request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusRequest {
    /// `00`: is the Listen node active?
    ListenNode,
    /// `01,<tag>`: has queue tag `tag` completed?
    QueueTag(u32),
}

impl StatusRequest {
    /// The packet.
    #[must_use]
    pub fn to_packet(self) -> Packet {
        match self {
            StatusRequest::ListenNode => Packet::new(Header::Tmsta, "00"),
            StatusRequest::QueueTag(tag) => Packet::new(Header::Tmsta, format!("01,{tag}")),
        }
    }

    /// From a `TMSTA` request.
    ///
    /// # Errors
    /// Another header, an unknown sub-command (a controller answers `CPERR 04`), a bad tag.
    pub fn from_packet(p: &Packet) -> Result<StatusRequest, MessageError> {
        expect(p, Header::Tmsta)?;
        match p.data.split(',').collect::<Vec<_>>().as_slice() {
            ["00"] => Ok(StatusRequest::ListenNode),
            ["01", tag] => {
                tag.parse().map(StatusRequest::QueueTag).map_err(|_| malformed(p, "the tag is not a number"))
            }
            _ => Err(malformed(p, "unknown TMSTA sub-command")),
        }
    }
}

/// A queue tag's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TagState {
    /// `true`: every motion queued before it has completed.
    Done,
    /// `false`: still pending.
    Pending,
    /// `none`: no such tag.
    Unknown,
}

impl TagState {
    fn as_str(self) -> &'static str {
        match self {
            TagState::Done => "true",
            TagState::Pending => "false",
            TagState::Unknown => "none",
        }
    }
}

/// A status reply (or an unprompted push).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StatusReply {
    /// `00,true,<node message>` / `00,false,`.
    ListenNode {
        /// Whether the flow is in the Listen node.
        active: bool,
        /// The node's message (e.g. `Listen1`), empty when inactive.
        message: String,
    },
    /// `01,<tag>,true|false|none` (the tag in two digits) — also pushed unprompted when a tag
    /// completes.
    QueueTag {
        /// The tag.
        tag: u32,
        /// Its state.
        state: TagState,
    },
    /// `90`–`99,<text>`: user data from `ListenSend()`.
    User {
        /// 90..=99.
        code: u8,
        /// The text.
        text: String,
    },
}

impl StatusReply {
    /// The packet.
    #[must_use]
    pub fn to_packet(&self) -> Packet {
        let data = match self {
            StatusReply::ListenNode { active: true, message } => format!("00,true,{message}"),
            StatusReply::ListenNode { active: false, .. } => "00,false,".to_string(),
            // The tag in two digits, as the controller's push (`01,01,true`) and the manual's
            // example write it; techmanpy reads `08` as the number 8 and `8` as a string.
            StatusReply::QueueTag { tag, state } => format!("01,{tag:02},{}", state.as_str()),
            StatusReply::User { code, text } => format!("{code},{text}"),
        };
        Packet::new(Header::Tmsta, data)
    }

    /// From a `TMSTA` reply.
    ///
    /// # Errors
    /// Another header or fields not as above.
    pub fn from_packet(p: &Packet) -> Result<StatusReply, MessageError> {
        expect(p, Header::Tmsta)?;
        let (code, rest) = p.data.split_once(',').ok_or_else(|| malformed(p, "no comma after the sub-command"))?;
        match code {
            "00" => match rest.split_once(',') {
                Some(("true", message)) => Ok(StatusReply::ListenNode { active: true, message: message.to_string() }),
                Some(("false", _)) => Ok(StatusReply::ListenNode { active: false, message: String::new() }),
                _ => Err(malformed(p, "00 reply is not true/false")),
            },
            "01" => {
                let (tag, state) = rest.split_once(',').ok_or_else(|| malformed(p, "01 reply has no state"))?;
                let tag = tag.parse().map_err(|_| malformed(p, "the tag is not a number"))?;
                let state = match state {
                    "true" => TagState::Done,
                    "false" => TagState::Pending,
                    "none" => TagState::Unknown,
                    _ => return Err(malformed(p, "the tag state is not true/false/none")),
                };
                Ok(StatusReply::QueueTag { tag, state })
            }
            c => match c.parse::<u8>() {
                Ok(code @ 90..=99) => Ok(StatusReply::User { code, text: rest.to_string() }),
                _ => Err(malformed(p, "unknown TMSTA sub-command")),
            },
        }
    }
}

// ---------------------------------------------------------------------------------------------
// CPERR

/// A controller's protocol error (`CPERR` DATA).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// `00`.
    #[error("no error (CPERR 00)")]
    None,
    /// `01`: the packet is malformed (e.g. a bad length).
    #[error("packet error (CPERR 01)")]
    Packet,
    /// `02`: the checksum does not match.
    #[error("checksum error (CPERR 02)")]
    Checksum,
    /// `03`: unknown header.
    #[error("header error (CPERR 03)")]
    Header,
    /// `04`: the data make no sense (e.g. an unknown TMSTA sub-command).
    #[error("data error (CPERR 04)")]
    Data,
    /// `F1`: a script was sent while the flow is not in the Listen node.
    #[error("not in the Listen node (CPERR F1): start the TMflow project and enter the Listen node")]
    NotInListenNode,
}

impl ProtocolError {
    /// The code as written.
    #[must_use]
    pub fn code(self) -> &'static str {
        match self {
            ProtocolError::None => "00",
            ProtocolError::Packet => "01",
            ProtocolError::Checksum => "02",
            ProtocolError::Header => "03",
            ProtocolError::Data => "04",
            ProtocolError::NotInListenNode => "F1",
        }
    }

    /// The packet.
    #[must_use]
    pub fn to_packet(self) -> Packet {
        Packet::new(Header::Cperr, self.code())
    }

    /// From a `CPERR` packet.
    ///
    /// # Errors
    /// Another header or an unknown code.
    pub fn from_packet(p: &Packet) -> Result<ProtocolError, MessageError> {
        expect(p, Header::Cperr)?;
        Ok(match p.data.to_ascii_uppercase().as_str() {
            "00" => ProtocolError::None,
            "01" => ProtocolError::Packet,
            "02" => ProtocolError::Checksum,
            "03" => ProtocolError::Header,
            "04" => ProtocolError::Data,
            "F1" => ProtocolError::NotInListenNode,
            _ => return Err(malformed(p, "unknown CPERR code")),
        })
    }
}

// ---------------------------------------------------------------------------------------------
// TMSVR

/// A `TMSVR` packet's mode, its second field (tmr_ros2's `TmSvrData::Mode`; techmanpy's
/// `TMSVR_type`): what the content is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SvrMode {
    /// `0`: a response, `<code>,<text>[;<errdata>]` ([`SvrCode`]).
    Response,
    /// `1`: binary values (write or reply).
    Binary,
    /// `2`: string values `item=value` (write or reply).
    String,
    /// `3`: JSON values (write or reply).
    Json,
    /// `11`: a read, replied in binary.
    ReadBinary,
    /// `12`: a read of item names, replied in string mode (techmanpy sees replies in mode 12).
    ReadString,
    /// `13`: a read, replied in JSON.
    ReadJson,
}

impl SvrMode {
    /// The mode as its number.
    #[must_use]
    pub fn number(self) -> u8 {
        match self {
            SvrMode::Response => 0,
            SvrMode::Binary => 1,
            SvrMode::String => 2,
            SvrMode::Json => 3,
            SvrMode::ReadBinary => 11,
            SvrMode::ReadString => 12,
            SvrMode::ReadJson => 13,
        }
    }

    /// The mode written as `s` (decimal, no sign or leading zero); `None` for another number.
    #[must_use]
    pub fn parse(s: &str) -> Option<SvrMode> {
        Some(match s {
            "0" => SvrMode::Response,
            "1" => SvrMode::Binary,
            "2" => SvrMode::String,
            "3" => SvrMode::Json,
            "11" => SvrMode::ReadBinary,
            "12" => SvrMode::ReadString,
            "13" => SvrMode::ReadJson,
            _ => return None,
        })
    }
}

/// The code of a mode-0 response, written as two hex digits with its text (techmanpy's
/// `TMSVR_status`, whose descriptions are quoted here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SvrCode {
    /// `00 OK`: success.
    Ok,
    /// `01 NotSupport`: the communication format or mode is not supported.
    NotSupport,
    /// `02 WritePermission`: the connected client is not permitted to write.
    WritePermission,
    /// `03 InvalidData`: the communication format and the data content format are mismatched.
    InvalidData,
    /// `04 NotExist`: the item to write or read does not exist.
    NotExist,
    /// `05 ReadOnly`: unable to write to read-only items.
    ReadOnly,
    /// `06 ModeError`: can't write in the current control mode (try switching to auto mode).
    ModeError,
    /// `07 ValueError`: the value written mismatches the configured type or size.
    ValueError,
}

impl SvrCode {
    /// The two digits, e.g. `04`.
    #[must_use]
    pub fn code(self) -> &'static str {
        match self {
            SvrCode::Ok => "00",
            SvrCode::NotSupport => "01",
            SvrCode::WritePermission => "02",
            SvrCode::InvalidData => "03",
            SvrCode::NotExist => "04",
            SvrCode::ReadOnly => "05",
            SvrCode::ModeError => "06",
            SvrCode::ValueError => "07",
        }
    }

    /// The text after the code, e.g. `NotExist`.
    #[must_use]
    pub fn text(self) -> &'static str {
        match self {
            SvrCode::Ok => "OK",
            SvrCode::NotSupport => "NotSupport",
            SvrCode::WritePermission => "WritePermission",
            SvrCode::InvalidData => "InvalidData",
            SvrCode::NotExist => "NotExist",
            SvrCode::ReadOnly => "ReadOnly",
            SvrCode::ModeError => "ModeError",
            SvrCode::ValueError => "ValueError",
        }
    }

    /// The response's content: `<code>,<text>` and `;<errdata>` when there is some.
    #[must_use]
    pub fn content(self, errdata: Option<&str>) -> String {
        match errdata {
            Some(e) => format!("{},{};{e}", self.code(), self.text()),
            None => format!("{},{}", self.code(), self.text()),
        }
    }
}

/// A read of one Ethernet Slave item in string mode: `DATA = <id>,12,<item>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SvrRead {
    /// Echoed in the reply.
    pub id: String,
    /// The item, e.g. `Coord_Robot_Tool`.
    pub item: String,
}

impl SvrRead {
    /// The packet.
    #[must_use]
    pub fn to_packet(&self) -> Packet {
        Packet::new(Header::Tmsvr, format!("{},12,{}", self.id, self.item))
    }

    /// From a `TMSVR` request; `None` for other modes.
    ///
    /// # Errors
    /// Another header or too few fields.
    pub fn from_packet(p: &Packet) -> Result<Option<SvrRead>, MessageError> {
        expect(p, Header::Tmsvr)?;
        let mut f = p.data.splitn(3, ',');
        let (Some(id), Some(mode), Some(item)) = (f.next(), f.next(), f.next()) else {
            return Err(malformed(p, "expected <id>,<mode>,<content>"));
        };
        Ok((mode == "12").then(|| SvrRead { id: id.to_string(), item: item.to_string() }))
    }
}

/// What a `TMSVR` reply carries.
#[derive(Debug, Clone, PartialEq)]
pub enum SvrReply {
    /// String mode: `<id>,12,<item>={v,v,…}` (or a scalar `<item>=v`).
    Value {
        /// The request's id.
        id: String,
        /// The item.
        item: String,
        /// Its values.
        values: Vec<f64>,
    },
    /// Mode 0: `<id>,0,<code>,<text>` — `00 OK`, `01 NotSupport`, … `04 NotExist`, …
    Response {
        /// The request's id.
        id: String,
        /// The two-digit code.
        code: String,
        /// Its text.
        text: String,
    },
}

impl SvrReply {
    /// The packet (values written with Rust's shortest round-trip form).
    #[must_use]
    pub fn to_packet(&self) -> Packet {
        let data = match self {
            SvrReply::Value { id, item, values } => {
                let v: Vec<String> = values.iter().map(|x| format_number(*x)).collect();
                format!("{id},12,{item}={{{}}}", v.join(","))
            }
            SvrReply::Response { id, code, text } => format!("{id},0,{code},{text}"),
        };
        Packet::new(Header::Tmsvr, data)
    }

    /// From a `TMSVR` reply.
    ///
    /// # Errors
    /// Another header, an unknown mode, a value that is not a finite number.
    pub fn from_packet(p: &Packet) -> Result<SvrReply, MessageError> {
        expect(p, Header::Tmsvr)?;
        let mut f = p.data.splitn(3, ',');
        let (Some(id), Some(mode), Some(content)) = (f.next(), f.next(), f.next()) else {
            return Err(malformed(p, "expected <id>,<mode>,<content>"));
        };
        match mode {
            "0" => {
                let (code, text) = content.split_once(',').unwrap_or((content, ""));
                Ok(SvrReply::Response { id: id.to_string(), code: code.to_string(), text: text.to_string() })
            }
            "12" | "2" => {
                let (item, value) = content.split_once('=').ok_or_else(|| malformed(p, "no '=' after the item"))?;
                let value = value.trim();
                let inner = value.strip_prefix('{').and_then(|v| v.strip_suffix('}')).unwrap_or(value);
                let values: Result<Vec<f64>, _> = inner.split(',').map(|x| x.trim().parse::<f64>()).collect();
                let values = values.map_err(|_| malformed(p, "a value is not a number"))?;
                if values.iter().any(|x| !x.is_finite()) {
                    return Err(malformed(p, "a value is not finite"));
                }
                Ok(SvrReply::Value { id: id.to_string(), item: item.to_string(), values })
            }
            _ => Err(malformed(p, "unknown TMSVR mode")),
        }
    }
}

/// A number as TM writes it: integers without a fraction (`180`), others in the shortest form
/// that reads back exactly.
#[must_use]
pub fn format_number(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e15 { format!("{}", x as i64) } else { format!("{x}") }
}

impl fmt::Display for TagState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

//! The TM external-script framing: `$HEADER,LEN,DATA,*CS\r\n`.
//!
//! - `HEADER` is one of [`Header`] (`TMSCT` scripts, `TMSTA` status, `CPERR` protocol errors,
//!   `TMSVR` Ethernet Slave variables);
//! - `LEN` is the number of bytes of `DATA` (UTF-8), in decimal (or hexadecimal after `0x`, which
//!   the manual allows; replies are written in decimal) — `DATA` may itself contain
//!   commas and even end in one (`$TMSTA,9,00,false,,*37`), so it is delimited by `LEN`, never
//!   by searching for `,*`;
//! - `CS` is the XOR of every byte after `$` up to and including the comma before `*`, as two
//!   hex digits. The manual prints upper case and Techman's ROS driver writes lower case: both
//!   are accepted, upper case is written.
//!
//! [`Decoder`] is a streaming decoder for TCP: bytes go in as they are read ([`Decoder::push`]),
//! whole packets come out ([`Decoder::next_packet`]) however the stream was split — several
//! packets in one read, one packet over many reads. A malformed packet is a typed
//! [`CodecError`] (with the `CPERR` code a controller answers it with) and the decoder resyncs
//! at the next `$`. Every size is bounded before anything is allocated: `LEN` has at most
//! [`MAX_LEN_DIGITS`] digits and at most [`Decoder::max_data_bytes`] bytes, and the buffer never
//! holds more than one packet of that size.
//!
//! Facts from Techman's "Expression Editor and Listen Node" manual and the official ROS drivers
//! (`tm_packet.cpp`).

use std::fmt;

/// Most digits of `LEN` (so a length is bounded before it is parsed).
pub const MAX_LEN_DIGITS: usize = 7;
/// The default bound on `DATA` (a PVT batch of a few hundred points fits many times over).
pub const DEFAULT_MAX_DATA_BYTES: usize = 64 * 1024;

/// A packet's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Header {
    /// `TMSCT`: run a script in the Listen node (port 5890); replies `<id>,OK` / `<id>,ERROR;…`.
    Tmsct,
    /// `TMSTA`: status of the Listen node and of queue tags (port 5890).
    Tmsta,
    /// `CPERR`: the controller's answer to a packet it could not take.
    Cperr,
    /// `TMSVR`: read or write Ethernet Slave variables (port 5891).
    Tmsvr,
}

impl Header {
    /// Every header.
    pub const ALL: [Header; 4] = [Header::Tmsct, Header::Tmsta, Header::Cperr, Header::Tmsvr];

    /// The header as it is written, e.g. `TMSCT`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Header::Tmsct => "TMSCT",
            Header::Tmsta => "TMSTA",
            Header::Cperr => "CPERR",
            Header::Tmsvr => "TMSVR",
        }
    }

    /// The header written as `s`.
    #[must_use]
    pub fn parse(s: &[u8]) -> Option<Header> {
        Header::ALL.into_iter().find(|h| h.as_str().as_bytes() == s)
    }
}

impl fmt::Display for Header {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One packet: a header and its `DATA`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packet {
    /// The header.
    pub header: Header,
    /// `DATA`, as UTF-8 text.
    pub data: String,
}

impl Packet {
    /// A packet of `header` carrying `data`.
    pub fn new(header: Header, data: impl Into<String>) -> Packet {
        Packet { header, data: data.into() }
    }

    /// The bytes on the wire: `$HEADER,LEN,DATA,*CS\r\n` with an upper-case checksum.
    #[must_use]
    pub fn encode(&self) -> Vec<u8> {
        let body = format!("{},{},{},", self.header, self.data.len(), self.data);
        let cs = checksum(body.as_bytes());
        let mut out = Vec::with_capacity(body.len() + 6);
        out.push(b'$');
        out.extend_from_slice(body.as_bytes());
        out.extend_from_slice(format!("*{cs:02X}\r\n").as_bytes());
        out
    }
}

impl fmt::Display for Packet {
    /// The packet as text without the final `\r\n`, e.g. `$TMSCT,4,1,OK,*5C`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bytes = self.encode();
        f.write_str(String::from_utf8_lossy(&bytes[..bytes.len() - 2]).as_ref())
    }
}

/// The XOR of `bytes` — the packet checksum when `bytes` is everything between `$` and `*`.
#[must_use]
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |acc, b| acc ^ b)
}

/// Why bytes are not a packet. [`CodecError::cperr`] is the `CPERR` code a controller replies
/// with.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// `LEN` is not a decimal number of at most [`MAX_LEN_DIGITS`] digits, or the bytes after
    /// `DATA` are not `,*XX\r\n`.
    #[error("packet error: {0}")]
    Framing(String),
    /// `LEN` is larger than the decoder accepts.
    #[error("packet error: DATA of {len} bytes exceeds the limit of {max}")]
    TooLong {
        /// The length announced.
        len: usize,
        /// The decoder's limit.
        max: usize,
    },
    /// The checksum does not match the bytes.
    #[error("checksum error: the packet says {got:02X}, its bytes give {expected:02X}")]
    Checksum {
        /// The XOR of the packet's bytes.
        expected: u8,
        /// What the packet carries.
        got: u8,
    },
    /// The header is none of TMSCT, TMSTA, CPERR, TMSVR.
    #[error("header error: unknown header '{0}'")]
    UnknownHeader(String),
    /// `DATA` is not UTF-8.
    #[error("data error: DATA is not UTF-8")]
    NotUtf8,
}

impl CodecError {
    /// The `CPERR` code for this error: `01` packet, `02` checksum, `03` header, `04` data.
    #[must_use]
    pub fn cperr(&self) -> &'static str {
        match self {
            CodecError::Framing(_) | CodecError::TooLong { .. } => "01",
            CodecError::Checksum { .. } => "02",
            CodecError::UnknownHeader(_) => "03",
            CodecError::NotUtf8 => "04",
        }
    }
}

/// A streaming decoder (see the module docs).
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    max_data_bytes: usize,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder::new(DEFAULT_MAX_DATA_BYTES)
    }
}

/// The most bytes a header can take (`TMSCT`).
const MAX_HEADER: usize = 5;

impl Decoder {
    /// A decoder that refuses `DATA` longer than `max_data_bytes`.
    #[must_use]
    pub fn new(max_data_bytes: usize) -> Decoder {
        Decoder { buf: Vec::new(), max_data_bytes }
    }

    /// The bound on `DATA`.
    #[must_use]
    pub fn max_data_bytes(&self) -> usize {
        self.max_data_bytes
    }

    /// Bytes held that are not a whole packet yet.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// The most bytes one packet can take.
    fn max_packet(&self) -> usize {
        1 + MAX_HEADER + 1 + MAX_LEN_DIGITS + 1 + self.max_data_bytes + 6
    }

    /// Adds bytes read from the stream. Bytes before a `$` are dropped at once, so the buffer
    /// holds at most one packet's worth plus what `bytes` brought.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
        self.drop_to_dollar();
    }

    fn drop_to_dollar(&mut self) {
        match self.buf.iter().position(|&b| b == b'$') {
            Some(0) => {}
            Some(i) => {
                self.buf.drain(..i);
            }
            None => self.buf.clear(),
        }
    }

    /// Skips the `$` at the front (after an error) so that the next packet can be found.
    fn resync(&mut self) {
        if !self.buf.is_empty() {
            self.buf.drain(..1);
        }
        self.drop_to_dollar();
    }

    /// The next whole packet, an error for a malformed one (the decoder then resyncs at the next
    /// `$`), or `None` when more bytes are needed.
    pub fn next_packet(&mut self) -> Option<Result<Packet, CodecError>> {
        loop {
            if self.buf.is_empty() {
                return None;
            }
            match self.parse_front() {
                Parsed::Incomplete => {
                    if self.buf.len() > self.max_packet() {
                        // Cannot happen for a well-formed front; be safe and resync.
                        self.resync();
                        continue;
                    }
                    return None;
                }
                Parsed::Packet(p, used) => {
                    self.buf.drain(..used);
                    self.drop_to_dollar();
                    return Some(Ok(p));
                }
                Parsed::Error(e, used) => {
                    match used {
                        Some(n) => {
                            self.buf.drain(..n);
                            self.drop_to_dollar();
                        }
                        None => self.resync(),
                    }
                    return Some(Err(e));
                }
            }
        }
    }

    /// Parses the packet at the front of the buffer (which starts with `$`).
    fn parse_front(&self) -> Parsed {
        let b = &self.buf;
        debug_assert_eq!(b.first(), Some(&b'$'));
        // HEADER up to the first comma.
        let Some(comma1) = b.iter().skip(1).take(MAX_HEADER + 1).position(|&c| c == b',').map(|i| i + 1) else {
            return if b.len() > MAX_HEADER + 1 {
                Parsed::Error(CodecError::Framing("no comma after the header".into()), None)
            } else {
                Parsed::Incomplete
            };
        };
        let header_bytes = &b[1..comma1];
        // LEN up to the second comma: at most MAX_LEN_DIGITS digits, decimal or `0x` + hex.
        let mut len_start = comma1 + 1;
        let hex = b.len() >= len_start + 2 && b[len_start] == b'0' && matches!(b[len_start + 1], b'x' | b'X');
        if hex {
            len_start += 2;
        } else if b.len() < len_start + 2 && b[len_start..].iter().all(|&c| c == b'0') {
            // `0` or nothing yet: may still become `0x…`.
            return Parsed::Incomplete;
        }
        let is_digit = |c: &u8| if hex { c.is_ascii_hexdigit() } else { c.is_ascii_digit() };
        let digits = b[len_start..].iter().take(MAX_LEN_DIGITS + 1).take_while(|c| is_digit(c)).count();
        if digits > MAX_LEN_DIGITS {
            return Parsed::Error(CodecError::Framing(format!("LEN has more than {MAX_LEN_DIGITS} digits")), None);
        }
        let after_len = len_start + digits;
        if after_len >= b.len() {
            return Parsed::Incomplete;
        }
        if digits == 0 || b[after_len] != b',' {
            return Parsed::Error(
                CodecError::Framing("LEN is not a decimal (or 0x hexadecimal) number followed by a comma".into()),
                None,
            );
        }
        let radix = if hex { 16 } else { 10 };
        let len = std::str::from_utf8(&b[len_start..after_len])
            .ok()
            .and_then(|s| usize::from_str_radix(s, radix).ok())
            .unwrap_or(0);
        if len > self.max_data_bytes {
            return Parsed::Error(CodecError::TooLong { len, max: self.max_data_bytes }, None);
        }
        let data_start = after_len + 1;
        let data_end = data_start + len;
        // DATA, then ",*XX\r\n".
        let total = data_end + 6;
        // The tail bytes already here must fit `,*XX\r\n`: a LEN that is too short shows at once
        // (a LEN that is too long can only show when more bytes come).
        let fits = |i: usize, c: u8| match i {
            0 => c == b',',
            1 => c == b'*',
            2 | 3 => c.is_ascii_hexdigit(),
            4 => c == b'\r',
            _ => c == b'\n',
        };
        if let Some(i) = (0..6).take_while(|i| data_end + i < b.len()).find(|&i| !fits(i, b[data_end + i])) {
            let why = if i < 2 {
                format!("DATA of LEN {len} is not followed by ',*' (wrong LEN?)")
            } else {
                format!("DATA of LEN {len} is not followed by ',*XX\\r\\n'")
            };
            return Parsed::Error(CodecError::Framing(why), None);
        }
        if b.len() < total {
            return Parsed::Incomplete;
        }
        let tail = &b[data_end..total];
        if tail[0] != b',' || tail[1] != b'*' || tail[4] != b'\r' || tail[5] != b'\n' {
            return Parsed::Error(
                CodecError::Framing(format!("DATA of LEN {len} is not followed by ',*XX\\r\\n'")),
                None,
            );
        }
        let Some(got) = std::str::from_utf8(&tail[2..4]).ok().and_then(|h| u8::from_str_radix(h, 16).ok()) else {
            return Parsed::Error(CodecError::Framing("the checksum is not two hex digits".into()), None);
        };
        let expected = checksum(&b[1..=data_end]);
        if got != expected {
            return Parsed::Error(CodecError::Checksum { expected, got }, Some(total));
        }
        let Some(header) = Header::parse(header_bytes) else {
            return Parsed::Error(
                CodecError::UnknownHeader(String::from_utf8_lossy(header_bytes).into_owned()),
                Some(total),
            );
        };
        match std::str::from_utf8(&b[data_start..data_end]) {
            Ok(data) => Parsed::Packet(Packet { header, data: data.to_string() }, total),
            Err(_) => Parsed::Error(CodecError::NotUtf8, Some(total)),
        }
    }
}

enum Parsed {
    Incomplete,
    /// A packet and the bytes it took.
    Packet(Packet, usize),
    /// An error and, when the packet's extent is known, the bytes to drop (else resync).
    Error(CodecError, Option<usize>),
}

/// Decodes every packet in `bytes` (a convenience for tests and one-shot replies).
#[must_use]
pub fn decode_all(bytes: &[u8]) -> Vec<Result<Packet, CodecError>> {
    let mut d = Decoder::default();
    d.push(bytes);
    std::iter::from_fn(|| d.next_packet()).collect()
}

//! CDR as ROS 2 writes it: the encapsulation "CDR_LE" (XCDR1, plain little-endian CDR).
//!
//! Layout (OMG DDS-XTypes 1.3, §7.6.3.1.2 "Encapsulation Identifier" and §7.4.1 "Extended CDR
//! Representation (encoding version 1)", which keeps the classic CDR of OMG CORBA 3.x / GIOP
//! §9.3 "CDR Transfer Syntax"):
//!
//! * a 4-byte encapsulation header: the representation identifier `0x00 0x01` (CDR_LE) and two
//!   option bytes, written `0x00 0x00`;
//! * the body, little-endian, each primitive aligned to its own size (1, 2, 4, 8) *relative to
//!   the start of the body* (the header does not count);
//! * a string is a `uint32` length that counts the terminating NUL, its UTF-8 bytes, then NUL;
//! * an unbounded sequence is a `uint32` element count, then its elements;
//! * a structure is its fields in declaration order, with no padding at its end.
//!
//! Decoding is bounded: every length read from the input is checked against the bytes that
//! remain before anything is allocated, so a hostile length cannot make the decoder allocate
//! more than the input's size.

use thiserror::Error;

/// The encapsulation header of CDR_LE (XCDR1, little-endian) with zero options.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why a CDR buffer could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CdrError {
    /// The buffer is shorter than the 4-byte encapsulation header.
    #[error("CDR buffer of {len} bytes has no 4-byte encapsulation header")]
    NoHeader { len: usize },
    /// The representation identifier is not CDR_LE (0x00 0x01).
    #[error("unsupported CDR representation identifier {0:#04x} {1:#04x} (only CDR_LE 0x00 0x01)")]
    UnsupportedEncapsulation(u8, u8),
    /// The body ends before a value (or its alignment padding) does.
    #[error("CDR body truncated at offset {offset}: {needed} more bytes needed, {remaining} left")]
    Truncated { offset: usize, needed: usize, remaining: usize },
    /// A string's length is 0: a CDR string always counts its terminating NUL.
    #[error("CDR string at offset {offset} has length 0 (the NUL is counted)")]
    EmptyStringLength { offset: usize },
    /// A string does not end with NUL.
    #[error("CDR string at offset {offset} is not NUL-terminated")]
    UnterminatedString { offset: usize },
    /// A string holds a NUL before its end.
    #[error("CDR string at offset {offset} holds a NUL before its end")]
    InteriorNul { offset: usize },
    /// A string is not UTF-8.
    #[error("CDR string at offset {offset} is not UTF-8")]
    InvalidUtf8 { offset: usize },
    /// A sequence's count cannot fit in the bytes that remain.
    #[error(
        "CDR sequence at offset {offset} claims {count} elements of at least {min_size} bytes, only {remaining} bytes left"
    )]
    SequenceTooLong { offset: usize, count: u32, min_size: usize, remaining: usize },
    /// Bytes remain after the message (beyond at most 3 zero bytes of final padding).
    #[error("{count} trailing bytes after the CDR message")]
    TrailingBytes { count: usize },
}

/// Writes one CDR_LE message: the header, then the body with alignment relative to the body.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// A writer holding only the encapsulation header.
    pub fn new() -> Self {
        let mut buf = Vec::with_capacity(64);
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let body = self.buf.len() - CDR_LE_HEADER.len();
        let pad = (n - body % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn write_i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn write_u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn write_u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn write_f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A string: `uint32` length including the NUL, the bytes, the NUL.
    ///
    /// # Panics
    /// If the string is 4 GiB or longer (its length does not fit the `uint32`).
    pub fn write_string(&mut self, s: &str) {
        let len = u32::try_from(s.len() + 1).expect("CDR string longer than u32::MAX");
        self.write_u32(len);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// The element count of a sequence.
    ///
    /// # Panics
    /// If the count does not fit the `uint32`.
    pub fn write_len(&mut self, n: usize) {
        self.write_u32(u32::try_from(n).expect("CDR sequence longer than u32::MAX"));
    }

    /// The finished buffer (header and body).
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads one CDR_LE message.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header (CDR_LE; the option bytes are not interpreted).
    pub fn new(bytes: &'a [u8]) -> Result<Self, CdrError> {
        if bytes.len() < CDR_LE_HEADER.len() {
            return Err(CdrError::NoHeader { len: bytes.len() });
        }
        if bytes[0] != 0x00 || bytes[1] != 0x01 {
            return Err(CdrError::UnsupportedEncapsulation(bytes[0], bytes[1]));
        }
        Ok(Self { body: &bytes[CDR_LE_HEADER.len()..], pos: 0 })
    }

    /// Bytes left in the body.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        if self.remaining() < n {
            return Err(CdrError::Truncated { offset: self.pos, needed: n, remaining: self.remaining() });
        }
        let s = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        self.take(pad).map(|_| ())
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    pub fn read_i32(&mut self) -> Result<i32, CdrError> {
        self.fixed().map(i32::from_le_bytes)
    }

    pub fn read_u32(&mut self) -> Result<u32, CdrError> {
        self.fixed().map(u32::from_le_bytes)
    }

    pub fn read_u64(&mut self) -> Result<u64, CdrError> {
        self.fixed().map(u64::from_le_bytes)
    }

    pub fn read_f64(&mut self) -> Result<f64, CdrError> {
        self.fixed().map(f64::from_le_bytes)
    }

    /// A string; its length is checked against the remaining bytes before it is copied.
    pub fn read_string(&mut self) -> Result<String, CdrError> {
        let len = self.read_u32()? as usize;
        let offset = self.pos;
        if len == 0 {
            return Err(CdrError::EmptyStringLength { offset });
        }
        let raw = self.take(len)?;
        let (text, nul) = raw.split_at(len - 1);
        if nul != [0] {
            return Err(CdrError::UnterminatedString { offset });
        }
        if text.contains(&0) {
            return Err(CdrError::InteriorNul { offset });
        }
        std::str::from_utf8(text).map(str::to_owned).map_err(|_| CdrError::InvalidUtf8 { offset })
    }

    /// A sequence's element count, refused when `count × min_size` exceeds the remaining bytes
    /// (`min_size` ≥ 1 is the smallest encoding of one element), so that the caller may reserve
    /// `count` elements.
    pub fn read_len(&mut self, min_size: usize) -> Result<usize, CdrError> {
        let count = self.read_u32()?;
        let remaining = self.remaining();
        if (count as usize).saturating_mul(min_size.max(1)) > remaining {
            return Err(CdrError::SequenceTooLong { offset: self.pos, count, min_size, remaining });
        }
        Ok(count as usize)
    }

    /// Ends the message: at most 3 zero bytes of padding may follow (writers that pad the
    /// serialized size to a multiple of 4); anything else is [`CdrError::TrailingBytes`].
    pub fn finish(self) -> Result<(), CdrError> {
        let rest = &self.body[self.pos..];
        if rest.len() < 4 && rest.iter().all(|&b| b == 0) {
            Ok(())
        } else {
            Err(CdrError::TrailingBytes { count: rest.len() })
        }
    }
}

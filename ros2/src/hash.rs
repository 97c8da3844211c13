//! Type descriptions and RIHS01 type hashes (REP 2011 "Evolving Message Types", section "Type
//! Hash": "ROS IDL Hash Standard" version 01).
//!
//! The hash is SHA-256 over the JSON form of the type's `type_description_interfaces/
//! TypeDescription` — the type's `IndividualTypeDescription` and those of every type it refers
//! to, directly or not, sorted by type name — with the fields' `default_value` left out. The
//! JSON is what rosidl's `rosidl_generator_type_description` writes for hashing: Python's
//! `json.dumps` with separators `", "` and `": "`, keys in declaration order
//! (`type_name`, `fields`; `name`, `type`; `type_id`, `capacity`, `string_capacity`,
//! `nested_type_name`), no indentation, ASCII only. The hash is written
//! `RIHS01_<64 lowercase hex digits>`.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use sha2::{Digest, Sha256};
use thiserror::Error;

/// A field's base type, with the `type_description_interfaces/FieldType` id it has.
#[derive(Debug, Clone, Copy)]
pub enum BaseType {
    Int32,
    UInt32,
    UInt64,
    Float64,
    String,
    /// A message type: its full name (`pkg/msg/Type`) and its description.
    Nested {
        name: &'static str,
        describe: fn() -> TypeDescription,
    },
}

impl BaseType {
    /// `type_description_interfaces/msg/FieldType` constants (FIELD_TYPE_NESTED_TYPE = 1,
    /// INT32 = 6, UINT32 = 7, UINT64 = 9, DOUBLE = 11, STRING = 17).
    fn type_id(self) -> u8 {
        match self {
            BaseType::Nested { .. } => 1,
            BaseType::Int32 => 6,
            BaseType::UInt32 => 7,
            BaseType::UInt64 => 9,
            BaseType::Float64 => 11,
            BaseType::String => 17,
        }
    }
}

/// A field's type: a single value or an unbounded sequence of its base type.
#[derive(Debug, Clone, Copy)]
pub struct FieldType {
    pub base: BaseType,
    pub unbounded_sequence: bool,
}

/// One field of a type description.
#[derive(Debug, Clone, Copy)]
pub struct FieldDescription {
    pub name: &'static str,
    pub ty: FieldType,
}

/// `type_description_interfaces/IndividualTypeDescription` without default values.
#[derive(Debug, Clone)]
pub struct TypeDescription {
    /// `pkg/msg/Type`.
    pub type_name: &'static str,
    pub fields: Vec<FieldDescription>,
}

/// The 32-byte SHA-256 of a RIHS01 type hash.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TypeHash(pub [u8; 32]);

/// Why a string is not a RIHS01 hash.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TypeHashParseError {
    #[error("type hash {0:?} is not RIHS01_ followed by 64 lowercase hex digits")]
    Malformed(String),
}

impl fmt::Display for TypeHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("RIHS01_")?;
        self.0.iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

impl FromStr for TypeHash {
    type Err = TypeHashParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || TypeHashParseError::Malformed(s.to_owned());
        let hex = s.strip_prefix("RIHS01_").ok_or_else(bad)?;
        if hex.len() != 64 || !hex.bytes().all(|c| matches!(c, b'0'..=b'9' | b'a'..=b'f')) {
            return Err(bad());
        }
        let mut out = [0u8; 32];
        for (i, byte) in out.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| bad())?;
        }
        Ok(TypeHash(out))
    }
}

fn collect(desc: &TypeDescription, refs: &mut BTreeMap<&'static str, TypeDescription>) {
    for f in &desc.fields {
        if let BaseType::Nested { name, describe } = f.ty.base {
            if !refs.contains_key(name) {
                let nested = describe();
                collect(&nested, refs);
                refs.insert(name, nested);
            }
        }
    }
}

fn push_json_str(out: &mut String, s: &str) {
    // Names are ROS identifiers (ASCII letters, digits, '_' and '/'): nothing to escape, but be
    // exact for anything else as Python's json.dumps(ensure_ascii=True) would be.
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 || (c as u32) > 0x7e => {
                let mut buf = [0u16; 2];
                for unit in c.encode_utf16(&mut buf) {
                    out.push_str(&format!("\\u{unit:04x}"));
                }
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

fn push_individual(out: &mut String, desc: &TypeDescription) {
    out.push_str("{\"type_name\": ");
    push_json_str(out, desc.type_name);
    out.push_str(", \"fields\": [");
    for (i, f) in desc.fields.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let id = f.ty.base.type_id() + if f.ty.unbounded_sequence { 144 } else { 0 };
        let nested = match f.ty.base {
            BaseType::Nested { name, .. } => name,
            _ => "",
        };
        out.push_str("{\"name\": ");
        push_json_str(out, f.name);
        out.push_str(&format!(
            ", \"type\": {{\"type_id\": {id}, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": "
        ));
        push_json_str(out, nested);
        out.push_str("}}");
    }
    out.push_str("]}");
}

/// The JSON that the RIHS01 hash of `desc` is taken over (REP 2011, "Type Hash").
pub fn hashable_json(desc: &TypeDescription) -> String {
    let mut refs = BTreeMap::new();
    collect(desc, &mut refs);
    refs.remove(desc.type_name);
    let mut out = String::from("{\"type_description\": ");
    push_individual(&mut out, desc);
    out.push_str(", \"referenced_type_descriptions\": [");
    for (i, r) in refs.values().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        push_individual(&mut out, r);
    }
    out.push_str("]}");
    out
}

/// The RIHS01 hash of a type description.
pub fn type_hash(desc: &TypeDescription) -> TypeHash {
    TypeHash(Sha256::digest(hashable_json(desc).as_bytes()).into())
}

//! A pre-scan of a request's protobuf bytes, before prost decodes them: memory bounded by the
//! wire size whatever the message's shape.
//!
//! prost allocates as it decodes, and what it allocates does not follow the wire size: an empty
//! nested message is 2 bytes on the wire and a whole struct (and a share of a `Vec`'s spare
//! capacity) in memory, so a 4 MiB `ActBatch` of 2 million empty items decodes to ~300 MiB. The
//! scan walks the bytes with a table made from the descriptor set of `grl.v1` (field number →
//! nested message, string, scalar; repeated or not), allocating nothing per element, and refuses
//! a request
//!
//! - whose repeated field holds more elements than its documented limit ([`Limit`]: the items of
//!   an `ActBatch` or a `RecordSteps`, the points of a state, the components of a spec) —
//!   `INVALID_ARGUMENT` naming the field and the limit, as the engine would after decoding; or
//! - whose decoded form would take more than [`DECODE_FACTOR`] × its wire size +
//!   [`DECODE_SLACK`] bytes, by a conservative estimate of what prost allocates (structs, `Vec`
//!   capacities, the allocator's per-block overhead) — `RESOURCE_EXHAUSTED`. With the transports'
//!   own copy of the bytes (at most 2×), a request then costs at most 8× its wire size plus the
//!   slack, which is what `docs/security.md` promises.
//!
//! Bytes the scan cannot follow (a truncated field, a bad varint) are left to prost, which
//! refuses them with its own message: the scan only ever refuses what it measured. Unknown
//! fields cost nothing (prost skips them without keeping them), so the scan skips them too.

use crate::limits::Limits;
use grl_proto::keys::Op;
use std::collections::HashMap;
use std::sync::LazyLock;

/// A decoded request may take at most this many times its wire size ([`DECODE_SLACK`] on top).
/// Real requests stay well below: their elements carry numbers and ids, and decode to 1–5× their
/// bytes; only near-empty elements reach beyond.
pub const DECODE_FACTOR: usize = 6;
/// Bytes a decoded request may take beyond [`DECODE_FACTOR`] × its wire size: small requests are
/// never refused for the fixed cost of their structs (a full 4096-item batch of one-point steps
/// stays within it).
pub const DECODE_SLACK: usize = 1 << 20;
/// Deepest nesting the scan follows (the `grl.v1` requests nest 8 deep at most; prost's own
/// limit is 100).
const MAX_DEPTH: usize = 32;
/// Most repeated fields one message type may have for the scan (the `grl.v1` messages have 3).
const MAX_REPEATED: usize = 8;

/// A repeated field's documented element limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// `ActBatch` items, `requests` + `returns` (`limits.max_batch_items`).
    BatchItems,
    /// `RecordSteps` items, `steps` + `returns` (`limits.max_record_items`).
    RecordItems,
    /// Points of a state, action or reference (`limits.max_state_points`).
    StatePoints,
    /// Components of a spec's space (the wire format's bound, `MAX_COMPONENTS`).
    Components,
}

impl Limit {
    /// The limit's value under `limits`.
    fn value(self, limits: &Limits) -> usize {
        match self {
            Limit::BatchItems => limits.max_batch_items,
            Limit::RecordItems => limits.max_record_items,
            Limit::StatePoints => limits.max_state_points,
            Limit::Components => crate::convert::MAX_COMPONENTS,
        }
    }

    /// The refusal of `n` elements at `field`: the words the engine uses for the same limit
    /// after decoding ([`Limits::check_batch`], [`Limits::check_points`], …), so that a client
    /// sees one message whichever check refused it.
    fn refusal(self, limits: &Limits, field: &str, n: usize) -> String {
        let checked = match self {
            Limit::BatchItems => limits.check_batch(n),
            Limit::RecordItems => limits.check_record_batch(n),
            Limit::StatePoints => limits.check_points(field, n),
            Limit::Components => {
                return format!(
                    "{field} needs 1..={} components, got {n} (the wire format's bound)",
                    crate::convert::MAX_COMPONENTS
                );
            }
        };
        checked.err().map_or_else(|| format!("{field}: {n} elements exceed their limit"), |e| e.message)
    }
}

/// The repeated fields with a documented limit: `(message, fields, limit)`. Fields of one message
/// that share a limit share one count (an `ActBatch`'s requests and returns together).
const LIMITED: &[(&str, &[&str], Limit)] = &[
    ("grl.v1.ActBatchRequest", &["requests", "returns"], Limit::BatchItems),
    ("grl.v1.RecordStepsRequest", &["steps", "returns"], Limit::RecordItems),
    ("grl.v1.ActRequest", &["state"], Limit::StatePoints),
    ("grl.v1.ActRequest", &["reference"], Limit::StatePoints),
    ("grl.v1.StepRecord", &["state"], Limit::StatePoints),
    ("grl.v1.StepRecord", &["action"], Limit::StatePoints),
    ("grl.v1.StepRecord", &["reference"], Limit::StatePoints),
    ("grl.v1.SessionSpec", &["action_space"], Limit::Components),
    ("grl.v1.StateFeatures", &["state_space"], Limit::Components),
    ("grl.v1.StateFeatures", &["base"], Limit::Components),
];

/// Why the scan refused a request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// A repeated field holds more elements than its limit.
    #[error("{message}")]
    TooMany {
        /// The RPC.
        op: &'static str,
        /// The field's path in the request, e.g. `requests[3].state` (or the fields sharing the
        /// limit, `requests + returns`).
        field: String,
        /// How many elements the field holds.
        count: usize,
        /// The limit.
        limit: usize,
        /// The refusal, naming the field, the count and the limit (and its config key), in the
        /// engine's words.
        message: String,
    },
    /// Decoding would take more memory than the request's size allows.
    #[error(
        "{op}: the request's {wire} bytes would take about {estimate} bytes decoded, more than the bound of \
         {DECODE_FACTOR} × its size + {DECODE_SLACK} bytes (near-empty repeated elements)"
    )]
    TooCostly {
        /// The RPC.
        op: &'static str,
        /// The request's size.
        wire: usize,
        /// The estimated decoded size.
        estimate: usize,
    },
    /// The request nests deeper than any `grl.v1` request can.
    #[error("{op}: the request nests more than {MAX_DEPTH} messages deep")]
    TooDeep {
        /// The RPC.
        op: &'static str,
    },
}

impl From<WireError> for crate::service::ServiceError {
    fn from(e: WireError) -> Self {
        use crate::service::{ServiceError, StatusCode};
        match e {
            WireError::TooMany { ref field, limit, .. } => {
                let detail = grl_proto::v1::InvalidField { path: field.clone(), limit: limit as u64 };
                ServiceError::invalid(e.to_string()).with_detail(crate::service::Detail::InvalidField(detail))
            }
            WireError::TooDeep { .. } => ServiceError::invalid(e.to_string()),
            WireError::TooCostly { .. } => ServiceError::new(StatusCode::ResourceExhausted, e.to_string()),
        }
    }
}

/// Checks `bytes`, the request of `op`, against `limits` and the decoding bound (module docs).
///
/// # Errors
///
/// [`WireError::TooMany`] for a repeated field beyond its limit, [`WireError::TooCostly`] for a
/// request whose decoded form would exceed the bound, [`WireError::TooDeep`] for nesting no
/// request has.
pub fn check_request(op: Op, bytes: &[u8], limits: &Limits) -> Result<(), WireError> {
    let schema = &*SCHEMA;
    let Some(&root) = schema.requests.get(&op) else {
        return Ok(());
    };
    let mut scan = Scan { schema, limits: Some(limits), op: op.name(), path: Vec::new(), largest_vec: 0 };
    let heap = scan.message(root, bytes, 0)?;
    let estimate = heap.saturating_add(schema.messages[root].size).saturating_add(scan.largest_vec / 2);
    if estimate > decode_bound(bytes.len()) {
        return Err(WireError::TooCostly { op: op.name(), wire: bytes.len(), estimate });
    }
    Ok(())
}

/// The most bytes a request of `wire` bytes may take decoded.
#[must_use]
pub fn decode_bound(wire: usize) -> usize {
    wire.saturating_mul(DECODE_FACTOR).saturating_add(DECODE_SLACK)
}

/// The estimated decoded size of `bytes` as the request of `op` (no limit applied): the estimate
/// [`check_request`] compares with [`decode_bound`]. `None` for bytes the scan cannot follow.
#[must_use]
pub fn estimate_request(op: Op, bytes: &[u8]) -> Option<usize> {
    let schema = &*SCHEMA;
    let root = *schema.requests.get(&op)?;
    let mut scan = Scan { schema, limits: None, op: op.name(), path: Vec::new(), largest_vec: 0 };
    let heap = scan.message(root, bytes, 0).ok()?;
    Some(heap + schema.messages[root].size + scan.largest_vec / 2)
}

/// The estimated size of the struct prost generates for the message `full_name` (e.g.
/// `grl.v1.ActRequest`): every field 8-byte aligned, an `Option` or oneof with a discriminant —
/// never below the real size. `None` for a message the descriptor set does not have.
#[must_use]
pub fn estimated_struct_size(full_name: &str) -> Option<usize> {
    SCHEMA.by_name.get(full_name).map(|&i| SCHEMA.messages[i].size)
}

/// A heap block of `bytes` as glibc's malloc takes it: 8 bytes of header, 16-byte granules, 32
/// bytes at least.
fn block(bytes: usize) -> usize {
    if bytes == 0 { 0 } else { (bytes.saturating_add(8 + 15) & !15).max(32) }
}

/// A `Vec` of `n` elements of `elem` bytes, grown by pushing (prost pushes one at a time): its
/// capacity doubles from 4 (1 for elements over 1 KiB).
fn vec_capacity(n: usize, elem: usize) -> usize {
    if n == 0 {
        return 0;
    }
    let min = if elem > 1024 { 1 } else { 4 };
    n.max(min).checked_next_power_of_two().unwrap_or(usize::MAX)
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    /// A nested message (index into `Schema::messages`).
    Message(usize),
    /// `string` or `bytes`: a copy of its bytes.
    Bytes,
    /// A number: `elem` bytes decoded; `wire` bytes each when packed (`None`: a varint).
    Scalar { elem: usize, wire: Option<usize> },
}

#[derive(Debug, Clone)]
struct Field {
    number: u32,
    name: String,
    kind: Kind,
    /// For a repeated field, its count slot in the message (`< MAX_REPEATED`).
    repeated: Option<usize>,
    /// For a limited field, its limit and the slot its count shares.
    limit: Option<(Limit, usize)>,
}

#[derive(Debug, Clone, Default)]
struct MessageType {
    /// Sorted by number.
    fields: Vec<Field>,
    /// The estimated struct size (see [`estimated_struct_size`]).
    size: usize,
    /// Per limit slot: the fields sharing it, for the error message.
    limit_names: Vec<String>,
}

struct Schema {
    messages: Vec<MessageType>,
    by_name: HashMap<String, usize>,
    requests: HashMap<Op, usize>,
}

static SCHEMA: LazyLock<Schema> = LazyLock::new(|| Schema::from_descriptors(grl_proto::FILE_DESCRIPTOR_SET));

/// The few parts of `google.protobuf.FileDescriptorSet` the scan needs (prost skips the rest).
mod descriptor {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct FileSet {
        #[prost(message, repeated, tag = "1")]
        pub file: Vec<File>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct File {
        #[prost(string, tag = "2")]
        pub package: String,
        #[prost(message, repeated, tag = "4")]
        pub message_type: Vec<Message>,
        #[prost(message, repeated, tag = "6")]
        pub service: Vec<Service>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Message {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, repeated, tag = "2")]
        pub field: Vec<Field>,
        #[prost(message, repeated, tag = "3")]
        pub nested_type: Vec<Message>,
        #[prost(message, repeated, tag = "8")]
        pub oneof_decl: Vec<Oneof>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Field {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(int32, tag = "3")]
        pub number: i32,
        #[prost(int32, tag = "4")]
        pub label: i32,
        #[prost(int32, tag = "5")]
        pub r#type: i32,
        #[prost(string, tag = "6")]
        pub type_name: String,
        #[prost(int32, optional, tag = "9")]
        pub oneof_index: Option<i32>,
        #[prost(bool, tag = "17")]
        pub proto3_optional: bool,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Oneof {
        #[prost(string, tag = "1")]
        pub name: String,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Service {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, repeated, tag = "2")]
        pub method: Vec<Method>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Method {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(string, tag = "2")]
        pub input_type: String,
    }
}

impl Schema {
    /// The tables of every message of `fds`. Panics only for a descriptor set the build did not
    /// make (the unit tests build it from the real one).
    fn from_descriptors(fds: &[u8]) -> Schema {
        use prost::Message as _;
        let set = descriptor::FileSet::decode(fds).expect("the build's descriptor set decodes");
        let mut flat: Vec<(String, descriptor::Message)> = Vec::new();
        fn collect(prefix: &str, m: &descriptor::Message, out: &mut Vec<(String, descriptor::Message)>) {
            let name = format!("{prefix}.{}", m.name);
            for n in &m.nested_type {
                collect(&name, n, out);
            }
            out.push((name, m.clone()));
        }
        for f in &set.file {
            for m in &f.message_type {
                collect(&f.package, m, &mut flat);
            }
        }
        let by_name: HashMap<String, usize> = flat.iter().enumerate().map(|(i, (n, _))| (n.clone(), i)).collect();
        let mut messages: Vec<MessageType> = flat
            .iter()
            .map(|(name, m)| {
                let mut fields: Vec<Field> = Vec::new();
                let mut slots = 0;
                for f in &m.field {
                    let kind = match f.r#type {
                        1 | 6 | 16 => Kind::Scalar { elem: 8, wire: Some(8) },
                        2 | 7 | 15 => Kind::Scalar { elem: 4, wire: Some(4) },
                        3 | 4 | 18 => Kind::Scalar { elem: 8, wire: None },
                        5 | 13 | 14 | 17 => Kind::Scalar { elem: 4, wire: None },
                        8 => Kind::Scalar { elem: 1, wire: None },
                        9 | 12 => Kind::Bytes,
                        _ => Kind::Message(by_name[f.type_name.trim_start_matches('.')]),
                    };
                    let repeated = (f.label == 3).then(|| {
                        slots += 1;
                        slots - 1
                    });
                    assert!(slots <= MAX_REPEATED, "{name} has more than {MAX_REPEATED} repeated fields");
                    fields.push(Field { number: f.number as u32, name: f.name.clone(), kind, repeated, limit: None });
                }
                fields.sort_by_key(|f| f.number);
                MessageType { fields, size: 0, limit_names: Vec::new() }
            })
            .collect();
        for (message, names, limit) in LIMITED {
            let Some(&i) = by_name.get(*message) else { continue };
            let m = &mut messages[i];
            let slot = m.limit_names.len();
            m.limit_names.push(names.join(" + "));
            for f in m.fields.iter_mut().filter(|f| names.contains(&f.name.as_str())) {
                f.limit = Some((*limit, slot));
            }
        }
        let mut sizes = vec![None; flat.len()];
        for (i, m) in messages.iter_mut().enumerate() {
            m.size = struct_size(i, &flat, &by_name, &mut sizes, 0);
        }
        let mut requests = HashMap::new();
        for f in &set.file {
            for s in &f.service {
                for method in &s.method {
                    let Some(op) = Op::ALL.iter().copied().find(|op| op_method(*op) == method.name) else { continue };
                    if let Some(&i) = by_name.get(method.input_type.trim_start_matches('.')) {
                        requests.insert(op, i);
                    }
                }
            }
        }
        Schema { messages, by_name, requests }
    }
}

/// The gRPC method name of `op` (`ActBatch`), as the descriptor names it.
fn op_method(op: Op) -> &'static str {
    macro_rules! methods {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $variant:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
            match op {
                $(Op::$variant => stringify!($variant),)*
            }
        };
    }
    grl_proto::for_each_rpc!(methods)
}

/// The estimated struct size of message `i` (see [`estimated_struct_size`]).
fn struct_size(
    i: usize,
    flat: &[(String, descriptor::Message)],
    by_name: &HashMap<String, usize>,
    memo: &mut Vec<Option<usize>>,
    depth: usize,
) -> usize {
    if let Some(s) = memo[i] {
        return s;
    }
    if depth > MAX_DEPTH {
        // A recursive message: prost boxes the recursion.
        return 8;
    }
    let m = &flat[i].1;
    let slot = |f: &descriptor::Field, memo: &mut Vec<Option<usize>>| -> usize {
        if f.label == 3 || matches!(f.r#type, 9 | 12) {
            24
        } else if f.r#type == 11 || f.r#type == 10 {
            8 + struct_size(by_name[f.type_name.trim_start_matches('.')], flat, by_name, memo, depth + 1)
        } else if f.proto3_optional {
            16
        } else {
            8
        }
    };
    let mut size = 0;
    let mut oneofs = vec![0usize; m.oneof_decl.len()];
    for f in &m.field {
        let s = slot(f, memo);
        match f.oneof_index {
            Some(o) if !f.proto3_optional => {
                let o = o as usize;
                oneofs[o] = oneofs[o].max(s);
            }
            _ => size += s,
        }
    }
    let size = (size + oneofs.iter().map(|s| s + 8).sum::<usize>()).max(8);
    memo[i] = Some(size);
    size
}

struct Scan<'a> {
    schema: &'a Schema,
    /// `None`: no limit is checked (only the estimate is made).
    limits: Option<&'a Limits>,
    op: &'static str,
    /// The fields being scanned: (message, field index, element index).
    path: Vec<(usize, usize, usize)>,
    /// The largest `Vec` buffer seen: growing it last moments holds the old buffer too.
    largest_vec: usize,
}

/// A varint at `*at`, or `None` past the end or beyond 10 bytes.
fn varint(bytes: &[u8], at: &mut usize) -> Option<u64> {
    let mut value = 0u64;
    for shift in 0..10 {
        let b = *bytes.get(*at)?;
        *at += 1;
        value |= u64::from(b & 0x7f) << (7 * shift);
        if b < 0x80 {
            return Some(value);
        }
    }
    None
}

/// The elements of the fields of `ty` sharing limit `slot` in `bytes` (the rest of a message
/// whose count went past its limit), to name the whole count in the refusal. No recursion: each
/// element is one length-delimited field.
fn count_rest(ty: &MessageType, bytes: &[u8], slot: usize) -> usize {
    let mut at = 0;
    let mut n = 0usize;
    while at < bytes.len() {
        let Some(key) = varint(bytes, &mut at) else { break };
        let len = match key & 7 {
            0 => varint(bytes, &mut at).map(|_| 0),
            1 => Some(8),
            5 => Some(4),
            2 => varint(bytes, &mut at).and_then(|l| usize::try_from(l).ok()),
            _ => None,
        };
        let Some(len) = len else { break };
        let number = (key >> 3) as u32;
        if key & 7 == 2 && ty.fields.iter().any(|f| f.number == number && matches!(f.limit, Some((_, s)) if s == slot))
        {
            n += 1;
        }
        at = at.saturating_add(len);
    }
    n
}

impl Scan<'_> {
    fn field_path(&self) -> String {
        let mut s = String::new();
        for (k, &(m, f, index)) in self.path.iter().enumerate() {
            let field = &self.schema.messages[m].fields[f];
            if k > 0 {
                s.push('.');
            }
            s.push_str(&field.name);
            if field.repeated.is_some() && k + 1 < self.path.len() {
                s.push_str(&format!("[{index}]"));
            }
        }
        s
    }

    /// Scans one message of type `m`; returns the heap bytes its decoded form holds (its own
    /// struct excluded: that lives in its parent's struct or `Vec`). Stops quietly at bytes it
    /// cannot follow (prost refuses them).
    fn message(&mut self, m: usize, bytes: &[u8], depth: usize) -> Result<usize, WireError> {
        if depth > MAX_DEPTH {
            return Err(WireError::TooDeep { op: self.op });
        }
        let schema = self.schema;
        let ty = &schema.messages[m];
        let mut counts = [0usize; MAX_REPEATED];
        let mut limited = [0usize; MAX_REPEATED];
        let mut heap = 0usize;
        let mut at = 0;
        while at < bytes.len() {
            let Some(key) = varint(bytes, &mut at) else { break };
            let (number, wire_type) = ((key >> 3) as u32, key & 7);
            let field = ty.fields.binary_search_by_key(&number, |f| f.number).ok();
            let len = match wire_type {
                0 => match varint(bytes, &mut at) {
                    Some(_) => None,
                    None => break,
                },
                1 => {
                    at += 8;
                    None
                }
                5 => {
                    at += 4;
                    None
                }
                2 => match varint(bytes, &mut at).and_then(|l| usize::try_from(l).ok()) {
                    Some(l) if l <= bytes.len() - at.min(bytes.len()) => Some(l),
                    _ => break,
                },
                // Groups (3, 4) and unassigned wire types: prost refuses or skips them.
                _ => break,
            };
            if at > bytes.len() {
                break;
            }
            let start = at;
            if let Some(l) = len {
                at += l;
            }
            let Some(fi) = field else { continue };
            let f = &ty.fields[fi];
            // How many elements this occurrence adds to the field.
            let n = match (f.kind, len) {
                (Kind::Scalar { wire: Some(w), .. }, Some(l)) => l / w,
                (Kind::Scalar { wire: None, .. }, Some(l)) => {
                    bytes[start..start + l].iter().filter(|b| **b < 0x80).count()
                }
                (_, _) => 1,
            };
            if let (Some((limit, slot)), Some(limits)) = (f.limit, self.limits) {
                limited[slot] = limited[slot].saturating_add(n);
                let max = limit.value(limits);
                if limited[slot] > max {
                    self.path.push((m, fi, 0));
                    let mut field = self.field_path();
                    self.path.pop();
                    let shared = &ty.limit_names[slot];
                    if shared.contains(" + ") {
                        let parent = field.rsplit_once('.').map_or(String::new(), |(p, _)| format!("{p}."));
                        field = format!("{parent}{shared}");
                    }
                    let count = limited[slot].saturating_add(count_rest(ty, &bytes[at.min(bytes.len())..], slot));
                    let message = limit.refusal(limits, &field, count);
                    return Err(WireError::TooMany { op: self.op, field, count, limit: max, message });
                }
            }
            if let Some(slot) = f.repeated {
                counts[slot] = counts[slot].saturating_add(n);
            }
            match (f.kind, len) {
                (Kind::Message(sub), Some(l)) => {
                    self.path.push((m, fi, f.repeated.map_or(0, |s| counts[s] - 1)));
                    let inner = self.message(sub, &bytes[start..start + l], depth + 1)?;
                    self.path.pop();
                    heap = heap.saturating_add(inner);
                }
                (Kind::Bytes, Some(l)) => heap = heap.saturating_add(block(l.max(8))),
                _ => {}
            }
        }
        // The repeated fields' buffers, at their final capacity.
        for f in &ty.fields {
            if let Some(slot) = f.repeated {
                let elem = match f.kind {
                    Kind::Message(sub) => schema.messages[sub].size,
                    Kind::Bytes => 24,
                    Kind::Scalar { elem, .. } => elem,
                };
                let buffer = vec_capacity(counts[slot], elem).saturating_mul(elem);
                self.largest_vec = self.largest_vec.max(buffer);
                heap = heap.saturating_add(block(buffer));
            }
        }
        Ok(heap)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use grl_proto::v1 as pb;
    use prost::Message as _;

    #[test]
    fn every_request_has_a_table_and_struct_estimates_are_never_below_the_real_size() {
        for op in Op::ALL {
            assert!(SCHEMA.requests.contains_key(&op), "{op:?}");
        }
        macro_rules! sizes {
            ($($t:ident),*) => {
                $(
                    let name = concat!("grl.v1.", stringify!($t));
                    let estimate = estimated_struct_size(name).unwrap();
                    let real = std::mem::size_of::<pb::$t>();
                    assert!(estimate >= real && estimate <= 3 * real.max(8), "{name}: estimate {estimate}, real {real}");
                )*
            };
        }
        sizes!(
            Quaternion,
            SpdMatrix,
            Vector,
            ManifoldPoint,
            ManifoldSpec,
            Parameterization,
            ComponentSpec,
            PolicySpec,
            StateFeatures,
            LearnerSpec,
            SessionSpec,
            CreateSessionRequest,
            ActRequest,
            ActBatchRequest,
            ReportReturnRequest,
            StepRecord,
            RecordStepsRequest,
            EchoRequest,
            GetSessionRequest
        );
    }

    #[test]
    fn limits_are_checked_with_the_field_path() {
        let limits = Limits::default();
        let item = pb::ActRequest { session_id: "0123456789abcdef0123456789abcdef".into(), ..Default::default() };
        let batch = |n: usize, r: usize| pb::ActBatchRequest {
            requests: vec![item.clone(); n],
            returns: vec![pb::ReportReturnRequest::default(); r],
        };
        let ok = batch(4000, 96).encode_to_vec();
        assert_eq!(check_request(Op::ActBatch, &ok, &limits), Ok(()));
        let over = batch(4000, 97).encode_to_vec();
        let err = check_request(Op::ActBatch, &over, &limits).unwrap_err();
        assert_eq!(
            err.to_string(),
            "ActBatch items (requests + returns) = 4097 exceeds the limit of 4096 (limits.max_batch_items)"
        );
        assert!(
            matches!(&err, WireError::TooMany { field, count: 4097, .. } if field == "requests + returns"),
            "{err:?}"
        );
        // The whole count is named, however far past the limit.
        let err = check_request(Op::ActBatch, &batch(10_000, 5).encode_to_vec(), &limits).unwrap_err();
        assert!(err.to_string().starts_with("ActBatch items (requests + returns) = 10005 exceeds"), "{err}");

        let points = |n| vec![pb::ManifoldPoint::default(); n];
        let act = pb::ActRequest { reference: points(65), ..Default::default() };
        let err = check_request(Op::Act, &act.encode_to_vec(), &limits).unwrap_err();
        assert_eq!(err.to_string(), "reference = 65 points exceeds the limit of 64 (limits.max_state_points)");
        let nested = pb::ActBatchRequest {
            requests: vec![item.clone(), pb::ActRequest { state: points(65), ..Default::default() }],
            returns: vec![],
        };
        let err = check_request(Op::ActBatch, &nested.encode_to_vec(), &limits).unwrap_err();
        assert_eq!(err.to_string(), "requests[1].state = 65 points exceeds the limit of 64 (limits.max_state_points)");
        let small = Limits { max_state_points: 2, ..Limits::default() };
        let act = pb::ActRequest { state: points(3), ..Default::default() };
        assert!(matches!(
            check_request(Op::Act, &act.encode_to_vec(), &small),
            Err(WireError::TooMany { limit: 2, .. })
        ));

        let spec = pb::SessionSpec { action_space: vec![pb::ComponentSpec::default(); 65], ..Default::default() };
        let create = pb::CreateSessionRequest { spec: Some(spec) };
        let err = check_request(Op::CreateSession, &create.encode_to_vec(), &limits).unwrap_err();
        assert_eq!(err.to_string(), "spec.action_space needs 1..=64 components, got 65 (the wire format's bound)");
    }

    #[test]
    fn packed_scalars_and_strings_count_and_unknown_fields_cost_nothing() {
        // 4096 doubles, packed: 32 KiB on the wire, 32 KiB decoded (capacity 4096).
        let act = pb::ActRequest { tangent_action: vec![1.0; 4096], ..Default::default() };
        let bytes = act.encode_to_vec();
        let estimate = estimate_request(Op::Act, &bytes).unwrap();
        assert!(estimate >= 4096 * 8 && estimate < 2 * bytes.len() + 1024, "{estimate} for {}", bytes.len());
        // An unknown field of 1 MiB: skipped by prost, free for the scan.
        let mut unknown = Vec::new();
        prost::encoding::bytes::encode(99, &vec![0u8; 1 << 20], &mut unknown);
        let estimate = estimate_request(Op::Act, &unknown).unwrap();
        assert_eq!(estimate, estimated_struct_size("grl.v1.ActRequest").unwrap());
        // A string is a copy of its bytes.
        let echo = pb::EchoRequest { payload: vec![7; 1 << 20] };
        let estimate = estimate_request(Op::Echo, &echo.encode_to_vec()).unwrap();
        assert!(estimate > 1 << 20 && estimate < (1 << 20) + 1024, "{estimate}");
    }

    #[test]
    fn near_empty_elements_beyond_the_bound_are_refused_and_real_requests_pass() {
        let limits = Limits::default();
        // 4096 items of 64 + 64 empty points each: ~1 MiB on the wire, tens of MiB decoded.
        let points = vec![pb::ManifoldPoint::default(); 64];
        let item = pb::ActRequest { state: points.clone(), reference: points, ..Default::default() };
        let hostile = pb::ActBatchRequest { requests: vec![item; 4096], returns: vec![] }.encode_to_vec();
        let err = check_request(Op::ActBatch, &hostile, &limits).unwrap_err();
        assert!(matches!(err, WireError::TooCostly { .. }), "{err}");
        let status = crate::service::ServiceError::from(err);
        assert_eq!(status.code, crate::service::StatusCode::ResourceExhausted);

        // A full batch of real first steps (an S³ state, a session id): accepted.
        let q = pb::ManifoldPoint {
            point: Some(pb::manifold_point::Point::Quaternion(pb::Quaternion { w: 0.5, x: 0.5, y: 0.5, z: 0.5 })),
        };
        let item = pb::ActRequest {
            session_id: "0123456789abcdef0123456789abcdef".into(),
            state: vec![q.clone()],
            ..Default::default()
        };
        let real = pb::ActBatchRequest { requests: vec![item; 4096], returns: vec![] }.encode_to_vec();
        assert_eq!(check_request(Op::ActBatch, &real, &limits), Ok(()));
        // Later steps, with the episode id, tangent actions and a reference.
        let item = pb::ActRequest {
            session_id: "0123456789abcdef0123456789abcdef".into(),
            episode_id: "0123456789abcdef0123456789abcdef".into(),
            step: 7,
            state: vec![q.clone()],
            tangent_action: vec![0.1; 3],
            reference: vec![q],
            ..Default::default()
        };
        let real = pb::ActBatchRequest { requests: vec![item; 4096], returns: vec![] }.encode_to_vec();
        assert_eq!(check_request(Op::ActBatch, &real, &limits), Ok(()));
    }

    /// Counts the heap bytes this thread holds, and their peak (the lib's unit tests only).
    struct Counting;

    thread_local! {
        static LIVE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
        static PEAK: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    }

    fn count(grown: usize, shrunk: usize) {
        let _ = LIVE.try_with(|live| {
            let now = (live.get() + grown).saturating_sub(shrunk);
            live.set(now);
            let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
        });
    }

    // SAFETY: every call is forwarded to the system allocator unchanged; only counted.
    unsafe impl std::alloc::GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
            // SAFETY: as the caller promised for `layout`.
            let p = unsafe { std::alloc::System.alloc(layout) };
            if !p.is_null() {
                count(layout.size(), 0);
            }
            p
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
            // SAFETY: as the caller promised for `ptr` and `layout`.
            unsafe { std::alloc::System.dealloc(ptr, layout) };
            count(0, layout.size());
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
            // SAFETY: as the caller promised for `ptr`, `layout` and `new_size`.
            let p = unsafe { std::alloc::System.realloc(ptr, layout, new_size) };
            if !p.is_null() {
                // Growing may copy: both blocks are held for a moment.
                count(new_size, 0);
                count(0, layout.size());
            }
            p
        }
    }

    #[global_allocator]
    static ALLOCATOR: Counting = Counting;

    /// The peak heap bytes decoding `bytes` as `M` takes on this thread.
    fn decoded_peak<M: prost::Message + Default>(bytes: &[u8]) -> usize {
        let start = LIVE.with(std::cell::Cell::get);
        PEAK.with(|p| p.set(start));
        let m = M::decode(bytes).unwrap();
        let peak = PEAK.with(std::cell::Cell::get) - start;
        drop(m);
        peak
    }

    /// The estimate is an upper bound of what prost really allocates, for hostile shapes and real
    /// ones alike (measured with a counting allocator).
    #[test]
    fn the_estimate_bounds_what_prost_allocates() {
        let empty = vec![pb::ManifoldPoint::default(); 64];
        let q = pb::ManifoldPoint {
            point: Some(pb::manifold_point::Point::Quaternion(pb::Quaternion { w: 1.0, ..Default::default() })),
        };
        let v = pb::ManifoldPoint {
            point: Some(pb::manifold_point::Point::Euclidean(pb::Vector { values: vec![0.5; 7] })),
        };
        let id = "0123456789abcdef0123456789abcdef".to_string();
        let batches = [
            pb::ActBatchRequest { requests: vec![pb::ActRequest::default(); 200_000], returns: vec![] },
            pb::ActBatchRequest {
                requests: vec![pb::ActRequest { state: empty.clone(), reference: empty, ..Default::default() }; 4096],
                returns: vec![pb::ReportReturnRequest::default(); 3],
            },
            pb::ActBatchRequest {
                requests: vec![
                    pb::ActRequest {
                        session_id: id.clone(),
                        episode_id: id.clone(),
                        state: vec![q.clone(), v],
                        tangent_action: vec![0.1; 9],
                        reference: vec![q],
                        ..Default::default()
                    };
                    4096
                ],
                returns: vec![
                    pb::ReportReturnRequest { session_id: id, rewards: vec![1.0; 100], ..Default::default() };
                    17
                ],
            },
        ];
        for (i, batch) in batches.iter().enumerate() {
            let bytes = batch.encode_to_vec();
            let real = decoded_peak::<pb::ActBatchRequest>(&bytes);
            let estimate = estimate_request(Op::ActBatch, &bytes).unwrap();
            println!("batch {i}: {} bytes on the wire, {real} allocated, {estimate} estimated", bytes.len());
            assert!(estimate >= real, "batch {i}: estimated {estimate} < {real} allocated ({} bytes)", bytes.len());
        }
        let create = pb::CreateSessionRequest {
            spec: Some(pb::SessionSpec {
                name: "n".repeat(200),
                action_space: vec![pb::ComponentSpec::default(); 100_000],
                ..Default::default()
            }),
        };
        let bytes = create.encode_to_vec();
        let (real, estimate) =
            (decoded_peak::<pb::CreateSessionRequest>(&bytes), estimate_request(Op::CreateSession, &bytes).unwrap());
        println!("CreateSession: {} bytes on the wire, {real} allocated, {estimate} estimated", bytes.len());
        assert!(estimate >= real, "CreateSession: estimated {estimate} < {real} allocated");
    }

    #[test]
    fn bytes_the_scan_cannot_follow_are_left_to_prost() {
        for bytes in [&[0x0a, 0xff][..], &[0xff; 11], &[0x0b], &[0x0a, 0x05, 0x01]] {
            assert_eq!(check_request(Op::ActBatch, bytes, &Limits::default()), Ok(()), "{bytes:?}");
        }
    }
}

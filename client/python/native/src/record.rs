//! One mapped step as a `grl.v1.StepRecord` (proto/grl/v1/grl.proto): the package's one encoder of
//! step records, written by hand so that a step is mapped and encoded in one call (the extension
//! links no protobuf runtime; building the message with Python's protobuf runtime costs several
//! times the mapping itself — docs/python.md).
//!
//! The encoding is protobuf's standard one (<https://protobuf.dev/programming-guides/encoding/>):
//! each field a key `(field << 3) | wire_type` as a varint, then a varint (type 0), eight
//! little-endian bytes (type 1, `double`) or a length-prefixed payload (type 2: strings,
//! sub-messages, packed `repeated double`). Field numbers are the proto's:
//!
//! - `StepRecord`: 1 `episode_id`, 2 `step`, 4 `tangent_action` (packed), 5 `action`,
//!   6 `reference`, 7 `time_unix_ns`; zero scalars and empty repeated fields are left out, as
//!   proto3 does.
//! - `ManifoldPoint`: 1 `quaternion` (`Quaternion` 1–4 = w, x, y, z, each written), 2 `spd`
//!   (`SpdMatrix` 1 `dim`, 2 `entries` row-major), 3 `euclidean` (`Vector` 1 `values`).
//!
//! Tested from Python (the crate's own tests do not run: it links libpython only inside
//! maturin's build): `tests/test_step_record.py` and `tests/test_native.py` parse what this writes
//! with the generated classes and compare it with the message the protobuf runtime builds from the
//! same values.

use grl_manifold::Component;

const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;

fn varint(out: &mut Vec<u8>, mut n: u64) {
    while n >= 0x80 {
        out.push((n as u8 & 0x7F) | 0x80);
        n >>= 7;
    }
    out.push(n as u8);
}

fn key(out: &mut Vec<u8>, field: u8, wire_type: u8) {
    out.push((field << 3) | wire_type);
}

fn len_field(out: &mut Vec<u8>, field: u8, payload: &[u8]) {
    key(out, field, LEN);
    varint(out, payload.len() as u64);
    out.extend_from_slice(payload);
}

fn doubles(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A packed `repeated double` (left out when empty).
fn packed_doubles(out: &mut Vec<u8>, field: u8, values: &[f64]) {
    if !values.is_empty() {
        len_field(out, field, &doubles(values));
    }
}

/// The encoded `ManifoldPoint` of `c` from its values in numpy order (`(w, x, y, z)`, SPD
/// row-major, vectors as they are); `values` has the component's point length.
fn point(c: &Component, values: &[f64]) -> Vec<u8> {
    let mut inner = Vec::with_capacity(8 * values.len() + 8);
    let field = match c {
        Component::Sphere3(_) => {
            for (f, v) in (1..=4).zip(values) {
                key(&mut inner, f, FIXED64);
                inner.extend_from_slice(&v.to_le_bytes());
            }
            1
        }
        Component::Spd(s) => {
            if s.d() > 0 {
                key(&mut inner, 1, VARINT);
                varint(&mut inner, s.d() as u64);
            }
            packed_doubles(&mut inner, 2, values);
            2
        }
        Component::Euclidean(_) => {
            packed_doubles(&mut inner, 1, values);
            3
        }
        // Every other registered kind as a self-described `NamedPoint` (field 4).
        #[allow(unreachable_patterns)]
        c => {
            len_field(&mut inner, 1, c.name().as_bytes());
            packed_doubles(&mut inner, 2, values);
            4
        }
    };
    let mut out = Vec::with_capacity(inner.len() + 4);
    len_field(&mut out, field, &inner);
    out
}

/// One step as an encoded `StepRecord`: `tangent` the learner values mapped, `action` and
/// `reference` one flat point per component of `components` (the reference optional).
pub fn step_record(
    components: &[Component],
    episode_id: &str,
    step: u32,
    tangent: &[f64],
    action: &[Vec<f64>],
    reference: Option<&[Vec<f64>]>,
    time_unix_ns: u64,
) -> Vec<u8> {
    let mut out = Vec::with_capacity(64 + 16 * tangent.len() + action.iter().map(|a| 12 + 9 * a.len()).sum::<usize>());
    len_field(&mut out, 1, episode_id.as_bytes());
    if step != 0 {
        key(&mut out, 2, VARINT);
        varint(&mut out, u64::from(step));
    }
    packed_doubles(&mut out, 4, tangent);
    for (c, a) in components.iter().zip(action) {
        len_field(&mut out, 5, &point(c, a));
    }
    for (c, r) in components.iter().zip(reference.unwrap_or_default()) {
        len_field(&mut out, 6, &point(c, r));
    }
    if time_unix_ns != 0 {
        key(&mut out, 7, VARINT);
        varint(&mut out, time_unix_ns);
    }
    out
}

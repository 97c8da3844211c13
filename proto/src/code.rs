//! The status numbers of the service, with gRPC's numbering. The gRPC transport sends them as the
//! status code, the Zenoh transport inside a [`crate::v1::Error`]; clients on either transport
//! compare against these constants.

/// The request is malformed or its values are invalid (wrong dimension, NaN/Inf, a non-unit
/// quaternion, a non-SPD matrix, garbage bytes).
pub const INVALID_ARGUMENT: u32 = 3;
/// No such session or episode.
pub const NOT_FOUND: u32 = 5;
/// A size or count limit was reached (message size, number of sessions).
pub const RESOURCE_EXHAUSTED: u32 = 8;
/// Valid, but not in the current state (e.g. a step out of order).
pub const FAILED_PRECONDITION: u32 = 9;
/// A server fault (e.g. I/O while checkpointing).
pub const INTERNAL: u32 = 13;
/// Try again later (every candidate of the generation is in flight).
pub const UNAVAILABLE: u32 = 14;

/// Every code the server uses, with its gRPC name.
pub const ALL: [(u32, &str); 6] = [
    (INVALID_ARGUMENT, "INVALID_ARGUMENT"),
    (NOT_FOUND, "NOT_FOUND"),
    (RESOURCE_EXHAUSTED, "RESOURCE_EXHAUSTED"),
    (FAILED_PRECONDITION, "FAILED_PRECONDITION"),
    (INTERNAL, "INTERNAL"),
    (UNAVAILABLE, "UNAVAILABLE"),
];

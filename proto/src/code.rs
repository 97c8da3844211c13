//! The status numbers of the service, with gRPC's numbering, from the proto's `StatusCode` enum
//! (the one list of codes; the Python package reads the same enum). The gRPC transport sends
//! them as the status code, the Zenoh transport inside a [`crate::v1::Error`]; clients on either
//! transport compare against these constants.

use crate::v1::StatusCode;

/// The request is malformed or its values are invalid (wrong dimension, NaN/Inf, a non-unit
/// quaternion, a non-SPD matrix, garbage bytes).
pub const INVALID_ARGUMENT: u32 = StatusCode::InvalidArgument as u32;
/// No such session or episode.
pub const NOT_FOUND: u32 = StatusCode::NotFound as u32;
/// The caller's role may not call this RPC (authentication is on; see docs/security.md).
pub const PERMISSION_DENIED: u32 = StatusCode::PermissionDenied as u32;
/// A size or count limit was reached (message size, number of sessions).
pub const RESOURCE_EXHAUSTED: u32 = StatusCode::ResourceExhausted as u32;
/// Valid, but not in the current state (e.g. a step out of order).
pub const FAILED_PRECONDITION: u32 = StatusCode::FailedPrecondition as u32;
/// A server fault (e.g. I/O while checkpointing).
pub const INTERNAL: u32 = StatusCode::Internal as u32;
/// Try again later (every candidate of the generation is in flight).
pub const UNAVAILABLE: u32 = StatusCode::Unavailable as u32;
/// No token, an unknown token, or (Zenoh) a request MAC that does not verify.
pub const UNAUTHENTICATED: u32 = StatusCode::Unauthenticated as u32;

/// The gRPC name of a status number (`"INVALID_ARGUMENT"`), `None` for numbers the server does
/// not use.
#[must_use]
pub fn name(code: u32) -> Option<&'static str> {
    let code = StatusCode::try_from(i32::try_from(code).ok()?).ok()?;
    (code != StatusCode::Ok).then(|| code.as_str_name().trim_start_matches("STATUS_CODE_"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_have_grpc_numbers_and_names() {
        // gRPC's own numbering (grpc/doc/statuscodes.md).
        let grpc = [
            (INVALID_ARGUMENT, 3, "INVALID_ARGUMENT"),
            (NOT_FOUND, 5, "NOT_FOUND"),
            (RESOURCE_EXHAUSTED, 8, "RESOURCE_EXHAUSTED"),
            (FAILED_PRECONDITION, 9, "FAILED_PRECONDITION"),
            (INTERNAL, 13, "INTERNAL"),
            (UNAVAILABLE, 14, "UNAVAILABLE"),
            (PERMISSION_DENIED, 7, "PERMISSION_DENIED"),
            (UNAUTHENTICATED, 16, "UNAUTHENTICATED"),
        ];
        for (ours, number, text) in grpc {
            assert_eq!(ours, number);
            assert_eq!(name(ours), Some(text));
        }
        assert_eq!(name(0), None, "OK is not an error");
        assert_eq!(name(4), None, "a code the server does not use");
        assert_eq!(name(u32::MAX), None);
    }
}

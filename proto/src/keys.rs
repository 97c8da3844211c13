//! Zenoh key expressions of the operations.
//!
//! Session-less operations live at `grl/v1/<op>`; operations on one session at
//! `grl/v1/sessions/<session_id>/<op>`. Payloads are the protobuf-encoded request; replies carry
//! the encoded response, errors a `reply_err` whose payload is an encoded [`crate::v1::Error`].
//!
//! Several servers may share one Zenoh router. Every server answers every query it receives;
//! one that does not hold the session answers `NOT_FOUND`, and the client (`grl-client`'s Zenoh
//! transport) keeps the first reply that is not `NOT_FOUND`. `create_session` keeps the first
//! success and closes any duplicate that another server created; `list_sessions`, `act_batch`
//! and `checkpoint` merge the servers' replies.

/// Prefix of every key.
pub const PREFIX: &str = "grl/v1";

macro_rules! define_ops {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// One operation of the service (one per RPC, from [`crate::for_each_rpc!`]).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Op {
            $($(#[$doc])* $op,)*
        }

        const COUNT: usize = [$($key),*].len();

        impl Op {
            /// Every operation, in the proto's order.
            pub const ALL: [Op; COUNT] = [$(Op::$op),*];

            /// The last segment of the key, e.g. `report_return`.
            #[must_use]
            pub fn name(self) -> &'static str {
                match self {
                    $(Op::$op => $key,)*
                }
            }

            /// Whether the key names a session (`grl/v1/sessions/<id>/<op>`).
            #[must_use]
            pub fn is_per_session(self) -> bool {
                match self {
                    $(Op::$op => scope_is_session!($scope),)*
                }
            }

            /// The gRPC method name, e.g. `ReportReturn` (the path is `/grl.v1.GrlService/<name>`).
            #[must_use]
            pub fn grpc_name(self) -> &'static str {
                match self {
                    $(Op::$op => stringify!($op),)*
                }
            }

            /// Whether the call may wait for the disk, so a transport runs it on a blocking thread.
            #[must_use]
            pub fn is_blocking(self) -> bool {
                match self {
                    $(Op::$op => run_is_blocking!($run),)*
                }
            }

            /// The least role that may call it when authentication is on (`(grl.v1.rpc).role`).
            #[must_use]
            pub fn min_role(self) -> crate::v1::Role {
                match self {
                    $(Op::$op => role_of!($role),)*
                }
            }

            /// Whether a client may retry it after a transport error, when it does not know
            /// whether the server did it (`idempotency_level` `IDEMPOTENT` or `NO_SIDE_EFFECTS`);
            /// every RPC may be retried after `UNAVAILABLE` (the server refused: it did nothing).
            #[must_use]
            pub fn retry_after_transport_error(self) -> bool {
                match self {
                    $(Op::$op => retry_after_transport_error!($retry),)*
                }
            }
        }
    };
}

macro_rules! role_of {
    (worker) => {
        crate::v1::Role::Worker
    };
    (admin) => {
        crate::v1::Role::Admin
    };
}

macro_rules! retry_after_transport_error {
    (idempotent) => {
        true
    };
    (no_side_effects) => {
        true
    };
    (refused_only) => {
        false
    };
}

macro_rules! scope_is_session {
    (session) => {
        true
    };
    (global) => {
        false
    };
}

macro_rules! run_is_blocking {
    (blocking) => {
        true
    };
    (inline) => {
        false
    };
}

for_each_rpc!(define_ops);

impl Op {
    /// The operation with key segment `name`.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Op> {
        Op::ALL.into_iter().find(|op| op.name() == name)
    }
}

/// The key of `op`; `session_id` is used by per-session operations.
#[must_use]
pub fn key(op: Op, session_id: &str) -> String {
    if op.is_per_session() {
        format!("{PREFIX}/sessions/{session_id}/{}", op.name())
    } else {
        format!("{PREFIX}/{}", op.name())
    }
}

/// Parses a key back into `(op, session_id)` (`""` for session-less operations).
#[must_use]
pub fn parse(key: &str) -> Option<(Op, String)> {
    let rest = key.strip_prefix(PREFIX)?.strip_prefix('/')?;
    if let Some(s) = rest.strip_prefix("sessions/") {
        let (id, op) = s.rsplit_once('/')?;
        let op = Op::from_name(op)?;
        (op.is_per_session() && !id.is_empty() && !id.contains('/')).then(|| (op, id.to_string()))
    } else {
        let op = Op::from_name(rest)?;
        (!op.is_per_session()).then(|| (op, String::new()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip() {
        for op in Op::ALL {
            let k = key(op, "s-42");
            let (back, id) = parse(&k).unwrap();
            assert_eq!(back, op);
            assert_eq!(id, if op.is_per_session() { "s-42" } else { "" });
        }
        assert_eq!(key(Op::Act, "abc"), "grl/v1/sessions/abc/act");
        assert_eq!(key(Op::CreateSession, "ignored"), "grl/v1/create_session");
        assert!(parse("grl/v1/sessions//act").is_none());
        assert!(parse("grl/v1/act").is_none());
        assert!(parse("grl/v1/sessions/x/create_session").is_none());
        assert!(parse("other/v1/echo").is_none());
    }
}

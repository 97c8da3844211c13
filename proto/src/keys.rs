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
    ($($(#[doc = $doc:literal])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// One operation of the service (one per RPC, from [`crate::for_each_rpc!`]).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Op {
            $($(#[doc = $doc])* $op,)*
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

            /// The RPC's one-line description: the proto's comment on the method, after the
            /// `` `Name`: `` prefix.
            #[must_use]
            pub fn summary(self) -> &'static str {
                let doc = match self {
                    $(Op::$op => concat!($($doc),*),)*
                };
                doc.split_once(": ").map_or(doc, |(_, rest)| rest)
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

    /// Why the call needs its role (`(grl.v1.rpc).role_reason`; the build refuses a method
    /// without one).
    #[must_use]
    pub fn role_reason(self) -> &'static str {
        crate::rpc::ROLE_REASONS.iter().find(|(name, _)| *name == self.grpc_name()).map_or("", |(_, why)| why)
    }
}

/// The tables of the docs that are generated from the proto's method options: the file (from
/// the repository's root), its begin and end markers' name, and the table.
#[must_use]
pub fn generated_doc_tables() -> [(&'static str, &'static str, String); 2] {
    [("docs/protocol.md", "rpc-rules", rpc_rules_table()), ("docs/security.md", "rpc-roles", rpc_roles_table())]
}

/// Who may call every RPC and why, as the markdown table `docs/security.md` shows ("Roles per
/// RPC"): `(grl.v1.rpc).role` and `role_reason`.
#[must_use]
pub fn rpc_roles_table() -> String {
    let mut table = String::from("| RPC | worker | admin | why |\n|---|---|---|---|\n");
    for op in Op::ALL {
        let worker = if op.min_role() == crate::v1::Role::Worker { "yes" } else { "no" };
        table.push_str(&format!("| `{}` | {worker} | yes | {} |\n", op.grpc_name(), op.role_reason()));
    }
    table
}

/// The facts the proto's method options state about every RPC, as the markdown table that
/// `docs/protocol.md` shows ("RPC rules"; a test compares the two).
#[must_use]
pub fn rpc_rules_table() -> String {
    let mut table = String::from(
        "| RPC | least role | Zenoh key | runs | retried after a transport error | does |\n|---|---|---|---|---|---|\n",
    );
    for op in Op::ALL {
        let role = match op.min_role() {
            crate::v1::Role::Admin => "admin",
            _ => "worker",
        };
        let key = if op.is_per_session() {
            format!("`{PREFIX}/sessions/<id>/{}`", op.name())
        } else {
            format!("`{PREFIX}/{}`", op.name())
        };
        let runs = if op.is_blocking() { "on a blocking thread" } else { "inline" };
        let retry = if op.retry_after_transport_error() { "yes" } else { "no (only after `UNAVAILABLE`)" };
        table.push_str(&format!("| `{}` | {role} | {key} | {runs} | {retry} | {} |\n", op.grpc_name(), op.summary()));
    }
    table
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

    /// The docs' generated tables are the ones the proto's options give: a new RPC or a changed
    /// option (role, retry safety, blocking, scope, the comment) changes authorization, the
    /// retry rules, the Zenoh dispatch and these tables together, and the test fails until the
    /// docs say so. `GRL_BLESS=1` writes the generated tables into the docs instead.
    #[test]
    fn the_documented_rpc_rules_are_the_proto_options() {
        for (file, name, table) in generated_doc_tables() {
            let path = format!("{}/../{file}", env!("CARGO_MANIFEST_DIR"));
            let doc = std::fs::read_to_string(&path).expect(file);
            let begin = format!(
                "<!-- {name}: generated from the proto's method options by grl_proto::keys; \
                 `GRL_BLESS=1 cargo test -p grl-proto` rewrites it -->"
            );
            let end = format!("<!-- /{name} -->");
            let (before, rest) = doc.split_once(&begin).unwrap_or_else(|| panic!("{file}: the marker {begin}"));
            let (documented, after) = rest.split_once(&end).unwrap_or_else(|| panic!("{file}: the marker {end}"));
            let generated = format!("\n{table}");
            if std::env::var_os("GRL_BLESS").is_some() {
                std::fs::write(&path, format!("{before}{begin}{generated}{end}{after}")).expect("write the docs");
                continue;
            }
            assert_eq!(
                documented, generated,
                "{file}'s {name} table differs from the proto: run GRL_BLESS=1 cargo test -p grl-proto"
            );
        }
    }

    #[test]
    fn every_rpc_says_why_it_needs_its_role() {
        assert_eq!(crate::rpc::ROLE_REASONS.len(), Op::ALL.len());
        for op in Op::ALL {
            assert!(!op.role_reason().is_empty(), "{op:?}");
        }
        let table = rpc_roles_table();
        assert!(table.contains("| `Act` | yes | yes | the rollout itself |"), "{table}");
        assert!(table.contains("| `Checkpoint` | no | yes | writes to the server's disk |"), "{table}");
    }

    #[test]
    fn the_rules_table_has_a_row_per_rpc_with_its_options() {
        let table = rpc_rules_table();
        let rows: Vec<&str> = table.lines().skip(2).collect();
        assert_eq!(rows.len(), Op::ALL.len());
        let row = |name: &str| *rows.iter().find(|r| r.starts_with(&format!("| `{name}` |"))).expect(name);
        assert_eq!(
            row("Checkpoint"),
            "| `Checkpoint` | admin | `grl/v1/checkpoint` | on a blocking thread | yes | Writes every session's state to the checkpoint file (and flushes the recording). |"
        );
        assert!(row("Act").starts_with("| `Act` | worker | `grl/v1/sessions/<id>/act` | inline | yes |"));
        assert!(
            row("CreateSession")
                .contains("| admin | `grl/v1/create_session` | inline | no (only after `UNAVAILABLE`) |")
        );
    }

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

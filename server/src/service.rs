//! The service: one trait with one method per RPC, implemented once ([`crate::engine::Engine`])
//! and served by thin transport adapters (`transport::grpc`, `transport::zenoh`, and in-process
//! calls). Methods are synchronous — each is microseconds of CPU work under a per-session lock —
//! and the adapters run them on the [`crate::pool::ServicePool`] the app hands them with the
//! service ([`crate::transport::Served`]), never on a transport thread.

use grl_proto::v1::*;

/// The kind of a [`ServiceError`]: gRPC's status codes, the project's one status-code type. The
/// server answers with `InvalidArgument` (malformed or invalid values), `NotFound` (no such
/// session or episode), `PermissionDenied` (the caller's role may not call the RPC),
/// `ResourceExhausted` (a limit), `FailedPrecondition` (valid, but not now), `Internal` (a server
/// fault), `Unavailable` (try again later) and `Unauthenticated` (no or an unknown token).
pub use grl_proto::StatusCode;

/// The longest identifier (session, episode, sender id) an error message repeats in full, in
/// bytes: a longer one is cut there and its length given, so that a hostile 100 KB id does not
/// come back inside the error (where it would exceed a gRPC client's metadata limit).
pub const MAX_SHOWN_ID_BYTES: usize = 64;

/// `id` as an error message shows it: whole up to [`MAX_SHOWN_ID_BYTES`], else its first bytes
/// (cut at a character boundary), `…` and its length.
#[must_use]
pub fn shown_id(id: &str) -> std::borrow::Cow<'_, str> {
    if id.len() <= MAX_SHOWN_ID_BYTES {
        return std::borrow::Cow::Borrowed(id);
    }
    let mut end = MAX_SHOWN_ID_BYTES;
    while !id.is_char_boundary(end) {
        end -= 1;
    }
    std::borrow::Cow::Owned(format!("{}… ({} bytes)", &id[..end], id.len()))
}

/// A typed failure of an RPC: a code and a message that says what was wrong (naming the field).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code:?}: {message}")]
pub struct ServiceError {
    /// The kind of failure.
    pub code: StatusCode,
    /// What was wrong, for people.
    pub message: String,
    /// What was wrong, for programs (`grl.v1.Error.detail`): clients match on it, never on the
    /// message's text.
    pub detail: Option<Detail>,
}

/// The structured detail of an error (`grl.v1.Error.detail`).
pub use grl_proto::v1::error::Detail;

impl ServiceError {
    /// An error with code `code`.
    pub fn new(code: StatusCode, message: impl Into<String>) -> Self {
        ServiceError { code, message: message.into(), detail: None }
    }

    /// The same error with its structured detail.
    #[must_use]
    pub fn with_detail(mut self, detail: Detail) -> Self {
        self.detail = Some(detail);
        self
    }

    /// The failed candidate this error reports, if it is one (`Act`'s `FAILED_PRECONDITION`).
    #[must_use]
    pub fn failed_candidate(&self) -> Option<&grl_proto::v1::FailedCandidate> {
        match &self.detail {
            Some(Detail::FailedCandidate(f)) => Some(f),
            _ => None,
        }
    }

    /// `INVALID_ARGUMENT`.
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(StatusCode::InvalidArgument, message)
    }

    /// `NOT_FOUND`.
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NotFound, message)
    }

    /// The wire form, as carried by `ActBatch` results and Zenoh error replies.
    #[must_use]
    pub fn to_proto(&self) -> grl_proto::v1::Error {
        grl_proto::v1::Error {
            code: self.code.number(),
            message: self.message.clone(),
            session_unknown: false,
            session_moved: false,
            detail: self.detail.clone(),
        }
    }

    /// Back from the wire form.
    #[must_use]
    pub fn from_proto(e: &grl_proto::v1::Error) -> Self {
        ServiceError { code: e.status_code(), message: e.message.clone(), detail: e.detail.clone() }
    }
}

/// What keeps a service from being healthy: each field is the last error of one duty, `None`
/// while it works. Reported by [`GrlService::health`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Health {
    /// The last checkpoint write failed (and no later one succeeded).
    pub checkpoint: Option<String>,
    /// The last append to the return journal failed (and no later one succeeded).
    pub journal: Option<String>,
    /// Writing the MCAP recording fails (a full disk): recorded messages are being dropped.
    pub recording: Option<String>,
    /// The server lost its failover claim to another server (`crate::failover`): it serves
    /// nothing any more.
    pub fenced: Option<String>,
}

impl Health {
    /// Whether every duty works.
    #[must_use]
    pub fn is_serving(&self) -> bool {
        self.checkpoint.is_none() && self.journal.is_none() && self.recording.is_none() && self.fenced.is_none()
    }
}

/// Result of a service method.
pub type ServiceResult<T> = Result<T, ServiceError>;

macro_rules! service_trait {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// The G-RL training service: one method per RPC of `grl.v1.GrlService` (from
        /// [`grl_proto::for_each_rpc!`]).
        pub trait GrlService: Send + Sync + 'static {
            $(
                $(#[$doc])*
                fn $name(&self, req: $req) -> ServiceResult<$resp>;
            )*

            /// `CreateSession` on behalf of `owner`, the caller's identity as the transport
            /// authenticated it (a token's name; `""` when authentication is off). The engine
            /// counts sessions per owner (`limits.max_sessions_per_owner`); services that do not
            /// care about owners create the session as [`GrlService::create_session`] does.
            fn create_session_for(&self, owner: &str, req: CreateSessionRequest) -> ServiceResult<CreateSessionResponse> {
                let _ = owner;
                self.create_session(req)
            }

            /// The service's health, followed by the transports (gRPC's `grpc.health.v1` says
            /// `NOT_SERVING` while it is unhealthy); `None` when the service has no such notion.
            fn health(&self) -> Option<tokio::sync::watch::Receiver<Health>> {
                None
            }

            /// Whether this service holds the session `id` (`None`: it cannot tell). The Zenoh
            /// transport marks a `NOT_FOUND` of a session it does not hold
            /// (`Error.session_unknown`), so that clients can tell "not here" from "the holder
            /// says no".
            fn holds_session(&self, id: &str) -> Option<bool> {
                let _ = id;
                None
            }

            /// The ids of the sessions this service holds now (none once it is fenced); `None`:
            /// it cannot tell. The Zenoh transport declares a queryable for each, so that a
            /// session's queries are routed to its owner alone (`transport::zenoh`, "Owner-routed
            /// sessions").
            fn held_sessions(&self) -> Option<Vec<String>> {
                None
            }

            /// The limits the service applies to requests ([`crate::limits`]): the transports
            /// check a request's repeated fields against them before decoding it
            /// ([`crate::wire`]). `None`: the defaults.
            fn limits(&self) -> Option<&crate::limits::Limits> {
                None
            }

            /// A registration for an `Act` start of session `session_id` that waits for a
            /// candidate ([`crate::waiting`]); `None`: it cannot wait (no such session, too
            /// many starts wait already, or a service without candidates), so it is tried once.
            fn start_waiter(&self, session_id: &str) -> Option<crate::waiting::StartWaiter> {
                let _ = session_id;
                None
            }
        }

        /// A service that implements only some RPCs: every method it does not define answers
        /// `UNIMPLEMENTED`, and every `PartialService` is a [`GrlService`]. For test doubles and
        /// adapters that serve part of the protocol, so that a new RPC needs no edit there (the
        /// engine implements [`GrlService`] itself, where a missing method is a compile error).
        pub trait PartialService: Send + Sync + 'static {
            $(
                $(#[$doc])*
                fn $name(&self, req: $req) -> ServiceResult<$resp> {
                    let _ = req;
                    Err(ServiceError::new(StatusCode::Unimplemented, concat!(stringify!($op), " is not served here")))
                }
            )*

            /// As [`GrlService::create_session_for`].
            fn create_session_for(&self, owner: &str, req: CreateSessionRequest) -> ServiceResult<CreateSessionResponse> {
                let _ = owner;
                self.create_session(req)
            }

            /// As [`GrlService::health`].
            fn health(&self) -> Option<tokio::sync::watch::Receiver<Health>> {
                None
            }

            /// As [`GrlService::holds_session`].
            fn holds_session(&self, id: &str) -> Option<bool> {
                let _ = id;
                None
            }

            /// As [`GrlService::held_sessions`].
            fn held_sessions(&self) -> Option<Vec<String>> {
                None
            }

            /// As [`GrlService::limits`].
            fn limits(&self) -> Option<&crate::limits::Limits> {
                None
            }

            /// As [`GrlService::start_waiter`].
            fn start_waiter(&self, session_id: &str) -> Option<crate::waiting::StartWaiter> {
                let _ = session_id;
                None
            }
        }

        impl<T: PartialService> GrlService for T {
            $(
                fn $name(&self, req: $req) -> ServiceResult<$resp> {
                    PartialService::$name(self, req)
                }
            )*

            fn create_session_for(&self, owner: &str, req: CreateSessionRequest) -> ServiceResult<CreateSessionResponse> {
                PartialService::create_session_for(self, owner, req)
            }

            fn health(&self) -> Option<tokio::sync::watch::Receiver<Health>> {
                PartialService::health(self)
            }

            fn holds_session(&self, id: &str) -> Option<bool> {
                PartialService::holds_session(self, id)
            }

            fn held_sessions(&self) -> Option<Vec<String>> {
                PartialService::held_sessions(self)
            }

            fn limits(&self) -> Option<&crate::limits::Limits> {
                PartialService::limits(self)
            }

            fn start_waiter(&self, session_id: &str) -> Option<crate::waiting::StartWaiter> {
                PartialService::start_waiter(self, session_id)
            }
        }
    };
}

grl_proto::for_each_rpc!(service_trait);

//! # grl-client: talk to a G-RL server over any transport
//!
//! [`GrlClient`] is one async trait with one method per RPC of `grl.v1.GrlService`. Each
//! transport is a feature, so a robot bridge or a simulator links only what it talks over:
//!
//! | feature | type | what it links |
//! |---|---|---|
//! | `grpc` (default) | [`grpc::GrpcClient`] | tonic's client channel (hyper, h2) |
//! | `zenoh` | [`zenoh::ZenohClient`] | zenoh with TCP links |
//! | `inprocess` | [`inprocess::InProcessClient`] | the whole server library (tests, embedded runs) |
//! | `manifold` | [`convert`] | `grl-manifold`: typed points (unit quaternions, SPD matrices) |
//! | `tls` | [`security::ClientSecurity`] | rustls (ring) for TLS; HMAC-SHA256 for Zenoh tokens |
//!
//! [`AnyClient`] is one type over whichever of them a program picks at run time (e.g. from a
//! `--transport` flag), forwarding every call.
//!
//! [`retry::Retrying`] wraps any client and retries what may be retried (a step, a report, a
//! read) with jittered exponential backoff after a transport error or `UNAVAILABLE`, so a worker
//! rides out a server restart or a failover (with `grpc` or `zenoh`).
//!
//! [`security::ClientSecurity`] carries TLS files and a token (docs/security.md):
//! `GrpcClient::connect_with` and `ZenohClient::connect_with` take it; the plain `connect`s
//! stay as they were.
//!
//! Code written against the trait runs unchanged on every transport. Nothing here depends on the
//! server except the optional in-process transport; requests are the `grl-proto` messages, and
//! [`spec`] builds the common parts of a session spec.
//!
//! Errors are a [`ClientError`]: the server's typed status (gRPC code + message, e.g.
//! `INVALID_ARGUMENT: state part 0: quaternion is not unit …`) or a transport failure.
//!
//! ```no_run
//! # #[cfg(feature = "grpc")]
//! # async fn demo() -> grl_client::ClientResult<()> {
//! use grl_client::{GrlClient, grpc::GrpcClient, spec};
//! use grl_proto::v1 as pb;
//!
//! let client = GrpcClient::connect("127.0.0.1:50051").await?;
//! let created = client
//!     .create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("demo", 3, 7)) })
//!     .await?;
//! let session_id = created.session.map(|s| s.session_id).unwrap_or_default();
//! let step = client.act(pb::ActRequest { session_id, ..Default::default() }).await?;
//! println!("episode {} action {:?}", step.episode_id, step.action);
//! # Ok(())
//! # }
//! ```
#![deny(missing_docs)]

use grl_proto::v1::*;
use std::future::Future;

mod any;
#[cfg(feature = "grpc")]
pub mod grpc;
#[cfg(feature = "inprocess")]
pub mod inprocess;
#[cfg(any(feature = "grpc", feature = "zenoh"))]
pub mod retry;
pub mod security;
#[cfg(feature = "zenoh")]
pub mod zenoh;

pub use any::AnyClient;
#[cfg(feature = "manifold")]
pub use grl_proto::convert;
pub use grl_proto::{StatusCode, spec};

/// Why a call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// The server answered with an error status.
    #[error("server error {code}: {message}")]
    Status {
        /// The status code (gRPC's codes, [`StatusCode`]).
        code: StatusCode,
        /// The server's message, for people (it may be reworded).
        message: String,
        /// What failed, for programs (`grl.v1.Error.detail`; on gRPC from
        /// `grpc-status-details-bin`): match on this, never on the message.
        detail: Option<Detail>,
    },
    /// The call did not reach the server or no answer came back.
    #[error("transport: {0}")]
    Transport(String),
    /// The answer could not be decoded.
    #[error("malformed reply: {0}")]
    Decode(String),
}

/// The structured detail of a server error (`grl.v1.Error.detail`).
pub use grl_proto::v1::error::Detail;

impl ClientError {
    /// A status without a detail.
    #[must_use]
    pub fn status(code: StatusCode, message: impl Into<String>) -> ClientError {
        ClientError::Status { code, message: message.into(), detail: None }
    }

    /// The error a server sent in its wire form.
    #[must_use]
    pub fn from_proto(e: grl_proto::v1::Error) -> ClientError {
        ClientError::Status { code: e.status_code(), message: e.message, detail: e.detail }
    }

    /// The structured detail, if the server sent one.
    #[must_use]
    pub fn detail(&self) -> Option<&Detail> {
        match self {
            ClientError::Status { detail, .. } => detail.as_ref(),
            _ => None,
        }
    }

    /// The failed candidate an `Act` reports (`FAILED_PRECONDITION` with `FailedCandidate`).
    #[must_use]
    pub fn failed_candidate(&self) -> Option<&grl_proto::v1::FailedCandidate> {
        match self.detail() {
            Some(Detail::FailedCandidate(f)) => Some(f),
            _ => None,
        }
    }

    /// The status code, if the server answered with one.
    #[must_use]
    pub fn code(&self) -> Option<StatusCode> {
        match self {
            ClientError::Status { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// Result of a client call.
pub type ClientResult<T> = Result<T, ClientError>;

macro_rules! client_trait {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// One method per RPC (from [`grl_proto::for_each_rpc!`]); every transport implements it.
        pub trait GrlClient: Send + Sync {
            $(
                $(#[$doc])*
                fn $name(&self, req: $req) -> impl Future<Output = ClientResult<$resp>> + Send;
            )*
        }

        /// A client that implements only some RPCs: every method it does not define fails with
        /// `UNIMPLEMENTED`, and every `PartialClient` is a [`GrlClient`]. For test doubles, so
        /// that a new RPC needs no edit there (the transports implement [`GrlClient`] itself,
        /// where a missing method is a compile error).
        pub trait PartialClient: Send + Sync {
            $(
                $(#[$doc])*
                fn $name(&self, req: $req) -> impl Future<Output = ClientResult<$resp>> + Send {
                    let _ = req;
                    std::future::ready(Err(ClientError::status(
                        StatusCode::Unimplemented,
                        concat!(stringify!($op), " is not implemented by this client"),
                    )))
                }
            )*
        }

        impl<T: PartialClient> GrlClient for T {
            $(
                fn $name(&self, req: $req) -> impl Future<Output = ClientResult<$resp>> + Send {
                    PartialClient::$name(self, req)
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(client_trait);

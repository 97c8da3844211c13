//! # grl-client: talk to a G-RL server over any transport
//!
//! [`GrlClient`] is one async trait with one method per RPC of `grl.v1.GrlService`; it is
//! implemented by [`grpc::GrpcClient`] (tonic), [`zenoh::ZenohClient`] (Zenoh queries carrying the
//! same protobuf bytes) and, with the default `embedded` feature, [`inprocess::InProcessClient`],
//! which runs the server library inside the caller (the default when no server address is given,
//! and what tests use). Code written against the trait runs unchanged on all three.
//!
//! Errors are a [`ClientError`]: the server's typed status (gRPC code + message, e.g.
//! `INVALID_ARGUMENT: state part 0: quaternion is not unit …`) or a transport failure.
#![deny(missing_docs)]

use grl_proto::v1::{
    ActBatchRequest, ActBatchResponse, ActRequest, ActResponse, CheckpointRequest, CheckpointResponse,
    CloseSessionRequest, CloseSessionResponse, CreateSessionRequest, CreateSessionResponse, EchoRequest, EchoResponse,
    GetSessionRequest, GetSessionResponse, ListSessionsRequest, ListSessionsResponse, ReportReturnRequest,
    ReportReturnResponse,
};
use std::future::Future;

pub mod bench;
#[cfg(feature = "embedded")]
pub mod cli;
pub mod grpc;
#[cfg(feature = "embedded")]
pub mod inprocess;
pub mod report;
#[cfg(feature = "embedded")]
pub mod reproduce;
#[cfg(feature = "embedded")]
pub mod runner;
pub mod spec;
#[cfg(feature = "embedded")]
pub mod tasks;
pub mod zenoh;

/// gRPC status numbers the server uses.
pub mod code {
    /// The request's values are invalid.
    pub const INVALID_ARGUMENT: u32 = 3;
    /// No such session or episode.
    pub const NOT_FOUND: u32 = 5;
    /// A size or count limit was hit.
    pub const RESOURCE_EXHAUSTED: u32 = 8;
    /// Valid, but not in the current state.
    pub const FAILED_PRECONDITION: u32 = 9;
    /// A server fault.
    pub const INTERNAL: u32 = 13;
    /// Try again later.
    pub const UNAVAILABLE: u32 = 14;
}

/// Why a call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// The server answered with an error status.
    #[error("server error {code}: {message}")]
    Status {
        /// gRPC status number (see [`code`]).
        code: u32,
        /// The server's message.
        message: String,
    },
    /// The call did not reach the server or no answer came back.
    #[error("transport: {0}")]
    Transport(String),
    /// The answer could not be decoded.
    #[error("malformed reply: {0}")]
    Decode(String),
}

impl ClientError {
    /// The gRPC status number, if the server answered with one.
    #[must_use]
    pub fn code(&self) -> Option<u32> {
        match self {
            ClientError::Status { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// Result of a client call.
pub type ClientResult<T> = Result<T, ClientError>;

/// One method per RPC; every transport implements it.
pub trait GrlClient: Send + Sync {
    /// `CreateSession`.
    fn create_session(
        &self,
        req: CreateSessionRequest,
    ) -> impl Future<Output = ClientResult<CreateSessionResponse>> + Send;
    /// `GetSession`.
    fn get_session(&self, req: GetSessionRequest) -> impl Future<Output = ClientResult<GetSessionResponse>> + Send;
    /// `ListSessions`.
    fn list_sessions(
        &self,
        req: ListSessionsRequest,
    ) -> impl Future<Output = ClientResult<ListSessionsResponse>> + Send;
    /// `CloseSession`.
    fn close_session(
        &self,
        req: CloseSessionRequest,
    ) -> impl Future<Output = ClientResult<CloseSessionResponse>> + Send;
    /// `Act`.
    fn act(&self, req: ActRequest) -> impl Future<Output = ClientResult<ActResponse>> + Send;
    /// `ActBatch`.
    fn act_batch(&self, req: ActBatchRequest) -> impl Future<Output = ClientResult<ActBatchResponse>> + Send;
    /// `ReportReturn`.
    fn report_return(
        &self,
        req: ReportReturnRequest,
    ) -> impl Future<Output = ClientResult<ReportReturnResponse>> + Send;
    /// `Checkpoint`.
    fn checkpoint(&self, req: CheckpointRequest) -> impl Future<Output = ClientResult<CheckpointResponse>> + Send;
    /// `Echo`.
    fn echo(&self, req: EchoRequest) -> impl Future<Output = ClientResult<EchoResponse>> + Send;
}

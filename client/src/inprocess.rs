//! The in-process transport: the server library runs inside the client.
//!
//! Every RPC of [`GrlClient`] calls the service directly with the protobuf messages as Rust
//! values (no network, no encoding). A client made of the engine itself
//! ([`InProcessClient::of_engine`]) also hands it out ([`InProcessClient::engine`]), so that a
//! caller in the same process can use the engine's typed API (`Engine::act_typed`,
//! `Engine::report_typed`: batches of steps in typed points, no message per step).

use crate::{ClientError, ClientResult, GrlClient};
use grl_proto::v1::*;
use grl_server::engine::Engine;
use grl_server::service::{GrlService, ServiceError};
use std::sync::Arc;

/// A client that calls a [`GrlService`] directly (no network, no encoding).
#[derive(Clone)]
pub struct InProcessClient {
    service: Arc<dyn GrlService>,
    engine: Option<Arc<Engine>>,
}

impl InProcessClient {
    /// A client of `service`.
    pub fn new(service: Arc<dyn GrlService>) -> Self {
        InProcessClient { service, engine: None }
    }

    /// A client of `engine` that also offers its typed API ([`InProcessClient::engine`]).
    pub fn of_engine(engine: Arc<Engine>) -> Self {
        InProcessClient { service: engine.clone(), engine: Some(engine) }
    }

    /// The engine, when the client was made of one ([`InProcessClient::of_engine`]).
    #[must_use]
    pub fn engine(&self) -> Option<&Arc<Engine>> {
        self.engine.as_ref()
    }
}

/// A service error as the client's error (the same code, message and detail).
#[must_use]
pub fn status(e: ServiceError) -> ClientError {
    ClientError::Status { code: e.code, message: e.message, detail: e.detail }
}

/// One call: `act` through [`grl_server::waiting::act_waiting`] (a start with `wait_ms` waits
/// in the caller's future, as it would in a transport's), every other call directly.
macro_rules! call {
    (act, $service:expr, $req:expr) => {
        grl_server::waiting::act_waiting(&*$service, $req, |r| std::future::ready($service.act(r))).await
    };
    ($name:ident, $service:expr, $req:expr) => {
        $service.$name($req)
    };
}

macro_rules! forward {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        impl GrlClient for InProcessClient {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    call!($name, self.service, req).map_err(status)
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(forward);

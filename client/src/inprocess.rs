//! The in-process transport: the server library runs inside the client.

use crate::{ClientError, ClientResult, GrlClient};
use grl_proto::v1::*;
use grl_server::service::{GrlService, ServiceError};
use std::sync::Arc;

/// A client that calls a [`GrlService`] directly (no network, no encoding).
#[derive(Clone)]
pub struct InProcessClient {
    service: Arc<dyn GrlService>,
}

impl InProcessClient {
    /// A client of `service`.
    pub fn new(service: Arc<dyn GrlService>) -> Self {
        InProcessClient { service }
    }
}

fn status(e: ServiceError) -> ClientError {
    ClientError::Status { code: e.code.number(), message: e.message }
}

macro_rules! forward {
    ($($name:ident($req:ty) -> $resp:ty;)*) => {
        impl GrlClient for InProcessClient {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    self.service.$name(req).map_err(status)
                }
            )*
        }
    };
}

forward! {
    create_session(CreateSessionRequest) -> CreateSessionResponse;
    get_session(GetSessionRequest) -> GetSessionResponse;
    list_sessions(ListSessionsRequest) -> ListSessionsResponse;
    close_session(CloseSessionRequest) -> CloseSessionResponse;
    act(ActRequest) -> ActResponse;
    act_batch(ActBatchRequest) -> ActBatchResponse;
    report_return(ReportReturnRequest) -> ReportReturnResponse;
    checkpoint(CheckpointRequest) -> CheckpointResponse;
    echo(EchoRequest) -> EchoResponse;
}

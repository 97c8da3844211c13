//! [`AnyClient`]: one client type over whichever transport a program chose at run time.

use crate::{ClientResult, GrlClient};
use grl_proto::v1::*;

/// A client over one of the transports this build has (`grpc`, `zenoh`, `inprocess`): code that
/// picks its transport from a flag holds this one type, and every call is forwarded to the
/// client inside.
#[derive(Clone)]
pub enum AnyClient {
    /// Over gRPC.
    #[cfg(feature = "grpc")]
    Grpc(crate::grpc::GrpcClient),
    /// Over Zenoh.
    #[cfg(feature = "zenoh")]
    Zenoh(crate::zenoh::ZenohClient),
    /// In the same process.
    #[cfg(feature = "inprocess")]
    InProcess(crate::inprocess::InProcessClient),
}

impl AnyClient {
    /// The transport's name: `gRPC`, `Zenoh` or `in-process`.
    #[must_use]
    pub fn transport(&self) -> &'static str {
        match *self {
            #[cfg(feature = "grpc")]
            AnyClient::Grpc(_) => "gRPC",
            #[cfg(feature = "zenoh")]
            AnyClient::Zenoh(_) => "Zenoh",
            #[cfg(feature = "inprocess")]
            AnyClient::InProcess(_) => "in-process",
        }
    }

    /// The engine of an in-process client made of one (its typed API); `None` for every other
    /// client.
    #[cfg(feature = "inprocess")]
    #[must_use]
    pub fn in_process_engine(&self) -> Option<&std::sync::Arc<grl_server::engine::Engine>> {
        match self {
            AnyClient::InProcess(c) => c.engine(),
            #[allow(unreachable_patterns)]
            _ => None,
        }
    }
}

impl std::fmt::Debug for AnyClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AnyClient({})", self.transport())
    }
}

#[cfg(feature = "grpc")]
impl From<crate::grpc::GrpcClient> for AnyClient {
    fn from(c: crate::grpc::GrpcClient) -> Self {
        AnyClient::Grpc(c)
    }
}

#[cfg(feature = "zenoh")]
impl From<crate::zenoh::ZenohClient> for AnyClient {
    fn from(c: crate::zenoh::ZenohClient) -> Self {
        AnyClient::Zenoh(c)
    }
}

#[cfg(feature = "inprocess")]
impl From<crate::inprocess::InProcessClient> for AnyClient {
    fn from(c: crate::inprocess::InProcessClient) -> Self {
        AnyClient::InProcess(c)
    }
}

macro_rules! forward {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        impl GrlClient for AnyClient {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    match *self {
                        #[cfg(feature = "grpc")]
                        AnyClient::Grpc(ref c) => c.$name(req).await,
                        #[cfg(feature = "zenoh")]
                        AnyClient::Zenoh(ref c) => c.$name(req).await,
                        #[cfg(feature = "inprocess")]
                        AnyClient::InProcess(ref c) => c.$name(req).await,
                    }
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(forward);

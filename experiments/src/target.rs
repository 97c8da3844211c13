//! The one way every command of `grl` reaches its server: [`connect`] a [`Target`] — a server
//! embedded in this process (started through `grl_server::app::start`, like the `grl-server`
//! binary) or a running server at an address — and get a [`Connection`] holding an
//! [`AnyClient`] and, when embedded, the server, which [`Connection::close`] shuts down.

use crate::cli::Transport;
use grl_client::grpc::GrpcClient;
use grl_client::inprocess::InProcessClient;
use grl_client::security::ClientSecurity;
use grl_client::zenoh::ZenohClient;
use grl_client::{AnyClient, ClientError};
use grl_server::app::{self, AppError, RunningServer, ServerOptions, ShutdownSummary};

/// Where a command's server is.
#[derive(Debug)]
pub enum Target {
    /// A server started in this process with these options, reached over `transport`:
    /// in process (calls into its engine, no encoding), or over its gRPC or Zenoh listener.
    Embedded {
        /// How the client reaches it.
        transport: Transport,
        /// Its settings (e.g. [`ServerOptions::loopback`]).
        options: Box<ServerOptions>,
    },
    /// A running server: a gRPC `host:port` or a Zenoh endpoint (`tcp/host:port`).
    Address {
        /// gRPC or Zenoh.
        transport: Transport,
        /// Where it is.
        addr: String,
        /// TLS and token.
        security: ClientSecurity,
    },
}

impl Target {
    /// A server embedded in this process, called in process: no listeners, no recording, no
    /// checkpoints, the dashboard of `dashboard` (a `--dashboard` flag value; see
    /// `grl_server::dashboard::DashboardConfig::apply_flag`) drawing at most
    /// `actions_per_second` actions per session and second.
    ///
    /// # Errors
    /// A `dashboard` value that names no sink.
    pub fn in_process(dashboard: &str, actions_per_second: f64) -> Result<Target, ConnectError> {
        let mut options = ServerOptions::loopback();
        options.config.grpc.enabled = false;
        options.config.zenoh.enabled = false;
        options.config.dashboard.actions_per_second = actions_per_second;
        options.config.dashboard.apply_flag(dashboard).map_err(AppError::from)?;
        let sink = options.config.dashboard.resolve().map_err(AppError::from)?;
        if !grl_server::dashboard::BUILT && sink != grl_server::dashboard::DashboardSink::Off {
            return Err(ConnectError::DashboardNotBuilt);
        }
        Ok(Target::Embedded { transport: Transport::InProcess, options: Box::new(options) })
    }
}

/// What a dashboard asked of a build without one says.
pub const DASHBOARD_NOT_BUILT: &str = "this grl was built without the live Rerun dashboard: rebuild it with \
     `cargo run --profile test -p grl-experiments --features dashboard -- …` (or leave out --dashboard)";

/// Why a command could not reach its server.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The embedded server did not start.
    #[error("cannot start the embedded server: {0}")]
    Start(#[from] AppError),
    /// The embedded server does not listen on the transport asked for (its options turned it off).
    #[error("the embedded server does not serve {0:?}")]
    NotServed(Transport),
    /// A further client was asked of a connection to an address (only an embedded server can be
    /// reached over another of its transports).
    #[error("the server is not embedded: connect to its other transport's address instead")]
    NotEmbedded,
    /// A dashboard was asked of a `grl` built without the `dashboard` feature.
    #[error("{DASHBOARD_NOT_BUILT}")]
    DashboardNotBuilt,
    /// An address was given for the in-process transport, which reaches embedded servers only.
    #[error("the in-process transport has no address ({0}): it reaches an embedded server only")]
    InProcessAddress(String),
    /// The server at the address could not be reached (or the endpoint or TLS files are bad).
    #[error("connecting over {transport:?} to {addr}: {source}")]
    Connect {
        /// gRPC or Zenoh.
        transport: Transport,
        /// The address or endpoint.
        addr: String,
        /// The client's reason.
        source: ClientError,
    },
    /// The embedded server could not be shut down cleanly (e.g. its recording).
    #[error("shutting the embedded server down: {0}")]
    Stop(AppError),
}

/// A client of a command's server and, when it is embedded, the server.
#[derive(Debug)]
pub struct Connection {
    /// The client, over the transport the target named.
    pub client: AnyClient,
    server: Option<RunningServer>,
}

/// Connects to `target`: starts an embedded server first, or reaches the one at the address.
///
/// # Errors
/// [`ConnectError`]: the embedded server does not start or does not serve the transport, the
/// server at the address cannot be reached.
pub async fn connect(target: Target) -> Result<Connection, ConnectError> {
    match target {
        Target::Embedded { transport, options } => {
            let server = app::start(*options).await?;
            let client = client_of(&server, transport).await?;
            Ok(Connection { client, server: Some(server) })
        }
        Target::Address { transport, addr, security } => {
            Ok(Connection { client: reach(transport, addr, &security).await?, server: None })
        }
    }
}

/// A client of the embedded `server` over `transport`.
async fn client_of(server: &RunningServer, transport: Transport) -> Result<AnyClient, ConnectError> {
    let addr = match transport {
        Transport::InProcess => return Ok(InProcessClient::of_engine(server.engine().clone()).into()),
        Transport::Grpc => server.grpc_addr().map(|a| a.to_string()),
        Transport::Zenoh => server.zenoh_locators().first().cloned(),
    };
    let addr = addr.ok_or(ConnectError::NotServed(transport))?;
    reach(transport, addr, &ClientSecurity::default()).await
}

/// A client of the server at `addr` over `transport`.
async fn reach(transport: Transport, addr: String, security: &ClientSecurity) -> Result<AnyClient, ConnectError> {
    let connected = match transport {
        Transport::InProcess => return Err(ConnectError::InProcessAddress(addr)),
        Transport::Grpc => GrpcClient::connect_with(&addr, security).await.map(AnyClient::from),
        Transport::Zenoh => ZenohClient::connect_with(std::slice::from_ref(&addr), security).await.map(AnyClient::from),
    };
    connected.map_err(|source| ConnectError::Connect { transport, addr, source })
}

impl Connection {
    /// The embedded server, if the target was one.
    #[must_use]
    pub fn server(&self) -> Option<&RunningServer> {
        self.server.as_ref()
    }

    /// Another client of the embedded server, over `transport` (e.g. Zenoh beside the first
    /// client's gRPC).
    ///
    /// # Errors
    /// [`ConnectError::NotServed`]: the server does not serve `transport`;
    /// [`ConnectError::NotEmbedded`]: the target was an address.
    pub async fn client_over(&self, transport: Transport) -> Result<AnyClient, ConnectError> {
        match &self.server {
            Some(server) => client_of(server, transport).await,
            None => Err(ConnectError::NotEmbedded),
        }
    }

    /// Shuts the embedded server down (transports drained, final checkpoint when it keeps
    /// them, dashboard and recording finished) and says what it did; `None` for a server at an
    /// address, which goes on running.
    ///
    /// # Errors
    /// [`ConnectError::Stop`], e.g. the recording could not be finished.
    pub async fn close(self) -> Result<Option<ShutdownSummary>, ConnectError> {
        match self.server {
            Some(server) => server.shutdown().await.map(Some).map_err(ConnectError::Stop),
            None => Ok(None),
        }
    }
}

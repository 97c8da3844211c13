//! The gRPC adapter: `grl.v1.GrlService` over tonic, plus `grpc.health.v1` and server
//! reflection (v1 and v1alpha) so that `grpcurl -plaintext 127.0.0.1:50051 list` works.
//!
//! Every handler runs its call on the service's [`crate::pool::ServicePool`] (in its session's
//! lane), never on the async thread — except `Echo`, which does no work and is answered in place
//! ([`crate::pool::answered_by_transport`]); `Checkpoint`, which waits for the disk, runs on
//! tokio's blocking pool. An `Act` start with `wait_ms` waits for a candidate in the handler's
//! future, between attempts on the pool ([`crate::waiting`]): a client that goes away drops it.
//! A [`ServiceError`] becomes a
//! [`tonic::Status`] with the same code number and message. Requests larger than the configured
//! limit are refused with `RESOURCE_EXHAUSTED` and undecodable ones with `INVALID_ARGUMENT`, as
//! on Zenoh (tonic itself says `OUT_OF_RANGE` and `INTERNAL`; see [`GrlStatusCodes`]), and the
//! connection keeps serving.
//!
//! # Security
//!
//! [`GrpcSecurity`] adds TLS (rustls with ring; optional client certificates) and token
//! authentication: every `grl.v1.GrlService` call must carry `authorization: Bearer <token>`
//! (`UNAUTHENTICATED` otherwise) whose role allows it (`PERMISSION_DENIED` otherwise, see
//! [`crate::auth::required_role`]). Health and reflection stay open: probes need health without a
//! token, and reflection only describes the public schema.
//!
//! The token is checked from the headers before the body is read, and the body is bounded
//! (time, a server-wide byte budget, a pre-scan of its repeated fields) before tonic decodes it:
//! see [`crate::transport::grpc_guard`]. Each connection is bounded as well ([`Http2Limits`]).

use crate::auth::TokenStore;
use crate::config::GrpcTlsConfig;
use crate::limits::Limits;
use crate::service::{GrlService, ServiceError};
use crate::transport::grpc_guard::{Arrived, BODY_TIMEOUT, BodyBudget, Caller, Guard};
use crate::transport::{Served, call_as};
use grl_proto::keys::Op;
use grl_proto::v1::grl_service_server::{self, GrlServiceServer};
use grl_proto::v1::*;
use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::codegen::http::{Request as HttpRequest, Response as HttpResponse};
use tonic::codegen::{BoxFuture, Service};
use tonic::server::NamedService;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tonic::{Request, Response, Status};

/// The fully-qualified gRPC name of the service (`grl.v1.GrlService`).
pub const SERVICE_NAME: &str = grl_service_server::SERVICE_NAME;

/// Why the gRPC server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum GrpcError {
    /// The listen address could not be bound (in use, not local, no permission).
    #[error("cannot listen for gRPC on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The reflection service could not be built from the descriptor set.
    #[error("gRPC reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The server failed while running, or its TLS settings are unusable.
    #[error("gRPC server: {0}")]
    Serve(#[from] tonic::transport::Error),
    /// A `[grpc.tls]` file could not be read.
    #[error("gRPC TLS: cannot read grpc.tls.{key} = {}: {source}", path.display())]
    TlsFile {
        /// The setting (`cert`, `key`, `client_ca`).
        key: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// TLS and authentication of the gRPC transport (both off by default).
#[derive(Debug, Clone, Default)]
pub struct GrpcSecurity {
    /// TLS settings made by [`load_tls`].
    pub tls: Option<ServerTlsConfig>,
    /// With tokens, every `grl.v1.GrlService` call is authenticated and authorised.
    pub tokens: Option<Arc<TokenStore>>,
}

/// The tonic TLS settings of `[grpc.tls]`: certificate and key, and the client CA (mutual TLS:
/// a client certificate signed by it is then required).
///
/// # Errors
///
/// [`GrpcError::TlsFile`] naming the file that cannot be read, [`GrpcError::Serve`] for a
/// certificate or key that does not parse (checked here, before anything is bound).
pub fn load_tls(config: &GrpcTlsConfig) -> Result<ServerTlsConfig, GrpcError> {
    let read = |key: &'static str, path: &std::path::Path| {
        std::fs::read(path).map_err(|source| GrpcError::TlsFile { key, path: path.to_path_buf(), source })
    };
    let identity = Identity::from_pem(read("cert", &config.cert)?, read("key", &config.key)?);
    let mut tls = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = &config.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read("client_ca", ca)?));
    }
    install_crypto_provider();
    tonic::transport::Server::builder().tls_config(tls.clone())?;
    Ok(tls)
}

/// Makes ring rustls' process-wide crypto provider unless one is installed already (the build may
/// also link aws-lc-rs, and rustls then refuses to guess). rustls 0.23.48 deprecates ring's
/// provider because it lacks post-quantum key exchange; ring is the project's choice (no cmake,
/// no system library, and zenoh's `transport_tls` installs the same provider).
#[allow(deprecated)]
pub fn install_crypto_provider() {
    if rustls::crypto::CryptoProvider::get_default().is_none() {
        // Fails only when another thread installed one first, which is as good.
        let _ = rustls::crypto::ring::default_provider().install_default();
    }
}

/// `ServiceError` → `Status`, same code number and message.
#[must_use]
pub fn to_status(e: ServiceError) -> Status {
    let code = tonic::Code::from(e.code);
    match &e.detail {
        // The detail travels as the encoded grl.v1.Error in `grpc-status-details-bin`.
        Some(_) => {
            let details = prost::Message::encode_to_vec(&e.to_proto());
            Status::with_details(code, e.message, details.into())
        }
        None => Status::new(code, e.message),
    }
}

/// Serves a [`GrlService`] as tonic's generated `grl.v1.GrlService` server trait.
#[derive(Clone)]
pub struct GrpcAdapter {
    service: Arc<dyn GrlService>,
    pool: Option<Arc<crate::pool::ServicePool>>,
    tokens: Option<Arc<TokenStore>>,
    metrics: Option<Arc<crate::metrics::RpcMetrics>>,
}

impl GrpcAdapter {
    /// An adapter over a served service (no authentication): its calls run on its pool.
    pub fn new(served: impl Into<Served>) -> Self {
        let Served { service, pool, metrics } = served.into();
        GrpcAdapter { service, pool, tokens: None, metrics }
    }

    /// With `tokens`, every call must carry a bearer token whose role allows it.
    #[must_use]
    pub fn with_tokens(mut self, tokens: Option<Arc<TokenStore>>) -> Self {
        self.tokens = tokens;
        self
    }

    /// The caller's name (`""` without authentication), or `UNAUTHENTICATED` /
    /// `PERMISSION_DENIED`: as the [`Guard`] found it before the body was read, or (a call that
    /// did not pass a guard) from the metadata.
    fn authorize<T>(&self, op: Op, request: &Request<T>) -> Result<String, Status> {
        if let Some(Caller(name)) = request.extensions().get::<Caller>() {
            return Ok(name.clone());
        }
        let Some(tokens) = &self.tokens else {
            return Ok(String::new());
        };
        let header = request.metadata().get("authorization").map(|v| v.to_str().unwrap_or_default());
        let who = tokens.authenticate_bearer(header).map_err(to_status)?;
        crate::auth::authorize(&who, op).map_err(to_status)?;
        Ok(who.name)
    }

    /// The tonic service, with both message-size limits set to `max_message_bytes`, oversize
    /// requests answered with `RESOURCE_EXHAUSTED` and undecodable ones with `INVALID_ARGUMENT`,
    /// behind a [`Guard`]: the token checked before the body is read, the body read within
    /// [`BODY_TIMEOUT`] and the server-wide [`BodyBudget`], and pre-scanned against `limits`
    /// before it is decoded.
    #[must_use]
    pub fn into_server(
        self,
        max_message_bytes: usize,
        limits: Limits,
    ) -> Guard<GrlStatusCodes<GrlServiceServer<GrpcAdapter>>> {
        let (tokens, metrics) = (self.tokens.clone(), self.metrics.clone());
        let server = GrlStatusCodes::new(
            GrlServiceServer::new(self)
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(max_message_bytes),
        )
        .with_metrics(metrics.clone());
        Guard::new(
            server,
            tokens,
            limits,
            max_message_bytes,
            BodyBudget::for_max_message(max_message_bytes),
            BODY_TIMEOUT,
        )
        .with_metrics(metrics)
    }
}

/// Runs one service call: `inline` ones on the pool it is served with ([`crate::pool`]; on the
/// async thread for a service without one, and for the calls the pool lets the transports answer
/// themselves, [`crate::pool::answered_by_transport`]), `blocking` ones (they wait for the disk,
/// and hold no session) on tokio's blocking pool.
macro_rules! adapter_call {
    // `Act`: a start with `wait_ms` waits here, between attempts on the pool ([`crate::waiting`]).
    (inline, $service:expr, $pool:expr, act, $op:ident, $owner:expr, $req:expr, $lane:expr) => {{
        let _ = ($owner, $lane);
        let result = crate::waiting::act_waiting(&*$service, $req, |req| {
            let (service, pool) = (Arc::clone(&$service), $pool.clone());
            async move {
                match pool {
                    Some(pool) => {
                        let lane = req.session_id.clone();
                        pool.run(Some(&lane), move || service.act(req)).await
                    }
                    None => service.act(req),
                }
            }
        })
        .await;
        result.map(Response::new).map_err(to_status)
    }};
    (inline, $service:expr, $pool:expr, $name:ident, $op:ident, $owner:expr, $req:expr, $lane:expr) => {{
        let result = match &$pool {
            Some(pool) if !crate::pool::answered_by_transport(Op::$op) => {
                let service = Arc::clone(&$service);
                let (owner, req) = ($owner, $req);
                pool.run($lane, move || call_as!($name, service, &owner, req)).await
            }
            _ => call_as!($name, $service, &$owner, $req),
        };
        result.map(Response::new).map_err(to_status)
    }};
    (blocking, $service:expr, $pool:expr, $name:ident, $op:ident, $owner:expr, $req:expr, $lane:expr) => {{
        let _ = ($lane, &$pool);
        let service = Arc::clone(&$service);
        let (owner, req) = ($owner, $req);
        match tokio::task::spawn_blocking(move || call_as!($name, service, &owner, req)).await {
            Ok(result) => result.map(Response::new).map_err(to_status),
            Err(e) => Err(Status::internal(format!("{} task failed: {e}", stringify!($name)))),
        }
    }};
}

/// The pool lane of a call: its session for per-session RPCs, none for the others.
macro_rules! lane {
    (session, $req:expr) => {
        Some($req.session_id.clone())
    };
    (global, $req:expr) => {
        None::<String>
    };
}

/// The generated trait's impl, one method per RPC (from [`grl_proto::for_each_rpc!`]).
/// (`async_trait` must see the expanded methods, so the macro emits the whole impl.)
macro_rules! adapter_impl {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        #[tonic::async_trait]
        impl grl_service_server::GrlService for GrpcAdapter {
            $(
                async fn $name(&self, request: Request<$req>) -> Result<Response<$resp>, Status> {
                    let started = request.extensions().get::<Arrived>().map_or_else(std::time::Instant::now, |a| a.0);
                    let answer: Result<Response<$resp>, Status> = async {
                        let owner = self.authorize(Op::$op, &request)?;
                        let request = request.into_inner();
                        let lane = lane!($scope, request);
                        adapter_call!($run, self.service, self.pool, $name, $op, owner, request, lane.as_deref())
                    }
                    .await;
                    if let Some(metrics) = &self.metrics {
                        let code = answer.as_ref().map_or_else(|s| grl_proto::StatusCode::from_number(s.code() as u32), |_| grl_proto::StatusCode::Ok);
                        metrics.observe(crate::metrics::Transport::Grpc, Some(Op::$op), code, started.elapsed());
                    }
                    answer
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(adapter_impl);

/// Wraps a tonic service so that the errors tonic raises before a handler runs get the codes
/// the rest of the server (the [`crate::transport::dispatch`] used by Zenoh) gives them:
///
/// - an oversize request: tonic's `OUT_OF_RANGE` "decoded message length too large" becomes
///   `RESOURCE_EXHAUSTED` (what gRPC's own status-code table and other implementations use);
/// - bytes that do not decode as the request message: tonic-prost's `INTERNAL` "failed to decode
///   Protobuf message" becomes `INVALID_ARGUMENT` (the client sent garbage; the server is fine).
///
/// Both come back as trailers-only responses (tonic refuses an oversize request from its length
/// prefix, before reading the body); only such a response's `grpc-status`/`grpc-message` headers
/// are rewritten, and the message gains the method path. Handlers never produce `OUT_OF_RANGE`,
/// and their `INTERNAL` messages do not start with prost's wording, so they pass unchanged.
#[derive(Debug, Clone)]
pub struct GrlStatusCodes<S> {
    inner: S,
    /// Where the refusals it rewrites are counted (tonic refused them before the adapter, which
    /// counts the calls it answers, saw them).
    metrics: Option<Arc<crate::metrics::RpcMetrics>>,
}

impl<S> GrlStatusCodes<S> {
    /// Wraps `inner`.
    pub fn new(inner: S) -> Self {
        GrlStatusCodes { inner, metrics: None }
    }

    /// The refusals it rewrites counted in `metrics` ([`crate::metrics`]).
    #[must_use]
    pub fn with_metrics(mut self, metrics: Option<Arc<crate::metrics::RpcMetrics>>) -> Self {
        self.metrics = metrics;
        self
    }
}

impl<S: NamedService> NamedService for GrlStatusCodes<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B, RB> Service<HttpRequest<B>> for GrlStatusCodes<S>
where
    S: Service<HttpRequest<B>, Response = HttpResponse<RB>, Error = Infallible>,
    S::Future: Send + 'static,
    RB: Send + 'static,
{
    type Response = HttpResponse<RB>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: HttpRequest<B>) -> Self::Future {
        // The path only for a rewritten message (a `Uri` clone shares its bytes, no allocation).
        let uri = req.uri().clone();
        let (metrics, started) = (self.metrics.clone(), std::time::Instant::now());
        let fut = self.inner.call(req);
        Box::pin(async move {
            let path = uri.path();
            let mut response = fut.await?;
            let headers = response.headers_mut();
            let code = headers.get("grpc-status").map(|v| v.as_bytes().to_vec());
            let rewritten = match code.as_deref() {
                Some(b"11") | Some(b"13") => Status::from_header_map(headers).and_then(|status| {
                    let message = status.message();
                    if status.code() == tonic::Code::OutOfRange && message.contains("message length too large") {
                        let what = message.replace("Error, decoded message length too large", "request too large");
                        Some(Status::resource_exhausted(format!("{path}: {what}")))
                    } else if status.code() == tonic::Code::Internal
                        && message.starts_with("failed to decode Protobuf message")
                    {
                        Some(Status::invalid_argument(format!("{path}: malformed request bytes: {message}")))
                    } else {
                        None
                    }
                }),
                _ => None,
            };
            if let Some(status) = rewritten {
                if let Some(m) = &metrics {
                    let code = grl_proto::StatusCode::from_number(status.code() as u32);
                    let op = crate::transport::grpc_guard::op_of(path);
                    m.observe(crate::metrics::Transport::Grpc, op, code, started.elapsed());
                }
                headers.remove("grpc-message");
                headers.remove("grpc-status-details-bin");
                // Only fails for a message that cannot be percent-encoded, which ours can.
                let _ = status.add_header(headers);
            }
            Ok(response)
        })
    }
}

/// The per-connection HTTP/2 settings of the gRPC server, and why.
///
/// - `max_concurrent_streams`: 100 calls at once per connection, the least RFC 9113 recommends
///   (hyper's own default is 200, tonic's none); a client with more waits for a free stream rather
///   than failing. Streams that send nothing cost their headers and then [`BODY_TIMEOUT`].
/// - `keepalive_interval` / `keepalive_timeout`: an idle connection is pinged every 30 s and
///   closed when no answer comes within 10 s, so a peer that vanished (a robot powered off, a NAT
///   that forgot the flow) stops holding its streams.
/// - `max_header_list_size`: 16 KiB of headers per call (a bearer token and gRPC's own headers
///   take a few hundred bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Http2Limits {
    /// Most calls in flight per connection.
    pub max_concurrent_streams: u32,
    /// How often an idle connection is pinged.
    pub keepalive_interval: Duration,
    /// How long a ping may go unanswered before the connection is closed.
    pub keepalive_timeout: Duration,
    /// Largest header list of one call, in bytes.
    pub max_header_list_size: u32,
}

impl Http2Limits {
    /// The figures the server uses (see the type's docs).
    pub const SERVER: Http2Limits = Http2Limits {
        max_concurrent_streams: 100,
        keepalive_interval: Duration::from_secs(30),
        keepalive_timeout: Duration::from_secs(10),
        max_header_list_size: 16 << 10,
    };
}

/// Binds `addr` and serves `service` there until `shutdown` completes (see
/// [`serve_with_listener`]).
///
/// # Errors
///
/// [`GrpcError::Bind`] when `addr` cannot be bound (e.g. the port is in use); otherwise as
/// [`serve_with_listener`].
pub async fn serve(
    served: impl Into<Served>,
    addr: SocketAddr,
    max_message_bytes: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), GrpcError> {
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|source| GrpcError::Bind { addr, source })?;
    serve_with_listener(served, listener, max_message_bytes, shutdown).await
}

/// Serves `service` on an already-bound `listener` until `shutdown` completes: `grl.v1.GrlService`
/// (both message limits `max_message_bytes`), `grpc.health.v1.Health` (`grl.v1.GrlService` and
/// the server as a whole SERVING until shutdown begins) and server reflection v1 and v1alpha over
/// the `grl.v1` and health descriptors. `TCP_NODELAY` is on. Accept failures back off
/// ([`super::accept::BackoffIncoming`]: at the open-file limit the loop waits rather than spins).
/// On shutdown the server stops accepting, lets in-flight calls finish, and returns.
///
/// # Errors
///
/// [`GrpcError::Reflection`] if the descriptor set is unusable, [`GrpcError::Serve`] if the server
/// fails while running.
pub async fn serve_with_listener(
    served: impl Into<Served>,
    listener: tokio::net::TcpListener,
    max_message_bytes: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), GrpcError> {
    serve_secured(served, listener, max_message_bytes, GrpcSecurity::default(), shutdown).await
}

/// As [`serve_with_listener`], with TLS and/or token authentication ([`GrpcSecurity`]).
///
/// # Errors
///
/// As [`serve_with_listener`]; [`GrpcError::Serve`] also for a certificate or key that does not
/// parse.
pub async fn serve_secured(
    served: impl Into<Served>,
    listener: tokio::net::TcpListener,
    max_message_bytes: usize,
    security: GrpcSecurity,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), GrpcError> {
    let local = listener.local_addr().map_or_else(|_| "?".to_string(), |a| a.to_string());
    let served = served.into();
    let service = Arc::clone(&served.service);
    let limits = service.limits().cloned().unwrap_or_default();
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_service_status(SERVICE_NAME, tonic_health::ServingStatus::Serving).await;
    // The service's own health (a failed checkpoint, a journal that cannot be written) makes
    // both the service and the server NOT_SERVING until it recovers.
    let follow = service.health().map(|mut rx| {
        let health = health.clone();
        tokio::spawn(async move {
            loop {
                let status = if rx.borrow_and_update().is_serving() {
                    tonic_health::ServingStatus::Serving
                } else {
                    tonic_health::ServingStatus::NotServing
                };
                health.set_service_status(SERVICE_NAME, status).await;
                health.set_service_status("", status).await;
                if rx.changed().await.is_err() {
                    break;
                }
            }
        })
    });

    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(grl_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;

    // Backs off when it cannot accept (out of file descriptors) instead of spinning.
    let incoming = super::accept::BackoffIncoming::new(listener, format!("gRPC {local}"));
    let addr = local.clone();
    let shutdown = async move {
        shutdown.await;
        tracing::info!(%addr, "gRPC: shutting down");
        if let Some(f) = follow {
            f.abort();
        }
        health.set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing).await;
        health.set_service_status("", tonic_health::ServingStatus::NotServing).await;
    };
    let (tls, authenticated) = (security.tls.is_some(), security.tokens.is_some());
    let h2 = Http2Limits::SERVER;
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(h2.max_concurrent_streams)
        .http2_keepalive_interval(Some(h2.keepalive_interval))
        .http2_keepalive_timeout(Some(h2.keepalive_timeout))
        .http2_max_header_list_size(h2.max_header_list_size);
    if let Some(config) = security.tls {
        install_crypto_provider();
        builder = builder.tls_config(config)?;
    }
    tracing::info!(addr = %local, max_message_bytes, tls, authenticated, "gRPC: serving {SERVICE_NAME}");
    builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(GrpcAdapter::new(served).with_tokens(security.tokens).into_server(max_message_bytes, limits))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}

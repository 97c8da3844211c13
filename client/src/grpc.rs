//! The gRPC transport: [`GrpcClient`] over a tonic [`Channel`], optionally over TLS and with a
//! bearer token ([`GrpcClient::connect_with`] and [`ClientSecurity`]).

use crate::security::ClientSecurity;
use crate::{ClientError, ClientResult, GrlClient, StatusCode};
use grl_proto::prost::Message;
use grl_proto::v1::grl_service_client::GrlServiceClient;
use grl_proto::v1::*;
use std::time::Duration;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Channel, Endpoint};

pub use grl_proto::DEFAULT_MAX_MESSAGE_BYTES;

/// How long [`GrpcClient::connect`] waits for the TCP connection.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// A client of `grl.v1.GrlService` over gRPC. Cloning is cheap and clones share one HTTP/2
/// connection (which reconnects by itself after the server restarts).
#[derive(Debug, Clone)]
pub struct GrpcClient {
    inner: GrlServiceClient<Channel>,
    max_message_bytes: usize,
    authorization: Option<MetadataValue<Ascii>>,
}

impl GrpcClient {
    /// Connects to `addr`: `host:port` (e.g. `127.0.0.1:50051`) or a URI (`http://host:port`).
    /// Fails with [`ClientError::Transport`] if the address is malformed or nothing answers.
    pub async fn connect(addr: &str) -> ClientResult<Self> {
        Self::connect_with(addr, &ClientSecurity::default()).await
    }

    /// Connects to `addr` with `security`: TLS when it has a CA (`https://`; the server's
    /// certificate must be signed by that CA and name the host, or `security.domain`), a client
    /// certificate when it has one, and the token on every call. A TLS failure (an untrusted
    /// certificate, a required client certificate missing) is a [`ClientError::Transport`].
    pub async fn connect_with(addr: &str, security: &ClientSecurity) -> ClientResult<Self> {
        security.check()?;
        let scheme = if security.uses_tls() { "https" } else { "http" };
        let uri = if addr.contains("://") { addr.to_string() } else { format!("{scheme}://{addr}") };
        #[cfg_attr(not(feature = "tls"), allow(unused_mut))]
        let mut endpoint = Endpoint::from_shared(uri)
            .map_err(|e| ClientError::Transport(format!("bad gRPC address '{addr}': {}", error_chain(&e))))?
            .tcp_nodelay(true)
            .connect_timeout(CONNECT_TIMEOUT);
        #[cfg(feature = "tls")]
        if let Some(ca) = &security.ca {
            use tonic::transport::{Certificate, ClientTlsConfig, Identity};
            let mut tls =
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(crate::security::read_pem("CA", ca)?));
            if let (Some(cert), Some(key)) = (&security.cert, &security.key) {
                let (cert, key) =
                    (crate::security::read_pem("certificate", cert)?, crate::security::read_pem("key", key)?);
                tls = tls.identity(Identity::from_pem(cert, key));
            }
            if let Some(domain) = &security.domain {
                tls = tls.domain_name(domain.clone());
            }
            endpoint = endpoint
                .tls_config(tls)
                .map_err(|e| ClientError::Transport(format!("TLS settings for {addr}: {}", error_chain(&e))))?;
        }
        let channel = endpoint.connect().await.map_err(|e| {
            ClientError::Transport(format!("cannot connect to gRPC server {addr}: {}", error_chain(&e)))
        })?;
        let client = Self::new(channel);
        match &security.token {
            Some(token) => client.with_token(token),
            None => Ok(client),
        }
    }

    /// A client over an existing channel (e.g. one made with `Endpoint::connect_lazy`).
    #[must_use]
    pub fn new(channel: Channel) -> Self {
        GrpcClient { inner: GrlServiceClient::new(channel), max_message_bytes: 0, authorization: None }
            .with_max_message_bytes(DEFAULT_MAX_MESSAGE_BYTES)
    }

    /// Sends `authorization: Bearer <token>` with every call.
    ///
    /// # Errors
    ///
    /// [`ClientError::Transport`] for a token that cannot be a metadata value (not printable
    /// ASCII).
    pub fn with_token(mut self, token: &str) -> ClientResult<Self> {
        let value = format!("Bearer {token}")
            .parse()
            .map_err(|_| ClientError::Transport("the token must be printable ASCII".into()))?;
        self.authorization = Some(value);
        Ok(self)
    }

    /// Sets the largest request this client sends and the largest response it accepts, in bytes.
    /// A larger request fails locally with `RESOURCE_EXHAUSTED` without being sent; the server has
    /// its own limit.
    #[must_use]
    pub fn with_max_message_bytes(mut self, max_message_bytes: usize) -> Self {
        self.max_message_bytes = max_message_bytes;
        self.inner =
            self.inner.max_decoding_message_size(max_message_bytes).max_encoding_message_size(max_message_bytes);
        self
    }

    /// The current message-size limit, in bytes.
    #[must_use]
    pub fn max_message_bytes(&self) -> usize {
        self.max_message_bytes
    }

    fn check_size(&self, op: &str, req: &impl Message) -> ClientResult<()> {
        let len = req.encoded_len();
        if len > self.max_message_bytes {
            return Err(ClientError::status(
                StatusCode::ResourceExhausted,
                format!("{op}: request of {len} bytes exceeds the client's limit of {}", self.max_message_bytes),
            ));
        }
        Ok(())
    }
}

/// `e` and its sources, joined by `": "` (tonic's own `Display` is often just "transport error").
fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = s.source();
    }
    out
}

/// Maps a tonic [`tonic::Status`] to a [`ClientError`]: a status the server sent keeps its code
/// and message; one that tonic made from an I/O or HTTP/2 failure (it carries a source error) is
/// a [`ClientError::Transport`]. tonic's local `OUT_OF_RANGE` "message length too large" (a
/// response over this client's limit) is reported as `RESOURCE_EXHAUSTED`, like the server does.
#[must_use]
pub fn from_status(status: tonic::Status) -> ClientError {
    use std::error::Error as _;
    if let Some(source) = status.source() {
        return ClientError::Transport(format!("{:?}: {}: {}", status.code(), status.message(), error_chain(source)));
    }
    if status.code() == tonic::Code::OutOfRange && status.message().contains("message length too large") {
        return ClientError::status(StatusCode::ResourceExhausted, status.message());
    }
    // The detail comes as the encoded grl.v1.Error in `grpc-status-details-bin`.
    let detail = (!status.details().is_empty())
        .then(|| grl_proto::v1::Error::decode(status.details()).ok())
        .flatten()
        .and_then(|e| e.detail);
    ClientError::Status { code: status.code().into(), message: status.message().to_string(), detail }
}

macro_rules! unary {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        impl GrlClient for GrpcClient {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    self.check_size(stringify!($name), &req)?;
                    let mut inner = self.inner.clone();
                    let mut request = tonic::Request::new(req);
                    if let Some(value) = &self.authorization {
                        request.metadata_mut().insert("authorization", value.clone());
                    }
                    inner.$name(request).await.map(tonic::Response::into_inner).map_err(from_status)
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(unary);

/// Raw bytes on the gRPC wire, for hostile clients and tests (`grl probe`, the transport
/// tests): what a broken or malicious client could send, which the typed client never does.
pub mod raw {
    use crate::{ClientError, ClientResult};
    use grl_proto::prost::bytes::{Buf, BufMut};
    use std::time::Duration;

    /// A codec that passes bytes through unchanged, both ways.
    #[derive(Debug, Clone, Copy, Default)]
    pub struct RawCodec;

    impl tonic::codec::Codec for RawCodec {
        type Encode = Vec<u8>;
        type Decode = Vec<u8>;
        type Encoder = RawCodec;
        type Decoder = RawCodec;
        fn encoder(&mut self) -> Self::Encoder {
            RawCodec
        }
        fn decoder(&mut self) -> Self::Decoder {
            RawCodec
        }
    }

    impl tonic::codec::Encoder for RawCodec {
        type Item = Vec<u8>;
        type Error = tonic::Status;
        fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
            dst.put_slice(&item);
            Ok(())
        }
    }

    impl tonic::codec::Decoder for RawCodec {
        type Item = Vec<u8>;
        type Error = tonic::Status;
        fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
            let mut v = vec![0; src.remaining()];
            src.copy_to_slice(&mut v);
            Ok(Some(v))
        }
    }

    /// Sends `body` as the request of the method at `path` (e.g. `/grl.v1.GrlService/Act`) to
    /// `addr` (`host:port` or a URI) on a new connection, and returns the reply's bytes or the
    /// server's status (see [`super::from_status`]).
    ///
    /// # Errors
    /// The server's status, or [`ClientError::Transport`] when `addr` or `path` is malformed or
    /// nothing answers.
    pub async fn unary(addr: &str, path: &str, body: Vec<u8>) -> ClientResult<Vec<u8>> {
        let uri = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
        let transport = |e: &dyn std::fmt::Display| ClientError::Transport(format!("{addr}{path}: {e}"));
        let channel = tonic::transport::Endpoint::from_shared(uri)
            .map_err(|e| transport(&e))?
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| transport(&e))?;
        let mut grpc = tonic::client::Grpc::new(channel);
        grpc.ready().await.map_err(|e| transport(&e))?;
        let path = tonic::codegen::http::uri::PathAndQuery::try_from(path).map_err(|e| transport(&e))?;
        grpc.unary(tonic::Request::new(body), path, RawCodec)
            .await
            .map(tonic::Response::into_inner)
            .map_err(super::from_status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_mapping() {
        let e = from_status(tonic::Status::invalid_argument("state part 0: not unit"));
        assert_eq!(e, ClientError::status(StatusCode::InvalidArgument, "state part 0: not unit"));
        let e = from_status(tonic::Status::unavailable("every candidate is in flight"));
        assert_eq!(e.code(), Some(StatusCode::Unavailable));
        let e = from_status(tonic::Status::out_of_range(
            "Error, decoded message length too large: found 9 bytes, the limit is: 8 bytes",
        ));
        assert_eq!(e.code(), Some(StatusCode::ResourceExhausted));
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset by peer");
        let e = from_status(tonic::Status::from_error(Box::new(io)));
        assert!(matches!(&e, ClientError::Transport(m) if m.contains("reset by peer")), "{e:?}");
    }

    #[tokio::test]
    async fn connect_failures_are_transport_errors() {
        // Bind and drop to get a port nobody listens on.
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let e = GrpcClient::connect(&format!("127.0.0.1:{port}")).await.unwrap_err();
        assert!(matches!(e, ClientError::Transport(_)), "{e:?}");
        let e = GrpcClient::connect("http://[not an address").await.unwrap_err();
        assert!(matches!(e, ClientError::Transport(_)), "{e:?}");
    }

    #[tokio::test]
    async fn oversize_requests_fail_locally() {
        let channel = Endpoint::from_static("http://127.0.0.1:9").connect_lazy();
        let client = GrpcClient::new(channel).with_max_message_bytes(16);
        assert_eq!(client.max_message_bytes(), 16);
        let e = client.echo(EchoRequest { payload: vec![0; 64] }).await.unwrap_err();
        assert_eq!(e.code(), Some(StatusCode::ResourceExhausted), "{e:?}");
    }
}

//! The `[zenoh]` settings and the Zenoh transport's errors: plain data, compiled with or without
//! the `zenoh` feature (a server built without it refuses `enabled = true` when validating).

use crate::transport::DEFAULT_MAX_MESSAGE_BYTES;

/// The settings of the Zenoh transport (the `[zenoh]` table of the server configuration).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohSettings {
    /// Whether the server serves Zenoh at all (default: on when the server is built with its
    /// `zenoh` feature).
    pub enabled: bool,
    /// Zenoh mode: `"peer"` (default), `"client"` (join a router or peer given in `connect`), or
    /// `"router"` (act as a router other servers and workers connect to).
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447` (port 0: any free port). Not used in
    /// client mode. Empty by default: a server listens only where it is told to, so two servers
    /// on one host do not fight over a port, and a server behind a router advertises no
    /// address its peers cannot reach (a loopback one); see [`ZenohSettings::serves`].
    pub listen: Vec<String>,
    /// Endpoints to connect to (routers or peers), e.g. `tcp/10.0.0.5:7447`.
    pub connect: Vec<String>,
    /// Whether to discover other zenoh nodes by UDP multicast (off: only explicit endpoints).
    pub multicast_scouting: bool,
    /// Largest accepted request payload, in bytes; bigger requests get `RESOURCE_EXHAUSTED`.
    pub max_message_bytes: usize,
    /// TLS for `tls/` endpoints (`[zenoh.tls]`); needed by any `tls/` endpoint.
    pub tls: Option<ZenohTlsSettings>,
    /// The link lease in milliseconds (zenoh's `transport/link/tx/lease`, default 10 000): the
    /// nodes linked to this one drop it (and withdraw its liveliness tokens, which a failover
    /// standby watches) when they hear nothing from it for this long.
    pub lease_ms: u64,
    /// How long, in milliseconds, a node connecting to this one has to finish the Zenoh
    /// handshake (zenoh's `transport/unicast/accept_timeout`, zenoh's default 10 000; here
    /// 3 000). A connection that has not finished by then is closed, so an idle TCP connection
    /// holds one of the `accept_pending` places for at most this long. The handshake is two round
    /// trips (after TLS's own, which has its own timeout): 3 s leaves room for a slow, lossy
    /// link.
    pub accept_timeout_ms: u64,
    /// How many connections may be in the handshake at once (zenoh's
    /// `transport/unicast/accept_pending`, zenoh's default 100; here 4096). Zenoh closes every
    /// connection beyond it at once, so with zenoh's 100, 101 idle TCP connections kept new
    /// workers out for the whole accept timeout. Each place costs a task and, at worst, one
    /// receive buffer of 64 KiB; the open-file limit bounds it too.
    pub accept_pending: usize,
    /// Most Zenoh sessions (connected workers, routers, peers) at once (zenoh's
    /// `transport/unicast/max_sessions`, default 1000); a node beyond it is refused in the
    /// handshake.
    pub max_sessions: usize,
}

/// `[zenoh.tls]`: certificates of `tls/` links (zenoh's `transport/link/tls` settings), PEM files.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohTlsSettings {
    /// This node's certificate: presented when listening (required for `tls/` listen endpoints),
    /// and when connecting to a node that asks for client certificates.
    pub cert: Option<std::path::PathBuf>,
    /// The private key of `cert`.
    pub key: Option<std::path::PathBuf>,
    /// The CA that the certificates of the nodes this one connects to (and, with `client_auth`,
    /// of the nodes connecting to it) must be signed by.
    pub root_ca: Option<std::path::PathBuf>,
    /// Mutual TLS: nodes connecting to this one must present a certificate signed by `root_ca`.
    pub client_auth: bool,
}

impl Default for ZenohSettings {
    fn default() -> Self {
        ZenohSettings {
            enabled: cfg!(feature = "zenoh"),
            mode: "peer".to_string(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            tls: None,
            lease_ms: 10_000,
            accept_timeout_ms: 3_000,
            accept_pending: 4096,
            max_sessions: 1000,
        }
    }
}

impl ZenohSettings {
    /// Whether a server with these settings serves Zenoh: `enabled`, and somewhere to be reached
    /// or to reach others — a listen endpoint, a connect endpoint (a router, or a peer, through
    /// which workers reach it) or multicast scouting. With none of them (the default: Zenoh
    /// listens on nothing unless told where) there is no Zenoh session at all, and the server
    /// serves gRPC only; a session of its own would only answer queries nobody can send.
    #[must_use]
    pub fn serves(&self) -> bool {
        self.enabled && (!self.listen.is_empty() || !self.connect.is_empty() || self.multicast_scouting)
    }
}

/// Why the Zenoh transport could not be configured, started or stopped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ZenohError {
    /// The transport cannot be configured as asked (a server built without Zenoh, a standby
    /// without it); the message says why.
    #[error("invalid zenoh settings: {0}")]
    Config(String),
    /// A setting is invalid (unknown mode, malformed or unsupported endpoint, limit out of
    /// range, TLS files missing); the error names the setting and the value.
    #[cfg(feature = "zenoh")]
    #[error("invalid zenoh settings: {0}")]
    Settings(#[from] grl_proto::zenoh_config::ConfigError),
    /// Zenoh could not open the session (e.g. the listen address is in use).
    #[error("cannot open the zenoh session: {0}")]
    Open(String),
    /// Zenoh could not declare the queryable.
    #[error("cannot declare the zenoh queryable on '{key}': {message}")]
    Declare {
        /// The key expression.
        key: String,
        /// Zenoh's error.
        message: String,
    },
    /// Zenoh reported an error while closing the session.
    #[error("cannot close the zenoh session: {0}")]
    Close(String),
}

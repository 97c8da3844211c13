//! The one builder of a `zenoh::Config` for every Zenoh node of the project — the server's
//! transport, the client's session (`grl-client`) and the robot bridge's camera — with the
//! endpoint checks in one place (feature `zenoh`).
//!
//! A [`Node`] says what the node is: its [`Mode`], where it listens and what it connects to,
//! whether it scouts by multicast, its TLS files and (a server) its [`LinkLimits`];
//! [`Node::config`] checks all of it and writes zenoh's keys:
//!
//! - `mode`, `listen/endpoints` (an explicit list, empty by default: zenoh's own peer default is
//!   every interface), `listen/exit_on_failure = true`, `connect/endpoints`;
//! - multicast scouting only when asked for, gossip only when connecting to someone, the admin
//!   space off;
//! - with [`LinkLimits`]: the receive limit per message (`2 × max_message_bytes + 64 KiB`), the
//!   link lease and the accept limits (`transport/unicast/accept_timeout`, `accept_pending`,
//!   `max_sessions`);
//! - with [`TlsFiles`]: zenoh's `transport/link/tls` keys (CA, certificate and key, mutual TLS,
//!   server names verified).
//!
//! Endpoints are `tcp/<host>:<port>` or `tls/<host>:<port>` (the link protocols the project
//! compiles in), without quotes, backslashes, spaces or control characters; port 0 only where the
//! node listens ([`resolve_port_zero`] turns it into a free port). Every refusal is a
//! [`ConfigError`] that names the setting.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use zenoh::config::EndPoint;

/// The link protocols an endpoint may name.
pub const PROTOCOLS: [&str; 2] = ["tcp", "tls"];

/// A Zenoh node's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// A peer: listens and connects, talks to other peers directly.
    Peer,
    /// A client: connects to a router or a peer, never listens.
    Client,
    /// A router that other nodes connect to.
    Router,
}

impl Mode {
    /// The mode's name in zenoh's configuration.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Mode {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Mode, ConfigError> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            "router" => Ok(Mode::Router),
            other => Err(ConfigError::Mode(other.to_string())),
        }
    }
}

/// Which list an endpoint is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// `listen`: port 0 allowed.
    Listen,
    /// `connect`: a real port.
    Connect,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Listen => "listen",
            Side::Connect => "connect",
        })
    }
}

/// What is wrong with one endpoint.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EndpointProblem {
    /// A character that zenoh's JSON5 configuration would need escaped.
    #[error("contains a quote, backslash, space or control character")]
    Characters,
    /// Not `<protocol>/<address>` at all (zenoh's reason).
    #[error("expected <protocol>/<host>:<port> ({0})")]
    Syntax(String),
    /// A link protocol other than `tcp` and `tls`.
    #[error("protocol '{0}' is not compiled in; use tcp/<host>:<port> or tls/<host>:<port>, e.g. tcp/127.0.0.1:7447")]
    Protocol(String),
    /// No `:<port>` after the host.
    #[error("expected <host>:<port> after the protocol")]
    NoPort,
    /// An empty host.
    #[error("the host is empty")]
    EmptyHost,
    /// A port that is not a number in 0..=65535.
    #[error("port '{0}' is not a number in 0..=65535")]
    Port(String),
    /// Port 0 in a `connect` endpoint.
    #[error("port 0 only makes sense for listening")]
    PortZero,
    /// Port 0 could not be resolved to a free port.
    #[error("cannot find a free port: {0}")]
    NoFreePort(String),
}

/// What is wrong with the TLS files of a node.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TlsProblem {
    /// A `tls/` endpoint without TLS files.
    #[error("tls/ endpoints need TLS files (the CA to connect; a certificate and key to listen)")]
    NoFiles,
    /// A certificate without its key or a key without its certificate.
    #[error("a certificate and its key go together")]
    HalfIdentity,
    /// A `tls/` listen endpoint without a certificate.
    #[error("listening on a tls/ endpoint needs a certificate and key")]
    ListenWithoutCertificate,
    /// A `tls/` connect endpoint, or mutual TLS, without the CA.
    #[error("the CA (root_ca) is needed to connect to tls/ endpoints and for mutual TLS")]
    NoCa,
    /// A path that is empty, not UTF-8 or would need escaping.
    #[error("the {what} path '{}' is empty, not UTF-8, or contains a quote, backslash or control character", path.display())]
    Path {
        /// Which file: `root_ca`, `cert` or `key`.
        what: &'static str,
        /// The path given.
        path: PathBuf,
    },
}

/// Why a Zenoh configuration could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// An unknown mode.
    #[error("zenoh mode '{0}': expected \"peer\", \"client\" or \"router\"")]
    Mode(String),
    /// A malformed or unsupported endpoint.
    #[error("zenoh {side} endpoint '{endpoint}': {problem}")]
    Endpoint {
        /// The list it is in.
        side: Side,
        /// The endpoint as given.
        endpoint: String,
        /// What is wrong with it.
        problem: EndpointProblem,
    },
    /// A client without an endpoint to connect to.
    #[error(
        "zenoh mode 'client' needs at least one connect endpoint, e.g. tcp/127.0.0.1:7447 (the router or peer to join)"
    )]
    ClientWithoutConnect,
    /// A client with listen endpoints (a client never listens).
    #[error("zenoh mode 'client' does not listen, but listen endpoints were given: {0:?}")]
    ClientListens(Vec<String>),
    /// A peer or router that nobody can reach and that reaches nobody.
    #[error("zenoh mode '{0}' with no listen and no connect endpoints (and no multicast scouting) is unreachable")]
    Unreachable(Mode),
    /// A link limit out of its range.
    #[error("zenoh {key} = {value}: expected {expected}")]
    Limit {
        /// The setting (`max_message_bytes`, `lease_ms`, …).
        key: &'static str,
        /// Its value.
        value: u64,
        /// The range it must be in.
        expected: &'static str,
    },
    /// The TLS files do not fit the endpoints.
    #[error("zenoh TLS: {0}")]
    Tls(TlsProblem),
    /// Zenoh refused a key (a value this module wrote that zenoh's schema does not take).
    #[error("zenoh config {key} = {value}: {message}")]
    Zenoh {
        /// The key.
        key: String,
        /// The JSON5 value.
        value: String,
        /// Zenoh's reason.
        message: String,
    },
}

/// The TLS files of a node's `tls/` links (PEM).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TlsFiles {
    /// The CA the certificates of the nodes this one connects to (and, with `mutual`, of the
    /// nodes connecting to it) must be signed by.
    pub root_ca: Option<PathBuf>,
    /// This node's certificate: presented when listening, and when connecting with `mutual`.
    pub cert: Option<PathBuf>,
    /// The private key of `cert`.
    pub key: Option<PathBuf>,
    /// Mutual TLS (zenoh's `enable_mtls`): a listening node requires client certificates, a
    /// connecting one presents its own.
    pub mutual: bool,
}

/// A server's link limits (zenoh's `transport/link` and `transport/unicast` keys).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkLimits {
    /// Largest request payload: zenoh drops messages over `2 × max_message_bytes + 64 KiB`.
    pub max_message_bytes: usize,
    /// The link lease in milliseconds (100 ..= 3 600 000).
    pub lease_ms: u64,
    /// Time to finish the handshake in milliseconds (100 ..= 600 000).
    pub accept_timeout_ms: u64,
    /// Connections in the handshake at once (positive).
    pub accept_pending: usize,
    /// Zenoh sessions at once (positive).
    pub max_sessions: usize,
}

impl LinkLimits {
    /// Zenoh's per-message receive limit for these limits.
    #[must_use]
    pub fn rx_limit(&self) -> usize {
        self.max_message_bytes.saturating_mul(2).saturating_add(64 * 1024)
    }

    fn check(&self) -> Result<(), ConfigError> {
        let limit = |key, value: u64, ok: bool, expected| match ok {
            true => Ok(()),
            false => Err(ConfigError::Limit { key, value, expected }),
        };
        let (bytes, pending, sessions) =
            (self.max_message_bytes as u64, self.accept_pending as u64, self.max_sessions as u64);
        limit("max_message_bytes", bytes, bytes > 0, "a positive number")?;
        limit("lease_ms", self.lease_ms, (100..=3_600_000).contains(&self.lease_ms), "100 to 3600000")?;
        let timeout = self.accept_timeout_ms;
        limit("accept_timeout_ms", timeout, (100..=600_000).contains(&timeout), "100 to 600000")?;
        limit("accept_pending", pending, pending > 0, "a positive number")?;
        limit("max_sessions", sessions, sessions > 0, "a positive number")
    }
}

/// What a Zenoh node is; [`Node::config`] makes its `zenoh::Config`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// Peer, client or router.
    pub mode: Mode,
    /// Endpoints to listen on (none for a client).
    pub listen: Vec<String>,
    /// Endpoints to connect to (routers or peers).
    pub connect: Vec<String>,
    /// Discover other nodes by UDP multicast.
    pub multicast_scouting: bool,
    /// TLS files; needed by any `tls/` endpoint.
    pub tls: Option<TlsFiles>,
    /// A server's link limits; without them zenoh's defaults apply.
    pub limits: Option<LinkLimits>,
}

impl Node {
    /// A client connecting to `endpoints`.
    #[must_use]
    pub fn client(endpoints: &[String]) -> Node {
        Node {
            mode: Mode::Client,
            listen: Vec::new(),
            connect: endpoints.to_vec(),
            multicast_scouting: false,
            tls: None,
            limits: None,
        }
    }

    /// A peer listening on `listen` and connecting to `connect`.
    #[must_use]
    pub fn peer(listen: &[String], connect: &[String]) -> Node {
        Node {
            mode: Mode::Peer,
            listen: listen.to_vec(),
            connect: connect.to_vec(),
            multicast_scouting: false,
            tls: None,
            limits: None,
        }
    }

    /// The `zenoh::Config` of this node (see the module docs for what it holds).
    ///
    /// # Errors
    ///
    /// A [`ConfigError`] naming the setting: a malformed endpoint ([`check_endpoint`]), a client
    /// without connect endpoints or with listen endpoints, a peer or router reachable by no
    /// one, a link limit out of range, TLS files that do not fit the endpoints.
    pub fn config(&self) -> Result<zenoh::Config, ConfigError> {
        for endpoint in &self.listen {
            check_endpoint(Side::Listen, endpoint)?;
        }
        for endpoint in &self.connect {
            check_endpoint(Side::Connect, endpoint)?;
        }
        match self.mode {
            Mode::Client if self.connect.is_empty() => return Err(ConfigError::ClientWithoutConnect),
            Mode::Client if !self.listen.is_empty() => return Err(ConfigError::ClientListens(self.listen.clone())),
            Mode::Peer | Mode::Router
                if self.listen.is_empty() && self.connect.is_empty() && !self.multicast_scouting =>
            {
                return Err(ConfigError::Unreachable(self.mode));
            }
            _ => {}
        }
        let mut config = Writer(zenoh::Config::default());
        config.insert("mode", json_str(self.mode.as_str()))?;
        config.insert("listen/endpoints", json_list(&self.listen))?;
        config.insert("listen/exit_on_failure", "true".into())?;
        config.insert("connect/endpoints", json_list(&self.connect))?;
        config.insert("scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        config.insert("scouting/gossip/enabled", (!self.connect.is_empty()).to_string())?;
        config.insert("adminspace/enabled", "false".into())?;
        if let Some(limits) = &self.limits {
            limits.check()?;
            config.insert("transport/link/rx/max_message_size", limits.rx_limit().to_string())?;
            config.insert("transport/link/tx/lease", limits.lease_ms.to_string())?;
            config.insert("transport/unicast/accept_timeout", limits.accept_timeout_ms.to_string())?;
            config.insert("transport/unicast/accept_pending", limits.accept_pending.to_string())?;
            config.insert("transport/unicast/max_sessions", limits.max_sessions.to_string())?;
        }
        self.write_tls(&mut config)?;
        Ok(config.0)
    }

    /// zenoh's `transport/link/tls` keys, after checking that every `tls/` endpoint has what it
    /// needs: listening needs a certificate and key, connecting and mutual TLS need the CA.
    fn write_tls(&self, config: &mut Writer) -> Result<(), ConfigError> {
        let is_tls = |e: &String| e.starts_with("tls/");
        let (tls_listen, tls_connect) = (self.listen.iter().any(is_tls), self.connect.iter().any(is_tls));
        let tls_problem = |p| Err(ConfigError::Tls(p));
        let Some(tls) = &self.tls else {
            return if tls_listen || tls_connect { tls_problem(TlsProblem::NoFiles) } else { Ok(()) };
        };
        if tls.cert.is_some() != tls.key.is_some() {
            return tls_problem(TlsProblem::HalfIdentity);
        }
        if tls_listen && tls.cert.is_none() {
            return tls_problem(TlsProblem::ListenWithoutCertificate);
        }
        if (tls_connect || tls.mutual) && tls.root_ca.is_none() {
            return tls_problem(TlsProblem::NoCa);
        }
        if let Some(ca) = &tls.root_ca {
            config.insert("transport/link/tls/root_ca_certificate", json_path("root_ca", ca)?)?;
        }
        if let (Some(cert), Some(key)) = (&tls.cert, &tls.key) {
            let (cert, key) = (json_path("cert", cert)?, json_path("key", key)?);
            if self.mode != Mode::Client {
                config.insert("transport/link/tls/listen_certificate", cert.clone())?;
                config.insert("transport/link/tls/listen_private_key", key.clone())?;
            }
            config.insert("transport/link/tls/connect_certificate", cert)?;
            config.insert("transport/link/tls/connect_private_key", key)?;
        }
        config.insert("transport/link/tls/enable_mtls", tls.mutual.to_string())?;
        config.insert("transport/link/tls/verify_name_on_connect", "true".into())
    }
}

/// A `zenoh::Config` being written, whose refusals become [`ConfigError::Zenoh`].
struct Writer(zenoh::Config);

impl Writer {
    fn insert(&mut self, key: &str, value: String) -> Result<(), ConfigError> {
        self.0.insert_json5(key, &value).map_err(|e| ConfigError::Zenoh {
            key: key.to_string(),
            value,
            message: e.to_string(),
        })
    }
}

/// Checks one endpoint: `tcp/` or `tls/`, a host, a port (0 only in `listen`), nothing that
/// would need escaping.
///
/// # Errors
///
/// [`ConfigError::Endpoint`] saying what is wrong.
pub fn check_endpoint(side: Side, endpoint: &str) -> Result<EndPoint, ConfigError> {
    let problem = |problem: EndpointProblem| ConfigError::Endpoint { side, endpoint: endpoint.to_string(), problem };
    if endpoint.chars().any(|c| c == '"' || c == '\\' || c.is_whitespace() || c.is_control()) {
        return Err(problem(EndpointProblem::Characters));
    }
    let ep = EndPoint::from_str(endpoint).map_err(|e| problem(EndpointProblem::Syntax(e.to_string())))?;
    let protocol = ep.protocol().as_str();
    if !PROTOCOLS.contains(&protocol) {
        return Err(problem(EndpointProblem::Protocol(protocol.to_string())));
    }
    let address = ep.address().as_str();
    let (host, port) = address.rsplit_once(':').ok_or_else(|| problem(EndpointProblem::NoPort))?;
    if host.is_empty() || host == "[]" {
        return Err(problem(EndpointProblem::EmptyHost));
    }
    let port: u16 = port.parse().map_err(|_| problem(EndpointProblem::Port(port.to_string())))?;
    if port == 0 && side == Side::Connect {
        return Err(problem(EndpointProblem::PortZero));
    }
    Ok(ep)
}

/// `endpoint` (a listen endpoint) with port 0 replaced by a port that was free a moment ago: a
/// throw-away `std::net::TcpListener` is bound to the address, its port read and the listener
/// closed. Zenoh's stable API does not tell which port it bound, so a node that listens on port
/// 0 and must say where resolves it first. (Another process could take the port in between;
/// zenoh's open then fails with "address in use" rather than binding elsewhere.) Other endpoints
/// are returned as they are.
///
/// # Errors
///
/// [`ConfigError::Endpoint`]: a malformed endpoint, or no free port on its host.
pub fn resolve_port_zero(endpoint: &str) -> Result<String, ConfigError> {
    let ep = check_endpoint(Side::Listen, endpoint)?;
    let address = ep.address().as_str().to_owned();
    let Some((host, "0")) = address.rsplit_once(':') else {
        return Ok(endpoint.to_string());
    };
    let no_port = |why: String| ConfigError::Endpoint {
        side: Side::Listen,
        endpoint: endpoint.to_string(),
        problem: EndpointProblem::NoFreePort(why),
    };
    let probe = std::net::TcpListener::bind(address.as_str()).map_err(|e| no_port(format!("bind {address}: {e}")))?;
    let port = probe.local_addr().map_err(|e| no_port(e.to_string()))?.port();
    drop(probe);
    let (protocol, _, metadata, config) = ep.split();
    let resolved = EndPoint::new(protocol.as_str(), format!("{host}:{port}"), metadata.as_str(), config.as_str())
        .map_err(|e| no_port(e.to_string()))?;
    Ok(resolved.to_string())
}

/// A JSON5 string literal of an already checked value (no quotes or backslashes in it).
fn json_str(s: &str) -> String {
    format!("\"{s}\"")
}

/// A JSON5 list of checked strings.
fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| json_str(s)).collect();
    format!("[{}]", quoted.join(","))
}

/// A path as a JSON5 string, refusing what would need escaping.
fn json_path(what: &'static str, path: &Path) -> Result<String, ConfigError> {
    match path.to_str() {
        Some(text) if !text.is_empty() && !text.chars().any(|c| c == '"' || c == '\\' || c.is_control()) => {
            Ok(json_str(text))
        }
        _ => Err(ConfigError::Tls(TlsProblem::Path { what, path: path.to_path_buf() })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn endpoints(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| (*s).to_string()).collect()
    }

    fn endpoint_problem(side: Side, endpoint: &str) -> EndpointProblem {
        match check_endpoint(side, endpoint) {
            Err(ConfigError::Endpoint { side: s, endpoint: e, problem }) if s == side && e == endpoint => problem,
            other => panic!("{endpoint}: expected an endpoint error, got {other:?}"),
        }
    }

    #[test]
    fn bad_endpoints_are_typed_errors_naming_the_endpoint() {
        use EndpointProblem::*;
        assert_eq!(endpoint_problem(Side::Connect, "tcp/\"x\":1"), Characters);
        assert_eq!(endpoint_problem(Side::Connect, "tcp/127.0.0.1 :1"), Characters);
        assert!(matches!(endpoint_problem(Side::Connect, "127.0.0.1:7447"), Syntax(_)));
        assert_eq!(endpoint_problem(Side::Connect, "udp/127.0.0.1:7447"), Protocol("udp".into()));
        assert_eq!(endpoint_problem(Side::Connect, "tcp/127.0.0.1"), NoPort);
        assert_eq!(endpoint_problem(Side::Connect, "tcp/:7447"), EmptyHost);
        assert_eq!(endpoint_problem(Side::Connect, "tcp/127.0.0.1:99999"), Port("99999".into()));
        assert_eq!(endpoint_problem(Side::Connect, "tcp/127.0.0.1:0"), PortZero);
        check_endpoint(Side::Listen, "tcp/127.0.0.1:0").expect("port 0 is fine for listening");
        check_endpoint(Side::Connect, "tls/server.example:7447").expect("tls/ is a link protocol");
        let message = Node::client(&endpoints(&["udp/h:1"])).config().unwrap_err().to_string();
        assert_eq!(
            message,
            "zenoh connect endpoint 'udp/h:1': protocol 'udp' is not compiled in; use tcp/<host>:<port> or \
             tls/<host>:<port>, e.g. tcp/127.0.0.1:7447"
        );
    }

    #[test]
    fn a_client_connects_and_never_listens() {
        let c = Node::client(&endpoints(&["tcp/127.0.0.1:7447"])).config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("adminspace/enabled").unwrap(), "false");
        assert_eq!(Node::client(&[]).config().unwrap_err(), ConfigError::ClientWithoutConnect);
        let listening = Node { listen: endpoints(&["tcp/127.0.0.1:0"]), ..Node::client(&endpoints(&["tcp/h:1"])) };
        assert!(matches!(listening.config(), Err(ConfigError::ClientListens(_))));
    }

    #[test]
    fn a_peer_listens_only_where_told_and_gossips_only_when_connecting() {
        let alone = Node::peer(&endpoints(&["tcp/127.0.0.1:7448"]), &[]).config().unwrap();
        assert_eq!(alone.get_json("listen/endpoints").unwrap(), "[\"tcp/127.0.0.1:7448\"]");
        assert_eq!(alone.get_json("scouting/gossip/enabled").unwrap(), "false");
        let joined = Node::peer(&[], &endpoints(&["tcp/10.0.0.5:7447"])).config().unwrap();
        // An explicit empty list: zenoh's own peer default would be every interface.
        assert_eq!(joined.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(joined.get_json("scouting/gossip/enabled").unwrap(), "true");
        assert_eq!(Node::peer(&[], &[]).config().unwrap_err(), ConfigError::Unreachable(Mode::Peer));
        let scouting = Node { multicast_scouting: true, ..Node::peer(&[], &[]) };
        assert_eq!(scouting.config().unwrap().get_json("scouting/multicast/enabled").unwrap(), "true");
    }

    #[test]
    fn link_limits_reach_zenoh_and_are_checked() {
        let limits = LinkLimits {
            max_message_bytes: 1000,
            lease_ms: 10_000,
            accept_timeout_ms: 3_000,
            accept_pending: 4096,
            max_sessions: 1000,
        };
        let node = |limits| Node { limits: Some(limits), ..Node::peer(&endpoints(&["tcp/127.0.0.1:0"]), &[]) };
        let c = node(limits).config().unwrap();
        assert_eq!(c.get_json("transport/link/rx/max_message_size").unwrap(), (2000 + 64 * 1024).to_string());
        assert_eq!(c.get_json("transport/link/tx/lease").unwrap(), "10000");
        assert_eq!(c.get_json("transport/unicast/accept_timeout").unwrap(), "3000");
        assert_eq!(c.get_json("transport/unicast/accept_pending").unwrap(), "4096");
        assert_eq!(c.get_json("transport/unicast/max_sessions").unwrap(), "1000");
        let refused = |l: LinkLimits| match node(l).config() {
            Err(ConfigError::Limit { key, .. }) => key,
            other => panic!("expected a limit error, got {other:?}"),
        };
        assert_eq!(refused(LinkLimits { max_message_bytes: 0, ..limits }), "max_message_bytes");
        assert_eq!(refused(LinkLimits { lease_ms: 99, ..limits }), "lease_ms");
        assert_eq!(refused(LinkLimits { accept_timeout_ms: 50, ..limits }), "accept_timeout_ms");
        assert_eq!(refused(LinkLimits { accept_pending: 0, ..limits }), "accept_pending");
        assert_eq!(refused(LinkLimits { max_sessions: 0, ..limits }), "max_sessions");
        let message = node(LinkLimits { accept_timeout_ms: 50, ..limits }).config().unwrap_err().to_string();
        assert_eq!(message, "zenoh accept_timeout_ms = 50: expected 100 to 600000");
    }

    #[test]
    fn tls_endpoints_need_their_files() {
        let tls = |listen: &[&str], connect: &[&str], files: Option<TlsFiles>| {
            Node { tls: files, ..Node::peer(&endpoints(listen), &endpoints(connect)) }.config()
        };
        let problem = |r: Result<zenoh::Config, ConfigError>| match r {
            Err(ConfigError::Tls(p)) => p,
            other => panic!("expected a TLS error, got {other:?}"),
        };
        let ca = || Some(PathBuf::from("/certs/ca.pem"));
        let identity = |mutual| TlsFiles {
            root_ca: ca(),
            cert: Some("/certs/node.pem".into()),
            key: Some("/certs/node.key".into()),
            mutual,
        };
        assert_eq!(problem(tls(&[], &["tls/h:1"], None)), TlsProblem::NoFiles);
        let half = TlsFiles { cert: Some("/c.pem".into()), ..TlsFiles::default() };
        assert_eq!(problem(tls(&["tls/h:1"], &[], Some(half))), TlsProblem::HalfIdentity);
        let ca_only = TlsFiles { root_ca: ca(), ..TlsFiles::default() };
        assert_eq!(problem(tls(&["tls/h:1"], &[], Some(ca_only.clone()))), TlsProblem::ListenWithoutCertificate);
        let no_ca = TlsFiles { root_ca: None, ..identity(false) };
        assert_eq!(problem(tls(&[], &["tls/h:1"], Some(no_ca))), TlsProblem::NoCa);
        let quoted = TlsFiles { root_ca: Some("/a\"b".into()), ..TlsFiles::default() };
        assert!(matches!(problem(tls(&[], &["tls/h:1"], Some(quoted))), TlsProblem::Path { what: "root_ca", .. }));

        let c = tls(&["tls/h:1"], &[], Some(identity(true))).unwrap();
        assert_eq!(c.get_json("transport/link/tls/root_ca_certificate").unwrap(), "\"/certs/ca.pem\"");
        assert_eq!(c.get_json("transport/link/tls/listen_certificate").unwrap(), "\"/certs/node.pem\"");
        assert_eq!(c.get_json("transport/link/tls/connect_private_key").unwrap(), "\"/certs/node.key\"");
        assert_eq!(c.get_json("transport/link/tls/enable_mtls").unwrap(), "true");
        assert_eq!(c.get_json("transport/link/tls/verify_name_on_connect").unwrap(), "true");
        let client = Node { tls: Some(ca_only), ..Node::client(&endpoints(&["tls/h:1"])) }.config().unwrap();
        assert_eq!(client.get_json("transport/link/tls/enable_mtls").unwrap(), "false");
    }

    #[test]
    fn port_zero_is_resolved_to_a_free_port() {
        let e = resolve_port_zero("tcp/127.0.0.1:0").unwrap();
        let port: u16 = e.strip_prefix("tcp/127.0.0.1:").unwrap().parse().unwrap();
        assert_ne!(port, 0);
        assert_eq!(resolve_port_zero("tcp/127.0.0.1:7447").unwrap(), "tcp/127.0.0.1:7447");
        assert!(matches!(resolve_port_zero("udp/127.0.0.1:0"), Err(ConfigError::Endpoint { .. })));
    }

    #[test]
    fn modes_parse_and_name_themselves() {
        for mode in [Mode::Peer, Mode::Client, Mode::Router] {
            assert_eq!(mode.as_str().parse::<Mode>().unwrap(), mode);
        }
        assert_eq!(
            "server".parse::<Mode>().unwrap_err().to_string(),
            "zenoh mode 'server': expected \"peer\", \"client\" or \"router\""
        );
    }
}

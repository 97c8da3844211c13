//! Where the dashboard streams to ([`DashboardSink`]) and how ([`DashboardConfig`], the
//! `[dashboard]` config section and `--dashboard` flag), and its typed errors.

use super::{ActionSampler, DEFAULT_ACTIONS_PER_SECOND, DEFAULT_CONNECT_URL, DEFAULT_PORT};
use serde::Deserialize;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

/// Where the dashboard streams to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DashboardSink {
    /// No dashboard.
    Off,
    /// Start a local viewer (`rerun` from `PATH`, `pip install rerun-sdk`) and stream to it.
    Spawn,
    /// Stream to a running viewer at this `rerun+http://HOST:PORT/proxy` URL.
    Connect(String),
    /// Serve Rerun's gRPC proxy on this address for viewers to connect to
    /// (`rerun --connect rerun+http://ADDR/proxy`).
    Serve(SocketAddr),
    /// Write an `.rrd` file.
    Save(PathBuf),
}

impl DashboardSink {
    /// The sink's name: `off`, `spawn`, `connect`, `serve` or `save`.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            DashboardSink::Off => "off",
            DashboardSink::Spawn => "spawn",
            DashboardSink::Connect(_) => "connect",
            DashboardSink::Serve(_) => "serve",
            DashboardSink::Save(_) => "save",
        }
    }
}

impl std::fmt::Display for DashboardSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DashboardSink::Off | DashboardSink::Spawn => f.write_str(self.name()),
            DashboardSink::Connect(url) => write!(f, "connect={url}"),
            DashboardSink::Serve(addr) => write!(f, "serve={addr}"),
            DashboardSink::Save(path) => write!(f, "save={}", path.display()),
        }
    }
}

impl std::str::FromStr for DashboardSink {
    type Err = DashboardError;

    /// `off`, `spawn`, `connect` / `connect=URL`, `serve` / `serve=ADDR:PORT` / `serve=PORT`,
    /// `save=PATH` (also a bare path ending in `.rrd`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        let (kind, arg) = match s.split_once('=') {
            Some((k, a)) => (k.trim(), Some(a.trim())),
            None => (s, None),
        };
        let bad = |why: &str| DashboardError::BadSink { given: s.to_string(), why: why.to_string() };
        match (kind, arg) {
            ("off", None) => Ok(DashboardSink::Off),
            ("spawn", None) => Ok(DashboardSink::Spawn),
            ("connect", None) => Ok(DashboardSink::Connect(DEFAULT_CONNECT_URL.into())),
            ("connect", Some(url)) => {
                check_url(url).map_err(|why| bad(&why))?;
                Ok(DashboardSink::Connect(url.into()))
            }
            ("serve", None) => Ok(DashboardSink::Serve(SocketAddr::from((Ipv4Addr::LOCALHOST, DEFAULT_PORT)))),
            ("serve", Some(a)) => {
                if let Ok(port) = a.parse::<u16>() {
                    return Ok(DashboardSink::Serve(SocketAddr::from((Ipv4Addr::LOCALHOST, port))));
                }
                a.parse::<SocketAddr>()
                    .map(DashboardSink::Serve)
                    .map_err(|_| bad("serve takes ADDR:PORT (e.g. 127.0.0.1:9876) or a port"))
            }
            ("save", Some(p)) if !p.is_empty() => Ok(DashboardSink::Save(PathBuf::from(p))),
            ("save", _) => Err(bad("save needs a file: save=PATH.rrd")),
            (path, None) if path.ends_with(".rrd") => Ok(DashboardSink::Save(PathBuf::from(path))),
            ("off" | "spawn", Some(_)) => Err(bad("off and spawn take no value")),
            _ => Err(bad("expected off, spawn, connect[=URL], serve[=ADDR:PORT] or save=PATH")),
        }
    }
}

/// A `connect` URL must be a Rerun proxy URL.
fn check_url(url: &str) -> Result<(), String> {
    let ok =
        ["rerun://", "rerun+http://", "rerun+https://"].iter().any(|p| url.starts_with(p)) && url.ends_with("/proxy");
    if ok { Ok(()) } else { Err(format!("'{url}' is not a Rerun proxy URL like {DEFAULT_CONNECT_URL}")) }
}

/// The `[dashboard]` table of the server's configuration (every key optional).
///
/// ```toml
/// [dashboard]
/// sink = "off"                 # off | spawn | connect | serve | save
/// url = "rerun+http://127.0.0.1:9876/proxy"   # for connect
/// listen = "127.0.0.1:9876"    # for serve (loopback unless told otherwise)
/// path = "dashboard.rrd"       # for save
/// queue = 65536                # events waiting for the logging thread; more are dropped
/// memory_limit_mb = 512        # serve: data kept for viewers that connect late
/// actions_per_second = 60      # most actions drawn per session per second; 0 = every Act
/// ```
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DashboardConfig {
    /// `off`, `spawn`, `connect`, `serve` or `save` (or any [`DashboardSink`] string, e.g.
    /// `serve=127.0.0.1:9000`).
    pub sink: String,
    /// The viewer's URL for `connect`.
    pub url: String,
    /// The address `serve` listens on.
    pub listen: SocketAddr,
    /// The `.rrd` file of `save`.
    pub path: PathBuf,
    /// How many events may wait for the logging thread; when full, events are dropped (and
    /// counted), never waited for.
    pub queue: usize,
    /// `serve` keeps at most this much data (MiB) for viewers that connect late.
    pub memory_limit_mb: u64,
    /// The most `Act`s per session and second whose action (and reference, tracking error)
    /// are drawn; `0` draws every `Act`. Returns, generation series and the text log are never
    /// thinned. See [`ActionSampler`].
    pub actions_per_second: f64,
}

impl Default for DashboardConfig {
    fn default() -> Self {
        DashboardConfig {
            sink: "off".into(),
            url: DEFAULT_CONNECT_URL.into(),
            listen: SocketAddr::from((IpAddr::V4(Ipv4Addr::LOCALHOST), DEFAULT_PORT)),
            path: PathBuf::from("dashboard.rrd"),
            queue: 65_536,
            memory_limit_mb: 512,
            actions_per_second: DEFAULT_ACTIONS_PER_SECOND,
        }
    }
}

impl DashboardConfig {
    /// The sink the table describes: `sink` with, when it gives no value itself, `url`,
    /// `listen` or `path`.
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadSink`] naming the value, [`DashboardError::BadQueue`] or
    /// [`DashboardError::BadActionRate`].
    pub fn resolve(&self) -> Result<DashboardSink, DashboardError> {
        if self.queue == 0 {
            return Err(DashboardError::BadQueue);
        }
        ActionSampler::new(self.actions_per_second)?;
        Ok(match self.sink.trim() {
            "connect" => {
                check_url(&self.url)
                    .map_err(|why| DashboardError::BadSink { given: format!("url = {}", self.url), why })?;
                DashboardSink::Connect(self.url.clone())
            }
            "serve" => DashboardSink::Serve(self.listen),
            "save" if self.path.as_os_str().is_empty() => {
                return Err(DashboardError::BadSink { given: "save".into(), why: "path is empty".into() });
            }
            "save" => DashboardSink::Save(self.path.clone()),
            other => other.parse()?,
        })
    }

    /// Sets the sink from a `--dashboard` flag value (it then takes precedence over the file).
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadSink`] when `flag` is not a sink.
    pub fn apply_flag(&mut self, flag: &str) -> Result<(), DashboardError> {
        match flag.parse::<DashboardSink>()? {
            DashboardSink::Connect(url) => {
                self.sink = "connect".into();
                self.url = url;
            }
            DashboardSink::Serve(addr) => {
                self.sink = "serve".into();
                self.listen = addr;
            }
            DashboardSink::Save(path) => {
                self.sink = "save".into();
                self.path = path;
            }
            s @ (DashboardSink::Off | DashboardSink::Spawn) => self.sink = s.name().into(),
        }
        Ok(())
    }
}

/// Why the dashboard could not start.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// A sink string that is not one of the sinks.
    #[error("bad dashboard sink '{given}': {why}")]
    BadSink {
        /// What was given.
        given: String,
        /// What was wrong.
        why: String,
    },
    /// `queue = 0`.
    #[error("dashboard.queue must be > 0")]
    BadQueue,
    /// `actions_per_second` negative, NaN or infinite.
    #[error("dashboard.actions_per_second must be a finite number ≥ 0 (0 = every Act), not {0}")]
    BadActionRate(f64),
    /// Rerun could not open the sink (no `rerun` executable to spawn, a port in use, a file
    /// that cannot be created, …).
    #[error("cannot start the Rerun {sink} sink: {message}")]
    Rerun {
        /// The sink.
        sink: String,
        /// Rerun's error.
        message: String,
    },
    /// The logging thread could not be started.
    #[error("cannot start the dashboard thread: {0}")]
    Thread(#[from] std::io::Error),
}

//! The live dashboard: what the server does, streamed to the [Rerun](https://rerun.io) viewer
//! (docs/dashboard.md).
//!
//! A [`Dashboard`] owns one Rerun recording stream and one logging thread. The engine hands it
//! [`Event`]s (session created/resumed/closed, every successful `Act`, every returned episode,
//! every learner update) with [`Dashboard::send`], which is a `try_send` on a bounded channel:
//! it never blocks the RPC path and never fails — when the queue is full the event is dropped and
//! counted ([`DashboardStats::dropped`]). The logging thread turns events into Rerun archetypes.
//!
//! # Sinks ([`DashboardSink`])
//!
//! `off` (nothing is built), `spawn` (start a local `rerun` viewer from `PATH` and stream to
//! it), `connect` (stream to a running viewer at a `rerun+http://HOST:PORT/proxy` URL), `serve`
//! (host Rerun's gRPC proxy for viewers to connect to; loopback `127.0.0.1:9876` by default,
//! buffering up to [`DashboardConfig::memory_limit_mb`] for late viewers) and `save` (write an
//! `.rrd` file).
//!
//! # What is logged, per session under `sessions/<session_id>/`
//!
//! | entity | archetype | timelines |
//! |---|---|---|
//! | `log` | `TextLog`: the session's configuration when created/resumed/closed, every learner update | `episode`, `generation` |
//! | `returns` | `Scalars`: the return of every reported episode | `episode`, `generation` |
//! | `generation/mean`, `generation/best`, `generation/sigma` | `Scalars`: mean and best of the generation's returns, the learner's σ after it | `generation`, and `episode` (the episode whose return completed it) |
//! | `action/<i>` (component i) | S³: `Transform3D` (the rotation) + `TransformAxes3D` + `Boxes3D`; SPD(d ≤ 3): `Ellipsoids3D`; Rⁿ: `Points3D` (first 3 coordinates) | `episode`, `step`, `generation` |
//! | `reference/<i>` | the same archetypes for the client's per-step target (`ActRequest.reference`), drawn as wireframes at the same place | `episode`, `step`, `generation` |
//! | `tracking_error/<i>` | `Scalars`: the geodesic distance between action and reference (S³: `antipodal_dist`, the rotation angle / 2; SPD: affine-invariant `‖log(A^{-1/2} R A^{-1/2})‖_F`; Rⁿ: Euclidean) | `episode`, `step`, `generation` |
//!
//! **Thinning.** Returns, generation series and the text log are logged for every episode and
//! generation. Actions (with their reference and tracking error) are drawn for at most
//! [`DashboardConfig::actions_per_second`] `Act`s per session and second (default
//! [`DEFAULT_ACTIONS_PER_SECOND`]; `0` draws every `Act`), see [`ActionSampler`].
//!
//! `episode` counts the session's episodes in the order the dashboard first saw them (from 0);
//! `step` is the `Act` step; `generation` is the 0-based generation the episode rolled out
//! (for `generation/*`, the generation just completed). Rerun adds its own wall-clock `log_time`.
//! Component i is drawn at x = [`COMPONENT_SPACING`]·i.
//!
//! **SPD ellipsoids.** For an SPD matrix `A = V diag(λ) Vᵀ` (eigenvalues ascending,
//! [`SpdMatrix::eigen`]), the ellipsoid `{x : xᵀ A⁻¹ x ≤ 1}` has half-axes `√λᵢ` along the
//! eigenvectors `vᵢ`. It is logged with `half_sizes = (√λ₁, √λ₂, √λ₃)` and the rotation
//! `R = V` (columns = eigenvectors; the last column is negated when `det V = −1` so that R is a
//! proper rotation — an eigenvector's sign is free), as a quaternion from Shepperd's method
//! (S. W. Shepperd, "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978).
//! So `R diag(h²) Rᵀ = A`. SPD(2) lies in the x–y plane (the z half-size is
//! [`FLAT_HALF_SIZE`]); SPD(1) is a segment along x; SPD(d > 3) logs its eigenvalues as
//! `Scalars` at `action/<i>/eigenvalues` instead of a 3-D shape.
//!
//! **Orientations.** A unit quaternion `(w, x, y, z)` (scalar first, as everywhere in G-RL) is
//! logged as Rerun's `(x, y, z, w)`; the box has half-sizes [`BOX_HALF_SIZES`], so its long axis
//! shows where the body's x-axis points.

use grl_manifold::{ComponentPoint, Manifold, Spd, SpdMatrix, UnitQuat};
use grl_proto::v1 as pb;
use rerun::{RecordingStream, RecordingStreamBuilder};
use serde::Deserialize;
use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The Rerun application id of the server's recording.
pub const APPLICATION_ID: &str = "grl-server";
/// The viewer's default gRPC port (Rerun's own default).
pub const DEFAULT_PORT: u16 = 9876;
/// The default `connect` URL: a viewer on this machine.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";
/// Distance along x between the drawings of consecutive action components.
pub const COMPONENT_SPACING: f32 = 3.0;
/// The z half-size of an SPD(2) ellipse drawn in 3-D (and the y, z half-sizes of SPD(1)).
pub const FLAT_HALF_SIZE: f32 = 0.01;
/// Half-sizes of the box that shows an orientation (long along the body's x-axis).
pub const BOX_HALF_SIZES: [f32; 3] = [0.5, 0.25, 0.1];
/// Colour of the actions (RGBA).
pub const ACTION_COLOR: [u8; 4] = [255, 140, 0, 160];
/// Colour of the references (RGBA).
pub const REFERENCE_COLOR: [u8; 4] = [40, 200, 90, 255];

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

/// What a session event was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionEvent {
    /// `CreateSession`.
    Created,
    /// Resumed from a checkpoint.
    Resumed,
    /// `CloseSession`.
    Closed,
}

/// What the engine hands the dashboard.
#[derive(Debug, Clone)]
pub enum Event {
    /// A session was created, resumed or closed.
    Session {
        /// Which.
        event: SessionEvent,
        /// The session as it is then.
        info: Box<pb::SessionInfo>,
    },
    /// A successful `Act`.
    Act {
        /// The session.
        session_id: String,
        /// The request's reference (empty when none was given).
        reference: Vec<pb::ManifoldPoint>,
        /// The response (episode id, step, generation, the manifold action).
        response: pb::ActResponse,
    },
    /// A successful `ReportReturn`.
    Return {
        /// The session.
        session_id: String,
        /// The episode that ended.
        episode_id: String,
        /// The generation it rolled out.
        generation: u64,
        /// Its return (`episode_return`, or the sum of `rewards`).
        episode_return: f64,
    },
    /// A generation completed and the learner updated.
    Learner(Box<pb::LearnerUpdate>),
}

/// What the dashboard did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DashboardStats {
    /// Events accepted into the queue.
    pub queued: u64,
    /// Events dropped because the queue was full (or the dashboard finished).
    pub dropped: u64,
    /// Events the logging thread has turned into Rerun data.
    pub logged: u64,
    /// `Act`s not drawn because of [`DashboardConfig::actions_per_second`].
    pub thinned: u64,
}

enum Command {
    Event(Event),
    Flush(SyncSender<()>),
}

#[derive(Default)]
struct Counters {
    queued: AtomicU64,
    dropped: AtomicU64,
    logged: AtomicU64,
    thinned: AtomicU64,
}

struct Inner {
    tx: Mutex<Option<SyncSender<Command>>>,
    /// A clone of `tx` for the hot path (no lock); `None` after finish.
    fast: std::sync::RwLock<Option<SyncSender<Command>>>,
    counters: Arc<Counters>,
    thread: Mutex<Option<JoinHandle<()>>>,
    sink: String,
    sampler: ActionSampler,
}

impl Drop for Inner {
    fn drop(&mut self) {
        self.close();
    }
}

impl Inner {
    fn close(&self) {
        self.fast.write().unwrap_or_else(PoisonError::into_inner).take();
        self.tx.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(t) = self.thread.lock().unwrap_or_else(PoisonError::into_inner).take() {
            let _ = t.join();
        }
    }
}

/// A cheap, cloneable handle on the dashboard; [`Dashboard::send`] never blocks.
///
/// When the last handle is dropped (or on [`Dashboard::finish`]) the logging thread logs what is
/// queued, flushes the sink and stops.
#[derive(Clone)]
pub struct Dashboard {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Dashboard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dashboard").field("sink", &self.inner.sink).field("stats", &self.stats()).finish()
    }
}

impl Dashboard {
    /// Starts the dashboard the configuration describes; `Ok(None)` when the sink is `off`.
    ///
    /// The recording stream is built on the logging thread (Rerun's gRPC client and server run
    /// their own runtimes), so this may be called from inside a tokio runtime.
    ///
    /// # Errors
    ///
    /// A bad configuration, or a sink Rerun cannot open ([`DashboardError::Rerun`]).
    pub fn start(config: &DashboardConfig) -> Result<Option<Dashboard>, DashboardError> {
        let sink = config.resolve()?;
        if sink == DashboardSink::Off {
            return Ok(None);
        }
        let sampler = ActionSampler::new(config.actions_per_second)?;
        let memory_limit = config.memory_limit_mb.saturating_mul(1024 * 1024);
        let name = sink.to_string();
        let (ready_tx, ready_rx) = mpsc::sync_channel::<Result<(), DashboardError>>(1);
        let build = move || -> Result<RecordingStream, DashboardError> {
            let b = RecordingStreamBuilder::new(APPLICATION_ID);
            let err =
                |e: &dyn std::fmt::Display| DashboardError::Rerun { sink: sink.to_string(), message: e.to_string() };
            match &sink {
                DashboardSink::Off => unreachable!("handled above"),
                DashboardSink::Spawn => b.spawn().map_err(|e| err(&e)),
                DashboardSink::Connect(url) => b.connect_grpc_opts(url.clone()).map_err(|e| err(&e)),
                DashboardSink::Serve(addr) => b
                    .serve_grpc_opts(
                        addr.ip().to_string(),
                        addr.port(),
                        rerun::ServerOptions {
                            memory_limit: rerun::MemoryLimit::from_bytes(memory_limit),
                            ..Default::default()
                        },
                    )
                    .map_err(|e| err(&e)),
                DashboardSink::Save(path) => {
                    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                        std::fs::create_dir_all(dir).map_err(|e| err(&e))?;
                    }
                    b.save(path).map_err(|e| err(&e))
                }
            }
        };
        let (tx, rx) = mpsc::sync_channel(config.queue);
        let counters = Arc::new(Counters::default());
        let thread_counters = Arc::clone(&counters);
        let thread = std::thread::Builder::new().name("grl-dashboard".into()).spawn(move || match build() {
            Ok(rec) => {
                let _ = ready_tx.send(Ok(()));
                run(&rec, &rx, &thread_counters);
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
            }
        })?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                let _ = thread.join();
                return Err(DashboardError::Rerun { sink: name, message: "the dashboard thread panicked".into() });
            }
        }
        tracing::info!(sink = %name, actions_per_second = config.actions_per_second, "dashboard started");
        Ok(Some(Dashboard::from_parts(tx, counters, thread, name, sampler)))
    }

    /// A dashboard that logs to a recording stream made by the caller (e.g.
    /// `RecordingStreamBuilder::new("grl-server").memory()` in tests), with room for `queue`
    /// waiting events, drawing every `Act` (see [`Dashboard::with_stream_thinned`]).
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadQueue`] for `queue = 0`, or the thread could not be started.
    pub fn with_stream(rec: RecordingStream, queue: usize) -> Result<Dashboard, DashboardError> {
        Dashboard::with_stream_thinned(rec, queue, 0.0)
    }

    /// As [`Dashboard::with_stream`], drawing at most `actions_per_second` `Act`s per session
    /// and second (`0`: every one).
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadQueue`], [`DashboardError::BadActionRate`], or the thread could not
    /// be started.
    pub fn with_stream_thinned(
        rec: RecordingStream,
        queue: usize,
        actions_per_second: f64,
    ) -> Result<Dashboard, DashboardError> {
        if queue == 0 {
            return Err(DashboardError::BadQueue);
        }
        let sampler = ActionSampler::new(actions_per_second)?;
        let (tx, rx) = mpsc::sync_channel(queue);
        let counters = Arc::new(Counters::default());
        let thread_counters = Arc::clone(&counters);
        let thread =
            std::thread::Builder::new().name("grl-dashboard".into()).spawn(move || run(&rec, &rx, &thread_counters))?;
        Ok(Dashboard::from_parts(tx, counters, thread, "stream".into(), sampler))
    }

    fn from_parts(
        tx: SyncSender<Command>,
        counters: Arc<Counters>,
        thread: JoinHandle<()>,
        sink: String,
        sampler: ActionSampler,
    ) -> Dashboard {
        Dashboard {
            inner: Arc::new(Inner {
                fast: std::sync::RwLock::new(Some(tx.clone())),
                tx: Mutex::new(Some(tx)),
                counters,
                thread: Mutex::new(Some(thread)),
                sink,
                sampler,
            }),
        }
    }

    /// Whether this `Act` of `session_id` is to be drawn ([`DashboardConfig::actions_per_second`]);
    /// the engine asks before it builds the [`Event::Act`], so a thinned `Act` costs one lock.
    pub fn wants_action(&self, session_id: &str) -> bool {
        let drawn = self.inner.sampler.take(session_id, Instant::now());
        if !drawn {
            self.inner.counters.thinned.fetch_add(1, Ordering::Relaxed);
        }
        drawn
    }

    /// Queues an event for logging; never blocks. When the queue is full (or the dashboard has
    /// finished) the event is dropped and counted.
    pub fn send(&self, event: Event) {
        if let Event::Session { event: SessionEvent::Closed, info } = &event {
            self.inner.sampler.forget(&info.session_id);
        }
        let fast = self.inner.fast.read().unwrap_or_else(PoisonError::into_inner);
        let c = &self.inner.counters;
        let sent = match fast.as_ref() {
            Some(tx) => match tx.try_send(Command::Event(event)) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
            },
            None => false,
        };
        if sent {
            c.queued.fetch_add(1, Ordering::Relaxed);
        } else {
            let n = c.dropped.fetch_add(1, Ordering::Relaxed);
            if n.is_power_of_two() {
                tracing::warn!(dropped = n + 1, "dashboard queue full: events dropped (the RPC path never waits)");
            }
        }
    }

    /// Waits until every event queued so far is logged and the sink is flushed (for tests and
    /// checkpoints; not for the RPC path).
    pub fn flush(&self) {
        let tx = self.inner.tx.lock().unwrap_or_else(PoisonError::into_inner).clone();
        if let Some(tx) = tx {
            let (done_tx, done_rx) = mpsc::sync_channel(1);
            if tx.send(Command::Flush(done_tx)).is_ok() {
                let _ = done_rx.recv();
            }
        }
    }

    /// Logs what is queued, flushes the sink, stops the logging thread and returns the counts.
    /// Later events are dropped.
    pub fn finish(&self) -> DashboardStats {
        self.inner.close();
        self.stats()
    }

    /// The counts so far.
    #[must_use]
    pub fn stats(&self) -> DashboardStats {
        let c = &self.inner.counters;
        DashboardStats {
            queued: c.queued.load(Ordering::Relaxed),
            dropped: c.dropped.load(Ordering::Relaxed),
            logged: c.logged.load(Ordering::Relaxed),
            thinned: c.thinned.load(Ordering::Relaxed),
        }
    }
}

/// The default of [`DashboardConfig::actions_per_second`]: about a viewer's frame rate.
pub const DEFAULT_ACTIONS_PER_SECOND: f64 = 60.0;

/// Thins the drawn actions to at most `rate` per session and second: an `Act` is drawn when
/// none of its session was drawn in the last `1/rate` seconds (the first `Act` of a session
/// always is). Drawing every action of a 10 000 `Act`/s run would cost the logging thread more
/// CPU than the RPC path it watches (on 2 cores, 0.70 of the throughput) and show nothing a
/// viewer at 60 frames/s could not; on the `step` timeline the drawn actions of many episodes
/// still trace the whole trajectory.
#[derive(Debug)]
pub struct ActionSampler {
    /// `None`: every `Act` is drawn.
    min_interval: Option<Duration>,
    last_drawn: Mutex<HashMap<String, Instant>>,
}

impl ActionSampler {
    /// At most `rate` drawn `Act`s per session and second; `0` draws all.
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadActionRate`] for a negative, NaN or infinite rate.
    pub fn new(rate: f64) -> Result<ActionSampler, DashboardError> {
        if !rate.is_finite() || rate < 0.0 {
            return Err(DashboardError::BadActionRate(rate));
        }
        let min_interval = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate));
        Ok(ActionSampler { min_interval, last_drawn: Mutex::new(HashMap::new()) })
    }

    /// Whether an `Act` of `session_id` at `now` is drawn (and if so, remembers `now`).
    pub fn take(&self, session_id: &str, now: Instant) -> bool {
        let Some(min) = self.min_interval else { return true };
        let mut last = self.last_drawn.lock().unwrap_or_else(PoisonError::into_inner);
        match last.get_mut(session_id) {
            Some(t) if now.saturating_duration_since(*t) < min => false,
            Some(t) => {
                *t = now;
                true
            }
            None => {
                last.insert(session_id.to_string(), now);
                true
            }
        }
    }

    /// Forgets a closed session.
    pub fn forget(&self, session_id: &str) {
        self.last_drawn.lock().unwrap_or_else(PoisonError::into_inner).remove(session_id);
    }
}

// ---------------------------------------------------------------------------------------------
// The logging thread

fn run(rec: &RecordingStream, rx: &Receiver<Command>, counters: &Counters) {
    let mut logger = Logger { rec, sessions: HashMap::new() };
    while let Ok(cmd) = rx.recv() {
        match cmd {
            Command::Event(e) => {
                logger.log(e);
                counters.logged.fetch_add(1, Ordering::Relaxed);
            }
            Command::Flush(done) => {
                if let Err(e) = rec.flush_blocking() {
                    tracing::warn!("dashboard flush: {e}");
                }
                let _ = done.send(());
            }
        }
    }
    if let Err(e) = rec.flush_blocking() {
        tracing::warn!("dashboard final flush: {e}");
    }
}

/// Most running episodes remembered per session (abandoned ones are forgotten beyond it).
const MAX_TRACKED_EPISODES: usize = 65_536;

#[derive(Default)]
struct SessionView {
    /// Episode id → (episode index, generation).
    episodes: HashMap<String, (u64, u64)>,
    next_episode: u64,
    /// The index of the last episode whose return was logged.
    last_returned: Option<u64>,
}

impl SessionView {
    fn episode(&mut self, id: &str, generation: u64) -> (u64, u64) {
        if let Some(e) = self.episodes.get(id) {
            return *e;
        }
        if self.episodes.len() >= MAX_TRACKED_EPISODES {
            self.episodes.clear();
        }
        let e = (self.next_episode, generation);
        self.next_episode += 1;
        self.episodes.insert(id.to_string(), e);
        e
    }
}

struct Logger<'a> {
    rec: &'a RecordingStream,
    sessions: HashMap<String, SessionView>,
}

/// The entity path of a session's part: `sessions/<id>/<part>`.
#[must_use]
pub fn entity(session_id: &str, part: &str) -> String {
    format!("sessions/{session_id}/{part}")
}

impl Logger<'_> {
    fn warn(&self, what: &str, e: impl std::fmt::Display) {
        tracing::debug!("dashboard: cannot log {what}: {e}");
    }

    /// A text line at the times already set.
    fn text(&self, session_id: &str, level: &'static str, text: String) {
        let log = rerun::TextLog::new(text).with_level(level);
        if let Err(e) = self.rec.log(entity(session_id, "log"), &log) {
            self.warn("a text log", e);
        }
    }

    fn scalar(&self, path: String, value: f64) {
        if let Err(e) = self.rec.log(path, &rerun::Scalars::single(value)) {
            self.warn("a scalar", e);
        }
    }

    fn log(&mut self, event: Event) {
        match event {
            Event::Session { event, info } => self.session(event, &info),
            Event::Act { session_id, reference, response } => self.act(&session_id, &reference, &response),
            Event::Return { session_id, episode_id, generation, episode_return } => {
                let view = self.sessions.entry(session_id.clone()).or_default();
                let (episode, _) = view.episode(&episode_id, generation);
                view.episodes.remove(&episode_id);
                view.last_returned = Some(episode);
                self.rec.reset_time();
                self.rec.set_time_sequence("episode", to_i64(episode));
                self.rec.set_time_sequence("generation", to_i64(generation));
                self.scalar(entity(&session_id, "returns"), episode_return);
            }
            Event::Learner(u) => self.learner(&u),
        }
    }

    fn session(&mut self, event: SessionEvent, info: &pb::SessionInfo) {
        let id = &info.session_id;
        let what = match event {
            SessionEvent::Created => "created",
            SessionEvent::Resumed => "resumed",
            SessionEvent::Closed => "closed",
        };
        let status = info.status.unwrap_or_default();
        let spec = info.spec.clone().unwrap_or_default();
        let text = format!(
            "session {what}: name '{}', {} action values, {} policy parameters, generation {}, \
             {} evaluations, σ {:.6}, best {:.6}, mean {:.6}\nspec: {spec:?}",
            spec.name,
            info.action_dim,
            info.policy_params,
            status.generation,
            status.evaluations,
            status.sigma,
            status.best_return,
            status.mean_return
        );
        self.rec.reset_time();
        self.rec.set_time_sequence("generation", to_i64(status.generation));
        match event {
            SessionEvent::Created | SessionEvent::Resumed => {
                let view = self.sessions.entry(id.clone()).or_default();
                self.rec.set_time_sequence("episode", to_i64(view.next_episode));
            }
            SessionEvent::Closed => {
                if let Some(view) = self.sessions.remove(id) {
                    self.rec.set_time_sequence("episode", to_i64(view.next_episode));
                }
            }
        }
        self.text(id, "INFO", text);
    }

    fn learner(&mut self, u: &pb::LearnerUpdate) {
        let status = u.status.unwrap_or_default();
        let generation = status.generation.saturating_sub(1);
        let n = u.returns.len();
        let mean = if n == 0 { f64::NAN } else { u.returns.iter().sum::<f64>() / n as f64 };
        let best = u.returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        self.rec.reset_time();
        self.rec.set_time_sequence("generation", to_i64(generation));
        let id = &u.session_id;
        // Also on the `episode` timeline (at the episode that completed the generation), so a
        // viewer on `episode` shows the generation series and the log beside the returns.
        if let Some(episode) = self.sessions.get(id).and_then(|v| v.last_returned) {
            self.rec.set_time_sequence("episode", to_i64(episode));
        }
        self.scalar(entity(id, "generation/mean"), mean);
        self.scalar(entity(id, "generation/best"), best);
        self.scalar(entity(id, "generation/sigma"), status.sigma);
        self.text(
            id,
            "INFO",
            format!(
                "generation {generation} complete: {n} returns, mean {mean:.6}, best {best:.6}, σ {:.6}, \
                 {} evaluations, best ever {:.6}",
                status.sigma, status.evaluations, status.best_return
            ),
        );
    }

    fn act(&mut self, session_id: &str, reference: &[pb::ManifoldPoint], r: &pb::ActResponse) {
        let view = self.sessions.entry(session_id.to_string()).or_default();
        let (episode, generation) = view.episode(&r.episode_id, r.generation);
        self.rec.reset_time();
        self.rec.set_time_sequence("episode", to_i64(episode));
        self.rec.set_time_sequence("step", i64::from(r.step));
        self.rec.set_time_sequence("generation", to_i64(generation));
        let decode = |points: &[pb::ManifoldPoint]| -> Option<Vec<ComponentPoint>> {
            points.iter().map(|p| crate::convert::point_from_proto(p, "point").ok()).collect()
        };
        let Some(action) = decode(&r.action) else {
            self.warn("an action", "undecodable point");
            return;
        };
        let reference = if reference.is_empty() { None } else { decode(reference) };
        for (i, a) in action.iter().enumerate() {
            let at = [COMPONENT_SPACING * i as f32, 0.0, 0.0];
            self.point(&entity(session_id, &format!("action/{i}")), a, at, false);
            if let Some(target) = reference.as_ref().and_then(|r| r.get(i)) {
                self.point(&entity(session_id, &format!("reference/{i}")), target, at, true);
                if let Some(d) = tracking_error(a, target) {
                    self.scalar(entity(session_id, &format!("tracking_error/{i}")), d);
                }
            }
        }
    }

    /// Logs one component point at `path`, drawn around `at`.
    fn point(&self, path: &str, p: &ComponentPoint, at: [f32; 3], is_reference: bool) {
        let color = if is_reference { REFERENCE_COLOR } else { ACTION_COLOR };
        let fill = if is_reference { rerun::FillMode::MajorWireframe } else { rerun::FillMode::Solid };
        let result = match p {
            ComponentPoint::Quat(q) => {
                let t = rerun::Transform3D::from_translation_rotation(at, quaternion_to_rerun(q));
                let axes = rerun::TransformAxes3D::new(1.0);
                let boxes = rerun::Boxes3D::from_half_sizes([BOX_HALF_SIZES]).with_colors([color]).with_fill_mode(fill);
                self.rec.log(path.to_string(), &[&t as &dyn rerun::AsComponents, &axes, &boxes])
            }
            ComponentPoint::Spd(s) => match spd_ellipsoid(s) {
                Some(e) => {
                    let ell = rerun::Ellipsoids3D::from_centers_and_half_sizes([at], [e.half_sizes])
                        .with_quaternions([rerun::Quaternion::from_xyzw(e.quaternion_xyzw)])
                        .with_colors([color])
                        .with_fill_mode(fill);
                    self.rec.log(path.to_string(), &ell)
                }
                None => {
                    let (vals, _) = s.eigen();
                    self.rec.log(format!("{path}/eigenvalues"), &rerun::Scalars::new(vals))
                }
            },
            ComponentPoint::Vector(v) => {
                let s = v.as_slice();
                let c = |k: usize| s.get(k).copied().unwrap_or(0.0) as f32;
                let pt = [at[0] + c(0), at[1] + c(1), at[2] + c(2)];
                let radius = if is_reference { 0.06 } else { 0.04 };
                let pts = rerun::Points3D::new([pt]).with_colors([color]).with_radii([radius]);
                self.rec.log(path.to_string(), &pts)
            }
        };
        if let Err(e) = result {
            self.warn(path, e);
        }
    }
}

fn to_i64(x: u64) -> i64 {
    i64::try_from(x).unwrap_or(i64::MAX)
}

/// A unit quaternion `(w, x, y, z)` as Rerun's `(x, y, z, w)`.
#[must_use]
pub fn quaternion_to_rerun(q: &UnitQuat) -> rerun::Quaternion {
    let [w, x, y, z] = q.to_array();
    rerun::Quaternion::from_xyzw([x as f32, y as f32, z as f32, w as f32])
}

/// The geodesic distance between an action and its reference, when both are of the same kind:
/// S³ antipodal-aware angle, SPD affine-invariant distance, Rⁿ Euclidean distance.
#[must_use]
pub fn tracking_error(action: &ComponentPoint, reference: &ComponentPoint) -> Option<f64> {
    match (action, reference) {
        (ComponentPoint::Quat(a), ComponentPoint::Quat(r)) => Some(a.antipodal_dist(r)),
        (ComponentPoint::Spd(a), ComponentPoint::Spd(r)) if a.d() == r.d() => Some(Spd::new(a.d()).dist(a, r)),
        (ComponentPoint::Vector(a), ComponentPoint::Vector(r)) if a.len() == r.len() => Some((a - r).norm()),
        _ => None,
    }
}

/// How an SPD(d ≤ 3) matrix is drawn: an ellipsoid with these half-sizes, rotated by this
/// quaternion (Rerun's `x, y, z, w` order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipsoidPose {
    /// `√λᵢ` for the eigenvalues in ascending order (padded with [`FLAT_HALF_SIZE`] for d < 3).
    pub half_sizes: [f32; 3],
    /// The rotation whose columns are the eigenvectors (det +1), as `(x, y, z, w)`.
    pub quaternion_xyzw: [f32; 4],
    /// The same rotation as a matrix, row-major, in f64.
    pub rotation: [[f64; 3]; 3],
}

/// The ellipsoid of an SPD(d) matrix for d ≤ 3 (see the module doc), `None` for d > 3.
#[must_use]
pub fn spd_ellipsoid(s: &SpdMatrix) -> Option<EllipsoidPose> {
    let d = s.d();
    if d > 3 {
        return None;
    }
    let (vals, vecs) = s.eigen();
    let mut r = [[0.0_f64; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = if i < d && j < d {
                vecs[(i, j)]
            } else if i == j {
                1.0
            } else {
                0.0
            };
        }
    }
    if det3(&r) < 0.0 {
        // Flip the last eigenvector of the block (its sign is arbitrary).
        for row in r.iter_mut().take(d) {
            row[d - 1] = -row[d - 1];
        }
    }
    let mut half_sizes = [FLAT_HALF_SIZE; 3];
    for (h, v) in half_sizes.iter_mut().zip(&vals) {
        *h = v.max(0.0).sqrt() as f32;
    }
    let [w, x, y, z] = rotation_to_quaternion(&r);
    Some(EllipsoidPose { half_sizes, quaternion_xyzw: [x as f32, y as f32, z as f32, w as f32], rotation: r })
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The unit quaternion `(w, x, y, z)` of a proper rotation matrix (Shepperd's method: take the
/// largest of `1 + tr R` and `1 + 2Rᵢᵢ − tr R` under the square root, so nothing cancels), with
/// `w ≥ 0`.
#[must_use]
pub fn rotation_to_quaternion(m: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let cands = [1.0 + tr, 1.0 + 2.0 * m[0][0] - tr, 1.0 + 2.0 * m[1][1] - tr, 1.0 + 2.0 * m[2][2] - tr];
    let k = (0..4).max_by(|&a, &b| cands[a].total_cmp(&cands[b])).unwrap_or(0);
    let s = cands[k].max(0.0).sqrt() * 2.0; // 4·|q_k|
    let q = match k {
        0 => [s / 4.0, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s],
        1 => [(m[2][1] - m[1][2]) / s, s / 4.0, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s],
        2 => [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, s / 4.0, (m[1][2] + m[2][1]) / s],
        _ => [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, s / 4.0],
    };
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|x| sign * x / n)
}

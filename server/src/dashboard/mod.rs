//! The live dashboard: what the server does, streamed to the [Rerun](https://rerun.io) viewer
//! (docs/dashboard.md).
//!
//! A [`Dashboard`] owns one Rerun recording stream and one logging thread. It observes the
//! engine ([`EngineObserver`]) and turns what it sees into [`Event`]s (session
//! created/resumed/closed, every successful `Act` that is drawn — with the typed points the engine
//! computed, never decoded again — every returned episode, every learner update), queued with
//! [`Dashboard::send`], which is a `try_send` on a bounded channel:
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
//! [`grl_manifold::SpdMatrix::principal_axes`]), the ellipsoid `{x : xᵀ A⁻¹ x ≤ 1}` has half-axes `√λᵢ` along the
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

mod config;
mod logger;
mod sampler;

pub use config::{DashboardConfig, DashboardError, DashboardSink};
pub use logger::{EllipsoidPose, entity, quaternion_to_rerun, spd_ellipsoid};
pub use sampler::{ActionSampler, DEFAULT_ACTIONS_PER_SECOND};

use logger::run;

use crate::observer::{ActObservation, EngineObserver, ReturnObservation, SessionChange};
use grl_manifold::ComponentPoint;
use grl_proto::v1 as pb;
use rerun::{RecordingStream, RecordingStreamBuilder};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Instant;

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

/// One drawn `Act`: where it belongs and its typed points.
#[derive(Debug, Clone)]
pub struct ActDrawing {
    /// The session.
    pub session_id: String,
    /// The episode.
    pub episode_id: String,
    /// The step within the episode.
    pub step: u32,
    /// The generation the episode rolls out.
    pub generation: u64,
    /// The manifold action, one point per component.
    pub action: Vec<ComponentPoint>,
    /// The client's reference for this step, if it sent one.
    pub reference: Option<Vec<ComponentPoint>>,
}

/// What the engine hands the dashboard.
#[derive(Debug, Clone)]
pub enum Event {
    /// A session was created, resumed or closed.
    Session {
        /// Which.
        event: SessionChange,
        /// The session as it is then.
        info: Box<pb::SessionInfo>,
    },
    /// A successful `Act` that is to be drawn.
    Act(Box<ActDrawing>),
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
    /// asked before the [`Event::Act`] is built, so a thinned `Act` costs one lock.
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
        if let Event::Session { event: SessionChange::Closed, info } = &event {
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

impl EngineObserver for Dashboard {
    fn session(&self, change: SessionChange, info: &pb::SessionInfo, _time_unix_ns: u64) {
        self.send(Event::Session { event: change, info: Box::new(info.clone()) });
    }

    fn act(&self, act: &ActObservation<'_>) {
        let Ok(acted) = &act.outcome else { return };
        // A repeated step (no new action) was drawn the first time.
        let Some(action) = acted.action else { return };
        if self.wants_action(&act.request.session_id) {
            self.send(Event::Act(Box::new(ActDrawing {
                session_id: act.request.session_id.clone(),
                episode_id: acted.response.episode_id.clone(),
                step: acted.response.step,
                generation: acted.response.generation,
                action: action.to_vec(),
                reference: acted.reference.map(<[ComponentPoint]>::to_vec),
            })));
        }
    }

    fn report_return(&self, ret: &ReturnObservation<'_>) {
        if let Ok(r) = &ret.outcome {
            self.send(Event::Return {
                session_id: ret.request.session_id.clone(),
                episode_id: ret.request.episode_id.clone(),
                generation: r.generation,
                episode_return: r.episode_return,
            });
        }
    }

    fn learner_update(&self, update: &pb::LearnerUpdate) {
        self.send(Event::Learner(Box::new(update.clone())));
    }
}

//! The dashboard handle: the bounded queue, the logging thread it feeds, and the observer
//! implementation that turns engine events into dashboard events.

use super::logger::run;
use super::*;
use crate::observer::{ActObservation, ClientSteps, EngineObserver, Refused, ReturnObservation, SessionChange};
use grl_manifold::ComponentPoint;
use grl_proto::v1 as pb;
use rerun::{RecordingStream, RecordingStreamBuilder};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Instant;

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
    /// The state the client sent (state features / state bases), empty when none; a part that
    /// does not convert is left out.
    pub state: Vec<ComponentPoint>,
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

pub(super) enum Command {
    Event(Event),
    Flush(SyncSender<()>),
}

#[derive(Default)]
pub(super) struct Counters {
    pub(super) queued: AtomicU64,
    pub(super) dropped: AtomicU64,
    pub(super) logged: AtomicU64,
    pub(super) thinned: AtomicU64,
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
                state: act
                    .request
                    .state
                    .iter()
                    .filter_map(|p| grl_proto::convert::point_from_proto(p, "state").ok())
                    .collect(),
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

    /// Drawn exactly as the `Act`s and `ReportReturn`s they stand for (thinned the same way);
    /// never refused (the dashboard drops what it cannot draw, as for `Act`).
    fn client_steps(&self, batch: &ClientSteps<'_>) -> Result<(), Refused> {
        for (st, checked) in batch.request.steps.iter().zip(batch.steps) {
            if self.wants_action(batch.session_id) {
                self.send(Event::Act(Box::new(ActDrawing {
                    session_id: batch.session_id.to_string(),
                    episode_id: st.episode_id.clone(),
                    step: st.step,
                    generation: batch.generation,
                    action: checked.action.clone(),
                    reference: checked.reference.clone(),
                    state: st
                        .state
                        .iter()
                        .filter_map(|p| grl_proto::convert::point_from_proto(p, "state").ok())
                        .collect(),
                })));
            }
        }
        for (r, (_, episode_return)) in batch.request.returns.iter().zip(batch.returns) {
            self.send(Event::Return {
                session_id: batch.session_id.to_string(),
                episode_id: r.episode_id.clone(),
                generation: batch.generation,
                episode_return: *episode_return,
            });
        }
        Ok(())
    }
}

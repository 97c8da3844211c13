//! The operator's metrics: a `/metrics` endpoint in the Prometheus text format (version 0.0.4),
//! off unless `[metrics] listen` (`--metrics ADDR`) is set. Every metric, its labels and
//! example alert rules are listed in `docs/operations.md` ("Metrics").
//!
//! # What is measured where
//!
//! - **RPCs** ([`RpcMetrics`]): each transport counts every call it answers, by transport, RPC
//!   and status code, with its latency (from the call's arrival to its answer: authorization,
//!   the pool's queue and the engine's work). On gRPC the adapter counts the calls it answers,
//!   and the body guard and the status-code rewrite the calls refused before it (so each call is
//!   counted once); on Zenoh every reply is counted where it is sent. An update is three relaxed atomic
//!   additions into fixed arrays — no lock, no allocation, no hashing — so the hot path pays
//!   nothing else; series that never saw a call are not exported.
//! - **Everything else** is read when scraped ([`ServerCollector`]): the engine's sessions
//!   (generation, returns, open episodes; [`crate::engine::Engine::stats`]), the pool's queue,
//!   the recorder's queue, the journal's and the last checkpoint's lag, the health and the
//!   failover claim. Nothing is kept per session between scrapes, so a session's series are gone
//!   from the next scrape once it is closed or expired, and their number is bounded by
//!   `limits.max_sessions`.
//!
//! The exposition is written by the Prometheus project's Rust client (`prometheus-client`,
//! its `prometheus_text` encoder: escaping, float formats, histogram buckets), from the values
//! above; its own metric types are not used, because its histogram takes a lock per
//! observation.
//!
//! The HTTP side is [`http`]: a small HTTP/1.1 responder over tokio with a bounded request, time
//! limits and a bounded number of connections; a scrape's encoding runs on tokio's blocking pool,
//! never on an async thread.

pub mod http;

use crate::engine::{Engine, EngineStats};
use crate::pool::ServicePool;
use crate::record::Recorder;
use grl_proto::StatusCode;
use grl_proto::keys::Op;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

/// The content type of the exposition (the Prometheus text format, version 0.0.4).
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The `[metrics]` table: where the endpoint listens (absent: no endpoint).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// The address of the HTTP endpoint serving `/metrics` (`--metrics ADDR`); port 0 picks a
    /// free port. `None` (the default): no endpoint, and the transports count nothing.
    pub listen: Option<SocketAddr>,
}

/// The transport a call came over (the `transport` label).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// gRPC (tonic).
    Grpc,
    /// Zenoh queryables.
    Zenoh,
}

impl Transport {
    const ALL: [Transport; 2] = [Transport::Grpc, Transport::Zenoh];

    /// The label value: `grpc` or `zenoh`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Transport::Grpc => "grpc",
            Transport::Zenoh => "zenoh",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// The upper bounds of the latency histogram's buckets, in seconds (from 50 µs, an `Echo` on
/// loopback, to 10 s, a long learner update or a checkpoint); `+Inf` is implicit.
pub const LATENCY_BUCKETS: [f64; 16] =
    [0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0];

/// The slots of the RPC label: every operation, and one for a Zenoh key that names none.
const RPCS: usize = Op::ALL.len() + 1;
/// gRPC's status codes, 0 ..= 16.
const CODES: usize = 17;

/// One (transport, RPC, code) series: the calls per latency bucket (the last one is `+Inf`) and
/// their summed latency.
struct Series {
    buckets: [AtomicU64; LATENCY_BUCKETS.len() + 1],
    sum_ns: AtomicU64,
}

impl Series {
    fn new() -> Series {
        Series { buckets: std::array::from_fn(|_| AtomicU64::new(0)), sum_ns: AtomicU64::new(0) }
    }
}

/// The per-RPC counters and latency histograms (see the module docs). Shared by the transports
/// of a server (`crate::transport::Served::metrics`).
pub struct RpcMetrics {
    /// Indexed `[transport][rpc][code]`, flattened.
    series: Vec<Series>,
}

impl std::fmt::Debug for RpcMetrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RpcMetrics").field("calls", &self.total()).finish()
    }
}

impl Default for RpcMetrics {
    fn default() -> Self {
        RpcMetrics::new()
    }
}

fn rpc_index(op: Option<Op>) -> usize {
    op.and_then(|op| Op::ALL.iter().position(|o| *o == op)).unwrap_or(Op::ALL.len())
}

fn rpc_name(index: usize) -> &'static str {
    Op::ALL.get(index).map_or("unknown", |op| op.grpc_name())
}

impl RpcMetrics {
    /// No call counted yet.
    #[must_use]
    pub fn new() -> RpcMetrics {
        RpcMetrics { series: (0..Transport::ALL.len() * RPCS * CODES).map(|_| Series::new()).collect() }
    }

    fn at(&self, transport: Transport, rpc: usize, code: usize) -> &Series {
        &self.series[(transport.index() * RPCS + rpc) * CODES + code]
    }

    /// Counts one call of `op` (`None`: a Zenoh key that names no operation) over `transport`
    /// that ended with `code` after `elapsed`.
    pub fn observe(&self, transport: Transport, op: Option<Op>, code: StatusCode, elapsed: Duration) {
        let code = (code.number() as usize).min(CODES - 1);
        let series = self.at(transport, rpc_index(op), code);
        let secs = elapsed.as_secs_f64();
        let bucket = LATENCY_BUCKETS.iter().position(|&le| secs <= le).unwrap_or(LATENCY_BUCKETS.len());
        series.buckets[bucket].fetch_add(1, Ordering::Relaxed);
        let ns = u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX);
        series.sum_ns.fetch_add(ns, Ordering::Relaxed);
    }

    /// Every call counted so far.
    #[must_use]
    pub fn total(&self) -> u64 {
        self.series.iter().flat_map(|s| s.buckets.iter()).map(|b| b.load(Ordering::Relaxed)).sum()
    }

    /// The calls counted for (`transport`, `op`, `code`).
    #[must_use]
    pub fn count(&self, transport: Transport, op: Option<Op>, code: StatusCode) -> u64 {
        let code = (code.number() as usize).min(CODES - 1);
        self.at(transport, rpc_index(op), code).buckets.iter().map(|b| b.load(Ordering::Relaxed)).sum()
    }

    /// Every series with at least one call: its labels, per-bucket counts, count and sum (s).
    fn snapshot(&self) -> Vec<RpcSeries> {
        let mut out = Vec::new();
        for transport in Transport::ALL {
            for rpc in 0..RPCS {
                for code in 0..CODES {
                    let s = self.at(transport, rpc, code);
                    let buckets: Vec<u64> = s.buckets.iter().map(|b| b.load(Ordering::Relaxed)).collect();
                    let count: u64 = buckets.iter().sum();
                    if count == 0 {
                        continue;
                    }
                    let code = StatusCode::from_number(code as u32).name();
                    let sum = s.sum_ns.load(Ordering::Relaxed) as f64 / 1e9;
                    out.push(RpcSeries { transport: transport.name(), rpc: rpc_name(rpc), code, buckets, count, sum });
                }
            }
        }
        out
    }
}

struct RpcSeries {
    transport: &'static str,
    rpc: &'static str,
    code: &'static str,
    buckets: Vec<u64>,
    count: u64,
    sum: f64,
}

impl RpcSeries {
    fn labels(&self) -> [(&'static str, &'static str); 3] {
        [("transport", self.transport), ("rpc", self.rpc), ("code", self.code)]
    }
}

/// What a scrape reads besides the RPC counters: the engine, the pool, the recorder.
#[derive(Clone)]
pub struct Sources {
    /// The per-RPC counters the transports update.
    pub rpc: Arc<RpcMetrics>,
    /// The engine.
    pub engine: Arc<Engine>,
    /// The service pool the transports run calls on.
    pub pool: Arc<ServicePool>,
    /// The recorder, when recording.
    pub recorder: Option<Recorder>,
}

/// The [`Collector`] that encodes every metric of the server at each scrape (see the module
/// docs). Its `encode` locks each session briefly ([`Engine::stats`]): call it off the async
/// threads. Before the engine exists (a standby waiting for its primary, a server still
/// starting) it says only that: `grl_health_serving 0` and, for a standby,
/// `grl_failover_standby{of} 1`.
pub struct ServerCollector {
    /// Set once the engine exists.
    sources: Arc<OnceLock<Sources>>,
    /// The primary this server stands by for (`[failover] standby_for`).
    standby_for: Option<String>,
    /// Whether that primary's token is seen, while standing by.
    primary_alive: Arc<AtomicBool>,
}

impl std::fmt::Debug for ServerCollector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerCollector").finish_non_exhaustive()
    }
}

/// The registry of a server's metrics: one [`ServerCollector`] over `sources`.
#[must_use]
pub fn registry(sources: Sources) -> Registry {
    collector_registry(ServerCollector {
        sources: Arc::new(OnceLock::from(sources)),
        standby_for: None,
        primary_alive: Arc::default(),
    })
}

fn collector_registry(collector: ServerCollector) -> Registry {
    let mut registry = Registry::default();
    registry.register_collector(Box::new(collector));
    registry
}

/// A running `/metrics` endpoint. It listens from the start of the server's start-up, before the
/// engine exists — so a standby of a failover group shows that it stands by while it waits — and
/// serves the engine's metrics once [`Endpoint::attach`] hands them over. Dropping it stops it.
pub struct Endpoint {
    addr: SocketAddr,
    rpc: Arc<RpcMetrics>,
    sources: Arc<OnceLock<Sources>>,
    primary_alive: Arc<AtomicBool>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl std::fmt::Debug for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Endpoint").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl Endpoint {
    /// Binds `addr` and serves (see [`http`]); `standby_for`: the primary this server stands by
    /// for, if it does.
    ///
    /// # Errors
    ///
    /// [`http::MetricsError::Bind`] when the address cannot be bound.
    pub async fn start(addr: SocketAddr, standby_for: Option<String>) -> Result<Endpoint, http::MetricsError> {
        let listener = http::bind(addr).await?;
        let addr = listener.local_addr().map_err(|source| http::MetricsError::Bind { addr, source })?;
        let (rpc, sources) = (Arc::new(RpcMetrics::new()), Arc::new(OnceLock::new()));
        let primary_alive = Arc::new(AtomicBool::new(false));
        let collector =
            ServerCollector { sources: Arc::clone(&sources), standby_for, primary_alive: Arc::clone(&primary_alive) };
        let registry = Arc::new(collector_registry(collector));
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(http::serve(listener, registry, async move {
            let _ = stopped.await;
        }));
        Ok(Endpoint { addr, rpc, sources, primary_alive, stop: Some(stop), task: Some(task) })
    }

    /// The bound address (the real port when port 0 was asked for).
    #[must_use]
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The RPC counters the transports update.
    #[must_use]
    pub fn rpc(&self) -> Arc<RpcMetrics> {
        Arc::clone(&self.rpc)
    }

    /// What a standby sets while it sees its primary's token (`grl_failover_primary_alive`).
    #[must_use]
    pub fn primary_alive(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.primary_alive)
    }

    /// Serves the metrics of this engine, pool and recorder from now on (the first call counts).
    pub fn attach(&self, engine: Arc<Engine>, pool: Arc<ServicePool>, recorder: Option<Recorder>) {
        let _ = self.sources.set(Sources { rpc: Arc::clone(&self.rpc), engine, pool, recorder });
    }

    /// Stops accepting and waits for the accept loop to end.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            let _ = task.await;
        }
    }
}

impl Drop for Endpoint {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

/// The exposition of `registry` now (Prometheus text format 0.0.4; [`CONTENT_TYPE`]).
///
/// # Errors
///
/// Only when the encoder fails to format (it writes into a `String`, which cannot fail).
pub fn render(registry: &Registry) -> Result<String, std::fmt::Error> {
    let mut text = String::with_capacity(16 * 1024);
    prometheus_client::encoding::prometheus_text::encode(&mut text, registry)?;
    Ok(text)
}

type Fmt = Result<(), std::fmt::Error>;

/// A gauge without labels.
fn gauge<N: prometheus_client::encoding::EncodeGaugeValue>(
    e: &mut DescriptorEncoder<'_>,
    name: &str,
    help: &str,
    value: N,
) -> Fmt {
    let g = ConstGauge::new(value);
    g.encode(e.encode_descriptor(name, help, None, g.metric_type())?)
}

/// A gauge with one series of labels `labels`.
fn labelled_gauge(e: &mut DescriptorEncoder<'_>, name: &str, help: &str, labels: &[(&str, &str)], value: i64) -> Fmt {
    let mut m = e.encode_descriptor(name, help, None, MetricType::Gauge)?;
    ConstGauge::new(value).encode(m.encode_family(&labels)?)
}

/// A counter without labels (the encoder appends `_total`).
fn counter(e: &mut DescriptorEncoder<'_>, name: &str, help: &str, value: u64) -> Fmt {
    let c = ConstCounter::new(value);
    c.encode(e.encode_descriptor(name, help, None, c.metric_type())?)
}

/// One gauge per session, labelled `session`.
fn per_session<N: prometheus_client::encoding::EncodeGaugeValue>(
    e: &mut DescriptorEncoder<'_>,
    stats: &EngineStats,
    name: &str,
    help: &str,
    value: impl Fn(&crate::engine::SessionStats) -> N,
) -> Fmt {
    if stats.sessions.is_empty() {
        return Ok(());
    }
    let mut m = e.encode_descriptor(name, help, None, MetricType::Gauge)?;
    for s in &stats.sessions {
        let labels = [("session", s.id.as_str())];
        ConstGauge::new(value(s)).encode(m.encode_family(&labels)?)?;
    }
    Ok(())
}

/// `grl_failover_standby{of}` of a standby: 1 while it waits, 0 once it serves.
fn standby(e: &mut DescriptorEncoder<'_>, of: Option<&str>, waiting: bool) -> Fmt {
    let Some(of) = of else { return Ok(()) };
    let help = "1 while this standby waits for its primary (it serves nothing), 0 once it took over";
    labelled_gauge(e, "grl_failover_standby", help, &[("of", of)], i64::from(waiting))
}

impl Collector for ServerCollector {
    fn encode(&self, mut e: DescriptorEncoder<'_>) -> Result<(), std::fmt::Error> {
        let Some(Sources { rpc, engine, pool, recorder }) = self.sources.get() else {
            standby(&mut e, self.standby_for.as_deref(), true)?;
            if let Some(of) = self.standby_for.as_deref() {
                let help = "1 while this standby sees its primary's liveliness token, else 0";
                let alive = i64::from(self.primary_alive.load(Ordering::Relaxed));
                labelled_gauge(&mut e, "grl_failover_primary_alive", help, &[("of", of)], alive)?;
            }
            return gauge(
                &mut e,
                "grl_health_serving",
                "1 while the engine serves (grpc.health.v1 SERVING), else 0",
                0,
            );
        };
        standby(&mut e, self.standby_for.as_deref(), false)?;
        encode_rpcs(&mut e, rpc)?;
        let stats = engine.stats();
        encode_sessions(&mut e, &stats)?;
        encode_durability(&mut e, &stats)?;
        let p = pool.stats();
        gauge(
            &mut e,
            "grl_pool_calls_admitted",
            "Service calls admitted to the pool now (waiting or running)",
            p.admitted,
        )?;
        gauge(
            &mut e,
            "grl_pool_calls_limit",
            "Service calls the pool admits at once (pool.max_queued_calls)",
            pool.max_queued(),
        )?;
        gauge(&mut e, "grl_pool_session_lanes", "Sessions with a call in the pool now", p.lanes)?;
        counter(&mut e, "grl_pool_calls_refused", "Service calls refused because the pool was full", p.refused as u64)?;
        if let Some(r) = recorder {
            let q = r.queue();
            gauge(&mut e, "grl_recorder_queue_bytes", "Recorded bytes waiting for the disk", q.queued_bytes)?;
            gauge(
                &mut e,
                "grl_recorder_queue_limit_bytes",
                "Most recorded bytes that may wait (recording.max_queue_mib)",
                q.max_queue_bytes,
            )?;
            counter(
                &mut e,
                "grl_recorder_messages_written",
                "Recorded messages written to complete chunks",
                q.messages,
            )?;
            counter(
                &mut e,
                "grl_recorder_messages_dropped",
                "Recorded messages lost (full queue, I/O errors)",
                q.dropped,
            )?;
        }
        Ok(())
    }
}

fn encode_rpcs(e: &mut DescriptorEncoder<'_>, rpc: &RpcMetrics) -> Fmt {
    let series = rpc.snapshot();
    if series.is_empty() {
        return Ok(());
    }
    {
        let mut m = e.encode_descriptor(
            "grl_rpc_handled",
            "RPCs answered, by transport, RPC and status code",
            None,
            MetricType::Counter,
        )?;
        for s in &series {
            ConstCounter::new(s.count).encode(m.encode_family(&s.labels())?)?;
        }
    }
    let mut m = e.encode_descriptor(
        "grl_rpc_duration_seconds",
        "RPC latency from arrival at the transport to the answer, by transport, RPC and status code",
        None,
        MetricType::Histogram,
    )?;
    for s in &series {
        let buckets: Vec<(f64, u64)> =
            LATENCY_BUCKETS.iter().copied().chain([f64::INFINITY]).zip(s.buckets.iter().copied()).collect();
        m.encode_family(&s.labels())?
            .encode_histogram::<prometheus_client::encoding::NoLabelSet>(s.sum, s.count, &buckets, None)?;
    }
    Ok(())
}

fn encode_sessions(e: &mut DescriptorEncoder<'_>, stats: &EngineStats) -> Fmt {
    gauge(e, "grl_sessions", "Sessions held now", stats.sessions.len())?;
    gauge(e, "grl_sessions_limit", "Most sessions the server holds (limits.max_sessions)", stats.max_sessions)?;
    let open: usize = stats.sessions.iter().map(|s| s.open_episodes).sum();
    gauge(e, "grl_open_episodes", "Episodes open now, in all sessions", open)?;
    counter(
        e,
        "grl_episode_leases_expired",
        "Episodes whose lease expired (their candidates were handed out again)",
        stats.leases_expired,
    )?;
    if !stats.sessions.is_empty() {
        let mut m =
            e.encode_descriptor("grl_session", "One per session: its name and learner", None, MetricType::Info)?;
        for s in &stats.sessions {
            m.encode_info(&[("session", s.id.as_str()), ("name", s.name.as_str()), ("learner", s.learner)])?;
        }
    }
    per_session(e, stats, "grl_session_generation", "Completed learner generations of the session", |s| s.generation)?;
    per_session(e, stats, "grl_session_evaluations", "Returns the session's learner has been told", |s| s.evaluations)?;
    per_session(e, stats, "grl_session_best_return", "Best return the session ever received (-Inf before any)", |s| {
        s.best_return
    })?;
    per_session(
        e,
        stats,
        "grl_session_mean_return",
        "Mean return of the session's last completed generation (NaN before the first)",
        |s| s.mean_return,
    )?;
    per_session(
        e,
        stats,
        "grl_session_sigma",
        "The session's learner step size (CMA-ES sigma, PoWER RMS exploration; 0 external)",
        |s| s.sigma,
    )?;
    per_session(
        e,
        stats,
        "grl_session_generation_size",
        "Candidates of the session's current generation (0 external)",
        |s| s.generation_size,
    )?;
    per_session(
        e,
        stats,
        "grl_session_pending_candidates",
        "Candidates of the session's current generation without a return",
        |s| s.pending,
    )?;
    per_session(e, stats, "grl_session_open_episodes", "Episodes open now in the session", |s| s.open_episodes)?;
    if !stats.sessions.is_empty() {
        let mut m = e.encode_descriptor(
            "grl_session_episodes_started",
            "Episodes ever started in the session",
            None,
            MetricType::Counter,
        )?;
        for s in &stats.sessions {
            ConstCounter::new(s.episodes_started).encode(m.encode_family(&[("session", s.id.as_str())])?)?;
        }
    }
    Ok(())
}

fn encode_durability(e: &mut DescriptorEncoder<'_>, stats: &EngineStats) -> Fmt {
    if let Some(j) = stats.journal {
        gauge(e, "grl_journal_seq", "The last return-journal sequence number written", j.seq)?;
        let durable = j.synced_seq.max(j.checkpointed_seq);
        gauge(
            e,
            "grl_journal_unsynced_records",
            "Journal records written but not fsynced yet (a power loss may lose them)",
            j.seq.saturating_sub(durable),
        )?;
        gauge(
            e,
            "grl_checkpoint_lag_records",
            "Journal records after the newest checkpoint (what a resume replays)",
            j.seq.saturating_sub(j.checkpointed_seq),
        )?;
        let last = stats.checkpoints.last_success_unix_ms.map_or(0.0, |ms| ms as f64 / 1000.0);
        gauge(
            e,
            "grl_checkpoint_last_success_timestamp_seconds",
            "Unix time of this run's last successful checkpoint (0: none yet)",
            last,
        )?;
        counter(e, "grl_checkpoint_failures", "Checkpoint writes that failed in this run", stats.checkpoints.failures)?;
    }
    let h = &stats.health;
    gauge(
        e,
        "grl_health_serving",
        "1 while the engine serves (grpc.health.v1 SERVING), else 0",
        i64::from(h.is_serving()),
    )?;
    {
        let mut m = e.encode_descriptor(
            "grl_health_failing",
            "1 while this duty fails and keeps the engine NOT_SERVING",
            None,
            MetricType::Gauge,
        )?;
        for (duty, failing) in [
            ("checkpoint", h.checkpoint.is_some()),
            ("journal", h.journal.is_some()),
            ("recording", h.recording.is_some()),
            ("fenced", h.fenced.is_some()),
        ] {
            ConstGauge::new(i64::from(failing)).encode(m.encode_family(&[("duty", duty)])?)?;
        }
    }
    if let Some(f) = &stats.fence {
        gauge(
            e,
            "grl_failover_fenced",
            "1 once another server took this server's sessions over (it serves nothing), else 0",
            i64::from(f.fenced),
        )?;
        let help = "The epoch of the failover claim this server serves under";
        let epoch = i64::try_from(f.epoch).unwrap_or(i64::MAX);
        labelled_gauge(e, "grl_failover_epoch", help, &[("owner", f.owner.as_str())], epoch)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_call_lands_in_one_bucket_and_only_counted_series_are_exported() {
        let m = RpcMetrics::new();
        assert!(m.snapshot().is_empty());
        m.observe(Transport::Grpc, Some(Op::Act), StatusCode::Ok, Duration::from_micros(30));
        m.observe(Transport::Grpc, Some(Op::Act), StatusCode::Ok, Duration::from_millis(3));
        m.observe(Transport::Zenoh, None, StatusCode::InvalidArgument, Duration::from_secs(60));
        assert_eq!(m.count(Transport::Grpc, Some(Op::Act), StatusCode::Ok), 2);
        assert_eq!(m.count(Transport::Zenoh, Some(Op::Act), StatusCode::Ok), 0);
        assert_eq!(m.total(), 3);
        let s = m.snapshot();
        assert_eq!(s.len(), 2);
        let act = s.iter().find(|s| s.rpc == "Act").unwrap();
        assert_eq!((act.transport, act.code, act.count), ("grpc", "OK", 2));
        assert_eq!(act.buckets[0], 1, "30 µs is in the first bucket (≤ 50 µs)");
        assert_eq!(act.buckets[LATENCY_BUCKETS.iter().position(|&b| b == 0.005).unwrap()], 1, "3 ms in ≤ 5 ms");
        assert!((act.sum - 0.00303).abs() < 1e-12, "{}", act.sum);
        let unknown = s.iter().find(|s| s.rpc == "unknown").unwrap();
        assert_eq!((unknown.transport, unknown.code), ("zenoh", "INVALID_ARGUMENT"));
        assert_eq!(unknown.buckets[LATENCY_BUCKETS.len()], 1, "60 s is only in +Inf");
    }

    #[test]
    fn every_rpc_has_its_grpc_name_as_label() {
        for op in Op::ALL {
            assert_eq!(rpc_name(rpc_index(Some(op))), op.grpc_name());
        }
        assert_eq!(rpc_name(rpc_index(None)), "unknown");
    }
}

//! `grl-client load`: a load generator that also checks what the server did with the load.
//!
//! `W` concurrent rollout workers (tokio tasks sharing one client) loop over `S` training
//! sessions — *start an episode (`Act` with an empty episode id) → `Act` each further step →
//! `ReportReturn`* — for a duration, a number of episodes, or until every session has completed a
//! number of generations. A start answered `UNAVAILABLE` (every candidate of the generation in
//! flight) waits a short jittered backoff and asks again; any other failure abandons the
//! episode (its lease hands the candidate out again) and starts the next one. Every call is
//! timed into a log-bucket histogram per RPC (p50/p99/max) and every error counted by code.
//!
//! Two invariants are checked by the tool itself, so a load run is also a correctness test:
//!
//! * **returns** ([`ReturnsCheck`]): every acknowledged return is counted by the server — over the
//!   run's sessions, the returns the server holds (`evaluations` of completed generations plus
//!   `generation_size − pending` of the current one) grew by exactly the number of
//!   `ReportReturn` calls answered OK (a report whose answer was lost in the transport may or
//!   may not have been counted: it widens the allowed range by one);
//! * **recording** ([`RecordingCheck`]): every acknowledged `Act` (episode id, step) and every
//!   acknowledged `ReportReturn` (episode id) of the run is in the server's MCAP recording,
//!   read back with [`grl_server::record::read_recording`] after the embedded server shut down,
//!   or from `--recording DIR` of an external server (re-read until complete or a timeout, since
//!   a running server flushes its recording every second).

use crate::tasks::{LearnerKind, Method, Task, TaskKind};
use grl_client::{ClientError, GrlClient, code};
use grl_manifold::ComponentPoint;
use grl_proto::convert::{point_from_proto, point_to_proto};
use grl_proto::v1 as pb;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Why a load run could not run (an invariant that fails is a result, not an error).
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A setting that cannot run.
    #[error("invalid setting: {0}")]
    Setting(String),
    /// Setting up or inspecting the sessions failed.
    #[error("server: {0}")]
    Client(#[from] ClientError),
    /// The task could not be built.
    #[error(transparent)]
    Task(#[from] crate::tasks::TaskError),
    /// The server's answer does not fit (no session in a reply).
    #[error("unexpected answer: {0}")]
    Protocol(String),
    /// The recording could not be read.
    #[error("reading the recording in {}: {message}", dir.display())]
    Recording {
        /// The recording directory.
        dir: PathBuf,
        /// What went wrong.
        message: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Latency histogram

/// Sub-buckets per power of two: values are kept to within 1/64 (1.6 %) of their true value.
const SUB_BITS: u32 = 6;
const SUB: u64 = 1 << SUB_BITS;
/// Samples are clamped below 2^44 ns (4.9 hours) for the buckets (the max stays exact).
const MAX_BITS: u32 = 44;

/// A log-bucket latency histogram in nanoseconds (HDR-like: exact below 64 ns, then 64 linear
/// sub-buckets per power of two), mergeable, fixed size, no allocation per sample.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u64>,
    total: u64,
    max: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { counts: vec![0; (MAX_BITS - SUB_BITS + 1) as usize * SUB as usize], total: 0, max: 0 }
    }
}

impl Histogram {
    fn bucket(v: u64) -> usize {
        if v < SUB {
            return v as usize;
        }
        let exp = 63 - v.leading_zeros(); // ≥ SUB_BITS
        let shift = exp - SUB_BITS;
        let sub = (v >> shift) - SUB; // 0..SUB
        ((shift as u64 + 1) * SUB + sub) as usize
    }

    /// The largest value of bucket `i` (what a percentile in it reports: never optimistic).
    fn upper(i: usize) -> u64 {
        let (block, sub) = ((i as u64) / SUB, (i as u64) % SUB);
        if block == 0 {
            return sub;
        }
        let shift = block - 1;
        ((SUB + sub + 1) << shift) - 1
    }

    /// Adds one sample.
    pub fn record(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.counts[Self::bucket(ns.min((1 << MAX_BITS) - 1))] += 1;
        self.total += 1;
        self.max = self.max.max(ns);
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.total += other.total;
        self.max = self.max.max(other.max);
    }

    /// Samples recorded.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.total
    }

    /// The `q`-quantile (0..=1), at most 1.6 % above the true value (and never above the max).
    #[must_use]
    pub fn quantile(&self, q: f64) -> Duration {
        if self.total == 0 {
            return Duration::ZERO;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Duration::from_nanos(Self::upper(i).min(self.max));
            }
        }
        Duration::from_nanos(self.max)
    }

    /// The largest sample.
    #[must_use]
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max)
    }
}

// ---------------------------------------------------------------------------------------------
// Settings and results

/// Which learners the sessions use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnerMix {
    /// Every session CMA-ES.
    Cmaes,
    /// Every session PoWER.
    Power,
    /// Alternating CMA-ES, PoWER, CMA-ES, …
    Mixed,
}

impl std::str::FromStr for LearnerMix {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cmaes" => Ok(LearnerMix::Cmaes),
            "power" => Ok(LearnerMix::Power),
            "mixed" => Ok(LearnerMix::Mixed),
            other => Err(format!("learner must be cmaes, power or mixed, not '{other}'")),
        }
    }
}

impl LearnerMix {
    fn of(self, i: usize) -> LearnerKind {
        match self {
            LearnerMix::Cmaes => LearnerKind::Cmaes,
            LearnerMix::Power => LearnerKind::Power,
            LearnerMix::Mixed if i % 2 == 0 => LearnerKind::Cmaes,
            LearnerMix::Mixed => LearnerKind::Power,
        }
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadSettings {
    /// Concurrent workers.
    pub workers: usize,
    /// Sessions to create (ignored when `attach` names sessions).
    pub sessions: usize,
    /// Train these existing sessions instead of creating new ones (their task must be `task`
    /// with `size`, so that the actions fit).
    pub attach: Vec<String>,
    /// The task every session trains (G-RL parameterization).
    pub task: TaskKind,
    /// The task's size (targets or steps).
    pub size: usize,
    /// The sessions' learners.
    pub learners: LearnerMix,
    /// Stop starting episodes after this long.
    pub duration: Option<Duration>,
    /// Stop after this many episodes were started (over all workers).
    pub episodes: Option<u64>,
    /// A worker stops once its session has completed this many generations.
    pub until_generation: Option<u64>,
    /// A pause before each step after the first (the simulated environment's time).
    pub think: Duration,
    /// The mean backoff after `UNAVAILABLE` (uniform in ½…1½ of it).
    pub backoff: Duration,
    /// Seed of the sessions (learner seed i = seed + i) and of the workers' jitter.
    pub seed: u64,
}

/// The RPCs a worker makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Rpc {
    /// `Act` with an empty episode id (start an episode).
    ActStart,
    /// `Act` of a further step.
    ActStep,
    /// `ReportReturn`.
    ReportReturn,
}

impl Rpc {
    /// Every RPC, in table order.
    pub const ALL: [Rpc; 3] = [Rpc::ActStart, Rpc::ActStep, Rpc::ReportReturn];

    /// Its name in the tables.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Rpc::ActStart => "Act (start)",
            Rpc::ActStep => "Act (step)",
            Rpc::ReportReturn => "ReportReturn",
        }
    }
}

/// Calls of one RPC: latencies of the calls answered OK, errors by code name.
#[derive(Debug, Clone, Default)]
pub struct RpcStats {
    /// Latencies of the calls answered OK.
    pub ok: Histogram,
    /// Calls made, failed ones included.
    pub calls: u64,
    /// Failed calls by code (`UNAVAILABLE`, `NOT_FOUND`, …, `transport`, `decode`).
    pub errors: BTreeMap<String, u64>,
}

impl RpcStats {
    fn merge(&mut self, other: &RpcStats) {
        self.ok.merge(&other.ok);
        self.calls += other.calls;
        for (k, v) in &other.errors {
            *self.errors.entry(k.clone()).or_default() += v;
        }
    }

    /// Calls made.
    #[must_use]
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// Failed calls.
    #[must_use]
    pub fn failed(&self) -> u64 {
        self.errors.values().sum()
    }
}

/// The label of a failed call: the server's code name, or `transport` / `decode`.
#[must_use]
pub fn error_label(e: &ClientError) -> String {
    match e {
        ClientError::Status { code, .. } => {
            code::name(*code).map_or_else(|| format!("code {code}"), std::string::ToString::to_string)
        }
        ClientError::Transport(_) => "transport".into(),
        ClientError::Decode(_) => "decode".into(),
    }
}

/// One episode as the client saw it.
#[derive(Debug, Clone)]
pub struct EpisodeLedger {
    /// Index into [`LoadRun::sessions`].
    pub session: usize,
    /// The episode id the server gave.
    pub episode_id: String,
    /// Steps answered OK (steps 0..acked_steps).
    pub acked_steps: u32,
    /// Its `ReportReturn` was answered OK.
    pub returned: bool,
    /// Its `ReportReturn` failed in the transport (the server may or may not have counted it).
    pub report_unresolved: bool,
    /// A step after the first failed in the transport (the server may have acted on it).
    pub act_unresolved: bool,
}

#[derive(Default)]
struct WorkerOutcome {
    stats: HashMap<Rpc, RpcStats>,
    ledger: Vec<EpisodeLedger>,
    backoffs: u64,
}

/// A session of the run: id, learner and the returns the server held at the start and end.
#[derive(Debug, Clone)]
pub struct SessionRun {
    /// The session id.
    pub id: String,
    /// Its learner (`None` for an attached session whose spec is not CMA-ES/PoWER).
    pub learner: Option<LearnerKind>,
    /// Returns the server held at the start (0 for a new session).
    pub held_before: u64,
    /// Returns the server held at the end.
    pub held_after: u64,
    /// Completed generations at the start.
    pub generation_before: u64,
    /// Completed generations at the end.
    pub generation_after: u64,
    /// Episodes open on the server at the end (abandoned ones until their lease expires).
    pub open_after: u32,
}

/// Everything a load run measured.
#[derive(Debug, Clone)]
pub struct LoadRun {
    /// The settings it ran with.
    pub settings: LoadSettings,
    /// The transport's name (for the tables).
    pub transport: String,
    /// The sessions.
    pub sessions: Vec<SessionRun>,
    /// Per RPC.
    pub stats: BTreeMap<Rpc, RpcStats>,
    /// Every episode started (its start acknowledged).
    pub ledger: Vec<EpisodeLedger>,
    /// Backoffs after `UNAVAILABLE`.
    pub backoffs: u64,
    /// Wall time of the load (workers started → all stopped).
    pub elapsed: Duration,
}

/// Whether the number of returns the server holds matches the acknowledged reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReturnsCheck {
    /// `ReportReturn` calls answered OK.
    pub acknowledged: u64,
    /// How much the server's held returns grew over the run (summed over the sessions).
    pub counted: u64,
    /// Reports whose answer was lost in the transport.
    pub unresolved: u64,
    /// `acknowledged ≤ counted ≤ acknowledged + unresolved` (equality without transport errors).
    pub ok: bool,
}

/// Whether every acknowledged call is in the recording.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecordingCheck {
    /// The MCAP files read.
    pub files: usize,
    /// Of them, cut short (a server still running or killed).
    pub truncated: usize,
    /// Acknowledged `Act` calls.
    pub acts_acknowledged: u64,
    /// Of them, not found in the recording.
    pub acts_missing: u64,
    /// `Act` records of the run's sessions with a response.
    pub acts_recorded: u64,
    /// Acknowledged `ReportReturn` calls.
    pub returns_acknowledged: u64,
    /// Of them, not found in the recording.
    pub returns_missing: u64,
    /// `ReportReturn` records of the run's sessions with a response.
    pub returns_recorded: u64,
    /// A few missing calls, for the message.
    pub examples: Vec<String>,
    /// Nothing missing (and, for new sessions, nothing recorded as answered that the client
    /// did not see answered, beyond calls whose answer was lost in the transport).
    pub ok: bool,
}

// ---------------------------------------------------------------------------------------------
// Running

fn session_of(resp: Result<Option<pb::SessionInfo>, ClientError>) -> Result<pb::SessionInfo, LoadError> {
    resp?.ok_or_else(|| LoadError::Protocol("no session in the reply".into()))
}

/// The returns a session holds: those of completed generations plus those reported for the
/// current one (`pending` counts the candidates not yet reported, running ones included).
#[must_use]
pub fn held_returns(info: &pb::SessionInfo) -> u64 {
    let s = info.status.unwrap_or_default();
    s.evaluations + u64::from(s.generation_size.saturating_sub(s.pending))
}

async fn get_info<C: GrlClient>(c: &C, id: &str) -> Result<pb::SessionInfo, LoadError> {
    session_of(c.get_session(pb::GetSessionRequest { session_id: id.to_string() }).await.map(|r| r.session))
}

fn learner_of(spec: Option<&pb::SessionSpec>) -> Option<LearnerKind> {
    match spec?.learner.as_ref()?.kind.as_ref()? {
        pb::learner_spec::Kind::Cmaes(_) => Some(LearnerKind::Cmaes),
        pb::learner_spec::Kind::Power(_) => Some(LearnerKind::Power),
        pb::learner_spec::Kind::External(_) => None,
    }
}

/// Shared state of the workers.
struct Ctx<C> {
    client: Arc<C>,
    task: Task,
    sessions: Vec<String>,
    settings: LoadSettings,
    deadline: Option<Instant>,
    started: AtomicU64,
    /// Highest completed generation seen per session.
    generation: Vec<AtomicU64>,
    stop: AtomicBool,
    // Progress counters.
    calls: AtomicU64,
    errors: AtomicU64,
    episodes_done: AtomicU64,
}

impl<C> Ctx<C> {
    /// Whether a worker of session `s` should start another episode.
    fn may_start(&self, s: usize) -> bool {
        if self.stop.load(Ordering::Relaxed) || self.deadline.is_some_and(|d| Instant::now() >= d) {
            return false;
        }
        if self.settings.until_generation.is_some_and(|g| self.generation[s].load(Ordering::Relaxed) >= g) {
            return false;
        }
        true
    }
}

fn one_point(resp: &pb::ActResponse) -> Option<ComponentPoint> {
    match resp.action.as_slice() {
        [p] => point_from_proto(p, "action").ok(),
        _ => None,
    }
}

async fn timed<T>(
    out: &mut WorkerOutcome,
    rpc: Rpc,
    calls: &AtomicU64,
    errors: &AtomicU64,
    fut: impl Future<Output = Result<T, ClientError>>,
) -> Result<T, ClientError> {
    let t = Instant::now();
    let r = fut.await;
    let d = t.elapsed();
    calls.fetch_add(1, Ordering::Relaxed);
    let stats = out.stats.entry(rpc).or_default();
    stats.calls += 1;
    match &r {
        Ok(_) => stats.ok.record(d),
        Err(e) => {
            errors.fetch_add(1, Ordering::Relaxed);
            *stats.errors.entry(error_label(e)).or_default() += 1;
        }
    }
    r
}

fn jitter(rng: &mut ChaCha8Rng, mean: Duration) -> Duration {
    mean.mul_f64(rng.random_range(0.5..1.5))
}

/// One worker: episodes on session `index % S` until told to stop.
async fn worker<C: GrlClient>(ctx: Arc<Ctx<C>>, index: usize) -> WorkerOutcome {
    let mut out = WorkerOutcome::default();
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.settings.seed ^ (index as u64).wrapping_mul(0x9e37_79b9));
    let s = index % ctx.sessions.len();
    let session_id = &ctx.sessions[s];
    let task = &ctx.task;
    let (calls, errors) = (&ctx.calls, &ctx.errors);
    let request = |episode_id: &str, t: usize, previous: Option<&ComponentPoint>| pb::ActRequest {
        session_id: session_id.clone(),
        episode_id: episode_id.to_string(),
        step: t as u32,
        state: task.state_at(t, previous).iter().map(point_to_proto).collect(),
        tangent_action: vec![],
        discrete_state: None,
        reference: vec![point_to_proto(&task.targets[t])],
    };
    'episodes: while ctx.may_start(s) {
        if let Some(budget) = ctx.settings.episodes
            && ctx.started.fetch_add(1, Ordering::Relaxed) >= budget
        {
            break;
        }
        // Start, backing off while every candidate is in flight.
        let first = loop {
            match timed(&mut out, Rpc::ActStart, calls, errors, ctx.client.act(request("", 0, None))).await {
                Ok(r) => break r,
                Err(e) => {
                    let pause = match e.code() {
                        Some(code::UNAVAILABLE) => {
                            out.backoffs += 1;
                            jitter(&mut rng, ctx.settings.backoff)
                        }
                        // The server is gone or overloaded: wait longer.
                        _ => jitter(&mut rng, Duration::from_millis(50)),
                    };
                    tokio::time::sleep(pause).await;
                    if !ctx.may_start(s) {
                        break 'episodes;
                    }
                }
            }
        };
        let mut ledger = EpisodeLedger {
            session: s,
            episode_id: first.episode_id.clone(),
            acked_steps: 1,
            returned: false,
            report_unresolved: false,
            act_unresolved: false,
        };
        let mut previous = one_point(&first);
        let mut ret = previous.as_ref().and_then(|a| task.reward(0, a).ok()).unwrap_or(0.0);
        let mut failed = false;
        for t in 1..task.horizon() {
            if !ctx.settings.think.is_zero() {
                tokio::time::sleep(ctx.settings.think).await;
            }
            let req = request(&ledger.episode_id, t, previous.as_ref());
            match timed(&mut out, Rpc::ActStep, calls, errors, ctx.client.act(req)).await {
                Ok(r) => {
                    ledger.acked_steps += 1;
                    let a = one_point(&r);
                    ret += a.as_ref().and_then(|a| task.reward(t, a).ok()).unwrap_or(0.0);
                    previous = a;
                }
                Err(e) => {
                    ledger.act_unresolved = matches!(e, ClientError::Transport(_));
                    failed = true;
                    break;
                }
            }
        }
        if !failed {
            let req = pb::ReportReturnRequest {
                session_id: session_id.clone(),
                episode_id: ledger.episode_id.clone(),
                episode_return: Some(ret),
                rewards: vec![],
            };
            match timed(&mut out, Rpc::ReportReturn, calls, errors, ctx.client.report_return(req)).await {
                Ok(r) => {
                    ledger.returned = true;
                    ctx.episodes_done.fetch_add(1, Ordering::Relaxed);
                    if let Some(status) = r.status {
                        ctx.generation[s].fetch_max(status.generation, Ordering::Relaxed);
                    }
                }
                Err(e) => ledger.report_unresolved = matches!(e, ClientError::Transport(_)),
            }
        }
        out.ledger.push(ledger);
        if failed {
            // Do not hammer a server that just failed a step.
            tokio::time::sleep(jitter(&mut rng, Duration::from_millis(20))).await;
        }
    }
    out
}

/// How often the progress line is logged.
const PROGRESS_EVERY: Duration = Duration::from_secs(2);

/// Runs the load on `client` (the sessions are created, or attached, through it) and returns
/// what it measured; `progress` is called every two seconds with a one-line summary. Check the
/// invariants with [`check_returns`] and [`check_recording`].
///
/// # Errors
/// Bad settings, or a failure creating or inspecting the sessions (failures of the load's own
/// calls are counted, not returned).
pub async fn run<C: GrlClient + 'static>(
    client: Arc<C>,
    transport: &str,
    settings: &LoadSettings,
    progress: impl Fn(&str) + Send + Sync + 'static,
) -> Result<LoadRun, LoadError> {
    if settings.workers == 0 {
        return Err(LoadError::Setting("--workers must be at least 1".into()));
    }
    if settings.duration.is_none() && settings.episodes.is_none() && settings.until_generation.is_none() {
        return Err(LoadError::Setting("give a --duration, --episodes or --until-generation".into()));
    }
    if settings.attach.is_empty() && settings.sessions == 0 {
        return Err(LoadError::Setting("--sessions must be at least 1".into()));
    }
    let task = Task::generate(settings.task, settings.size, settings.seed)?;
    let mut sessions = Vec::new();
    if settings.attach.is_empty() {
        for i in 0..settings.sessions {
            let learner = settings.learners.of(i);
            let mut spec = task.session_spec(Method::Grl, learner, settings.seed + i as u64)?;
            spec.name = format!("load-{i}-{}", spec.name);
            let info = session_of(
                client.create_session(pb::CreateSessionRequest { spec: Some(spec) }).await.map(|r| r.session),
            )?;
            let status = info.status.unwrap_or_default();
            sessions.push(SessionRun {
                id: info.session_id.clone(),
                learner: Some(learner),
                held_before: held_returns(&info),
                held_after: 0,
                generation_before: status.generation,
                generation_after: 0,
                open_after: 0,
            });
        }
    } else {
        for id in &settings.attach {
            let info = get_info(&*client, id).await?;
            let status = info.status.unwrap_or_default();
            sessions.push(SessionRun {
                id: id.clone(),
                learner: learner_of(info.spec.as_ref()),
                held_before: held_returns(&info),
                held_after: 0,
                generation_before: status.generation,
                generation_after: 0,
                open_after: 0,
            });
        }
    }
    let ctx = Arc::new(Ctx {
        client: client.clone(),
        task,
        sessions: sessions.iter().map(|s| s.id.clone()).collect(),
        settings: settings.clone(),
        deadline: settings.duration.map(|d| Instant::now() + d),
        started: AtomicU64::new(0),
        generation: sessions.iter().map(|s| AtomicU64::new(s.generation_before)).collect(),
        stop: AtomicBool::new(false),
        calls: AtomicU64::new(0),
        errors: AtomicU64::new(0),
        episodes_done: AtomicU64::new(0),
    });
    let started = Instant::now();
    let reporter = {
        let ctx = ctx.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + PROGRESS_EVERY, PROGRESS_EVERY);
            let mut last = (0u64, Instant::now());
            loop {
                tick.tick().await;
                let calls = ctx.calls.load(Ordering::Relaxed);
                let rate = (calls - last.0) as f64 / last.1.elapsed().as_secs_f64();
                last = (calls, Instant::now());
                let generations: Vec<u64> = ctx.generation.iter().map(|g| g.load(Ordering::Relaxed)).collect();
                let line = format!(
                    "{:.0} s: {calls} calls ({rate:.0}/s), {} episodes reported, {} errors, generations {generations:?}",
                    started.elapsed().as_secs_f64(),
                    ctx.episodes_done.load(Ordering::Relaxed),
                    ctx.errors.load(Ordering::Relaxed),
                );
                tracing::info!("load: {line}");
                progress(&line);
            }
        })
    };
    let mut workers = tokio::task::JoinSet::new();
    for i in 0..settings.workers {
        workers.spawn(worker(ctx.clone(), i));
    }
    let mut stats: BTreeMap<Rpc, RpcStats> = Rpc::ALL.iter().map(|r| (*r, RpcStats::default())).collect();
    let (mut ledger, mut backoffs) = (Vec::new(), 0);
    while let Some(done) = workers.join_next().await {
        match done {
            Ok(out) => {
                for (rpc, s) in &out.stats {
                    stats.entry(*rpc).or_default().merge(s);
                }
                ledger.extend(out.ledger);
                backoffs += out.backoffs;
            }
            Err(e) => {
                reporter.abort();
                return Err(LoadError::Protocol(format!("a worker failed: {e}")));
            }
        }
    }
    let elapsed = started.elapsed();
    reporter.abort();
    for s in &mut sessions {
        let info = get_info(&*client, &s.id).await?;
        let status = info.status.unwrap_or_default();
        s.held_after = held_returns(&info);
        s.generation_after = status.generation;
        s.open_after = info.open_episodes;
    }
    Ok(LoadRun {
        settings: settings.clone(),
        transport: transport.to_string(),
        sessions,
        stats,
        ledger,
        backoffs,
        elapsed,
    })
}

/// Invariant (a): the server counted every acknowledged return, and nothing else.
#[must_use]
pub fn check_returns(run: &LoadRun) -> ReturnsCheck {
    let acknowledged = run.ledger.iter().filter(|e| e.returned).count() as u64;
    let unresolved = run.ledger.iter().filter(|e| e.report_unresolved).count() as u64;
    let counted: u64 = run.sessions.iter().map(|s| s.held_after.saturating_sub(s.held_before)).sum();
    let ok = acknowledged <= counted && counted <= acknowledged + unresolved;
    ReturnsCheck { acknowledged, counted, unresolved, ok }
}

/// The `.mcap` files in `dir`, sorted by name.
fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, LoadError> {
    let entries =
        std::fs::read_dir(dir).map_err(|e| LoadError::Recording { dir: dir.to_path_buf(), message: e.to_string() })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    Ok(files)
}

/// Invariant (b), read once: every acknowledged `Act` and `ReportReturn` of `run` is in the MCAP
/// files of `dir`.
///
/// # Errors
/// The directory or a file cannot be read, or a file is corrupt (a truncated tail is not an
/// error: it is read up to its last complete chunk).
pub fn check_recording(dir: &Path, run: &LoadRun) -> Result<RecordingCheck, LoadError> {
    use grl_server::record::{Topic, read_recording};
    let ours: HashMap<&str, usize> = run.sessions.iter().enumerate().map(|(i, s)| (s.id.as_str(), i)).collect();
    let mut acts: HashSet<(String, u32)> = HashSet::new();
    let mut returns: HashSet<String> = HashSet::new();
    let mut check = RecordingCheck::default();
    let bad = |message: String| LoadError::Recording { dir: dir.to_path_buf(), message };
    for file in mcap_files(dir)? {
        let rec = read_recording(&file).map_err(|e| bad(format!("{}: {e}", file.display())))?;
        check.files += 1;
        check.truncated += usize::from(!rec.complete);
        for m in &rec.messages {
            match m.topic() {
                Some(Topic::Act) => {
                    let r: pb::ActRecord = m.decode().map_err(|e| bad(format!("an ActRecord: {e}")))?;
                    let session = r.request.as_ref().map(|q| q.session_id.as_str()).unwrap_or_default();
                    if let (true, Some(resp), None) = (ours.contains_key(session), r.response, r.error) {
                        check.acts_recorded += 1;
                        acts.insert((resp.episode_id, resp.step));
                    }
                }
                Some(Topic::Returns) => {
                    let r: pb::ReturnRecord = m.decode().map_err(|e| bad(format!("a ReturnRecord: {e}")))?;
                    if let (Some(req), Some(_), None) = (r.request, r.response, r.error)
                        && ours.contains_key(req.session_id.as_str())
                    {
                        check.returns_recorded += 1;
                        returns.insert(req.episode_id);
                    }
                }
                _ => {}
            }
        }
    }
    let (mut act_unresolved, mut report_unresolved) = (0u64, 0u64);
    for e in &run.ledger {
        act_unresolved += u64::from(e.act_unresolved);
        report_unresolved += u64::from(e.report_unresolved);
        for step in 0..e.acked_steps {
            check.acts_acknowledged += 1;
            if !acts.contains(&(e.episode_id.clone(), step)) {
                check.acts_missing += 1;
                if check.examples.len() < 5 {
                    check.examples.push(format!("Act {} step {step}", e.episode_id));
                }
            }
        }
        if e.returned {
            check.returns_acknowledged += 1;
            if !returns.contains(&e.episode_id) {
                check.returns_missing += 1;
                if check.examples.len() < 5 {
                    check.examples.push(format!("ReportReturn {}", e.episode_id));
                }
            }
        }
    }
    // A start whose answer was lost in the transport may be recorded as answered; so may a
    // step or a report whose answer was lost.
    let start_unresolved = run.stats.get(&Rpc::ActStart).map_or(0, |s| s.errors.get("transport").copied().unwrap_or(0));
    let extra_acts = check.acts_recorded.saturating_sub(check.acts_acknowledged - check.acts_missing);
    let extra_returns = check.returns_recorded.saturating_sub(check.returns_acknowledged - check.returns_missing);
    let fresh = run.settings.attach.is_empty();
    check.ok = check.acts_missing == 0
        && check.returns_missing == 0
        && (!fresh || (extra_acts <= act_unresolved + start_unresolved && extra_returns <= report_unresolved));
    Ok(check)
}

/// [`check_recording`] until it passes or `wait` has passed (a running server flushes its
/// recording every second), re-reading the files every 500 ms.
///
/// # Errors
/// As [`check_recording`].
pub async fn check_recording_within(dir: &Path, run: &LoadRun, wait: Duration) -> Result<RecordingCheck, LoadError> {
    let deadline = Instant::now() + wait;
    loop {
        let (d, r) = (dir.to_path_buf(), run.clone());
        let check = tokio::task::spawn_blocking(move || check_recording(&d, &r))
            .await
            .map_err(|e| LoadError::Recording { dir: dir.to_path_buf(), message: e.to_string() })??;
        if check.ok || Instant::now() >= deadline {
            return Ok(check);
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

// ---------------------------------------------------------------------------------------------
// Reports

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn errors_text(errors: &BTreeMap<String, u64>) -> String {
    if errors.is_empty() {
        return "—".into();
    }
    errors.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

/// The markdown report: settings, the per-RPC table, the sessions, both invariants.
#[must_use]
pub fn markdown(run: &LoadRun, returns: &ReturnsCheck, recording: Option<&RecordingCheck>) -> String {
    let mut s = String::new();
    let secs = run.elapsed.as_secs_f64();
    let _ = writeln!(
        s,
        "{} workers over {} on {} session(s) of {} (size {}), {:.1} s\n",
        run.settings.workers,
        run.transport,
        run.sessions.len(),
        run.settings.task,
        run.settings.size,
        secs
    );
    s.push_str(
        "| RPC | calls | OK calls/s | p50 µs | p99 µs | max µs | errors |\n|---|---:|---:|---:|---:|---:|---|\n",
    );
    for rpc in Rpc::ALL {
        let st = run.stats.get(&rpc).cloned().unwrap_or_default();
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {} |",
            rpc.name(),
            st.calls(),
            st.ok.count() as f64 / secs,
            us(st.ok.quantile(0.5)),
            us(st.ok.quantile(0.99)),
            us(st.ok.max()),
            errors_text(&st.errors)
        );
    }
    let total: u64 = run.stats.values().map(RpcStats::calls).sum();
    let episodes = run.ledger.iter().filter(|e| e.returned).count();
    let _ = writeln!(
        s,
        "\n{total} calls ({:.0}/s), {episodes} episodes reported ({:.0}/s), {} backoffs after UNAVAILABLE, {} episodes abandoned\n",
        total as f64 / secs,
        episodes as f64 / secs,
        run.backoffs,
        run.ledger.iter().filter(|e| !e.returned).count()
    );
    s.push_str("| session | learner | generations | returns held (start → end) | open episodes at end |\n|---|---|---:|---:|---:|\n");
    for x in &run.sessions {
        let _ = writeln!(
            s,
            "| {} | {} | {} → {} | {} → {} | {} |",
            x.id,
            x.learner.map_or("?", LearnerKind::label),
            x.generation_before,
            x.generation_after,
            x.held_before,
            x.held_after,
            x.open_after
        );
    }
    let _ = writeln!(
        s,
        "\n- returns invariant: **{}** — {} ReportReturn acknowledged, the server's held returns grew by {}{}",
        if returns.ok { "OK" } else { "FAILED" },
        returns.acknowledged,
        returns.counted,
        if returns.unresolved > 0 {
            format!(" ({} reports with a lost answer)", returns.unresolved)
        } else {
            String::new()
        }
    );
    match recording {
        Some(r) => {
            let _ = writeln!(
                s,
                "- recording invariant: **{}** — {} files ({} truncated); Act: {} acknowledged, {} missing, {} recorded; ReportReturn: {} acknowledged, {} missing, {} recorded{}",
                if r.ok { "OK" } else { "FAILED" },
                r.files,
                r.truncated,
                r.acts_acknowledged,
                r.acts_missing,
                r.acts_recorded,
                r.returns_acknowledged,
                r.returns_missing,
                r.returns_recorded,
                if r.examples.is_empty() { String::new() } else { format!("; missing e.g. {}", r.examples.join(", ")) }
            );
        }
        None => s.push_str("- recording invariant: not checked (no --recording DIR for an external server)\n"),
    }
    s
}

fn stats_json(st: &RpcStats, secs: f64) -> serde_json::Value {
    serde_json::json!({
        "calls": st.calls(),
        "ok": st.ok.count(),
        "ok_per_s": st.ok.count() as f64 / secs,
        "p50_us": us(st.ok.quantile(0.5)),
        "p99_us": us(st.ok.quantile(0.99)),
        "max_us": us(st.ok.max()),
        "errors": st.errors,
    })
}

/// The machine-readable report (`--json`).
#[must_use]
pub fn json(run: &LoadRun, returns: &ReturnsCheck, recording: Option<&RecordingCheck>) -> serde_json::Value {
    let secs = run.elapsed.as_secs_f64();
    let rpcs: serde_json::Map<String, serde_json::Value> = Rpc::ALL
        .iter()
        .map(|r| (r.name().to_string(), stats_json(&run.stats.get(r).cloned().unwrap_or_default(), secs)))
        .collect();
    serde_json::json!({
        "transport": run.transport,
        "workers": run.settings.workers,
        "task": run.settings.task.name(),
        "size": run.settings.size,
        "elapsed_s": secs,
        "rpcs": rpcs,
        "calls": run.stats.values().map(RpcStats::calls).sum::<u64>(),
        "episodes_reported": returns.acknowledged,
        "episodes_abandoned": run.ledger.iter().filter(|e| !e.returned).count(),
        "backoffs": run.backoffs,
        "sessions": run.sessions.iter().map(|s| serde_json::json!({
            "id": s.id,
            "learner": s.learner.map(LearnerKind::name),
            "generation_before": s.generation_before,
            "generation_after": s.generation_after,
            "held_before": s.held_before,
            "held_after": s.held_after,
            "open_after": s.open_after,
        })).collect::<Vec<_>>(),
        "returns_invariant": {
            "ok": returns.ok,
            "acknowledged": returns.acknowledged,
            "counted": returns.counted,
            "unresolved": returns.unresolved,
        },
        "recording_invariant": recording.map(|r| serde_json::json!({
            "ok": r.ok,
            "files": r.files,
            "truncated": r.truncated,
            "acts_acknowledged": r.acts_acknowledged,
            "acts_missing": r.acts_missing,
            "acts_recorded": r.acts_recorded,
            "returns_acknowledged": r.returns_acknowledged,
            "returns_missing": r.returns_missing,
            "returns_recorded": r.returns_recorded,
            "examples": r.examples,
        })),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles_are_within_the_bucket_precision() {
        let mut h = Histogram::default();
        for us in 1..=10_000u64 {
            h.record(Duration::from_micros(us));
        }
        for (q, exact) in [(0.5, 5_000.0), (0.99, 9_900.0), (1.0, 10_000.0)] {
            let got = h.quantile(q).as_secs_f64() * 1e6;
            assert!(got >= exact && got <= exact * (1.0 + 1.0 / 64.0) + 1e-3, "q {q}: {got} vs {exact}");
        }
        assert_eq!(h.max(), Duration::from_micros(10_000));
        assert_eq!(h.count(), 10_000);
        // Small values are exact; buckets are ordered and contiguous.
        for v in 0..200_000u64 {
            let b = Histogram::bucket(v);
            assert!(Histogram::upper(b) >= v, "{v} above its bucket's upper bound");
            if b > 0 {
                assert!(Histogram::upper(b - 1) < v, "{v} belongs to an earlier bucket");
            }
        }
        let mut other = Histogram::default();
        other.record(Duration::from_secs(3));
        h.merge(&other);
        assert_eq!((h.count(), h.max()), (10_001, Duration::from_secs(3)));
        assert_eq!(Histogram::default().quantile(0.5), Duration::ZERO);
    }
}

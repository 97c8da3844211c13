//! `grl load`: a load generator that also checks what the server did with the load.
//!
//! `W` concurrent rollout workers (tokio tasks sharing a few clients) loop over `S` training
//! sessions — *start an episode (`Act` with an empty episode id) → `Act` each further step →
//! `ReportReturn`* — for a duration, a number of episodes, or until every session has completed a
//! number of generations. A start waits on the server for a candidate (`ActRequest.wait_ms`,
//! `--wait-ms`, default 10 s, never past the run's end); a start answered `UNAVAILABLE` anyway
//! (no waiting, or the wait passed) comes back after the server's retry-after (1…1½ × it, at most
//! 2 s; without one a short jittered backoff) and asks again; any other failure abandons the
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

//!
//! The files: `run.rs` (the workers), `histogram.rs` (latencies), `check.rs` (the two
//! invariants), `report.rs` (markdown and JSON); this one holds the settings and the results.

use crate::tasks::{LearnerKind, TaskKind};
use grl_client::ClientError;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::Duration;

mod check;
mod histogram;
mod report;
mod run;

pub use check::{RecordingCheck, ReturnsCheck, check_recording, check_recording_within, check_returns};
pub use histogram::Histogram;
pub use report::{json, markdown};
pub use run::{held_returns, run};

impl LoadRun {
    /// Calls refused because every candidate was in flight (starts answered `UNAVAILABLE`).
    #[must_use]
    pub fn refused(&self) -> u64 {
        self.stats.get(&Rpc::ActStart).and_then(|s| s.errors.get("UNAVAILABLE")).copied().unwrap_or(0)
    }

    /// [`LoadRun::refused`] as a share of all calls.
    #[must_use]
    pub fn refused_share(&self) -> f64 {
        let total: u64 = self.stats.values().map(RpcStats::calls).sum();
        if total == 0 { 0.0 } else { self.refused() as f64 / total as f64 }
    }

    /// As [`LoadRun::refused_share`], without the starts refused at the run's end
    /// ([`LoadRun::refused_at_end`]).
    #[must_use]
    pub fn refused_share_before_end(&self) -> f64 {
        let total: u64 = self.stats.values().map(RpcStats::calls).sum();
        let refused = self.refused().saturating_sub(self.refused_at_end);
        if total == 0 { 0.0 } else { refused as f64 / total as f64 }
    }

    /// How evenly the workers got episodes.
    #[must_use]
    pub fn spread(&self) -> Spread {
        Spread::of(&self.per_worker)
    }
}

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
    /// The mean backoff after `UNAVAILABLE` without a retry-after (uniform in ½…1½ of it).
    pub backoff: Duration,
    /// How long a start may wait on the server for a candidate (`ActRequest.wait_ms`); 0 = no
    /// waiting (refused starts are retried after the server's retry-after).
    pub wait_ms: u32,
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
        ClientError::Status { code, .. } => code.name().to_string(),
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
    refused_at_end: u64,
}

/// How evenly the workers got episodes: the episodes each reported, summarised.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Spread {
    /// The fewest episodes a worker reported.
    pub min: u64,
    /// The median worker's.
    pub median: u64,
    /// The most.
    pub max: u64,
    /// The coefficient of variation σ/μ over the workers (0: all equal).
    pub cv: f64,
}

impl Spread {
    /// The spread of `counts` (one per worker).
    #[must_use]
    pub fn of(counts: &[u64]) -> Spread {
        if counts.is_empty() {
            return Spread::default();
        }
        let mut sorted = counts.to_vec();
        sorted.sort_unstable();
        let n = sorted.len() as f64;
        let mean = sorted.iter().sum::<u64>() as f64 / n;
        let var = sorted.iter().map(|&c| (c as f64 - mean).powi(2)).sum::<f64>() / n;
        Spread {
            min: sorted[0],
            median: sorted[sorted.len() / 2],
            max: sorted[sorted.len() - 1],
            cv: if mean > 0.0 { var.sqrt() / mean } else { 0.0 },
        }
    }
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
    /// Starts refused at the run's end: their wait was cut to the run's end (`--duration`)
    /// and passed there.
    pub refused_at_end: u64,
    /// Episodes reported by each worker, in worker order.
    pub per_worker: Vec<u64>,
    /// Wall time of the load (workers started → all stopped).
    pub elapsed: Duration,
}

//! What the engine's state looks like now, for the operator's metrics (`crate::metrics`): every
//! session's learner progress and open episodes, the leases that expired, how far the return
//! journal and the last checkpoint are behind, the health and the failover claim.
//!
//! [`Engine::stats`] reads counters the engine keeps in atomics anyway and locks each session
//! once, briefly, to copy its numbers: it takes no other lock and does no I/O, but it waits for a
//! session busy in a long learner update, so callers on an async thread run it on tokio's
//! blocking pool (the metrics endpoint does).

use super::session::Session;
use super::{Engine, lock};
use crate::learner::Learner;
use crate::service::Health;
use grl_proto::v1 as pb;
use prost::Message;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// One session's numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionStats {
    /// The session id.
    pub id: String,
    /// The spec's `name`.
    pub name: String,
    /// The learner's kind: `cmaes`, `power` or `external`.
    pub learner: &'static str,
    /// Completed generations.
    pub generation: u64,
    /// Returns the learner has been told.
    pub evaluations: u64,
    /// Best return ever received (`-inf` before any).
    pub best_return: f64,
    /// Mean return of the last completed generation (NaN before the first).
    pub mean_return: f64,
    /// The learner's step size (CMA-ES σ, PoWER's RMS exploration; 0 for external).
    pub sigma: f64,
    /// Candidates of the current generation (0 for external sessions).
    pub generation_size: u32,
    /// Candidates of the current generation without a return yet.
    pub pending: u32,
    /// Episodes open now (an episode past its lease counts until the session's next
    /// `Act` / `ReportReturn` expires it).
    pub open_episodes: usize,
    /// Episodes ever started in this session (kept across checkpoints).
    pub episodes_started: u64,
}

/// The return journal's progress, by record sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JournalStats {
    /// The last sequence number handed out (every record up to it is written).
    pub seq: u64,
    /// The last one made durable by an `fsync` (a power loss may lose the records after it).
    pub synced_seq: u64,
    /// The last one the newest checkpoint holds (a resume replays the records after it).
    pub checkpointed_seq: u64,
}

/// The checkpoints written by this run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CheckpointStats {
    /// When the last one succeeded, Unix milliseconds (`None`: none yet in this run).
    pub last_success_unix_ms: Option<u64>,
    /// Writes that failed in this run.
    pub failures: u64,
}

/// The failover claim the engine serves under.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FenceStats {
    /// The server name of the claim.
    pub owner: String,
    /// The claim's epoch (it grows with every takeover).
    pub epoch: u64,
    /// Whether another server took the sessions over (this one serves nothing any more).
    pub fenced: bool,
}

/// Everything [`Engine::stats`] reports.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineStats {
    /// Every session, in id order.
    pub sessions: Vec<SessionStats>,
    /// `limits.max_sessions`.
    pub max_sessions: usize,
    /// Episodes whose lease expired (their candidates were handed out again), this run.
    pub leases_expired: u64,
    /// The journal (`None`: checkpoints are off, so there is none).
    pub journal: Option<JournalStats>,
    /// The checkpoints of this run.
    pub checkpoints: CheckpointStats,
    /// What keeps the engine from serving now.
    pub health: Health,
    /// The failover claim (`None`: not in a failover group).
    pub fence: Option<FenceStats>,
}

/// The engine's counters that no session holds (see [`EngineStats`]).
#[derive(Debug, Default)]
pub(super) struct Counters {
    pub(super) leases_expired: AtomicU64,
    /// Journal sequence numbers: the last fsynced, the last in the newest checkpoint.
    pub(super) synced_seq: AtomicU64,
    pub(super) checkpointed_seq: AtomicU64,
    /// Unix ms of the last successful checkpoint; 0 = none yet.
    pub(super) last_checkpoint_unix_ms: AtomicU64,
    pub(super) checkpoint_failures: AtomicU64,
}

impl Counters {
    /// Moves the episodes session `s` expired during its last call into the engine's count.
    pub(super) fn take_expired(&self, s: &mut Session) -> usize {
        let n = std::mem::take(&mut s.leases_expired);
        if n > 0 {
            self.leases_expired.fetch_add(n, Ordering::Relaxed);
        }
        usize::try_from(n).unwrap_or(usize::MAX)
    }

    /// A checkpoint holding every journal record up to `seq` was written.
    pub(super) fn checkpointed(&self, seq: u64) {
        self.checkpointed_seq.fetch_max(seq, Ordering::Relaxed);
        let now = super::now_ns() / 1_000_000;
        self.last_checkpoint_unix_ms.store(now.max(1), Ordering::Relaxed);
    }
}

fn learner_kind(l: &Learner) -> &'static str {
    match l {
        Learner::Cmaes(_) => "cmaes",
        Learner::Power(_) => "power",
        Learner::External(_) => "external",
    }
}

impl Session {
    fn stats(&self) -> SessionStats {
        let status = self.status();
        SessionStats {
            id: self.id.clone(),
            name: pb::SessionSpec::decode(self.spec.as_slice()).map(|s| s.name).unwrap_or_default(),
            learner: learner_kind(&self.learner),
            generation: status.generation,
            evaluations: status.evaluations,
            best_return: status.best_return,
            mean_return: status.mean_return,
            sigma: status.sigma,
            generation_size: status.generation_size,
            pending: status.pending,
            open_episodes: self.episodes.len(),
            episodes_started: self.episodes_started,
        }
    }
}

impl Engine {
    /// The engine's state now (see the module docs; a fenced engine reports no sessions, as it
    /// serves none).
    #[must_use]
    pub fn stats(&self) -> EngineStats {
        let sessions: Vec<Arc<Mutex<Session>>> = if self.fenced().is_some() {
            Vec::new()
        } else {
            self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values().cloned().collect()
        };
        let c = &self.counters;
        let journal = self.config.checkpoint_path.as_ref().map(|_| JournalStats {
            seq: self.durability.journal_seq.load(Ordering::Relaxed),
            synced_seq: c.synced_seq.load(Ordering::Relaxed),
            checkpointed_seq: c.checkpointed_seq.load(Ordering::Relaxed),
        });
        let last = c.last_checkpoint_unix_ms.load(Ordering::Relaxed);
        EngineStats {
            sessions: sessions.iter().map(|s| lock(s).stats()).collect(),
            max_sessions: self.config.limits.max_sessions,
            leases_expired: c.leases_expired.load(Ordering::Relaxed),
            journal,
            checkpoints: CheckpointStats {
                last_success_unix_ms: (last > 0).then_some(last),
                failures: c.checkpoint_failures.load(Ordering::Relaxed),
            },
            health: self.health_now(),
            fence: self.config.fence.as_ref().map(|f| FenceStats {
                owner: f.claim().owner.clone(),
                epoch: f.claim().epoch,
                fenced: f.lost().is_some(),
            }),
        }
    }
}

//! What makes a session's changes survive a crash, and what stops them: the return journal (a
//! session's creation, close and every [`Transition`] are appended before they are applied, see
//! [`super::journal`]), the failover fence (checked under the journal's lock before every append:
//! once the claim is lost nothing more is written, see `crate::failover`), and the health that
//! says when either fails (the transports answer `NOT_SERVING` then).

use super::journal;
use super::session::{Session, Transition};
use crate::failover::Fence;
use crate::service::{Health, ServiceError, ServiceResult, StatusCode, shown_id};
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};

/// The engine's journal, fence and health.
pub(super) struct Durability {
    /// The checkpoint the journal lies beside (`None`: no checkpoints, no journal).
    checkpoint_path: Option<PathBuf>,
    /// The failover claim the engine serves under (`None`: no failover group).
    fence: Option<Arc<Fence>>,
    /// The return journal (`None` without checkpoints, or when it cannot be opened — then
    /// health says so).
    pub(super) journal: Mutex<Option<journal::Journal>>,
    /// The last journal sequence number handed out.
    pub(super) journal_seq: AtomicU64,
    /// What keeps the engine from serving (checkpoint, journal, recording or fence failures).
    pub(super) health: tokio::sync::watch::Sender<Health>,
}

impl Durability {
    /// The durability of an engine checkpointing to `checkpoint_path` (opening its journal) under
    /// `fence`.
    pub(super) fn new(checkpoint_path: Option<PathBuf>, fence: Option<Arc<Fence>>) -> Durability {
        let d = Durability {
            checkpoint_path,
            fence,
            journal: Mutex::new(None),
            journal_seq: AtomicU64::new(0),
            health: tokio::sync::watch::Sender::new(Health::default()),
        };
        if let Some(path) = d.checkpoint_path.clone() {
            d.open_journal(&path);
        }
        d
    }

    fn open_journal(&self, checkpoint: &std::path::Path) {
        if let Some(dir) = checkpoint.parent().filter(|d| !d.as_os_str().is_empty()) {
            let _ = std::fs::create_dir_all(dir);
        }
        let opened = journal::Journal::open(checkpoint);
        let error = opened
            .as_ref()
            .err()
            .map(|e| format!("cannot open the return journal beside {}: {e}", checkpoint.display()));
        if let Some(e) = &error {
            tracing::error!("{e}");
        }
        *self.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = opened.ok();
        self.set_health(|h| h.journal = error);
    }

    pub(super) fn set_health(&self, change: impl FnOnce(&mut crate::service::Health)) {
        self.health.send_if_modified(|h| {
            let before = h.clone();
            change(h);
            if before.is_serving() && !h.is_serving() {
                tracing::error!(?h, "the engine is NOT_SERVING");
            } else if !before.is_serving() && h.is_serving() {
                tracing::info!("the engine is SERVING again");
            }
            *h != before
        });
    }

    /// The recording's write state (`crate::record::Recorder::health`), part of the engine's
    /// health: `Some(error)` while recorded messages are being lost.
    pub(super) fn report_recording(&self, error: Option<String>) {
        self.set_health(|h| h.recording = error);
    }

    /// Whether this engine still holds its failover claim (always, outside a failover group):
    /// re-reads the owner file when it changed (`crate::failover::Fence::check`). Once the claim
    /// is lost the engine is fenced for good: health says why, every session call answers
    /// `NOT_FOUND`, returns and checkpoints are refused.
    ///
    /// # Errors
    ///
    /// Why the engine is fenced.
    pub(super) fn check_fence(&self) -> Result<(), String> {
        let Some(fence) = &self.fence else { return Ok(()) };
        fence.check().inspect_err(|why| {
            if self.health.borrow().fenced.is_none() {
                self.set_health(|h| h.fenced = Some(why.clone()));
            }
        })
    }

    /// Why the engine is fenced (`None`: it serves). Reads no file.
    #[must_use]
    pub(super) fn fenced(&self) -> Option<&str> {
        self.fence.as_ref().and_then(|f| f.lost())
    }

    /// What keeps the engine from serving now (nothing: `is_serving()`).
    #[must_use]
    pub(super) fn health_now(&self) -> crate::service::Health {
        self.health.borrow().clone()
    }

    /// Appends `record` to the journal (when there is one) with the next sequence number and
    /// returns that number; the change it describes (`what`: "return", "session", …) must be
    /// applied only after this succeeds. `NOT_FOUND` once the failover claim is lost,
    /// `UNAVAILABLE` when the journal cannot be written.
    pub(super) fn append(&self, mut record: journal::Record, what: &str) -> ServiceResult<Option<u64>> {
        if self.checkpoint_path.is_none() {
            return Ok(None);
        }
        let mut journal = self.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        // Under the journal's lock: no append after the claim is seen lost (crate::failover).
        if let Err(why) = self.check_fence() {
            return Err(ServiceError::not_found(format!(
                "session '{}' is not served here any more ({why}); the {what} was not applied",
                shown_id(&record.session)
            )));
        }
        let Some(j) = journal.as_mut() else {
            return Err(ServiceError::new(
                StatusCode::Unavailable,
                format!("the journal is not open (see the server's log); the {what} was not applied, retry later"),
            ));
        };
        record.seq = self.journal_seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        match j.append(&record) {
            Ok(()) => {
                drop(journal);
                if self.health.borrow().journal.is_some() {
                    self.set_health(|h| h.journal = None);
                }
                Ok(Some(record.seq))
            }
            Err(e) => {
                drop(journal);
                let message = format!("cannot append to the journal: {e}");
                self.set_health(|h| h.journal = Some(message.clone()));
                Err(ServiceError::new(
                    StatusCode::Unavailable,
                    format!("{message}; the {what} was not applied, retry later"),
                ))
            }
        }
    }

    /// Appends transition `t` of session `s` (a return or a failed candidate) to the journal and
    /// moves the session's `journal_seq` to it; see [`Durability::append`]. The transition
    /// is applied only after this succeeds.
    pub(super) fn transition(&self, s: &mut Session, t: &Transition) -> ServiceResult<()> {
        let mut record = journal::Record::new(journal::Event::Return, &s.id);
        record.prev = Some(s.journal_seq);
        let what = match t {
            Transition::Returned(r) => {
                record.episode.clone_from(&r.episode);
                record.candidate = r.candidate;
                record.generation = r.generation;
                record.episode_return = r.episode_return;
                "return"
            }
            Transition::Failed(f) => {
                record.episode = f.episode.clone().unwrap_or_default();
                record.candidate = Some(f.candidate);
                record.generation = f.generation;
                record.failed = Some(f.reason.clone());
                "failure"
            }
        };
        if let Some(seq) = self.append(record, what)? {
            s.journal_seq = seq;
        }
        Ok(())
    }

    /// The journal record of session `s`'s creation (its whole state, as a checkpoint holds it).
    pub(super) fn created(&self, s: &mut Session) -> ServiceResult<()> {
        if self.checkpoint_path.is_none() {
            return Ok(());
        }
        let mut record = journal::Record::new(journal::Event::Created, &s.id);
        record.state = Some(
            serde_json::to_value(&*s)
                .map_err(|e| ServiceError::new(StatusCode::Internal, format!("session state: {e}")))?,
        );
        if let Some(seq) = self.append(record, "session")? {
            s.journal_seq = seq;
        }
        Ok(())
    }

    /// The journal record of session `s`'s close (by `CloseSession` or idle expiry).
    pub(super) fn closed(&self, s: &mut Session) -> ServiceResult<()> {
        let mut record = journal::Record::new(journal::Event::Closed, &s.id);
        record.prev = Some(s.journal_seq);
        if let Some(seq) = self.append(record, "close")? {
            s.journal_seq = seq;
        }
        Ok(())
    }
}

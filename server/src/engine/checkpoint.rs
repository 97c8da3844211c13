//! Checkpoints: every session to one JSON file, atomically, and back.

use super::state::{Session, Slot};
use super::{Engine, EngineConfig, lock};
use crate::learner::{EpisodicLearner, Learner};
use crate::observer::SessionChange;
use crate::service::{Code, ServiceError, ServiceResult};
use grl_proto::v1 as pb;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The checkpoint file's contents.
#[derive(Serialize, Deserialize)]
pub(super) struct CheckpointFile {
    pub(super) format: u32,
    pub(super) sessions: Vec<Session>,
}

/// The version of the checkpoint file's layout.
const CHECKPOINT_FORMAT: u32 = 1;

impl Engine {
    /// An engine with the sessions of the checkpoint at `from`, each where it was: the same
    /// learner state (so the same candidates for the same seed) and the returns already reported
    /// for the current generation; episodes that were running are gone and their candidates
    /// pending again.
    pub fn resume(config: EngineConfig, from: &Path) -> ServiceResult<Engine> {
        let text = std::fs::read_to_string(from).map_err(|e| {
            ServiceError::new(Code::FailedPrecondition, format!("cannot read checkpoint {}: {e}", from.display()))
        })?;
        let file: CheckpointFile = serde_json::from_str(&text)
            .map_err(|e| ServiceError::invalid(format!("checkpoint {} is not valid: {e}", from.display())))?;
        if file.format != CHECKPOINT_FORMAT {
            return Err(ServiceError::invalid(format!("checkpoint format {} is not {CHECKPOINT_FORMAT}", file.format)));
        }
        let engine = Engine::new(config);
        {
            let mut map = engine.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner);
            for mut s in file.sessions {
                engine.check_resumed(&mut s)?;
                for slot in &mut s.slots {
                    if matches!(slot, Slot::Running { .. }) {
                        *slot = Slot::Pending;
                    }
                }
                engine.observe_session(SessionChange::Resumed, &s.info());
                tracing::info!(session = %s.id, generation = s.learner.status().generation, "resumed session");
                map.insert(s.id.clone(), Arc::new(Mutex::new(s)));
            }
        }
        Ok(engine)
    }

    /// Checks a session read from a checkpoint before it is served: its spec must still build a
    /// session, whose action map, policy and state encoder replace the stored ones (derived data:
    /// a damaged copy must not reach the mapping code), and its learner must be the spec's kind,
    /// dimension and generation size, with one slot per candidate and finite returns.
    fn check_resumed(&self, s: &mut Session) -> ServiceResult<()> {
        let bad = |what: String| ServiceError::invalid(format!("checkpoint session {}: {what}", s.id));
        let spec = pb::SessionSpec::decode(s.spec.as_slice()).map_err(|e| bad(format!("spec: {e}")))?;
        let fresh = self.build_session(&spec).map_err(|e| bad(format!("spec: {e}")))?;
        let kind = |l: &Learner| std::mem::discriminant(l);
        if kind(&s.learner) != kind(&fresh.learner)
            || s.learner.dim() != fresh.learner.dim()
            || s.learner.candidates().len() != fresh.learner.candidates().len()
        {
            return Err(bad(format!(
                "the learner ({} parameters, {} candidates) is not the spec's ({} parameters, {} candidates)",
                s.learner.dim(),
                s.learner.candidates().len(),
                fresh.learner.dim(),
                fresh.learner.candidates().len()
            )));
        }
        if s.slots.len() != s.learner.candidates().len() {
            return Err(bad(format!("{} slots for {} candidates", s.slots.len(), s.learner.candidates().len())));
        }
        let power = matches!(s.learner, Learner::Power(_));
        for slot in &s.slots {
            if let Slot::Done { episode_return: r } = slot
                && !(r.is_finite() && (!power || *r >= 0.0))
            {
                return Err(bad(format!("a reported return of {r}")));
            }
        }
        s.map = fresh.map;
        s.policy = fresh.policy;
        s.encoder = fresh.encoder;
        s.horizon = fresh.horizon;
        Ok(())
    }

    /// Writes every session to the checkpoint file (atomically, see [`write_atomically`]).
    pub fn write_checkpoint(&self) -> ServiceResult<pb::CheckpointResponse> {
        let Some(path) = &self.config.checkpoint_path else {
            return Err(ServiceError::new(Code::FailedPrecondition, "checkpoints are disabled (no checkpoint path)"));
        };
        let _guard = self.checkpoint_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let sessions: Vec<Arc<Mutex<Session>>> =
            self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values().cloned().collect();
        let mut parts = Vec::with_capacity(sessions.len());
        for s in &sessions {
            let s = lock(s);
            parts.push(serde_json::to_string(&*s).map_err(|e| ServiceError::new(Code::Internal, e.to_string()))?);
        }
        let text = format!("{{\"format\":{CHECKPOINT_FORMAT},\"sessions\":[{}]}}", parts.join(","));
        let io = |e: std::io::Error| {
            ServiceError::new(Code::Internal, format!("writing checkpoint {}: {e}", path.display()))
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        write_atomically(path, text.as_bytes()).map_err(io)?;
        tracing::debug!(path = %path.display(), sessions = sessions.len(), "checkpoint written");
        Ok(pb::CheckpointResponse { path: path.display().to_string(), sessions: sessions.len() as u32 })
    }
}

/// Replaces `path` by `bytes` so that a crash leaves either the old file or the new one: the
/// bytes go to a temporary file with a name unique to this process and call (so two writers
/// never share one) in the same directory, which is fsynced, renamed over `path`, and then the
/// directory is fsynced so that the rename itself is durable. A failed write removes its
/// temporary file.
///
/// # Errors
/// The I/O error of the step that failed.
pub fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::sync::atomic::{AtomicU64, Ordering};
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    let tmp =
        path.with_file_name(format!(".{name}.{}.{}.tmp", std::process::id(), WRITES.fetch_add(1, Ordering::Relaxed)));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // The directory entry: without this a power loss may forget the rename.
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    std::fs::File::open(dir)?.sync_all()
}

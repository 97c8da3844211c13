//! Idle sessions: a session no call reached for longer than the configured idle time is saved
//! on its own (a one-session checkpoint that `--resume` takes) and closed, so an abandoned run
//! does not hold its memory and its slot for ever.

use super::checkpoint::{CHECKPOINT_FORMAT, write_atomically};
use super::session::Session;
use super::{Engine, lock};
use crate::observer::SessionChange;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

impl Engine {
    /// Closes every session that no `Act` or `ReportReturn` reached for longer than `idle`,
    /// after saving each to `<checkpoint dir>/expired/<session id>.json` (a checkpoint of that
    /// one session, which `--resume` takes). A session whose save fails stays open (and is
    /// tried again next time); without checkpoints nothing is saved and the session is closed
    /// with a warning. Returns the ids closed.
    pub fn expire_idle_sessions(&self, idle: Duration) -> Vec<String> {
        let now = Instant::now();
        let candidates: Vec<(String, Arc<Mutex<Session>>)> = self
            .sessions
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .filter(|(_, s)| now.duration_since(lock(s).last_active) > idle)
            .map(|(id, s)| (id.clone(), Arc::clone(s)))
            .collect();
        let mut closed = Vec::new();
        for (id, s) in candidates {
            // The save, the close's journal record and the removal happen on one side of a
            // checkpoint's journal switch (see `journal`).
            let _closing = self.membership.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let mut session = lock(&s);
            if now.duration_since(session.last_active) <= idle {
                continue; // woke up meanwhile
            }
            let saved = match self.config.checkpoint_path.as_deref().and_then(Path::parent) {
                None if self.config.checkpoint_path.is_none() => {
                    tracing::warn!(session = %id, "idle session closed without a save: checkpoints are off");
                    Ok(None)
                }
                dir => {
                    let file = dir.unwrap_or(Path::new(".")).join("expired").join(format!("{id}.json"));
                    serde_json::to_string(&*session)
                        .map_err(std::io::Error::other)
                        .and_then(|one| {
                            std::fs::create_dir_all(file.parent().unwrap_or(Path::new(".")))?;
                            let text = format!("{{\"format\":{CHECKPOINT_FORMAT},\"sessions\":[{one}]}}");
                            write_atomically(&file, text.as_bytes())
                        })
                        .map(|()| Some(file))
                }
            };
            let file = match saved {
                Ok(file) => file,
                Err(e) => {
                    tracing::error!(session = %id, "idle session not closed: cannot save it: {e}");
                    continue;
                }
            };
            if let Err(e) = self.durability.closed(&mut session) {
                tracing::error!(session = %id, "idle session not closed: {}", e.message);
                continue;
            }
            let info = session.info();
            drop(session);
            self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&id);
            self.waits_closed(&id);
            tracing::info!(session = %id, saved = ?file, "idle session expired and closed");
            self.observe_session(SessionChange::Closed, &info);
            closed.push(id);
        }
        closed
    }
}

//! Checkpoints: every session to one JSON file, atomically, and back; the background writer
//! that takes checkpoint requests off the request path and coalesces them.

use super::state::{Session, Slot};
use super::{Engine, EngineConfig, lock};
use crate::learner::{EpisodicLearner, Learner};
use crate::observer::SessionChange;
use crate::service::{Code, ServiceError, ServiceResult};
use grl_proto::v1 as pb;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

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
                map.insert(s.id.clone(), Arc::new(Mutex::new(s)));
            }
        }
        engine.replay_journal(from);
        for s in engine.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values() {
            let s = lock(s);
            engine.observe_session(SessionChange::Resumed, &s.info());
            tracing::info!(session = %s.id, generation = s.learner.status().generation, "resumed session");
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
        let fresh = self.build_session(&spec, &s.owner).map_err(|e| bad(format!("spec: {}", e.message)))?;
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
        s.learner_bytes = fresh.learner_bytes;
        Ok(())
    }

    /// Applies the journal records of `from`'s journal that its sessions had not applied when
    /// it was written (see [`super::journal`]).
    fn replay_journal(&self, from: &Path) {
        let (records, bad) = super::journal::read(from);
        if bad > 0 {
            tracing::warn!(lines = bad, "journal lines that could not be read (torn by a crash?) were skipped");
        }
        let (mut applied, mut skipped) = (0usize, 0usize);
        let sessions = self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        for r in &records {
            self.journal_seq.fetch_max(r.seq, std::sync::atomic::Ordering::Relaxed);
            let Some(s) = sessions.get(&r.session) else {
                skipped += 1;
                continue;
            };
            let mut s = lock(s);
            if r.seq <= s.journal_seq {
                continue;
            }
            let fits = match r.candidate {
                None => s.is_external(),
                Some(c) => {
                    r.generation == s.learner.status().generation && matches!(s.slots.get(c), Some(Slot::Pending))
                }
            };
            if !fits || !r.episode_return.is_finite() {
                tracing::warn!(seq = r.seq, session = %r.session, "journal record does not fit the checkpoint; skipped");
                skipped += 1;
                continue;
            }
            let applied_record = match (&r.failed, r.candidate) {
                (Some(reason), Some(c)) => s.apply_failure(c, reason.clone()),
                (Some(_), None) => {
                    tracing::warn!(seq = r.seq, "journal record of a failure without a candidate; skipped");
                    skipped += 1;
                    continue;
                }
                (None, _) => s.apply_return(r.candidate, r.episode_return),
            };
            match applied_record {
                Ok(_) => {
                    s.journal_seq = r.seq;
                    applied += 1;
                }
                Err(e) => {
                    tracing::warn!(seq = r.seq, "journal record not applied: {}", e.message);
                    skipped += 1;
                }
            }
        }
        if applied + skipped > 0 {
            tracing::info!(applied, skipped, "replayed the return journal written after the checkpoint");
        }
    }

    /// Writes every session to the checkpoint file (atomically, see [`write_atomically`]) now,
    /// on the calling thread, and then deletes the journal files it holds. Health follows the
    /// outcome.
    pub fn write_checkpoint(&self) -> ServiceResult<pb::CheckpointResponse> {
        let result = self.write_checkpoint_inner();
        match &result {
            Ok(_) => self.set_health(|h| h.checkpoint = None),
            Err(e) => self.set_health(|h| h.checkpoint = Some(e.message.clone())),
        }
        result
    }

    fn write_checkpoint_inner(&self) -> ServiceResult<pb::CheckpointResponse> {
        let Some(path) = &self.config.checkpoint_path else {
            return Err(ServiceError::new(Code::FailedPrecondition, "checkpoints are disabled (no checkpoint path)"));
        };
        let _guard = self.checkpoint_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Err(why) = self.check_fence() {
            return Err(ServiceError::new(
                Code::FailedPrecondition,
                format!("no checkpoint written: this server does not own its sessions any more ({why})"),
            ));
        }
        // Appends from now on go to a new journal file; the old ones are in this snapshot.
        let held_journal = {
            let mut journal = self.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            match journal.as_mut().map(super::journal::Journal::rotate) {
                Some(Ok(index)) => Some(index),
                Some(Err(e)) => {
                    tracing::warn!("cannot start a new journal file: {e}; the current one stays");
                    None
                }
                None => None,
            }
        };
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
        if let Some(index) = held_journal {
            let journal = self.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if let Some(j) = journal.as_ref() {
                j.remove_through(index);
            }
        }
        tracing::debug!(path = %path.display(), sessions = sessions.len(), "checkpoint written");
        Ok(pb::CheckpointResponse { path: path.display().to_string(), sessions: sessions.len() as u32 })
    }
}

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
            let saved = {
                let s = lock(&s);
                if now.duration_since(s.last_active) <= idle {
                    continue; // woke up meanwhile
                }
                match self.config.checkpoint_path.as_deref().and_then(Path::parent) {
                    None if self.config.checkpoint_path.is_none() => {
                        tracing::warn!(session = %id, "idle session closed without a save: checkpoints are off");
                        Ok(None)
                    }
                    dir => {
                        let file = dir.unwrap_or(Path::new(".")).join("expired").join(format!("{id}.json"));
                        serde_json::to_string(&*s)
                            .map_err(std::io::Error::other)
                            .and_then(|one| {
                                std::fs::create_dir_all(file.parent().unwrap_or(Path::new(".")))?;
                                let text = format!("{{\"format\":{CHECKPOINT_FORMAT},\"sessions\":[{one}]}}");
                                write_atomically(&file, text.as_bytes())
                            })
                            .map(|()| Some(file))
                    }
                }
            };
            match saved {
                Ok(file) => {
                    let removed = self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&id);
                    if let Some(s) = removed {
                        let info = lock(&s).info();
                        tracing::info!(session = %id, saved = ?file, "idle session expired and closed");
                        self.observe_session(SessionChange::Closed, &info);
                        closed.push(id);
                    }
                }
                Err(e) => tracing::error!(session = %id, "idle session not closed: cannot save it: {e}"),
            }
        }
        closed
    }
}

/// Checkpoint requests and their outcome, shared by the engine and its [`CheckpointWriter`].
#[derive(Default)]
pub(super) struct Requests {
    state: Mutex<RequestState>,
    /// The writer waits here for work.
    wake: Condvar,
    /// Callers of [`Engine::checkpoint_now`] wait here for their write.
    done: Condvar,
}

#[derive(Default)]
struct RequestState {
    /// A writer thread runs: requests are queued, not written by the caller.
    running: bool,
    stop: bool,
    /// Tickets: requests made, the newest one a write started for, and finished writes.
    requested: u64,
    started: u64,
    finished: u64,
    last: Option<ServiceResult<pb::CheckpointResponse>>,
}

/// How often the writer syncs the return journal and retries a failed checkpoint.
const WRITER_TICK: Duration = Duration::from_secs(1);

impl Engine {
    /// Asks for a checkpoint without waiting for it: the writer thread, when one runs, writes
    /// one checkpoint for every burst of requests; without a writer (the engine used as a
    /// library) it is written now, on this thread.
    pub fn checkpoint_soon(&self, why: &str) {
        let mut st = self.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if st.running {
            st.requested += 1;
            self.checkpoints.wake.notify_one();
            return;
        }
        drop(st);
        if let Err(e) = self.write_checkpoint() {
            tracing::error!("checkpoint {why} failed: {}", e.message);
        }
    }

    /// A checkpoint that contains everything acknowledged before this call, and its outcome:
    /// queued to the writer thread (and waited for) when one runs, else written here.
    pub fn checkpoint_now(&self) -> ServiceResult<pb::CheckpointResponse> {
        let mut st = self.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if !st.running {
            drop(st);
            return self.write_checkpoint();
        }
        st.requested += 1;
        let ticket = st.requested;
        self.checkpoints.wake.notify_one();
        while st.finished < ticket && st.running {
            st = self.checkpoints.done.wait(st).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
        match (&st.last, st.finished >= ticket) {
            (Some(result), true) => result.clone(),
            _ => {
                drop(st);
                self.write_checkpoint()
            }
        }
    }

    /// Starts the background checkpoint writer: from now on [`Engine::checkpoint_soon`] only
    /// queues a request. It also `fsync`s the return journal every second and retries a failed
    /// checkpoint every second until one succeeds (so a disk that fills and empties again heals
    /// without help). Nothing is written when checkpoints are off.
    #[must_use]
    pub fn start_checkpoint_writer(engine: &Arc<Engine>) -> CheckpointWriter {
        engine.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner).running = true;
        let e = Arc::clone(engine);
        let thread = std::thread::Builder::new()
            .name("grl-checkpoint".into())
            .spawn(move || e.writer_loop())
            .expect("the checkpoint writer thread starts");
        CheckpointWriter { engine: Arc::clone(engine), thread: Some(thread) }
    }

    fn writer_loop(&self) {
        let mut last_sync = Instant::now();
        loop {
            let mut st = self.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            while !st.stop && st.requested == st.started {
                let failed = matches!(st.last, Some(Err(_)));
                let (next, timeout) = self
                    .checkpoints
                    .wake
                    .wait_timeout(st, WRITER_TICK)
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                st = next;
                if timeout.timed_out() {
                    if failed && st.requested == st.started {
                        st.requested += 1; // retry the failed checkpoint
                    }
                    break;
                }
            }
            if st.stop {
                st.running = false;
                self.checkpoints.done.notify_all();
                return;
            }
            let work = st.requested > st.started;
            st.started = st.requested;
            drop(st);
            if last_sync.elapsed() >= WRITER_TICK {
                self.sync_journal();
                last_sync = Instant::now();
            }
            if !work {
                continue;
            }
            let result = self.write_checkpoint();
            match &result {
                Ok(r) => tracing::debug!(path = %r.path, sessions = r.sessions, "checkpoint written"),
                Err(e) => tracing::error!("checkpoint failed: {}", e.message),
            }
            let mut st = self.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            st.finished = st.started;
            st.last = Some(result);
            self.checkpoints.done.notify_all();
        }
    }

    fn sync_journal(&self) {
        let journal = self.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(Err(e)) = journal.as_ref().map(super::journal::Journal::sync) {
            tracing::warn!("cannot fsync the return journal: {e}");
        }
    }
}

/// The running background checkpoint writer ([`Engine::start_checkpoint_writer`]). Dropping it
/// stops the thread after the write in progress, if any (queued requests are then written by
/// their callers).
pub struct CheckpointWriter {
    engine: Arc<Engine>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl CheckpointWriter {
    /// Stops the writer and waits for its thread (at most one write in progress).
    pub fn stop(mut self) {
        self.signal_stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    fn signal_stop(&self) {
        let mut st = self.engine.checkpoints.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        st.stop = true;
        self.engine.checkpoints.wake.notify_one();
    }
}

impl Drop for CheckpointWriter {
    fn drop(&mut self) {
        self.signal_stop();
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

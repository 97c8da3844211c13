//! Checkpoints: every session to one JSON file, atomically, and back; the background writer
//! that takes checkpoint requests off the request path and coalesces them.

use super::session::{Failure, Return, Session, Slot, Transition};
use super::{Engine, EngineConfig, lock};
use crate::learner::{EpisodicLearner, Learner};
use crate::observer::SessionChange;
use crate::service::{ServiceError, ServiceResult, StatusCode, shown_id};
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
    /// The last journal sequence number handed out when the snapshot was taken: a resumed
    /// engine numbers its records after it (and after every number the journal holds), so a
    /// number is never used twice — not even after a clean stop emptied the journal.
    #[serde(default)]
    pub(super) journal_seq: u64,
    pub(super) sessions: Vec<Session>,
}

/// The version of the checkpoint file's layout.
pub(super) const CHECKPOINT_FORMAT: u32 = 1;

impl Engine {
    /// An engine with the sessions of the checkpoint at `from` and of its journal, each where it
    /// was: the same learner state (so the same candidates for the same seed) and the returns
    /// already reported for the current generation; episodes that were running are gone and
    /// their candidates pending again. Without a checkpoint file the journal alone is replayed
    /// (a server killed before its first checkpoint).
    ///
    /// # Errors
    ///
    /// `FAILED_PRECONDITION` when there is neither a checkpoint nor a journal at `from`, or when
    /// the journal holds a record it cannot place (see [`super::journal`]); `INVALID_ARGUMENT`
    /// for a checkpoint that does not parse or holds a session that does not check.
    pub fn resume(config: EngineConfig, from: &Path) -> ServiceResult<Engine> {
        let file = match std::fs::read_to_string(from) {
            Ok(text) => {
                let file: CheckpointFile = serde_json::from_str(&text)
                    .map_err(|e| ServiceError::invalid(format!("checkpoint {} is not valid: {e}", from.display())))?;
                if file.format != CHECKPOINT_FORMAT {
                    return Err(ServiceError::invalid(format!(
                        "checkpoint format {} is not {CHECKPOINT_FORMAT}",
                        file.format
                    )));
                }
                file
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && super::journal::exists(from) => {
                tracing::warn!(
                    checkpoint = %from.display(),
                    "no checkpoint file: resuming from the journal alone (the last run stopped before its first checkpoint)"
                );
                CheckpointFile { format: CHECKPOINT_FORMAT, journal_seq: 0, sessions: Vec::new() }
            }
            Err(e) => {
                return Err(ServiceError::new(
                    StatusCode::FailedPrecondition,
                    format!("cannot read checkpoint {}: {e}", from.display()),
                ));
            }
        };
        let engine = Engine::new(config);
        let mut last_seq = file.journal_seq;
        {
            let mut map = engine.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner);
            for mut s in file.sessions {
                engine.check_resumed(&mut s)?;
                last_seq = last_seq.max(s.journal_seq);
                map.insert(s.id.clone(), Arc::new(Mutex::new(s)));
            }
        }
        engine.durability.journal_seq.fetch_max(last_seq, std::sync::atomic::Ordering::Relaxed);
        // What the checkpoint holds, and the journal found on disk: already written and synced.
        engine.counters.checkpointed_seq.store(file.journal_seq, std::sync::atomic::Ordering::Relaxed);
        engine.counters.synced_seq.store(last_seq, std::sync::atomic::Ordering::Relaxed);
        engine.replay_journal(from)?;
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
        let fresh = Session::from_spec(&spec, &s.owner, &self.config.limits)
            .map_err(|e| bad(format!("spec: {}", e.message)))?;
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
        for slot in &mut s.slots {
            if matches!(slot, Slot::Running { .. }) {
                *slot = Slot::Pending;
            }
        }
        if s.slots.len() != s.learner.candidates().len() {
            return Err(bad(format!("{} slots for {} candidates", s.slots.len(), s.learner.candidates().len())));
        }
        for slot in &s.slots {
            if let Slot::Done { episode_return: r } = slot
                && s.learner.check_return(*r).is_err()
            {
                return Err(bad(format!("a reported return of {r}")));
            }
        }
        s.map = fresh.map;
        s.driver = fresh.driver;
        s.horizon = fresh.horizon;
        s.learner_bytes = fresh.learner_bytes;
        Ok(())
    }

    /// Applies the journal records of `from`'s journal that its sessions had not applied when
    /// it was written (see [`super::journal`]), in sequence order: creations add a session,
    /// closes remove one, returns and failures are applied to their session. A record already
    /// in the checkpoint (its number at most the session's `journal_seq`) is passed over.
    ///
    /// # Errors
    ///
    /// `FAILED_PRECONDITION` naming every record that cannot be placed — a session neither in
    /// the checkpoint nor created in the journal, a break in a session's chain of records, a
    /// return that does not fit its generation — rather than starting without them.
    fn replay_journal(&self, from: &Path) -> ServiceResult<()> {
        use super::journal::Event;
        let (records, bad) = super::journal::read(from);
        if bad > 0 {
            tracing::warn!(lines = bad, "journal lines that could not be read (torn by a crash?) were skipped");
        }
        // Sessions closed in the journal: their earlier records may be of a session the
        // checkpoint no longer holds.
        let closed: std::collections::HashSet<&str> =
            records.iter().filter(|r| r.event == Event::Closed).map(|r| r.session.as_str()).collect();
        let (mut applied, mut in_checkpoint) = (0usize, 0usize);
        let mut unplaced: Vec<String> = Vec::new();
        let mut sessions = self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner);
        for r in &records {
            self.durability.journal_seq.fetch_max(r.seq, std::sync::atomic::Ordering::Relaxed);
            let mut refuse = |why: String| {
                unplaced.push(format!("record {} ({:?}, session {}): {why}", r.seq, r.event, shown_id(&r.session)))
            };
            if r.event == Event::Created {
                if sessions.contains_key(&r.session) {
                    in_checkpoint += 1;
                    continue;
                }
                let Some(state) = &r.state else {
                    refuse("a creation without the session's state".into());
                    continue;
                };
                let mut s: Session = match Session::deserialize(state) {
                    Ok(s) => s,
                    Err(e) => {
                        refuse(format!("the session's state does not parse: {e}"));
                        continue;
                    }
                };
                if s.id != r.session {
                    refuse(format!("the state is of session {}", shown_id(&s.id)));
                    continue;
                }
                if let Err(e) = self.check_resumed(&mut s) {
                    refuse(e.message);
                    continue;
                }
                s.journal_seq = r.seq;
                sessions.insert(s.id.clone(), Arc::new(Mutex::new(s)));
                applied += 1;
                continue;
            }
            let Some(session) = sessions.get(&r.session).cloned() else {
                if closed.contains(r.session.as_str()) {
                    in_checkpoint += 1; // closed before the checkpoint was written
                } else {
                    refuse("no such session in the checkpoint, and the journal does not create it".into());
                }
                continue;
            };
            let mut s = lock(&session);
            if r.seq <= s.journal_seq {
                in_checkpoint += 1;
                continue;
            }
            if let Some(prev) = r.prev
                && prev != s.journal_seq
            {
                refuse(format!(
                    "it follows record {prev}, but the session's last record is {} (records are missing between)",
                    s.journal_seq
                ));
                continue;
            }
            if r.event == Event::Closed {
                drop(s);
                sessions.remove(&r.session);
                applied += 1;
                continue;
            }
            let fits = match r.candidate {
                None => s.is_external(),
                Some(c) => {
                    r.generation == s.learner.status().generation && matches!(s.slots.get(c), Some(Slot::Pending))
                }
            };
            if !fits || !r.episode_return.is_finite() {
                refuse(format!(
                    "a return for candidate {:?} of generation {} does not fit the session (generation {})",
                    r.candidate,
                    r.generation,
                    s.learner.status().generation
                ));
                continue;
            }
            let transition = match (&r.failed, r.candidate) {
                (Some(reason), Some(candidate)) => Transition::Failed(Failure {
                    episode: (!r.episode.is_empty()).then(|| r.episode.clone()),
                    candidate,
                    generation: r.generation,
                    reason: reason.clone(),
                }),
                (Some(_), None) => {
                    refuse("a failure without a candidate".into());
                    continue;
                }
                (None, candidate) => Transition::Returned(Return {
                    episode: r.episode.clone(),
                    candidate,
                    generation: r.generation,
                    episode_return: r.episode_return,
                }),
            };
            let outcome = s.apply(&transition);
            // The live server moved the session's chain on before applying (and answered the
            // caller with the error if applying failed): so does the replay.
            s.journal_seq = r.seq;
            match outcome {
                Ok(_) => applied += 1,
                Err(e) => tracing::warn!(
                    seq = r.seq,
                    "journal record not applied, as it was not when it was written: {}",
                    e.message
                ),
            }
        }
        if !unplaced.is_empty() {
            let shown = unplaced.iter().take(5).cloned().collect::<Vec<_>>().join("; ");
            let message = format!(
                "the journal beside {} holds {} record(s) that cannot be placed after the checkpoint, so resuming would \
                 lose them: {shown}{}. Move the journal files (*.returns.*.jsonl) aside to resume from the checkpoint \
                 alone, knowing that those records are then lost",
                from.display(),
                unplaced.len(),
                if unplaced.len() > 5 { "; …" } else { "" }
            );
            tracing::error!("{message}");
            return Err(ServiceError::new(StatusCode::FailedPrecondition, message));
        }
        if applied + in_checkpoint > 0 {
            tracing::info!(applied, in_checkpoint, "replayed the journal written after the checkpoint");
        }
        Ok(())
    }

    /// Writes every session to the checkpoint file (atomically, see [`write_atomically`]) now,
    /// on the calling thread, and then deletes the journal files it holds. Health follows the
    /// outcome.
    pub fn write_checkpoint(&self) -> ServiceResult<pb::CheckpointResponse> {
        let result = self.write_checkpoint_inner();
        match &result {
            Ok(_) => self.durability.set_health(|h| h.checkpoint = None),
            Err(e) => {
                if self.config.checkpoint_path.is_some() {
                    self.counters.checkpoint_failures.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                self.durability.set_health(|h| h.checkpoint = Some(e.message.clone()));
            }
        }
        result
    }

    fn write_checkpoint_inner(&self) -> ServiceResult<pb::CheckpointResponse> {
        let Some(path) = &self.config.checkpoint_path else {
            return Err(ServiceError::new(
                StatusCode::FailedPrecondition,
                "checkpoints are disabled (no checkpoint path)",
            ));
        };
        let _guard = self.checkpoint_lock.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Err(why) = self.durability.check_fence() {
            return Err(ServiceError::new(
                StatusCode::FailedPrecondition,
                format!("no checkpoint written: this server does not own its sessions any more ({why})"),
            ));
        }
        // Appends from now on go to a new journal file; the old ones are in this snapshot. No
        // session is created or closed between the switch and the list of sessions taken below.
        let membership = self.membership.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let held_journal = {
            let mut journal = self.durability.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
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
        drop(membership);
        let mut parts = Vec::with_capacity(sessions.len());
        for s in &sessions {
            let s = lock(s);
            parts.push(serde_json::to_string(&*s).map_err(|e| ServiceError::new(StatusCode::Internal, e.to_string()))?);
        }
        // Read after every session's snapshot: at least every number a snapshot holds.
        let journal_seq = self.durability.journal_seq.load(std::sync::atomic::Ordering::Relaxed);
        let text = format!(
            "{{\"format\":{CHECKPOINT_FORMAT},\"journal_seq\":{journal_seq},\"sessions\":[{}]}}",
            parts.join(",")
        );
        let io = |e: std::io::Error| {
            ServiceError::new(StatusCode::Internal, format!("writing checkpoint {}: {e}", path.display()))
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        write_atomically(path, text.as_bytes()).map_err(io)?;
        self.counters.checkpointed(journal_seq);
        if let Some(index) = held_journal {
            let journal = self.durability.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if let Some(j) = journal.as_ref() {
                j.remove_through(index);
            }
        }
        tracing::debug!(path = %path.display(), sessions = sessions.len(), "checkpoint written");
        Ok(pb::CheckpointResponse { path: path.display().to_string(), sessions: sessions.len() as u32 })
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
    /// queues a request. It also `fsync`s the journal every second, probes a journal whose last
    /// append failed every second, and retries a failed checkpoint every second until one
    /// succeeds (so a disk that fills and empties again heals without help or traffic). Nothing
    /// is written when checkpoints are off.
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

    /// Syncs the journal; after a failed append (health names the journal) it first probes
    /// whether the journal can be written again, so that health heals without waiting for a
    /// call (one probe per [`WRITER_TICK`]).
    fn sync_journal(&self) {
        let mut journal = self.durability.journal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let Some(j) = journal.as_mut() else { return };
        if self.durability.health.borrow().journal.is_some() {
            let probed = j.probe();
            drop(journal);
            match probed {
                Ok(()) => {
                    tracing::info!("the journal can be written again");
                    self.durability.set_health(|h| h.journal = None);
                }
                Err(e) => tracing::debug!("the journal still cannot be written: {e}"),
            }
            return;
        }
        // Under the journal's lock: every record up to `seq` is written, so the sync makes it durable.
        let seq = self.durability.journal_seq.load(std::sync::atomic::Ordering::Relaxed);
        match j.sync() {
            Ok(()) => {
                self.counters.synced_seq.fetch_max(seq, std::sync::atomic::Ordering::Relaxed);
            }
            Err(e) => tracing::warn!("cannot fsync the journal: {e}"),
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

/// Why a server cannot take its checkpoint path ([`CheckpointLock::acquire`]).
#[derive(Debug, thiserror::Error)]
pub enum CheckpointLockError {
    /// Another live server holds the checkpoint.
    #[error(
        "the checkpoint {} is in use by another server ({holder}; lock file {}); two servers on one checkpoint \
         would overwrite each other's sessions: give this one its own checkpoint path (--checkpoint-dir), stop the \
         other, or make both members of one failover group ([failover] name)",
        checkpoint.display(),
        lock.display()
    )]
    Held {
        /// The checkpoint asked for.
        checkpoint: std::path::PathBuf,
        /// The lock file.
        lock: std::path::PathBuf,
        /// Who holds it, as the holder wrote it into the lock file.
        holder: String,
    },
    /// The lock file cannot be opened or locked.
    #[error("cannot lock {}: {source}", lock.display())]
    Io {
        /// The lock file.
        lock: std::path::PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
}

/// The lock that makes one server the only user of a checkpoint path: an `flock` on
/// `<checkpoint>.lock`, exclusive for a lone server and shared for the members of a failover
/// group (which decide among themselves through the owner file, `crate::failover`), so that a
/// lone server and a group never share a path, nor do two lone servers. The holder writes who
/// it is into the file (process id, host, start time) for the refusal's message. The
/// operating system releases the lock when the process ends, however it ends: a crashed
/// server never blocks its successor.
#[derive(Debug)]
pub struct CheckpointLock {
    _file: std::fs::File,
}

impl CheckpointLock {
    /// The lock file of `checkpoint`: `<checkpoint>.lock`.
    #[must_use]
    pub fn path_of(checkpoint: &Path) -> std::path::PathBuf {
        let name = checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        checkpoint.with_file_name(format!("{name}.lock"))
    }

    /// Takes the lock of `checkpoint` without waiting: shared for a failover group's member
    /// (`shared`), else exclusive.
    ///
    /// # Errors
    ///
    /// [`CheckpointLockError::Held`] naming the holder when another server has it.
    pub fn acquire(checkpoint: &Path, shared: bool) -> Result<CheckpointLock, CheckpointLockError> {
        use std::io::{Read, Seek, Write};
        let lock = Self::path_of(checkpoint);
        let io = |source| CheckpointLockError::Io { lock: lock.clone(), source };
        let mut file =
            std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&lock).map_err(io)?;
        // `File::try_lock*` is stable since 1.89; the server builds on 1.95 (its rerun dependency
        // needs it), whatever the workspace's declared minimum for the light crates.
        #[allow(clippy::incompatible_msrv)]
        let taken = if shared { file.try_lock_shared() } else { file.try_lock() };
        match taken {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = match holder.trim() {
                    "" => "a server that has not written its name yet".to_string(),
                    h => h.chars().take(200).collect(),
                };
                return Err(CheckpointLockError::Held { checkpoint: checkpoint.to_path_buf(), lock, holder });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        // Who holds it, for a refused server's message (with shared holders, the latest).
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let me = format!(
            "{}pid {} on host {}, since unix time {since}",
            if shared { "failover group member " } else { "" },
            std::process::id(),
            host.trim()
        );
        file.set_len(0).and_then(|()| file.rewind()).and_then(|()| file.write_all(me.as_bytes())).map_err(io)?;
        tracing::debug!(lock = %lock.display(), shared, "checkpoint lock taken");
        Ok(CheckpointLock { _file: file })
    }
}

/// Whether `checkpoint` has anything a resume would read: the checkpoint file or journal files.
#[must_use]
pub fn has_saved_state(checkpoint: &Path) -> bool {
    checkpoint.exists() || super::journal::exists(checkpoint)
}

/// Moves `checkpoint` and its journal files into a new folder beside them,
/// `superseded-<unix time>[-n]`, and returns it (`None` when there was nothing to move — no
/// checkpoint and only empty journal files, which are deleted): a
/// server started without `--resume` on a path an earlier run used keeps that run's sessions
/// out of its own checkpoint and journal, and loses none of them (they resume with
/// `--resume <folder>/<checkpoint name>`).
///
/// # Errors
///
/// The I/O error of the first move that failed.
pub fn set_aside(checkpoint: &Path) -> std::io::Result<Option<std::path::PathBuf>> {
    if !checkpoint.exists() && super::journal::all_empty(checkpoint) {
        // Nothing was recorded (a run that created no session leaves an empty journal file).
        super::journal::remove_empty(checkpoint);
        return Ok(None);
    }
    let dir = checkpoint.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let mut target = dir.join(format!("superseded-{since}"));
    let mut n = 1;
    while target.exists() {
        target = dir.join(format!("superseded-{since}-{n}"));
        n += 1;
    }
    std::fs::create_dir_all(&target)?;
    if checkpoint.exists() {
        std::fs::rename(checkpoint, target.join(checkpoint.file_name().unwrap_or_default()))?;
    }
    super::journal::move_files(checkpoint, &target)?;
    Ok(Some(target))
}

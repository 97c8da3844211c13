//! The engine: the one implementation of [`GrlService`].
//!
//! It keeps every session — its action map, policy, learner and the candidates of the current
//! generation — and every running episode, and records each operation.
//!
//! * `Act` with an empty episode id starts an episode and binds it to a pending candidate θ of
//!   the current generation (`UNAVAILABLE` when all are in flight); later steps use the same θ
//!   and the episode's own local bases. Steps must come in order; repeating the last step
//!   returns the same response, so a client may retry after a lost reply.
//! * `ReportReturn` closes the episode; when every candidate of the generation has its return,
//!   the learner updates and samples the next generation (external sessions update per episode).
//! * `RecordSteps` records steps that a client mapped itself (external sessions), validated like
//!   `Act`, idempotent per (sender, sequence), refused with `UNAVAILABLE` when an observer
//!   cannot take the batch without loss (see `client_steps`).
//! * An episode not heard from within the lease expires; its candidate is handed out again.
//! * A candidate whose action cannot be formed in floating point (an SPD action too
//!   ill-conditioned for `f64`, an overflow: `grl_actions::MappingError::is_unformable`) fails:
//!   the `Act` answers `FAILED_PRECONDITION` naming the session, the candidate and why
//!   ([`failed_candidate_message`]), its episode is closed, and the candidate counts as finished
//!   with no return — the learner scores it (CMA-ES ranks it last, PoWER gives it no weight, see
//!   [`crate::learner`]) and the next `Act` gets the next candidate. The failure is journaled and
//!   checkpointed like a return, and listed in the generation's `LearnerUpdate.failed`. An
//!   external session's tangent action whose action cannot be formed is refused with
//!   `FAILED_PRECONDITION` too (there is no candidate to fail).
//! * Invalid input is rejected before anything changes: a failed call leaves the session and its
//!   learner exactly as they were (the one exception: an `Act` that fails its candidate, above).
//! * Every call is told to the configured [`EngineObserver`]s (the recorder, the dashboard) once,
//!   with typed points (see [`crate::observer`]).
//! * `Checkpoint` (and, when configured, every generation update) writes all sessions to one
//!   JSON file atomically (write to `*.tmp`, then rename). Reported returns of the current
//!   generation are part of it; running episodes are not (their candidates are pending again
//!   after [`Engine::resume`]), so a resumed run hands out the same candidates for the same seed.

mod checkpoint;
mod client_steps;
mod durability;
mod idle;
mod journal;
mod session;
mod stats;
mod typed;

pub use checkpoint::{
    CheckpointLock, CheckpointLockError, CheckpointWriter, has_saved_state, set_aside, write_atomically,
};
pub use client_steps::MAX_CLIENT_ID_BYTES;
pub use stats::{CheckpointStats, EngineStats, FenceStats, JournalStats, SessionStats};
pub use typed::{TypedAct, TypedActed, TypedReturn, wire_point};

use crate::convert::Invalid;
use crate::limits::Limits;
use crate::observer::{ActObservation, Acted, EngineObserver, ReturnObservation, Returned, SessionChange};
use crate::service::{GrlService, ServiceError, ServiceResult, StatusCode, shown_id};
use grl_proto::v1 as pb;
use session::{ActInput, ActStep, ActedOwned, Failure, Session, StepContext, Transition};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// How the engine behaves.
#[derive(Clone)]
pub struct EngineConfig {
    /// An episode not heard from for this long expires and its candidate is handed out again.
    pub lease: Duration,
    /// Where `Checkpoint` writes; `None` disables checkpoints (the RPC fails with
    /// `FAILED_PRECONDITION`).
    pub checkpoint_path: Option<PathBuf>,
    /// Also write the checkpoint after every generation update.
    pub checkpoint_on_generation: bool,
    /// Every size a request controls (sessions, open episodes, populations, memory, …).
    pub limits: Limits,
    /// Who is told about every call, in this order (the MCAP recorder, the dashboard, …).
    pub observers: Vec<Arc<dyn EngineObserver>>,
    /// The failover claim this engine serves under (`crate::failover`): checked before every
    /// journal append and checkpoint write; once lost, the engine serves nothing. `None`: no
    /// failover group.
    pub fence: Option<Arc<crate::failover::Fence>>,
}

impl EngineConfig {
    /// This configuration with `observer` added after the others.
    #[must_use]
    pub fn observed_by(mut self, observer: impl EngineObserver + 'static) -> Self {
        self.observers.push(Arc::new(observer));
        self
    }
}

impl std::fmt::Debug for EngineConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineConfig")
            .field("lease", &self.lease)
            .field("checkpoint_path", &self.checkpoint_path)
            .field("checkpoint_on_generation", &self.checkpoint_on_generation)
            .field("limits", &self.limits)
            .field("observers", &self.observers.len())
            .field("fence", &self.fence.as_ref().map(|f| f.claim().to_string()))
            .finish()
    }
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            lease: Duration::from_secs(30),
            checkpoint_path: None,
            checkpoint_on_generation: false,
            limits: Limits::default(),
            observers: Vec::new(),
            fence: None,
        }
    }
}

/// The engine. Cheap to share (`Arc<Engine>`); all methods take `&self`.
pub struct Engine {
    config: EngineConfig,
    sessions: RwLock<BTreeMap<String, Arc<Mutex<Session>>>>,
    /// Distinguishes ids of this run from those of an earlier run of the same checkpoint.
    nonce: u32,
    /// Serialises checkpoint writers.
    checkpoint_lock: Mutex<()>,
    /// Serialises the changes of which sessions exist (`CreateSession`'s check of the limits, its
    /// journal record and its insert; closes and expiries) with a checkpoint's journal switch.
    membership: Mutex<()>,
    /// Requests for the background checkpoint writer, when one runs.
    checkpoints: checkpoint::Requests,
    /// The journal, the failover fence and the health ([`durability`]).
    durability: durability::Durability,
    /// The counters of [`Engine::stats`] that no session holds.
    counters: stats::Counters,
    /// The `Act` starts waiting for a candidate, by session ([`crate::waiting`]); an entry is
    /// made by the first start that waits and goes with its session.
    waits: Mutex<std::collections::HashMap<String, Arc<crate::waiting::StartWaits>>>,
}

/// The phrase every `FAILED_PRECONDITION` of an `Act` whose action cannot be formed in floating
/// point contains, for people; programs read the error's detail (`FailedCandidate`,
/// `ActionNotFormed`).
pub const ACTION_NOT_FORMED: &str = "action cannot be formed";

/// The message of the `FAILED_PRECONDITION` that `Act` answers when candidate `candidate` of
/// generation `generation` of `session` fails (its action cannot be formed, `reason`) — for
/// people; programs read the error's `FailedCandidate` detail.
#[must_use]
pub fn failed_candidate_message(session: &str, generation: u64, candidate: usize, reason: &str) -> String {
    format!(
        "session '{session}': candidate {candidate} of generation {generation} failed: {reason}; it is scored as failed \
         (CMA-ES ranks it below every return, PoWER gives it no weight) and the next Act with an empty episode_id \
         gets the next candidate"
    )
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn lock(s: &Mutex<Session>) -> MutexGuard<'_, Session> {
    s.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn invalid(e: Invalid) -> ServiceError {
    ServiceError::invalid(e.to_string())
}

impl Engine {
    /// An engine with no sessions.
    #[must_use]
    pub fn new(config: EngineConfig) -> Engine {
        Engine {
            sessions: RwLock::new(BTreeMap::new()),
            nonce: rand::random(),
            checkpoint_lock: Mutex::new(()),
            membership: Mutex::new(()),
            checkpoints: checkpoint::Requests::default(),
            durability: durability::Durability::new(config.checkpoint_path.clone(), config.fence.clone()),
            counters: stats::Counters::default(),
            waits: Mutex::new(std::collections::HashMap::new()),
            config,
        }
    }

    /// The recording's write state (`crate::record::Recorder::health`), part of the engine's
    /// health: `Some(error)` while recorded messages are being lost.
    pub fn report_recording(&self, error: Option<String>) {
        self.durability.report_recording(error);
    }

    /// Whether this engine still holds its failover claim (always, outside a failover group):
    /// re-reads the owner file when it changed (`crate::failover::Fence::check`). Once the claim
    /// is lost the engine is fenced for good: health says why, every session call answers
    /// `NOT_FOUND`, returns and checkpoints are refused.
    ///
    /// # Errors
    ///
    /// Why the engine is fenced.
    pub fn check_fence(&self) -> Result<(), String> {
        self.durability.check_fence()
    }

    /// The failover claim this engine serves under (e.g. `A (epoch 3)`), if any.
    #[must_use]
    pub fn fence_claim(&self) -> Option<String> {
        self.config.fence.as_ref().map(|f| f.claim().to_string())
    }

    /// Why the engine is fenced (`None`: it serves). Reads no file.
    #[must_use]
    pub fn fenced(&self) -> Option<&str> {
        self.durability.fenced()
    }

    /// What keeps the engine from serving now (nothing: `is_serving()`).
    #[must_use]
    pub fn health_now(&self) -> crate::service::Health {
        self.durability.health_now()
    }

    /// Where checkpoints are written (`None`: checkpoints are off).
    #[must_use]
    pub fn checkpoint_path(&self) -> Option<&std::path::Path> {
        self.config.checkpoint_path.as_deref()
    }

    /// `n` candidates of session `id` became pending (a new generation, expired leases): wakes
    /// up to `n` of its waiting starts ([`crate::waiting`]).
    fn candidates_freed(&self, id: &str, n: usize) {
        if n == 0 {
            return;
        }
        let waits = self.waits.lock().unwrap_or_else(std::sync::PoisonError::into_inner).get(id).cloned();
        if let Some(w) = waits {
            w.freed(n);
        }
    }

    /// Session `id` is gone: its waiting starts are woken (they are answered `NOT_FOUND`) and
    /// its entry dropped.
    fn waits_closed(&self, id: &str) {
        let waits = self.waits.lock().unwrap_or_else(std::sync::PoisonError::into_inner).remove(id);
        if let Some(w) = waits {
            w.closed();
        }
    }

    /// `Act` starts waiting for a candidate now, over all sessions ([`crate::waiting`]).
    #[must_use]
    pub fn waiting_starts(&self) -> usize {
        self.waits.lock().unwrap_or_else(std::sync::PoisonError::into_inner).values().map(|w| w.waiting()).sum()
    }

    /// A call (a return, or an `Act` that failed the last candidate) completed a generation:
    /// logs it, wakes the starts waiting for its candidates, tells the observers and, when
    /// configured, checkpoints.
    fn generation_completed(&self, u: &pb::LearnerUpdate) {
        self.candidates_freed(&u.session_id, u.status.as_ref().map_or(0, |s| s.generation_size as usize));
        tracing::info!(
            session = %u.session_id,
            generation = u.status.as_ref().map_or(0, |s| s.generation),
            mean_return = u.status.as_ref().map_or(f64::NAN, |s| s.mean_return),
            failed = u.failed.len(),
            "generation complete"
        );
        for o in &self.config.observers {
            o.learner_update(u);
        }
        if self.config.checkpoint_on_generation && self.config.checkpoint_path.is_some() {
            self.checkpoint_soon("after a generation update");
        }
    }

    fn observe_session(&self, change: SessionChange, info: &pb::SessionInfo) {
        let time = now_ns();
        for o in &self.config.observers {
            o.session(change, info, time);
        }
    }

    fn session(&self, id: &str) -> ServiceResult<Arc<Mutex<Session>>> {
        if id.is_empty() {
            return Err(ServiceError::invalid("session_id is empty"));
        }
        if let Some(why) = self.fenced() {
            return Err(ServiceError::not_found(format!(
                "session '{}' is not served here any more ({why})",
                shown_id(id)
            )));
        }
        self.sessions
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get(id)
            .cloned()
            .ok_or_else(|| ServiceError::not_found(format!("session '{}' not found", shown_id(id))))
    }

    /// What a call's transition needs from outside its session, now.
    fn step_context(&self) -> StepContext {
        StepContext {
            now: std::time::Instant::now(),
            lease: self.config.lease,
            max_open_episodes: self.config.limits.max_open_episodes,
            nonce: self.nonce,
        }
    }

    /// An `Act` on locked session `s`; `update` receives the learner update when the call failed
    /// a candidate and that completed the generation.
    fn act_locked(
        &self,
        s: &mut Session,
        req: &ActInput<'_>,
        ctx: &StepContext,
        update: &mut Option<pb::LearnerUpdate>,
    ) -> ServiceResult<ActedOwned> {
        let step = s.act_typed(req, ctx);
        let expired = self.counters.take_expired(s);
        self.candidates_freed(&s.id, expired);
        match step? {
            ActStep::Acted(acted) => Ok(acted),
            ActStep::Failed(f) => Err(self.fail_candidate(s, f, update)),
        }
    }

    /// A server-side candidate whose action cannot be formed
    /// ([`grl_actions::MappingError::is_unformable`]): the failure is journaled, then applied —
    /// its episode (if one was open) closes and its slot is failed, which may complete the
    /// generation (`update`) — and the `Act` answers `FAILED_PRECONDITION`
    /// ([`failed_candidate_message`], with the detail `FailedCandidate`). Nothing changes if the
    /// journal cannot be written (`UNAVAILABLE`, as for a return).
    fn fail_candidate(&self, s: &mut Session, f: Failure, update: &mut Option<pb::LearnerUpdate>) -> ServiceError {
        tracing::warn!(session = %s.id, generation = f.generation, candidate = f.candidate, "candidate failed: {}", f.reason);
        let message = failed_candidate_message(&s.id, f.generation, f.candidate, &f.reason);
        let detail = pb::FailedCandidate {
            generation: f.generation,
            candidate: u32::try_from(f.candidate).unwrap_or(u32::MAX),
            reason: f.reason.clone(),
        };
        let t = Transition::Failed(f);
        if let Err(err) = self.durability.transition(s, &t) {
            return err;
        }
        match s.apply(&t) {
            Ok(u) => *update = u,
            Err(err) => return err,
        }
        ServiceError::new(StatusCode::FailedPrecondition, message)
            .with_detail(crate::service::Detail::FailedCandidate(detail))
    }

    /// A `ReportReturn` on locked session `s`: the return is journaled, then applied.
    fn report_locked(&self, s: &mut Session, req: &pb::ReportReturnRequest) -> ServiceResult<Reported> {
        let r = s.report(req, &self.step_context());
        let expired = self.counters.take_expired(s);
        self.candidates_freed(&s.id, expired);
        let r = r?;
        let (candidate, generation, episode_return) = (r.candidate, r.generation, r.episode_return);
        let t = Transition::Returned(r);
        self.durability.transition(s, &t)?;
        let update = s.apply(&t)?;
        let advanced = update.is_some() || candidate.is_none();
        let response = pb::ReportReturnResponse { status: Some(s.status()), generation_advanced: advanced };
        Ok(Reported { response, update, generation, episode_return })
    }
}

/// What an accepted `ReportReturn` did.
struct Reported {
    response: pb::ReportReturnResponse,
    /// The learner update when the report completed a generation.
    update: Option<pb::LearnerUpdate>,
    /// The generation the episode rolled out.
    generation: u64,
    /// The return accepted: `episode_return`, else the sum of `rewards`.
    episode_return: f64,
}

impl GrlService for Engine {
    fn create_session(&self, req: pb::CreateSessionRequest) -> ServiceResult<pb::CreateSessionResponse> {
        self.create_session_for("", req)
    }

    fn create_session_for(
        &self,
        owner: &str,
        req: pb::CreateSessionRequest,
    ) -> ServiceResult<pb::CreateSessionResponse> {
        if let Some(why) = self.fenced() {
            return Err(ServiceError::new(
                StatusCode::Unavailable,
                format!("this server creates no sessions any more ({why}); retry to reach the new owner"),
            ));
        }
        let spec = req.spec.ok_or_else(|| ServiceError::invalid("spec is missing"))?;
        let mut session = Session::from_spec(&spec, owner, &self.config.limits)?;
        let info = session.info();
        {
            // Creations take turns, so the counts below stay true until the insert; the sessions
            // are counted without the map's lock, which a session busy in a long update would
            // otherwise hold for every other session's calls. A checkpoint's journal switch
            // takes this lock too, so the creation's record and the insert land on one side of it.
            let _creating = self.membership.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let all: Vec<Arc<Mutex<Session>>> =
                self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values().cloned().collect();
            let (mut of_owner, mut held) = (0, 0usize);
            for s in &all {
                let s = lock(s);
                of_owner += usize::from(s.owner == owner);
                held = held.saturating_add(s.learner_bytes);
            }
            self.config.limits.check_room(all.len(), of_owner, owner, held, session.learner_bytes)?;
            // Durable before it is acknowledged: a crash from here on resumes it.
            self.durability.created(&mut session)?;
            self.sessions
                .write()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .insert(session.id.clone(), Arc::new(Mutex::new(session)));
        }
        tracing::info!(session = %info.session_id, name = %spec.name, owner, "session created");
        self.observe_session(SessionChange::Created, &info);
        Ok(pb::CreateSessionResponse { session: Some(info) })
    }

    fn get_session(&self, req: pb::GetSessionRequest) -> ServiceResult<pb::GetSessionResponse> {
        let s = self.session(&req.session_id)?;
        let info = lock(&s).info();
        Ok(pb::GetSessionResponse { session: Some(info) })
    }

    fn list_sessions(&self, _req: pb::ListSessionsRequest) -> ServiceResult<pb::ListSessionsResponse> {
        if self.fenced().is_some() {
            return Ok(pb::ListSessionsResponse { sessions: Vec::new() });
        }
        let all: Vec<Arc<Mutex<Session>>> =
            self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values().cloned().collect();
        Ok(pb::ListSessionsResponse { sessions: all.iter().map(|s| lock(s).info()).collect() })
    }

    fn close_session(&self, req: pb::CloseSessionRequest) -> ServiceResult<pb::CloseSessionResponse> {
        // `session` answers NOT_FOUND once the engine is fenced.
        let _closing = self.membership.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let s = self.session(&req.session_id)?;
        let info = {
            let mut s = lock(&s);
            // Durable before it is acknowledged: a crash from here on does not bring it back.
            self.durability.closed(&mut s)?;
            s.info()
        };
        self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&req.session_id);
        self.waits_closed(&req.session_id);
        tracing::info!(session = %info.session_id, "session closed");
        self.observe_session(SessionChange::Closed, &info);
        Ok(pb::CloseSessionResponse { session: Some(info) })
    }

    fn act(&self, req: pb::ActRequest) -> ServiceResult<pb::ActResponse> {
        let time = now_ns();
        let mut update = None;
        let mut reference = None;
        let result = session::check_act_points(&self.config.limits, &req)
            .and_then(|()| self.session(&req.session_id))
            .and_then(|s| {
                let mut s = lock(&s);
                let points = s.decode_points(&req)?;
                reference = points.reference;
                let input = ActInput::of_request(&req, points.state.as_deref());
                self.act_locked(&mut s, &input, &self.step_context(), &mut update)
            });
        let result = result.map(|a| (a.response(), a));
        if !self.config.observers.is_empty() {
            let observation = ActObservation {
                time_unix_ns: time,
                request: &req,
                outcome: match &result {
                    Ok((response, a)) => {
                        Ok(Acted { response, action: a.new_action(), reference: reference.as_deref() })
                    }
                    Err(e) => Err(e),
                },
            };
            for o in &self.config.observers {
                o.act(&observation);
            }
        }
        if let Some(u) = &update {
            self.generation_completed(u);
        }
        result.map(|(response, _)| response)
    }

    fn act_batch(&self, req: pb::ActBatchRequest) -> ServiceResult<pb::ActBatchResponse> {
        self.config.limits.check_batch(req.requests.len() + req.returns.len())?;
        let returns = req
            .returns
            .into_iter()
            .map(|r| pb::ReturnResult {
                result: Some(match self.report_return(r) {
                    Ok(resp) => pb::return_result::Result::Response(resp),
                    Err(e) => pb::return_result::Result::Error(e.to_proto()),
                }),
            })
            .collect();
        let results = req
            .requests
            .into_iter()
            .map(|r| pb::ActResult {
                result: Some(match self.act(r) {
                    Ok(resp) => pb::act_result::Result::Response(resp),
                    Err(e) => pb::act_result::Result::Error(e.to_proto()),
                }),
            })
            .collect();
        Ok(pb::ActBatchResponse { results, returns })
    }

    fn report_return(&self, req: pb::ReportReturnRequest) -> ServiceResult<pb::ReportReturnResponse> {
        let time = now_ns();
        let result = self.session(&req.session_id).and_then(|s| self.report_locked(&mut lock(&s), &req));
        let observation = ReturnObservation {
            time_unix_ns: time,
            request: &req,
            outcome: match &result {
                Ok(r) => {
                    Ok(Returned { response: &r.response, generation: r.generation, episode_return: r.episode_return })
                }
                Err(e) => Err(e),
            },
        };
        for o in &self.config.observers {
            o.report_return(&observation);
        }
        let Reported { response, update, .. } = result?;
        if let Some(u) = &update {
            self.generation_completed(u);
        }
        Ok(response)
    }

    fn echo(&self, req: pb::EchoRequest) -> ServiceResult<pb::EchoResponse> {
        Ok(pb::EchoResponse { payload: req.payload })
    }

    fn record_steps(&self, req: pb::RecordStepsRequest) -> ServiceResult<pb::RecordStepsResponse> {
        let s = self.session(&req.session_id)?;
        let result = self.record_steps_locked(&mut lock(&s), &req);
        if let Err(e) = &result {
            tracing::debug!(session = %req.session_id, sender = %req.sender_id, sequence = req.sequence, error = %e, "RecordSteps refused");
        }
        result
    }

    fn checkpoint(&self, _req: pb::CheckpointRequest) -> ServiceResult<pb::CheckpointResponse> {
        for o in &self.config.observers {
            o.flush();
        }
        self.checkpoint_now()
    }

    fn health(&self) -> Option<tokio::sync::watch::Receiver<crate::service::Health>> {
        Some(self.durability.health.subscribe())
    }

    fn limits(&self) -> Option<&Limits> {
        Some(&self.config.limits)
    }

    fn start_waiter(&self, session_id: &str) -> Option<crate::waiting::StartWaiter> {
        if self.fenced().is_some() {
            return None;
        }
        // Under the map's read lock, so that a close (which removes the session under its write
        // lock, then the entry) cannot leave an entry of a session that is gone.
        let sessions = self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        if !sessions.contains_key(session_id) {
            return None;
        }
        let waits = Arc::clone(
            self.waits
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .entry(session_id.to_string())
                .or_default(),
        );
        drop(sessions);
        waits.join(self.config.limits.max_waiting_starts, self.config.lease)
    }

    fn holds_session(&self, id: &str) -> Option<bool> {
        Some(
            self.fenced().is_none()
                && self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).contains_key(id),
        )
    }

    fn held_sessions(&self) -> Option<Vec<String>> {
        if self.fenced().is_some() {
            return Some(Vec::new());
        }
        Some(self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).keys().cloned().collect())
    }
}

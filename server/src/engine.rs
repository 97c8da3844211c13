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
//! * An episode not heard from within the lease expires; its candidate is handed out again.
//! * Invalid input is rejected before anything changes: a failed call leaves the session and its
//!   learner exactly as they were.
//! * `Checkpoint` (and, when configured, every generation update) writes all sessions to one
//!   JSON file atomically (write to `*.tmp`, then rename). Reported returns of the current
//!   generation are part of it; running episodes are not (their candidates are pending again
//!   after [`Engine::resume`]), so a resumed run hands out the same candidates for the same seed.

use crate::convert::{self, Invalid};
use crate::dashboard::{Dashboard, Event as DashEvent, SessionEvent};
use crate::learner::{EpisodicLearner, Learner, LearnerStatus};
use crate::parameterization::{ActionMap, LocalBases};
use crate::policy::{LinearPolicy, Observation, StateEncoder};
use crate::record::{Recorder, Topic};
use crate::service::{Code, GrlService, ServiceError, ServiceResult};
use grl_manifold::Product;
use grl_proto::v1 as pb;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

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
    /// Most sessions at once (`RESOURCE_EXHAUSTED` beyond).
    pub max_sessions: usize,
    /// Where operations are recorded (`None`: not recorded).
    pub recorder: Option<Recorder>,
    /// The live dashboard (`None`: off); it gets the same events as the recorder, without
    /// blocking (see [`Dashboard::send`]).
    pub dashboard: Option<Dashboard>,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            lease: Duration::from_secs(30),
            checkpoint_path: None,
            checkpoint_on_generation: false,
            max_sessions: 1024,
            recorder: None,
            dashboard: None,
        }
    }
}

/// One candidate of the current generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
enum Slot {
    /// Not handed out (or handed back after an expired lease).
    Pending,
    /// Being rolled out by an episode (checkpointed as `Pending`: episodes do not survive a
    /// restart).
    Running { episode: String },
    /// Rolled out; its return.
    Done { episode_return: f64 },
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

/// A running episode (not checkpointed).
#[derive(Debug, Clone)]
struct Episode {
    /// The candidate it rolls out (`None` for external sessions).
    candidate: Option<usize>,
    bases: LocalBases,
    next_step: u32,
    last: Option<pb::ActResponse>,
    last_seen: Instant,
}

/// Everything about one session; what a checkpoint stores.
#[derive(Debug, Serialize, Deserialize)]
struct Session {
    id: String,
    /// The encoded `SessionSpec`, as given.
    spec: Vec<u8>,
    map: ActionMap,
    policy: Option<LinearPolicy>,
    encoder: Option<StateEncoder>,
    learner: Learner,
    horizon: u32,
    #[serde(serialize_with = "running_as_pending")]
    slots: Vec<Slot>,
    episodes_started: u64,
    #[serde(skip)]
    episodes: HashMap<String, Episode>,
}

/// Running slots are saved as `Pending`: their episodes do not survive a restart.
fn running_as_pending<S: serde::Serializer>(slots: &[Slot], ser: S) -> Result<S::Ok, S::Error> {
    let saved: Vec<Slot> =
        slots.iter().map(|x| if matches!(x, Slot::Running { .. }) { Slot::Pending } else { x.clone() }).collect();
    saved.serialize(ser)
}

impl Session {
    fn spec(&self) -> pb::SessionSpec {
        pb::SessionSpec::decode(self.spec.as_slice()).unwrap_or_default()
    }

    fn is_external(&self) -> bool {
        matches!(self.learner, Learner::External(_))
    }

    fn status(&self) -> pb::LearnerStatus {
        let s: LearnerStatus = self.learner.status();
        pb::LearnerStatus {
            generation: s.generation,
            evaluations: s.evaluations,
            best_return: s.best_return,
            mean_return: s.mean_return,
            sigma: s.sigma,
            generation_size: self.slots.len() as u32,
            pending: self.slots.iter().filter(|s| !matches!(s, Slot::Done { .. })).count() as u32,
        }
    }

    fn info(&self) -> pb::SessionInfo {
        pb::SessionInfo {
            session_id: self.id.clone(),
            spec: Some(self.spec()),
            status: Some(self.status()),
            action_dim: self.map.input_dim() as u32,
            policy_params: self.policy.as_ref().map_or(0, |p| p.n_params() as u32),
            open_episodes: self.episodes.len() as u32,
            mean: self.learner.mean().as_slice().to_vec(),
        }
    }

    /// Fresh pending slots for the learner's current generation.
    fn reset_slots(&mut self) {
        self.slots = vec![Slot::Pending; self.learner.candidates().len()];
    }

    /// Expires episodes idle for longer than `lease`, handing their candidates back.
    fn expire(&mut self, lease: Duration, now: Instant) {
        let expired: Vec<String> = self
            .episodes
            .iter()
            .filter(|(_, e)| now.duration_since(e.last_seen) > lease)
            .map(|(k, _)| k.clone())
            .collect();
        for id in expired {
            if let Some(ep) = self.episodes.remove(&id) {
                tracing::info!(session = %self.id, episode = %id, "episode expired after its lease; candidate handed out again");
                if let Some(c) = ep.candidate {
                    if matches!(&self.slots[c], Slot::Running { episode } if *episode == id) {
                        self.slots[c] = Slot::Pending;
                    }
                }
            }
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
}

/// The checkpoint file's contents.
#[derive(Serialize, Deserialize)]
struct CheckpointFile {
    format: u32,
    sessions: Vec<Session>,
}

const CHECKPOINT_FORMAT: u32 = 1;

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn lock(s: &Mutex<Session>) -> MutexGuard<'_, Session> {
    s.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn invalid(e: Invalid) -> ServiceError {
    ServiceError::invalid(e)
}

impl Engine {
    /// An engine with no sessions.
    #[must_use]
    pub fn new(config: EngineConfig) -> Engine {
        Engine {
            config,
            sessions: RwLock::new(BTreeMap::new()),
            nonce: rand::random(),
            checkpoint_lock: Mutex::new(()),
        }
    }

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
                if s.slots.len() != s.learner.candidates().len() {
                    return Err(ServiceError::invalid(format!(
                        "checkpoint session {}: {} slots for {} candidates",
                        s.id,
                        s.slots.len(),
                        s.learner.candidates().len()
                    )));
                }
                for slot in &mut s.slots {
                    if matches!(slot, Slot::Running { .. }) {
                        *slot = Slot::Pending;
                    }
                }
                engine.record(
                    Topic::Sessions,
                    &pb::SessionRecord {
                        event: pb::session_record::Event::Resumed as i32,
                        session: Some(s.info()),
                        time_unix_ns: now_ns(),
                    },
                );
                engine.dash(|| DashEvent::Session { event: SessionEvent::Resumed, info: Box::new(s.info()) });
                tracing::info!(session = %s.id, generation = s.learner.status().generation, "resumed session");
                map.insert(s.id.clone(), Arc::new(Mutex::new(s)));
            }
        }
        Ok(engine)
    }

    fn record<M: Message>(&self, topic: Topic, msg: &M) {
        if let Some(r) = &self.config.recorder {
            r.record(topic, now_ns(), msg);
        }
    }

    /// Hands the dashboard an event (built only when there is a dashboard); never blocks.
    fn dash(&self, event: impl FnOnce() -> DashEvent) {
        if let Some(d) = &self.config.dashboard {
            d.send(event());
        }
    }

    fn session(&self, id: &str) -> ServiceResult<Arc<Mutex<Session>>> {
        if id.is_empty() {
            return Err(ServiceError::invalid("session_id is empty"));
        }
        self.sessions
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get(id)
            .cloned()
            .ok_or_else(|| ServiceError::not_found(format!("session '{id}' not found")))
    }

    /// Builds a session from its spec (no side effects).
    fn build_session(&self, spec: &pb::SessionSpec) -> Result<Session, Invalid> {
        if spec.action_space.is_empty() || spec.action_space.len() > convert::MAX_COMPONENTS {
            return Err(format!("spec.action_space needs 1..={} components", convert::MAX_COMPONENTS));
        }
        let mut comps = Vec::new();
        let mut params = Vec::new();
        for (i, c) in spec.action_space.iter().enumerate() {
            let field = format!("spec.action_space[{i}]");
            let m = convert::manifold_from_proto(c.manifold.as_ref(), &format!("{field}.manifold"))?;
            params.push(convert::param_from_proto(
                &m,
                c.parameterization.as_ref(),
                &format!("{field}.parameterization"),
            )?);
            comps.push(m);
        }
        let map = ActionMap::new(Product::new(comps), params).map_err(|e| format!("spec.action_space: {e}"))?;
        let external =
            matches!(spec.learner.as_ref().and_then(|l| l.kind.as_ref()), Some(pb::learner_spec::Kind::External(_)));
        let (policy, encoder, dim) = if external {
            (None, None, 0)
        } else {
            let (features, state) = convert::features_from_proto(spec.policy.as_ref(), spec.horizon)?;
            let policy = LinearPolicy::new(features, map.input_dim()).map_err(|e| format!("spec.policy: {e}"))?;
            if policy.n_params() > convert::MAX_POLICY_PARAMS {
                return Err(format!(
                    "spec.policy: {} parameters exceed the limit of {}",
                    policy.n_params(),
                    convert::MAX_POLICY_PARAMS
                ));
            }
            let encoder = state
                .map(|(space, base)| StateEncoder::new(space, base))
                .transpose()
                .map_err(|e| format!("spec.policy.state: {e}"))?;
            let n = policy.n_params();
            (Some(policy), encoder, n)
        };
        let learner = if external {
            convert::learner_from_proto(spec.learner.as_ref(), 0, spec.seed)?
        } else {
            convert::learner_from_proto(spec.learner.as_ref(), dim, spec.seed)?
        };
        let mut s = Session {
            id: format!("{:016x}", rand::random::<u64>()),
            spec: spec.encode_to_vec(),
            map,
            policy,
            encoder,
            learner,
            horizon: spec.horizon,
            slots: Vec::new(),
            episodes_started: 0,
            episodes: HashMap::new(),
        };
        s.reset_slots();
        Ok(s)
    }

    /// Writes every session to the checkpoint file (atomically).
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
        let tmp = path.with_extension("json.tmp");
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(text.as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        tracing::debug!(path = %path.display(), sessions = sessions.len(), "checkpoint written");
        Ok(pb::CheckpointResponse { path: path.display().to_string(), sessions: sessions.len() as u32 })
    }

    fn act_locked(&self, s: &mut Session, req: &pb::ActRequest) -> ServiceResult<pb::ActResponse> {
        let now = Instant::now();
        s.expire(self.config.lease, now);
        // Validate everything first; commit only at the end.
        let state = if req.state.is_empty() {
            None
        } else {
            Some(convert::product_point_from_proto(&req.state, "state", None).map_err(invalid)?)
        };
        if !req.reference.is_empty() {
            convert::product_point_from_proto(&req.reference, "reference", Some(s.map.space())).map_err(invalid)?;
        }
        let (episode_id, candidate, mut bases, step) = if req.episode_id.is_empty() {
            if req.step != 0 {
                return Err(ServiceError::invalid(format!("a new episode starts at step 0, got step {}", req.step)));
            }
            let candidate = if s.is_external() {
                None
            } else {
                let Some(c) = s.slots.iter().position(|x| *x == Slot::Pending) else {
                    return Err(ServiceError::new(
                        Code::Unavailable,
                        format!(
                            "all {} candidates of generation {} are in flight; retry after a report (lease {:.1} s)",
                            s.slots.len(),
                            s.learner.status().generation,
                            self.config.lease.as_secs_f64()
                        ),
                    ));
                };
                Some(c)
            };
            (None, candidate, s.map.start_episode(), 0)
        } else {
            let ep = s.episodes.get_mut(&req.episode_id).ok_or_else(|| {
                ServiceError::not_found(format!(
                    "episode '{}' not found in session '{}' (unknown, already reported, or expired after its lease)",
                    req.episode_id, s.id
                ))
            })?;
            if let Some(last) = &ep.last {
                if last.step == req.step {
                    ep.last_seen = now;
                    return Ok(last.clone());
                }
            }
            if req.step != ep.next_step {
                return Err(ServiceError::new(
                    Code::FailedPrecondition,
                    format!("episode '{}' expects step {}, got step {}", req.episode_id, ep.next_step, req.step),
                ));
            }
            (Some(req.episode_id.clone()), ep.candidate, ep.bases.clone(), ep.next_step)
        };
        let x: Vec<f64> = if s.is_external() {
            req.tangent_action.clone()
        } else {
            if !req.tangent_action.is_empty() {
                return Err(ServiceError::invalid(
                    "tangent_action is only for external sessions; this session's learner chooses the action",
                ));
            }
            let policy = s.policy.as_ref().expect("server-side learners have a policy");
            let c = candidate.expect("server-side episodes have a candidate");
            let coords = match (&s.encoder, &state) {
                (Some(enc), Some(st)) => {
                    Some(enc.encode(st).map_err(|e| ServiceError::invalid(format!("state: {e}")))?)
                }
                (Some(_), None) => {
                    return Err(ServiceError::invalid("state: this session's state features need the state"));
                }
                _ => None,
            };
            let obs = Observation {
                step: step as usize,
                horizon: s.horizon as usize,
                discrete: req.discrete_state.map(|d| d as usize),
                state_coords: coords.as_ref().map(|c| c.as_slice()),
            };
            let theta = &s.learner.candidates()[c];
            policy
                .act(theta.as_slice(), &obs)
                .map_err(|e| ServiceError::invalid(format!("policy: {e}")))?
                .as_slice()
                .to_vec()
        };
        let action = s.map.map(&x, &mut bases, state.as_deref()).map_err(|e| {
            ServiceError::invalid(if s.is_external() { format!("tangent_action: {e}") } else { e.to_string() })
        })?;
        // Commit.
        let episode_id = episode_id.unwrap_or_else(|| {
            s.episodes_started += 1;
            format!("{}-{:08x}-{}", s.id, self.nonce, s.episodes_started)
        });
        if let Some(c) = candidate {
            s.slots[c] = Slot::Running { episode: episode_id.clone() };
        }
        let response = pb::ActResponse {
            episode_id: episode_id.clone(),
            step,
            action: action.iter().map(convert::point_to_proto).collect(),
            tangent_action: x,
            generation: s.learner.status().generation,
            candidate: candidate.map_or(0, |c| c as u32),
        };
        s.episodes.insert(
            episode_id,
            Episode { candidate, bases, next_step: step + 1, last: Some(response.clone()), last_seen: now },
        );
        Ok(response)
    }

    /// Returns the response, whether a generation completed, and the learner update to record.
    fn report_locked(&self, s: &mut Session, req: &pb::ReportReturnRequest) -> ServiceResult<Reported> {
        s.expire(self.config.lease, Instant::now());
        if let Some(i) = req.rewards.iter().position(|r| !r.is_finite()) {
            return Err(ServiceError::invalid(format!("rewards[{i}] is not finite")));
        }
        let ret = match req.episode_return {
            Some(r) => r,
            None if !req.rewards.is_empty() => req.rewards.iter().sum(),
            None => return Err(ServiceError::invalid("episode_return is missing and no rewards were given")),
        };
        if !ret.is_finite() {
            return Err(ServiceError::invalid(format!("episode_return is not finite: {ret}")));
        }
        if matches!(s.learner, Learner::Power(_)) && ret < 0.0 {
            return Err(ServiceError::invalid(format!("episode_return {ret} is negative; PoWER needs returns >= 0")));
        }
        let Some(ep) = s.episodes.get(&req.episode_id) else {
            return Err(ServiceError::not_found(format!(
                "episode '{}' not found in session '{}' (unknown, already reported, or expired after its lease)",
                req.episode_id, s.id
            )));
        };
        let candidate = ep.candidate;
        let generation = ep.last.as_ref().map_or(0, |r| r.generation);
        let mut update = None;
        match candidate {
            None => {
                s.learner.tell(&[ret]).map_err(|e| ServiceError::invalid(format!("episode_return: {e}")))?;
                s.episodes.remove(&req.episode_id);
            }
            Some(c) => {
                s.episodes.remove(&req.episode_id);
                s.slots[c] = Slot::Done { episode_return: ret };
                if s.slots.iter().all(|x| matches!(x, Slot::Done { .. })) {
                    let returns: Vec<f64> = s
                        .slots
                        .iter()
                        .map(|x| match x {
                            Slot::Done { episode_return } => *episode_return,
                            _ => unreachable!("all slots are done"),
                        })
                        .collect();
                    s.learner
                        .tell(&returns)
                        .map_err(|e| ServiceError::new(Code::Internal, format!("learner update: {e}")))?;
                    s.reset_slots();
                    update = Some(pb::LearnerUpdate {
                        session_id: s.id.clone(),
                        status: Some(s.status()),
                        mean: s.learner.mean().as_slice().to_vec(),
                        returns,
                        time_unix_ns: now_ns(),
                    });
                }
            }
        }
        let advanced = update.is_some() || candidate.is_none();
        let response = pb::ReportReturnResponse { status: Some(s.status()), generation_advanced: advanced };
        Ok(Reported { response, update, generation, episode_return: ret })
    }
}

impl GrlService for Engine {
    fn create_session(&self, req: pb::CreateSessionRequest) -> ServiceResult<pb::CreateSessionResponse> {
        let spec = req.spec.ok_or_else(|| ServiceError::invalid("spec is missing"))?;
        let session = self.build_session(&spec).map_err(invalid)?;
        let info = session.info();
        {
            let mut map = self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner);
            if map.len() >= self.config.max_sessions {
                return Err(ServiceError::new(
                    Code::ResourceExhausted,
                    format!("the server already has {} sessions (the limit)", map.len()),
                ));
            }
            map.insert(session.id.clone(), Arc::new(Mutex::new(session)));
        }
        tracing::info!(session = %info.session_id, name = %spec.name, "session created");
        self.dash(|| DashEvent::Session { event: SessionEvent::Created, info: Box::new(info.clone()) });
        self.record(
            Topic::Sessions,
            &pb::SessionRecord {
                event: pb::session_record::Event::Created as i32,
                session: Some(info.clone()),
                time_unix_ns: now_ns(),
            },
        );
        Ok(pb::CreateSessionResponse { session: Some(info) })
    }

    fn get_session(&self, req: pb::GetSessionRequest) -> ServiceResult<pb::GetSessionResponse> {
        let s = self.session(&req.session_id)?;
        let info = lock(&s).info();
        Ok(pb::GetSessionResponse { session: Some(info) })
    }

    fn list_sessions(&self, _req: pb::ListSessionsRequest) -> ServiceResult<pb::ListSessionsResponse> {
        let all: Vec<Arc<Mutex<Session>>> =
            self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner).values().cloned().collect();
        Ok(pb::ListSessionsResponse { sessions: all.iter().map(|s| lock(s).info()).collect() })
    }

    fn close_session(&self, req: pb::CloseSessionRequest) -> ServiceResult<pb::CloseSessionResponse> {
        let s = self
            .sessions
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .remove(&req.session_id)
            .ok_or_else(|| ServiceError::not_found(format!("session '{}' not found", req.session_id)))?;
        let info = lock(&s).info();
        tracing::info!(session = %info.session_id, "session closed");
        self.dash(|| DashEvent::Session { event: SessionEvent::Closed, info: Box::new(info.clone()) });
        self.record(
            Topic::Sessions,
            &pb::SessionRecord {
                event: pb::session_record::Event::Closed as i32,
                session: Some(info.clone()),
                time_unix_ns: now_ns(),
            },
        );
        Ok(pb::CloseSessionResponse { session: Some(info) })
    }

    fn act(&self, req: pb::ActRequest) -> ServiceResult<pb::ActResponse> {
        let time = now_ns();
        let result = self.session(&req.session_id).and_then(|s| self.act_locked(&mut lock(&s), &req));
        if let (Ok(response), Some(d)) = (&result, &self.config.dashboard) {
            if d.wants_action(&req.session_id) {
                d.send(DashEvent::Act {
                    session_id: req.session_id.clone(),
                    reference: req.reference.clone(),
                    response: response.clone(),
                });
            }
        }
        self.record(
            Topic::Act,
            &pb::ActRecord {
                response: result.as_ref().ok().cloned(),
                error: result.as_ref().err().map(ServiceError::to_proto),
                request: Some(req),
                time_unix_ns: time,
            },
        );
        result
    }

    fn act_batch(&self, req: pb::ActBatchRequest) -> ServiceResult<pb::ActBatchResponse> {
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
        let result = result.map(|Reported { response: resp, update, generation, episode_return }| {
            // Before the learner update it completed: the dashboard logs the generation at
            // this episode.
            self.dash(|| DashEvent::Return {
                session_id: req.session_id.clone(),
                episode_id: req.episode_id.clone(),
                generation,
                episode_return,
            });
            if let Some(u) = &update {
                tracing::info!(
                    session = %u.session_id,
                    generation = u.status.as_ref().map_or(0, |s| s.generation),
                    mean_return = u.status.as_ref().map_or(f64::NAN, |s| s.mean_return),
                    "generation complete"
                );
                self.record(Topic::Learner, u);
                self.dash(|| DashEvent::Learner(Box::new(u.clone())));
                if self.config.checkpoint_on_generation && self.config.checkpoint_path.is_some() {
                    if let Err(e) = self.write_checkpoint() {
                        tracing::error!("checkpoint after generation update failed: {}", e.message);
                    }
                }
            }
            resp
        });
        self.record(
            Topic::Returns,
            &pb::ReturnRecord {
                response: result.as_ref().ok().cloned(),
                error: result.as_ref().err().map(ServiceError::to_proto),
                request: Some(req),
                time_unix_ns: time,
            },
        );
        result
    }

    fn checkpoint(&self, _req: pb::CheckpointRequest) -> ServiceResult<pb::CheckpointResponse> {
        if let Some(r) = &self.config.recorder {
            if let Err(e) = r.flush() {
                tracing::error!("recording flush before checkpoint failed: {e}");
            }
        }
        self.write_checkpoint()
    }
}

//! The session state machine: candidates (slots) of the current generation, running episodes,
//! and the two transitions `Act` and `ReportReturn`. Everything is validated before anything
//! changes, so a rejected call leaves the session exactly as it was — except an `Act` whose
//! candidate's action cannot be formed, which fails that candidate ([`Engine::fail_candidate`]).

use super::{Engine, invalid, now_ns};
use crate::convert;
use crate::learner::{EpisodicLearner, Learner, LearnerStatus};
use crate::parameterization::{ActionMap, LocalBases};
use crate::policy::{LinearPolicy, Observation, StateEncoder};
use crate::service::{ServiceError, ServiceResult, StatusCode, shown_id};
use grl_manifold::ComponentPoint;
use grl_proto::v1 as pb;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, HashMap};
use std::time::{Duration, Instant};

/// One candidate of the current generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) enum Slot {
    /// Not handed out (or handed back after an expired lease).
    Pending,
    /// Being rolled out by an episode (checkpointed as `Pending`: episodes do not survive a
    /// restart).
    Running { episode: String },
    /// Rolled out; its return.
    Done { episode_return: f64 },
    /// Its action could not be formed (see [`Engine::fail_candidate`]): no return; the learner
    /// scores it as failed ([`crate::learner::EpisodicLearner::tell_outcomes`]).
    Failed {
        /// Why, for people reading a checkpoint.
        reason: String,
    },
}

impl Slot {
    /// Rolled out or failed: nothing more will come for it this generation.
    pub(super) fn is_finished(&self) -> bool {
        matches!(self, Slot::Done { .. } | Slot::Failed { .. })
    }
}

/// What an accepted `Act` did: the response and the typed points the observers see.
pub(super) struct ActedOwned {
    pub(super) response: pb::ActResponse,
    /// `None` when the call repeated the episode's last step.
    pub(super) action: Option<Vec<ComponentPoint>>,
    pub(super) reference: Option<Vec<ComponentPoint>>,
}

/// What an accepted `ReportReturn` did.
pub(super) struct Reported {
    pub(super) response: pb::ReportReturnResponse,
    /// The learner update when the report completed a generation.
    pub(super) update: Option<pb::LearnerUpdate>,
    /// The generation the episode rolled out.
    pub(super) generation: u64,
    /// The return accepted: `episode_return`, else the sum of `rewards`.
    pub(super) episode_return: f64,
}

/// A running episode (not checkpointed).
#[derive(Debug, Clone)]
pub(super) struct Episode {
    /// The candidate it rolls out (`None` for external sessions).
    pub(super) candidate: Option<usize>,
    pub(super) bases: LocalBases,
    pub(super) next_step: u32,
    pub(super) last: Option<pb::ActResponse>,
    pub(super) last_seen: Instant,
}

/// A client that records steps with `RecordSteps` (not checkpointed).
#[derive(Debug, Clone)]
pub(super) struct ClientSender {
    /// The last batch sequence number accepted from it.
    pub(super) last_sequence: u64,
    pub(super) last_seen: Instant,
}

/// Everything about one session; what a checkpoint stores.
#[derive(Debug, Serialize, Deserialize)]
pub(super) struct Session {
    pub(super) id: String,
    /// The encoded `SessionSpec`, as given.
    pub(super) spec: Vec<u8>,
    pub(super) map: ActionMap,
    pub(super) policy: Option<LinearPolicy>,
    pub(super) encoder: Option<StateEncoder>,
    pub(super) learner: Learner,
    pub(super) horizon: u32,
    #[serde(serialize_with = "running_as_pending")]
    pub(super) slots: Vec<Slot>,
    pub(super) episodes_started: u64,
    #[serde(skip)]
    pub(super) episodes: HashMap<String, Episode>,
    /// The open episodes ordered by when they were last heard from, so that expiry looks only at
    /// the oldest: `O(log n)` per call, not a scan of every open episode.
    #[serde(skip)]
    pub(super) deadlines: BTreeSet<(Instant, String)>,
    /// Who created the session (the authenticated identity; `""` without authentication).
    #[serde(default)]
    pub(super) owner: String,
    /// The learner's estimated memory in bytes ([`crate::limits`]), counted against
    /// `limits.max_total_mib`; recomputed from the spec on resume.
    #[serde(skip)]
    pub(super) learner_bytes: usize,
    /// The sequence number of the last journal record applied (see `journal`).
    #[serde(default)]
    pub(super) journal_seq: u64,
    /// When an `Act`, `ReportReturn` or `RecordSteps` last reached the session (idle expiry).
    #[serde(skip, default = "Instant::now")]
    pub(super) last_active: Instant,
    /// The clients recording steps with `RecordSteps`, by sender id (idempotent retries).
    #[serde(skip)]
    pub(super) senders: HashMap<String, ClientSender>,
}

/// Running slots are saved as `Pending`: their episodes do not survive a restart.
pub(super) fn running_as_pending<S: serde::Serializer>(slots: &[Slot], ser: S) -> Result<S::Ok, S::Error> {
    let saved: Vec<Slot> =
        slots.iter().map(|x| if matches!(x, Slot::Running { .. }) { Slot::Pending } else { x.clone() }).collect();
    saved.serialize(ser)
}

impl Session {
    pub(super) fn spec(&self) -> pb::SessionSpec {
        pb::SessionSpec::decode(self.spec.as_slice()).unwrap_or_default()
    }

    pub(super) fn is_external(&self) -> bool {
        matches!(self.learner, Learner::External(_))
    }

    pub(super) fn status(&self) -> pb::LearnerStatus {
        let s: LearnerStatus = self.learner.status();
        pb::LearnerStatus {
            generation: s.generation,
            evaluations: s.evaluations,
            best_return: s.best_return,
            mean_return: s.mean_return,
            sigma: s.sigma,
            generation_size: self.slots.len() as u32,
            pending: self.slots.iter().filter(|s| !s.is_finished()).count() as u32,
        }
    }

    pub(super) fn info(&self) -> pb::SessionInfo {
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
    pub(super) fn reset_slots(&mut self) {
        self.slots = vec![Slot::Pending; self.learner.candidates().len()];
    }

    /// Opens or updates episode `id` (its deadline moves to `ep.last_seen`).
    pub(super) fn put_episode(&mut self, id: String, ep: Episode) {
        if let Some(old) = self.episodes.get(&id) {
            self.deadlines.remove(&(old.last_seen, id.clone()));
        }
        self.deadlines.insert((ep.last_seen, id.clone()));
        self.episodes.insert(id, ep);
    }

    /// Episode `id` was heard from at `now`.
    pub(super) fn touch_episode(&mut self, id: &str, now: Instant) {
        if let Some(ep) = self.episodes.get_mut(id) {
            self.deadlines.remove(&(ep.last_seen, id.to_string()));
            ep.last_seen = now;
            self.deadlines.insert((now, id.to_string()));
        }
    }

    /// Closes episode `id`.
    pub(super) fn close_episode(&mut self, id: &str) -> Option<Episode> {
        let ep = self.episodes.remove(id)?;
        self.deadlines.remove(&(ep.last_seen, id.to_string()));
        Some(ep)
    }

    /// Applies an accepted return of `candidate` (`None`: an external session's episode) and,
    /// when it completes the generation, updates the learner; returns the update to record.
    pub(super) fn apply_return(
        &mut self,
        candidate: Option<usize>,
        ret: f64,
    ) -> ServiceResult<Option<pb::LearnerUpdate>> {
        let Some(c) = candidate else {
            self.learner.tell(&[ret]).map_err(|e| ServiceError::invalid(format!("episode_return: {e}")))?;
            return Ok(None);
        };
        self.slots[c] = Slot::Done { episode_return: ret };
        self.complete_generation()
    }

    /// Marks `candidate` as failed (its action cannot be formed) and, when that completes the
    /// generation, updates the learner; returns the update to record.
    pub(super) fn apply_failure(
        &mut self,
        candidate: usize,
        reason: String,
    ) -> ServiceResult<Option<pb::LearnerUpdate>> {
        self.slots[candidate] = Slot::Failed { reason };
        self.complete_generation()
    }

    /// When every slot is finished: tells the learner (failed candidates as `None`), starts the
    /// next generation and returns the update to record (failed candidates' returns are NaN).
    fn complete_generation(&mut self) -> ServiceResult<Option<pb::LearnerUpdate>> {
        if !self.slots.iter().all(Slot::is_finished) {
            return Ok(None);
        }
        let outcomes: Vec<Option<f64>> = self
            .slots
            .iter()
            .map(|x| match x {
                Slot::Done { episode_return } => Some(*episode_return),
                _ => None,
            })
            .collect();
        self.learner
            .tell_outcomes(&outcomes)
            .map_err(|e| ServiceError::new(StatusCode::Internal, format!("learner update: {e}")))?;
        self.reset_slots();
        Ok(Some(pb::LearnerUpdate {
            session_id: self.id.clone(),
            status: Some(self.status()),
            mean: self.learner.mean().as_slice().to_vec(),
            returns: outcomes.iter().map(|r| r.unwrap_or(f64::NAN)).collect(),
            time_unix_ns: now_ns(),
            failed: (0..outcomes.len()).filter(|&i| outcomes[i].is_none()).map(|i| i as u32).collect(),
        }))
    }

    /// Expires episodes idle for longer than `lease`, handing their candidates back; looks only
    /// at the episodes whose deadline has passed.
    pub(super) fn expire(&mut self, lease: Duration, now: Instant) {
        let mut expired = Vec::new();
        while let Some((seen, _)) = self.deadlines.first() {
            if now.duration_since(*seen) <= lease {
                break;
            }
            if let Some((_, id)) = self.deadlines.pop_first() {
                expired.push(id);
            }
        }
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

/// The return a report gives: `episode_return`, else the sum of `rewards`, all finite; errors
/// name the field after `prefix` (e.g. `returns[2].`).
pub(super) fn return_value(req: &pb::ReportReturnRequest, prefix: &str) -> ServiceResult<f64> {
    if let Some(i) = req.rewards.iter().position(|r| !r.is_finite()) {
        return Err(ServiceError::invalid(format!("{prefix}rewards[{i}] is not finite")));
    }
    let ret = match req.episode_return {
        Some(r) => r,
        None if !req.rewards.is_empty() => req.rewards.iter().sum(),
        None => {
            return Err(ServiceError::invalid(format!("{prefix}episode_return is missing and no rewards were given")));
        }
    };
    if !ret.is_finite() {
        return Err(ServiceError::invalid(format!("{prefix}episode_return is not finite: {ret}")));
    }
    Ok(ret)
}

impl Engine {
    /// An `Act`'s point counts within `limits.max_state_points`: checked before the session is
    /// looked up, so that an oversize request is `INVALID_ARGUMENT` whatever session it names
    /// (not `NOT_FOUND`), and before any of its points is converted.
    pub(super) fn check_act_points(&self, req: &pb::ActRequest) -> ServiceResult<()> {
        self.config.limits.check_points("state", req.state.len())?;
        self.config.limits.check_points("reference", req.reference.len())
    }

    /// `update` receives the learner update when the call failed a candidate and that completed
    /// the generation.
    pub(super) fn act_locked(
        &self,
        s: &mut Session,
        req: &pb::ActRequest,
        update: &mut Option<pb::LearnerUpdate>,
    ) -> ServiceResult<ActedOwned> {
        let now = Instant::now();
        s.expire(self.config.lease, now);
        s.last_active = now;
        // Validate everything first (the point counts were checked by `act`, before the session
        // was looked up); commit only at the end.
        let state = if req.state.is_empty() {
            None
        } else {
            Some(convert::product_point_from_proto(&req.state, "state", None).map_err(invalid)?)
        };
        let reference = if req.reference.is_empty() {
            None
        } else {
            Some(convert::product_point_from_proto(&req.reference, "reference", Some(s.map.space())).map_err(invalid)?)
        };
        let (episode_id, candidate, mut bases, step) = if req.episode_id.is_empty() {
            if req.step != 0 {
                return Err(ServiceError::invalid(format!("a new episode starts at step 0, got step {}", req.step)));
            }
            if s.episodes.len() >= self.config.limits.max_open_episodes {
                return Err(ServiceError::new(
                    StatusCode::ResourceExhausted,
                    format!(
                        "session has {} open episodes, the limit (limits.max_open_episodes): report their returns or let their lease ({:.1} s) expire",
                        s.episodes.len(),
                        self.config.lease.as_secs_f64()
                    ),
                ));
            }
            let candidate = if s.is_external() {
                None
            } else {
                let Some(c) = s.slots.iter().position(|x| *x == Slot::Pending) else {
                    return Err(ServiceError::new(
                        StatusCode::Unavailable,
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
                    shown_id(&req.episode_id),
                    s.id
                ))
            })?;
            if let Some(last) = ep.last.clone()
                && last.step == req.step
            {
                s.touch_episode(&req.episode_id, now);
                return Ok(ActedOwned { response: last, action: None, reference });
            }
            if req.step != ep.next_step {
                return Err(ServiceError::new(
                    StatusCode::FailedPrecondition,
                    format!(
                        "episode '{}' expects step {}, got step {}",
                        shown_id(&req.episode_id),
                        ep.next_step,
                        req.step
                    ),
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
        let action = match s.map.map(&x, &mut bases, state.as_deref()) {
            Ok(a) => a,
            // The candidate's own action cannot be formed (not the client's input): it fails.
            Err(e) if candidate.is_some() && e.is_unformable() => {
                let c = candidate.expect("checked");
                return Err(self.fail_candidate(s, c, episode_id.as_deref(), step, &e, update));
            }
            // An external session's tangent action is finite but its action cannot be formed.
            Err(e) if s.is_external() && e.is_unformable() && x.iter().all(|v| v.is_finite()) => {
                let detail = pb::ActionNotFormed { step, reason: e.to_string() };
                return Err(ServiceError::new(
                    StatusCode::FailedPrecondition,
                    format!("tangent_action: at step {step} the {}: {e}", super::ACTION_NOT_FORMED),
                )
                .with_detail(crate::service::Detail::ActionNotFormed(detail)));
            }
            Err(e) => {
                return Err(ServiceError::invalid(if s.is_external() {
                    format!("tangent_action: {e}")
                } else {
                    e.to_string()
                }));
            }
        };
        // Commit.
        let episode_id = episode_id.unwrap_or_else(|| {
            // Wrapping: the counter comes from checkpoints too; ids also carry the run's nonce.
            s.episodes_started = s.episodes_started.wrapping_add(1);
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
        s.put_episode(
            episode_id,
            Episode { candidate, bases, next_step: step + 1, last: Some(response.clone()), last_seen: now },
        );
        Ok(ActedOwned { response, action: Some(action), reference })
    }

    /// A server-side candidate whose action at `step` cannot be formed (`e`,
    /// [`grl_actions::MappingError::is_unformable`]): it is journaled, its episode (if one was
    /// open) closed, its slot marked [`Slot::Failed`] — which may complete the generation
    /// (`update`) — and the `Act` answers `FAILED_PRECONDITION` ([`super::failed_candidate_message`],
    /// with the detail `FailedCandidate`).
    /// Nothing changes if the journal cannot be written (`UNAVAILABLE`, as for a return).
    fn fail_candidate(
        &self,
        s: &mut Session,
        candidate: usize,
        episode: Option<&str>,
        step: u32,
        e: &grl_actions::MappingError,
        update: &mut Option<pb::LearnerUpdate>,
    ) -> ServiceError {
        let generation = s.learner.status().generation;
        let reason = format!("at step {step} its {}: {e}", super::ACTION_NOT_FORMED);
        if let Err(err) = self.journal_return(s, episode.unwrap_or(""), Some(candidate), generation, 0.0, Some(&reason))
        {
            return err;
        }
        if let Some(id) = episode {
            s.close_episode(id);
        }
        tracing::warn!(session = %s.id, generation, candidate, step, "candidate failed: {reason}");
        let message = super::failed_candidate_message(&s.id, generation, candidate, &reason);
        let detail = pb::FailedCandidate {
            generation,
            candidate: u32::try_from(candidate).unwrap_or(u32::MAX),
            reason: reason.clone(),
        };
        match s.apply_failure(candidate, reason) {
            Ok(u) => *update = u,
            Err(err) => return err,
        }
        ServiceError::new(StatusCode::FailedPrecondition, message)
            .with_detail(crate::service::Detail::FailedCandidate(detail))
    }

    /// Returns the response, whether a generation completed, and the learner update to record.
    pub(super) fn report_locked(&self, s: &mut Session, req: &pb::ReportReturnRequest) -> ServiceResult<Reported> {
        s.expire(self.config.lease, Instant::now());
        s.last_active = Instant::now();
        let ret = return_value(req, "")?;
        s.learner.check_return(ret).map_err(|e| ServiceError::invalid(format!("episode_return: {e}")))?;
        let Some(ep) = s.episodes.get(&req.episode_id) else {
            return Err(ServiceError::not_found(format!(
                "episode '{}' not found in session '{}' (unknown, already reported, or expired after its lease)",
                shown_id(&req.episode_id),
                s.id
            )));
        };
        let candidate = ep.candidate;
        let generation = ep.last.as_ref().map_or(0, |r| r.generation);
        self.journal_return(s, &req.episode_id, candidate, generation, ret, None)?;
        s.close_episode(&req.episode_id);
        let update = s.apply_return(candidate, ret)?;
        let advanced = update.is_some() || candidate.is_none();
        let response = pb::ReportReturnResponse { status: Some(s.status()), generation_advanced: advanced };
        Ok(Reported { response, update, generation, episode_return: ret })
    }
}

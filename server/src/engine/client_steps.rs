//! `RecordSteps`: steps (and finished episodes) that a client mapped itself with the session's
//! configuration, recorded and dashboarded as if they had been `Act`s and `ReportReturn`s.
//!
//! * External sessions only (a server-side learner chooses its own actions).
//! * The whole batch is validated before anything changes, as `Act` validates: sizes against
//!   [`crate::limits`] (items per batch, points per field, id lengths, senders per session),
//!   `tangent_action` of the session's `action_dim` finite values, `action` and `reference`
//!   valid points of the session's action space (unit quaternions within 1e-6, SPD matrices),
//!   `state` valid points, returns finite. A rejected batch records nothing.
//! * Idempotent: each session remembers, per sender, the last accepted `sequence`; a batch
//!   whose sequence is not above it is answered `duplicate` and records nothing, so a client may
//!   retry a batch whose answer was lost. The table is not checkpointed: after a restart a
//!   retried batch is recorded again — a reader deduplicates on
//!   `ClientMapped (sender_id, sequence, index)`, which every record carries.
//! * Back-pressure: the observers are handed the batch under the session's lock, before it
//!   counts as accepted; an observer that cannot take it whole without loss (the recorder's
//!   queue is full) refuses, and the call is answered `UNAVAILABLE` with nothing recorded and
//!   the sequence not consumed — the client retries later, nothing is dropped.
//! * Returns tell the session's (external) learner, as `ReportReturn` does; they are not
//!   written to the return journal (the external learner's state is statistics only).

use super::session::{ClientSender, Session, return_value};
use super::{Engine, invalid, now_ns};
use crate::convert;
use crate::learner::{EpisodicLearner, Learner};
use crate::observer::{ClientStep, ClientSteps};
use crate::service::{ServiceError, ServiceResult, StatusCode, shown_id};
use grl_proto::v1 as pb;
use std::time::Instant;

/// Longest `sender_id` and client episode id, in bytes.
pub const MAX_CLIENT_ID_BYTES: usize = 256;

fn check_id(field: &str, id: &str) -> ServiceResult<()> {
    if id.is_empty() {
        return Err(ServiceError::invalid(format!("{field} is empty")));
    }
    if id.len() > MAX_CLIENT_ID_BYTES {
        return Err(ServiceError::invalid(format!(
            "{field} = {} bytes exceeds the limit of {MAX_CLIENT_ID_BYTES}",
            id.len()
        )));
    }
    Ok(())
}

/// One validated step's points.
fn validate_step(
    s: &Session,
    limits: &crate::limits::Limits,
    i: usize,
    st: &pb::StepRecord,
) -> ServiceResult<ClientStep> {
    let field = format!("steps[{i}]");
    check_id(&format!("{field}.episode_id"), &st.episode_id)?;
    limits.check_points(&format!("{field}.state"), st.state.len())?;
    limits.check_points(&format!("{field}.action"), st.action.len())?;
    limits.check_points(&format!("{field}.reference"), st.reference.len())?;
    let dim = s.map.input_dim();
    if st.tangent_action.len() != dim {
        return Err(ServiceError::invalid(format!(
            "{field}.tangent_action has {} values, the session's action_dim is {dim}",
            st.tangent_action.len()
        )));
    }
    if let Some(k) = st.tangent_action.iter().position(|v| !v.is_finite()) {
        return Err(ServiceError::invalid(format!("{field}.tangent_action[{k}] is not finite")));
    }
    if !st.state.is_empty() {
        convert::product_point_from_proto(&st.state, &format!("{field}.state"), None).map_err(invalid)?;
    }
    let action = convert::product_point_from_proto(&st.action, &format!("{field}.action"), Some(s.map.space()))
        .map_err(invalid)?;
    let reference = if st.reference.is_empty() {
        None
    } else {
        Some(
            convert::product_point_from_proto(&st.reference, &format!("{field}.reference"), Some(s.map.space()))
                .map_err(invalid)?,
        )
    };
    Ok(ClientStep { action, reference })
}

/// One validated return's value (`episode_return`, else the sum of `rewards`).
fn validate_return(i: usize, r: &pb::ReportReturnRequest, session_id: &str) -> ServiceResult<f64> {
    let field = format!("returns[{i}]");
    if !r.session_id.is_empty() && r.session_id != session_id {
        return Err(ServiceError::invalid(format!(
            "{field}.session_id '{}' is not the batch's session '{}'",
            shown_id(&r.session_id),
            shown_id(session_id)
        )));
    }
    check_id(&format!("{field}.episode_id"), &r.episode_id)?;
    return_value(r, &format!("{field}."))
}

impl Engine {
    pub(super) fn record_steps_locked(
        &self,
        s: &mut Session,
        req: &pb::RecordStepsRequest,
    ) -> ServiceResult<pb::RecordStepsResponse> {
        let limits = &self.config.limits;
        let time = now_ns();
        let now = Instant::now();
        s.last_active = now;
        check_id("sender_id", &req.sender_id)?;
        if req.sequence == 0 {
            return Err(ServiceError::invalid("sequence must be at least 1"));
        }
        limits.check_record_batch(req.steps.len() + req.returns.len())?;
        if !s.is_external() {
            return Err(ServiceError::new(
                StatusCode::FailedPrecondition,
                format!(
                    "session '{}' has a server-side learner, which chooses its actions: RecordSteps is for external sessions",
                    s.id
                ),
            ));
        }
        if let Some(sender) = s.senders.get_mut(&req.sender_id)
            && req.sequence <= sender.last_sequence
        {
            sender.last_seen = now;
            return Ok(pb::RecordStepsResponse { duplicate: true, status: Some(s.status()), ..Default::default() });
        }
        // Validate everything first.
        let steps = req
            .steps
            .iter()
            .enumerate()
            .map(|(i, st)| validate_step(s, limits, i, st))
            .collect::<Result<Vec<_>, _>>()?;
        let values =
            req.returns.iter().enumerate().map(|(i, r)| validate_return(i, r, &s.id)).collect::<Result<Vec<_>, _>>()?;
        let evict = if s.senders.contains_key(&req.sender_id) || s.senders.len() < limits.max_senders_per_session {
            None
        } else {
            // Full: the sender heard from least recently makes room if it has been quiet for a
            // lease; else the new sender must wait.
            let oldest = s.senders.iter().min_by_key(|(_, v)| v.last_seen).map(|(k, v)| (k.clone(), v.last_seen));
            match oldest {
                Some((id, seen)) if now.duration_since(seen) > self.config.lease => Some(id),
                _ => {
                    return Err(ServiceError::new(
                        StatusCode::ResourceExhausted,
                        format!(
                            "session '{}' already has {} recording senders, the limit (limits.max_senders_per_session), \
                             all heard from within the lease ({:.1} s)",
                            s.id,
                            s.senders.len(),
                            self.config.lease.as_secs_f64()
                        ),
                    ));
                }
            }
        };
        // The learner as it will be: each return told in order (an external learner is statistics
        // only, so the copy is cheap).
        let mut learner: Learner = s.learner.clone();
        let mut responses = Vec::with_capacity(values.len());
        for (i, v) in values.iter().enumerate() {
            learner.tell(&[*v]).map_err(|e| ServiceError::invalid(format!("returns[{i}].episode_return: {e}")))?;
            let mut status = s.status();
            let l = learner.status();
            (status.generation, status.evaluations, status.best_return, status.mean_return, status.sigma) =
                (l.generation, l.evaluations, l.best_return, l.mean_return, l.sigma);
            responses.push((pb::ReportReturnResponse { status: Some(status), generation_advanced: true }, *v));
        }
        let generation = s.learner.status().generation;
        let observation = ClientSteps {
            time_unix_ns: time,
            session_id: &s.id,
            request: req,
            generation,
            steps: &steps,
            returns: &responses,
        };
        for o in &self.config.observers {
            if let Err(refused) = o.client_steps(&observation) {
                return Err(ServiceError::new(
                    StatusCode::Unavailable,
                    format!("{refused}; nothing of batch {} was recorded, retry it later", req.sequence),
                ));
            }
        }
        // Commit.
        s.learner = learner;
        if let Some(id) = evict {
            s.senders.remove(&id);
        }
        s.senders.insert(req.sender_id.clone(), ClientSender { last_sequence: req.sequence, last_seen: now });
        Ok(pb::RecordStepsResponse {
            accepted_steps: req.steps.len() as u32,
            accepted_returns: req.returns.len() as u32,
            duplicate: false,
            status: Some(s.status()),
        })
    }
}

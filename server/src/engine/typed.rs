//! The typed in-process API: `Act` and `ReportReturn` for a batch of episodes (e.g. every
//! candidate of a generation) in `grl-manifold` points, for a client in the same process — no
//! protobuf request or response per step, one session lookup and one lock per batch.
//!
//! It is not a second engine: every item runs the same session transition as the protobuf
//! `Act` ([`super::session::Session::act_typed`], which `GrlService::act` calls after decoding
//! its request) and the same `ReportReturn` ([`Engine::report_locked`]), under the same limits
//! (`limits.max_batch_items` items, `limits.max_state_points` points), with the same journal, the same
//! failed-candidate rule and the same errors. So a run driven through it hands out the same
//! candidates and computes bit for bit the same actions as one driven by one `Act` per step.
//!
//! The observers (recorder, dashboard) see every item as the protobuf call it stands for — the
//! request and response are built for them only when there are observers — in batch order, each
//! `Act` or `ReportReturn` followed by the learner update it caused, after the session's lock is
//! released (as for `ActBatch`). One clock reading serves a batch (lease bookkeeping and the
//! observers' time stamps).

use super::session::{self, ActInput, ActedOwned};
use super::{Engine, lock, now_ns};
use crate::observer::{ActObservation, Acted, ReturnObservation, Returned};
use crate::service::{ServiceError, ServiceResult};
use grl_manifold::{ComponentPoint, UnitQuat};
use grl_proto::convert::{point_from_proto, point_to_proto};
use grl_proto::v1 as pb;

/// One `Act` of a batch, in typed form (the fields of `ActRequest` but the session id, which
/// the batch names once).
#[derive(Debug, Clone, Copy, Default)]
pub struct TypedAct<'a> {
    /// The episode; empty starts a new one (at step 0).
    pub episode_id: &'a str,
    /// The step.
    pub step: u32,
    /// The state (`None`: none), taken as the engine would decode it from the wire
    /// ([`wire_point`]).
    pub state: Option<&'a [ComponentPoint]>,
    /// The reference (target) for the observers, a point of the session's action space.
    pub reference: Option<&'a [ComponentPoint]>,
    /// External sessions: the learner values.
    pub tangent_action: &'a [f64],
    /// The discrete state, for one-hot policies over states.
    pub discrete_state: Option<u32>,
}

/// An accepted `Act` of a batch: the fields of `ActResponse`, the action as typed points (as a
/// client decoding the response gets them, [`wire_point`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TypedActed {
    /// The episode (new for a start).
    pub episode_id: String,
    /// The step answered.
    pub step: u32,
    /// The action, one point per component.
    pub action: Vec<ComponentPoint>,
    /// The learner values it was mapped from.
    pub tangent_action: Vec<f64>,
    /// The learner generation.
    pub generation: u64,
    /// The candidate rolled out (0 in external sessions).
    pub candidate: u32,
    /// The call repeated the episode's last step (the same answer again; nothing changed).
    pub repeated: bool,
}

/// One `ReportReturn` of a batch.
#[derive(Debug, Clone, Copy)]
pub struct TypedReturn<'a> {
    /// The episode.
    pub episode_id: &'a str,
    /// Its return.
    pub episode_return: f64,
}

/// The answer as a client decoding the `ActResponse` gets it (the action through [`wire_point`]).
fn typed(a: ActedOwned) -> ServiceResult<TypedActed> {
    let s = a.answer;
    Ok(TypedActed {
        episode_id: a.episode_id,
        step: s.step,
        action: s.action.iter().map(|p| wire_point(p, "action")).collect::<ServiceResult<_>>()?,
        tangent_action: s.tangent_action,
        generation: s.generation,
        candidate: s.candidate.map_or(0, |c| c as u32),
        repeated: a.repeated,
    })
}

/// `p` as a client or the engine gets it from the wire: what `point_from_proto(point_to_proto(p))`
/// gives, validated as that decode validates (errors name `field`). A unit quaternion is
/// divided by its norm again there (`UnitQuat::try_new`), which can move its last bits; doing
/// the same here — without building the message, the hot path — is what makes the typed API
/// answer bit for bit what the protobuf path answers (tested against the round trip). Other
/// kinds take the round trip itself.
///
/// # Errors
/// `INVALID_ARGUMENT` for a point the decode refuses.
pub fn wire_point(p: &ComponentPoint, field: &str) -> ServiceResult<ComponentPoint> {
    let invalid = |e: &dyn std::fmt::Display| ServiceError::invalid(format!("{field}: {e}"));
    match p {
        ComponentPoint::Quat(q) => {
            let [w, x, y, z] = q.to_array();
            UnitQuat::try_new(w, x, y, z).map(ComponentPoint::Quat).map_err(|e| invalid(&e))
        }
        other => point_from_proto(&point_to_proto(other), field).map_err(|e| invalid(&e)),
    }
}

fn wire_points(points: &[ComponentPoint], field: &str) -> ServiceResult<Vec<ComponentPoint>> {
    points.iter().enumerate().map(|(i, p)| wire_point(p, &format!("{field}[{i}]"))).collect()
}

impl Engine {
    /// `Act` for every item of `steps` in session `session_id`, in order, under one lock: one
    /// result per item, each what `GrlService::act` answers for the same request (a start when
    /// all candidates are in flight is `UNAVAILABLE` at once; this API does not wait).
    ///
    /// # Errors
    /// The whole batch: more items than `limits.max_batch_items` (`INVALID_ARGUMENT`), no such
    /// session (`NOT_FOUND`, or `INVALID_ARGUMENT` for an empty id).
    pub fn act_typed(&self, session_id: &str, steps: &[TypedAct<'_>]) -> ServiceResult<Vec<ServiceResult<TypedActed>>> {
        self.config.limits.check_batch(steps.len())?;
        let session = self.session(session_id)?;
        let time = now_ns();
        let ctx = self.step_context();
        let mut results = Vec::with_capacity(steps.len());
        let mut updates = Vec::with_capacity(steps.len());
        {
            let mut s = lock(&session);
            for item in steps {
                let mut update = None;
                let result = self.act_one(&mut s, item, &ctx, &mut update);
                results.push(result);
                updates.push(update);
            }
        }
        let observed = !self.config.observers.is_empty();
        let mut out = Vec::with_capacity(steps.len());
        for ((item, result), update) in steps.iter().zip(results).zip(updates) {
            if observed {
                self.observe_typed_act(session_id, item, time, &result);
            }
            if let Some(u) = &update {
                self.generation_completed(u);
            }
            out.push(result.and_then(typed));
        }
        Ok(out)
    }

    fn act_one(
        &self,
        s: &mut session::Session,
        item: &TypedAct<'_>,
        ctx: &session::StepContext,
        update: &mut Option<pb::LearnerUpdate>,
    ) -> ServiceResult<ActedOwned> {
        let limits = &self.config.limits;
        limits.check_points("state", item.state.map_or(0, <[_]>::len))?;
        limits.check_points("reference", item.reference.map_or(0, <[_]>::len))?;
        let state = item.state.filter(|st| !st.is_empty()).map(|st| wire_points(st, "state")).transpose()?;
        if let Some(reference) = item.reference.filter(|r| !r.is_empty()) {
            wire_points(reference, "reference")?;
            s.map.space().check_point(reference).map_err(|e| ServiceError::invalid(format!("reference: {e}")))?;
        }
        let input = ActInput {
            episode_id: item.episode_id,
            step: item.step,
            state: state.as_deref(),
            tangent_action: item.tangent_action,
            discrete_state: item.discrete_state,
        };
        self.act_locked(s, &input, ctx, update)
    }

    /// Tells the observers about one typed `Act` as the protobuf call it stands for.
    fn observe_typed_act(&self, session_id: &str, item: &TypedAct<'_>, time: u64, result: &ServiceResult<ActedOwned>) {
        let points = |p: Option<&[ComponentPoint]>| p.map_or_else(Vec::new, |p| p.iter().map(point_to_proto).collect());
        let request = pb::ActRequest {
            session_id: session_id.to_string(),
            episode_id: item.episode_id.to_string(),
            step: item.step,
            state: points(item.state),
            tangent_action: item.tangent_action.to_vec(),
            discrete_state: item.discrete_state,
            reference: points(item.reference),
            wait_ms: 0,
        };
        let response = result.as_ref().ok().map(ActedOwned::response);
        let observation = ActObservation {
            time_unix_ns: time,
            request: &request,
            outcome: match (result, &response) {
                (Ok(a), Some(response)) => {
                    Ok(Acted { response, action: a.new_action(), reference: item.reference.filter(|r| !r.is_empty()) })
                }
                (Err(e), _) => Err(e),
                (Ok(_), None) => unreachable!("a response for every accepted step"),
            },
        };
        for o in &self.config.observers {
            o.act(&observation);
        }
    }

    /// `ReportReturn` for every item of `returns` in session `session_id`, in order, under one
    /// lock: one result per item, each what `GrlService::report_return` answers for the same
    /// request (journaled before it is applied, as there).
    ///
    /// # Errors
    /// As [`Engine::act_typed`].
    pub fn report_typed(
        &self,
        session_id: &str,
        returns: &[TypedReturn<'_>],
    ) -> ServiceResult<Vec<ServiceResult<pb::ReportReturnResponse>>> {
        self.config.limits.check_batch(returns.len())?;
        let session = self.session(session_id)?;
        let time = now_ns();
        let requests: Vec<pb::ReportReturnRequest> = returns
            .iter()
            .map(|r| pb::ReportReturnRequest {
                session_id: session_id.to_string(),
                episode_id: r.episode_id.to_string(),
                episode_return: Some(r.episode_return),
                rewards: vec![],
            })
            .collect();
        let results: Vec<_> = {
            let mut s = lock(&session);
            requests.iter().map(|req| self.report_locked(&mut s, req)).collect()
        };
        let mut out = Vec::with_capacity(returns.len());
        for (req, result) in requests.iter().zip(results) {
            let observation = ReturnObservation {
                time_unix_ns: time,
                request: req,
                outcome: match &result {
                    Ok(r) => Ok(Returned {
                        response: &r.response,
                        generation: r.generation,
                        episode_return: r.episode_return,
                    }),
                    Err(e) => Err(e),
                },
            };
            for o in &self.config.observers {
                o.report_return(&observation);
            }
            out.push(result.map(|r| {
                if let Some(u) = &r.update {
                    self.generation_completed(u);
                }
                r.response
            }));
        }
        Ok(out)
    }
}

/// The typed API against the protobuf `Act` / `ReportReturn` of another engine with the same
/// session: the same candidates, actions and learner state bit for bit; its refusals.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::EngineConfig;
    use crate::observer::EngineObserver;
    use crate::service::{GrlService, StatusCode};
    use grl_proto::spec;
    use rand::{Rng, SeedableRng};
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::{Arc, Mutex};

    fn session(engine: &Engine, targets: u32) -> (String, usize) {
        let info = engine
            .create_session(pb::CreateSessionRequest { spec: Some(spec::wahba_cmaes("t", targets, 5)) })
            .unwrap()
            .session
            .unwrap();
        (info.session_id, info.status.unwrap().generation_size as usize)
    }

    fn mean(engine: &Engine, id: &str) -> Vec<u64> {
        let info = engine.get_session(pb::GetSessionRequest { session_id: id.into() }).unwrap().session.unwrap();
        info.mean.iter().map(|x| x.to_bits()).collect()
    }

    fn bits(p: &[ComponentPoint]) -> Vec<u64> {
        p.iter().flat_map(ComponentPoint::values).map(f64::to_bits).collect()
    }

    #[test]
    fn wire_point_is_the_protobuf_round_trip_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut moved = 0;
        for _ in 0..10_000 {
            let v = nalgebra::Vector4::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let Ok(q) = UnitQuat::new_normalize(v) else { continue };
            let p = ComponentPoint::Quat(q);
            let wire = point_from_proto(&point_to_proto(&p), "p").unwrap();
            let ours = wire_point(&p, "p").unwrap();
            assert_eq!(bits(std::slice::from_ref(&ours)), bits(std::slice::from_ref(&wire)));
            moved += usize::from(bits(std::slice::from_ref(&wire)) != bits(std::slice::from_ref(&p)));
        }
        // The decode's division by the norm moves some normalised quaternions' last bits: the
        // reason the typed API applies it too.
        assert!(moved > 0);
        let spd = ComponentPoint::Spd(grl_manifold::SpdMatrix::identity(3));
        assert_eq!(wire_point(&spd, "p").unwrap(), point_from_proto(&point_to_proto(&spd), "p").unwrap());
        let bad = ComponentPoint::Vector(nalgebra::DVector::from_element(2, f64::NAN));
        assert_eq!(wire_point(&bad, "state[0]").unwrap_err().code, StatusCode::InvalidArgument);
    }

    #[test]
    fn typed_batches_answer_what_one_act_per_step_answers() {
        let (rpc, typed) = (Engine::new(EngineConfig::default()), Engine::new(EngineConfig::default()));
        let targets = 3;
        let (a, lambda) = session(&rpc, targets);
        let (b, _) = session(&typed, targets);
        let reference = [ComponentPoint::Quat(UnitQuat::identity())];
        for generation in 0..3u64 {
            let mut ids = vec![String::new(); lambda];
            let mut rpc_ids = vec![String::new(); lambda];
            for t in 0..targets {
                let steps: Vec<TypedAct<'_>> = ids
                    .iter()
                    .map(|id| TypedAct { episode_id: id, step: t, reference: Some(&reference), ..TypedAct::default() })
                    .collect();
                let answers = typed.act_typed(&b, &steps).unwrap();
                for (c, answer) in answers.into_iter().enumerate() {
                    let answer = answer.unwrap();
                    let resp = rpc
                        .act(pb::ActRequest {
                            session_id: a.clone(),
                            episode_id: rpc_ids[c].clone(),
                            step: t,
                            reference: reference.iter().map(point_to_proto).collect(),
                            ..Default::default()
                        })
                        .unwrap();
                    let decoded: Vec<ComponentPoint> =
                        resp.action.iter().map(|p| point_from_proto(p, "action").unwrap()).collect();
                    assert_eq!(bits(&answer.action), bits(&decoded), "generation {generation} candidate {c} step {t}");
                    assert_eq!(answer.tangent_action, resp.tangent_action);
                    assert_eq!((answer.generation, answer.candidate, answer.step), (generation, c as u32, t));
                    assert_eq!((resp.generation, resp.candidate), (generation, c as u32));
                    assert!(!answer.repeated);
                    ids[c] = answer.episode_id;
                    rpc_ids[c] = resp.episode_id;
                }
            }
            // The last step again: the same answer, marked repeated.
            let again = typed
                .act_typed(&b, &[TypedAct { episode_id: &ids[0], step: targets - 1, ..TypedAct::default() }])
                .unwrap()
                .remove(0)
                .unwrap();
            assert!(again.repeated);
            let returns: Vec<TypedReturn<'_>> = ids
                .iter()
                .enumerate()
                .map(|(c, id)| TypedReturn { episode_id: id, episode_return: c as f64 * 0.25 })
                .collect();
            let reported = typed.report_typed(&b, &returns).unwrap();
            for (c, r) in reported.into_iter().enumerate() {
                let mine = r.unwrap();
                let theirs = rpc
                    .report_return(pb::ReportReturnRequest {
                        session_id: a.clone(),
                        episode_id: rpc_ids[c].clone(),
                        episode_return: Some(c as f64 * 0.25),
                        rewards: vec![],
                    })
                    .unwrap();
                // Debug forms: before the first update the mean return is NaN on both.
                assert_eq!(format!("{mine:?}"), format!("{theirs:?}"));
            }
            assert_eq!(mean(&typed, &b), mean(&rpc, &a), "generation {generation}: the learners agree");
        }
    }

    #[derive(Default)]
    struct Count {
        acts: AtomicUsize,
        refused: AtomicUsize,
        returns: AtomicUsize,
        updates: AtomicUsize,
        references: Mutex<Vec<usize>>,
    }

    impl EngineObserver for Count {
        fn act(&self, act: &ActObservation<'_>) {
            self.acts.fetch_add(1, Ordering::Relaxed);
            match act.outcome {
                Ok(a) => self.references.lock().unwrap().push(a.reference.map_or(0, <[_]>::len)),
                Err(_) => {
                    self.refused.fetch_add(1, Ordering::Relaxed);
                }
            }
            assert_eq!(act.request.reference.len(), 1, "the request as the protobuf call it stands for");
        }
        fn report_return(&self, ret: &ReturnObservation<'_>) {
            assert!(ret.outcome.is_ok());
            self.returns.fetch_add(1, Ordering::Relaxed);
        }
        fn learner_update(&self, _: &pb::LearnerUpdate) {
            self.updates.fetch_add(1, Ordering::Relaxed);
        }
    }

    #[test]
    fn refusals_are_typed_and_observers_see_every_item() {
        let count = Arc::new(Count::default());
        let mut config = EngineConfig::default();
        config.observers.push(count.clone());
        config.limits.max_batch_items = 4;
        let engine = Engine::new(config);
        let (id, lambda) = session(&engine, 1);
        let reference = [ComponentPoint::Quat(UnitQuat::identity())];
        let start = TypedAct { reference: Some(&reference), ..TypedAct::default() };
        // The whole batch: too many items, no such session.
        let e = engine.act_typed(&id, &vec![start; 5]).unwrap_err();
        assert_eq!(e.code, StatusCode::InvalidArgument, "{}", e.message);
        assert_eq!(engine.act_typed("nope", &[start]).unwrap_err().code, StatusCode::NotFound);
        assert_eq!(engine.report_typed("", &[]).unwrap_err().code, StatusCode::InvalidArgument);
        // One item: a reference of the wrong kind, a start past step 0; the others go on.
        let spd = [ComponentPoint::Spd(grl_manifold::SpdMatrix::identity(3))];
        let items = [TypedAct { reference: Some(&spd), ..start }, TypedAct { step: 1, ..start }, start];
        let answers = engine.act_typed(&id, &items).unwrap();
        assert_eq!(answers[0].as_ref().unwrap_err().code, StatusCode::InvalidArgument);
        assert!(answers[0].as_ref().unwrap_err().message.contains("reference"));
        assert_eq!(answers[1].as_ref().unwrap_err().code, StatusCode::InvalidArgument);
        let first = answers[2].as_ref().unwrap();
        assert_eq!(first.candidate, 0, "the refused items took no candidate");
        // The rest of the generation, then every return.
        let mut ids = vec![first.episode_id.clone()];
        for _ in 1..lambda {
            ids.push(engine.act_typed(&id, &[start]).unwrap().remove(0).unwrap().episode_id);
        }
        assert_eq!(engine.act_typed(&id, &[start]).unwrap().remove(0).unwrap_err().code, StatusCode::Unavailable);
        for chunk in ids.chunks(4) {
            let returns: Vec<_> = chunk.iter().map(|e| TypedReturn { episode_id: e, episode_return: 0.5 }).collect();
            assert!(engine.report_typed(&id, &returns).unwrap().iter().all(Result::is_ok));
        }
        assert_eq!(count.acts.load(Ordering::Relaxed), 3 + (lambda - 1) + 1);
        assert_eq!(count.refused.load(Ordering::Relaxed), 3);
        assert_eq!(count.returns.load(Ordering::Relaxed), lambda);
        assert_eq!(count.updates.load(Ordering::Relaxed), 1, "the generation's update, once");
        assert!(count.references.lock().unwrap().iter().all(|&n| n == 1), "observers get the reference");
    }
}

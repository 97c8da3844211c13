//! What the engine tells the outside world: one [`EngineObserver`] interface, implemented by the
//! MCAP recorder ([`crate::record::Recorder`]) and the live dashboard
//! ([`crate::dashboard::Dashboard`]), and by tests that want to see what the engine did.
//!
//! The engine builds each event once and hands every observer the same borrowed view, in the
//! order it happened: the request, and either the typed outcome (the response together with the
//! action's `grl-manifold` points, so no observer decodes wire points again) or the error. An
//! observer decides itself what to keep, and must not block: it runs on the RPC path, under no
//! session lock, after the session's state has changed. Per RPC the order is:
//!
//! - `CreateSession`, `CloseSession`, resume at start-up: [`EngineObserver::session`];
//! - `Act`: [`EngineObserver::act`] (also for rejected calls), then
//!   [`EngineObserver::learner_update`] when the call failed the generation's last candidate
//!   (its action could not be formed) and so completed the generation;
//! - `ReportReturn`: [`EngineObserver::report_return`] (also for rejected calls), then
//!   [`EngineObserver::learner_update`] when the return completed a generation;
//! - `Checkpoint`: [`EngineObserver::flush`] before the checkpoint is written;
//! - `RecordSteps` (steps a client mapped itself): [`EngineObserver::client_steps`], for an
//!   accepted batch only, once (a duplicate retry is not told again). It is the one event an
//!   observer may refuse — when it cannot take the whole batch without loss (the recorder's
//!   queue is full) — and the one told under the session's lock, before the batch counts as
//!   accepted: the engine then answers `UNAVAILABLE` and the client retries. Observers are
//!   asked in order and the first refusal stops the others, so the ones that may refuse (the
//!   recorder) come first.
//!
//! `ActBatch` is its items, returns first, as if each were its own call.

use crate::service::ServiceError;
use grl_manifold::ComponentPoint;
use grl_proto::v1 as pb;

/// What happened to a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionChange {
    /// `CreateSession` made it.
    Created,
    /// It was loaded from a checkpoint at start-up.
    Resumed,
    /// `CloseSession` removed it.
    Closed,
}

/// One `Act` call as the engine handled it.
#[derive(Debug, Clone, Copy)]
pub struct ActObservation<'a> {
    /// When the call arrived, nanoseconds since the Unix epoch.
    pub time_unix_ns: u64,
    /// The request as received.
    pub request: &'a pb::ActRequest,
    /// What the engine answered.
    pub outcome: Result<Acted<'a>, &'a ServiceError>,
}

/// An accepted `Act`.
#[derive(Debug, Clone, Copy)]
pub struct Acted<'a> {
    /// The response sent back.
    pub response: &'a pb::ActResponse,
    /// The manifold action, one point per component (`None` when the call repeated the
    /// episode's last step and got the same response again: nothing new happened).
    pub action: Option<&'a [ComponentPoint]>,
    /// The request's reference as validated points (`None` when it gave none).
    pub reference: Option<&'a [ComponentPoint]>,
}

/// One `ReportReturn` call as the engine handled it.
#[derive(Debug, Clone, Copy)]
pub struct ReturnObservation<'a> {
    /// When the call arrived, nanoseconds since the Unix epoch.
    pub time_unix_ns: u64,
    /// The request as received.
    pub request: &'a pb::ReportReturnRequest,
    /// What the engine answered.
    pub outcome: Result<Returned<'a>, &'a ServiceError>,
}

/// An accepted `ReportReturn`.
#[derive(Debug, Clone, Copy)]
pub struct Returned<'a> {
    /// The response sent back.
    pub response: &'a pb::ReportReturnResponse,
    /// The generation the episode rolled out.
    pub generation: u64,
    /// The return accepted: `episode_return`, else the sum of `rewards`.
    pub episode_return: f64,
}

/// A `RecordSteps` batch the engine validated: steps and finished episodes that a client mapped
/// itself, to be recorded and drawn as if they had been `Act`s and `ReportReturn`s.
#[derive(Debug, Clone, Copy)]
pub struct ClientSteps<'a> {
    /// When the call arrived, nanoseconds since the Unix epoch.
    pub time_unix_ns: u64,
    /// The session (the request's `session_id`).
    pub session_id: &'a str,
    /// The request as received.
    pub request: &'a pb::RecordStepsRequest,
    /// The session's learner generation.
    pub generation: u64,
    /// Per `request.steps` item, its validated points.
    pub steps: &'a [ClientStep],
    /// Per `request.returns` item, the response a `ReportReturn` would have given and the
    /// return accepted (`episode_return`, else the sum of `rewards`).
    pub returns: &'a [(pb::ReportReturnResponse, f64)],
}

/// One validated client-mapped step.
#[derive(Debug, Clone)]
pub struct ClientStep {
    /// The manifold action the client computed, one point per component (re-normalised).
    pub action: Vec<ComponentPoint>,
    /// The step's reference, when it has one.
    pub reference: Option<Vec<ComponentPoint>>,
}

/// An observer cannot take a [`ClientSteps`] batch without losing part of it now (the message
/// says why, e.g. the recording queue is full); the client should retry later.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// Receives every event of an engine (see the module docs). Every method has an empty default,
/// so an observer implements only what it uses.
pub trait EngineObserver: Send + Sync {
    /// A session was created, resumed or closed; `info` is the session as it is then.
    fn session(&self, change: SessionChange, info: &pb::SessionInfo, time_unix_ns: u64) {
        let _ = (change, info, time_unix_ns);
    }

    /// An `Act` call, accepted or not.
    fn act(&self, act: &ActObservation<'_>) {
        let _ = act;
    }

    /// A `ReportReturn` call, accepted or not.
    fn report_return(&self, ret: &ReturnObservation<'_>) {
        let _ = ret;
    }

    /// A generation completed and the learner updated (after a `ReportReturn`, or an `Act` that
    /// failed the last candidate).
    fn learner_update(&self, update: &pb::LearnerUpdate) {
        let _ = update;
    }

    /// An accepted `RecordSteps` batch (see the module docs): take it whole or refuse it; must
    /// not block.
    ///
    /// # Errors
    /// [`Refused`] when it cannot be taken without loss now.
    fn client_steps(&self, steps: &ClientSteps<'_>) -> Result<(), Refused> {
        let _ = steps;
        Ok(())
    }

    /// A `Checkpoint` call is about to write: make what was observed so far durable (the
    /// recorder flushes its file). The one method that may wait for I/O.
    fn flush(&self) {}
}

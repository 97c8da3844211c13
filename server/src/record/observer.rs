//! The recorder as an [`EngineObserver`]: one message per event, on the topic of its kind.
//!
//! `ActRecord` and `ReturnRecord` are encoded field by field from the borrowed request and
//! response, with prost's own field encoders in tag order — the same bytes prost's derived
//! `encode` writes for the owned message (tested), without cloning the request.

use super::{Recorder, Topic};
use crate::observer::{ActObservation, EngineObserver, ReturnObservation, SessionChange};
use crate::service::ServiceError;
use grl_proto::v1 as pb;
use prost::Message;
use prost::encoding::{message, uint64};

/// The bytes of a `grl.v1.ActRecord` / `grl.v1.ReturnRecord` (both are
/// `request = 1, response = 2, error = 3, time_unix_ns = 4`).
fn encode_call_record<Req: Message, Resp: Message>(
    request: &Req,
    response: Option<&Resp>,
    error: Option<&pb::Error>,
    time_unix_ns: u64,
) -> Vec<u8> {
    let len = message::encoded_len(1, request)
        + response.map_or(0, |r| message::encoded_len(2, r))
        + error.map_or(0, |e| message::encoded_len(3, e))
        + if time_unix_ns == 0 { 0 } else { uint64::encoded_len(4, &time_unix_ns) };
    let mut buf = Vec::with_capacity(len);
    message::encode(1, request, &mut buf);
    if let Some(r) = response {
        message::encode(2, r, &mut buf);
    }
    if let Some(e) = error {
        message::encode(3, e, &mut buf);
    }
    if time_unix_ns != 0 {
        uint64::encode(4, &time_unix_ns, &mut buf);
    }
    buf
}

/// [`encode_call_record`] for an `Act` (public for the byte-identity test).
#[must_use]
pub fn encode_act_record(act: &ActObservation<'_>) -> Vec<u8> {
    let (response, error) = split(act.outcome.as_ref().map(|a| a.response));
    encode_call_record(act.request, response, error.as_ref(), act.time_unix_ns)
}

/// [`encode_call_record`] for a `ReportReturn`.
#[must_use]
pub fn encode_return_record(ret: &ReturnObservation<'_>) -> Vec<u8> {
    let (response, error) = split(ret.outcome.as_ref().map(|r| r.response));
    encode_call_record(ret.request, response, error.as_ref(), ret.time_unix_ns)
}

fn split<'a, T>(outcome: Result<&'a T, &&ServiceError>) -> (Option<&'a T>, Option<pb::Error>) {
    match outcome {
        Ok(r) => (Some(r), None),
        Err(e) => (None, Some(e.to_proto())),
    }
}

impl EngineObserver for Recorder {
    fn session(&self, change: SessionChange, info: &pb::SessionInfo, time_unix_ns: u64) {
        let event = match change {
            SessionChange::Created => pb::session_record::Event::Created,
            SessionChange::Resumed => pb::session_record::Event::Resumed,
            SessionChange::Closed => pb::session_record::Event::Closed,
        };
        let record = pb::SessionRecord { event: event as i32, session: Some(info.clone()), time_unix_ns };
        self.record(Topic::Sessions, super::now_unix_ns(), &record);
    }

    fn act(&self, act: &ActObservation<'_>) {
        self.record_encoded(Topic::Act, super::now_unix_ns(), encode_act_record(act));
    }

    fn report_return(&self, ret: &ReturnObservation<'_>) {
        self.record_encoded(Topic::Returns, super::now_unix_ns(), encode_return_record(ret));
    }

    fn learner_update(&self, update: &pb::LearnerUpdate) {
        self.record(Topic::Learner, super::now_unix_ns(), update);
    }

    fn flush(&self) {
        if let Err(e) = Recorder::flush(self) {
            tracing::error!("recording flush before checkpoint failed: {e}");
        }
    }
}

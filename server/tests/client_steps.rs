//! `RecordSteps`: steps a client mapped itself are validated like `Act`, recorded once per
//! (sender, sequence) on the Act and return channels with their `ClientMapped` mark, and refused
//! — not dropped — while the recorder's queue is full.

use grl_manifold::{ComponentPoint, UnitQuat};
use grl_proto::v1 as pb;
use grl_server::convert::{point_from_proto, point_to_proto};
use grl_server::engine::{Engine, EngineConfig};
use grl_server::limits::Limits;
use grl_server::observer::{ClientSteps, EngineObserver, Refused};
use grl_server::parameterization::ActionMap;
use grl_server::record::{Recorder, RecorderConfig, Topic, read_recording};
use grl_server::service::{GrlService, StatusCode};
use prost::Message;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::support::{cmaes_spec, external_s3_spd};

/// `n` steps of one client-mapped episode of the external S³ × SPD(3) session, mapped by the
/// library's own `ActionMap` (as the Python extension does), with per-step learner values.
fn mapped_steps(map: &ActionMap, episode: &str, n: u32) -> Vec<pb::StepRecord> {
    let mut bases = map.start_episode();
    (0..n)
        .map(|t| {
            let x: Vec<f64> = (0..9u32).map(|i| 0.03 * (f64::from(i) - 4.0) + 0.01 * f64::from(t)).collect();
            let action = map.map(&x, &mut bases, None).unwrap();
            pb::StepRecord {
                episode_id: episode.into(),
                step: t,
                tangent_action: x,
                action: action.iter().map(point_to_proto).collect(),
                reference: vec![],
                state: vec![],
                time_unix_ns: 1_000 + u64::from(t),
            }
        })
        .collect()
}

fn batch(
    session: &str,
    sender: &str,
    sequence: u64,
    steps: Vec<pb::StepRecord>,
    returns: Vec<pb::ReportReturnRequest>,
) -> pb::RecordStepsRequest {
    pb::RecordStepsRequest { session_id: session.into(), sender_id: sender.into(), sequence, steps, returns }
}

fn finished(episode: &str, rewards: Vec<f64>) -> pb::ReportReturnRequest {
    pb::ReportReturnRequest { episode_id: episode.into(), rewards, ..Default::default() }
}

fn external_session(e: &Engine) -> (String, ActionMap) {
    let l0 = UnitQuat::from_axis_angle([0.0, 0.0, 1.0], 0.5).unwrap();
    let (spec, map) = external_s3_spd("client-mapped", l0);
    let info = e.create_session(pb::CreateSessionRequest { spec: Some(spec) }).unwrap().session.unwrap();
    (info.session_id, map)
}

fn evaluations(e: &Engine, id: &str) -> u64 {
    let info = e.get_session(pb::GetSessionRequest { session_id: id.into() }).unwrap().session.unwrap();
    info.status.unwrap().evaluations
}

/// Every point of `got` within `tol` of `want` (the server re-normalises quaternions).
fn assert_points_close(got: &[pb::ManifoldPoint], want: &[pb::ManifoldPoint], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        let (g, w) = (point_from_proto(g, "got").unwrap(), point_from_proto(w, "want").unwrap());
        let (g, w): (Vec<f64>, Vec<f64>) = match (&g, &w) {
            (ComponentPoint::Quat(a), ComponentPoint::Quat(b)) => (a.to_array().to_vec(), b.to_array().to_vec()),
            (ComponentPoint::Spd(a), ComponentPoint::Spd(b)) => {
                (a.matrix().iter().copied().collect(), b.matrix().iter().copied().collect())
            }
            other => panic!("unexpected points {other:?}"),
        };
        for (a, b) in g.iter().zip(&w) {
            assert!((a - b).abs() <= tol, "{g:?} vs {w:?}");
        }
    }
}

#[test]
fn client_mapped_steps_are_recorded_as_acts_with_their_mark_once() {
    let dir = tempfile::tempdir().unwrap();
    let recorder =
        Recorder::start(RecorderConfig { dir: dir.path().to_path_buf(), ..RecorderConfig::default() }).unwrap();
    let e = Engine::new(EngineConfig::default().observed_by(recorder.clone()));
    let (id, map) = external_session(&e);
    let first = mapped_steps(&map, "c-1", 5);
    let second = mapped_steps(&map, "c-2", 3);
    let rewards = vec![0.5, 0.25, 0.125];

    let r = e.record_steps(batch(&id, "s", 1, first.clone(), vec![finished("c-1", vec![1.0; 5])])).unwrap();
    assert_eq!((r.accepted_steps, r.accepted_returns, r.duplicate), (5, 1, false));
    assert_eq!(r.status.unwrap().evaluations, 1, "the return told the external learner");
    // A retry of batch 1 (its answer was lost) records nothing and tells the learner nothing.
    let again = e.record_steps(batch(&id, "s", 1, first.clone(), vec![finished("c-1", vec![1.0; 5])])).unwrap();
    assert_eq!((again.accepted_steps, again.accepted_returns, again.duplicate), (0, 0, true));
    assert_eq!(evaluations(&e, &id), 1);
    let r = e.record_steps(batch(&id, "s", 2, second.clone(), vec![finished("c-2", rewards.clone())])).unwrap();
    assert_eq!((r.accepted_steps, r.duplicate), (3, false));
    // An older sequence is a duplicate too; another sender has its own sequence.
    assert!(e.record_steps(batch(&id, "s", 1, first.clone(), vec![])).unwrap().duplicate);
    assert_eq!(e.record_steps(batch(&id, "t", 1, second[..1].to_vec(), vec![])).unwrap().accepted_steps, 1);
    assert_eq!(evaluations(&e, &id), 2);
    // An Act on the same session, for contrast.
    e.act(pb::ActRequest { session_id: id.clone(), tangent_action: vec![0.0; 9], ..Default::default() }).unwrap();
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.dropped, 0);

    let recording = read_recording(&summary.files[0]).unwrap();
    let acts: Vec<pb::ActRecord> = recording
        .messages
        .iter()
        .filter(|m| m.topic() == Some(Topic::Act))
        .map(|m| m.decode::<pb::ActRecord>().unwrap())
        .collect();
    assert_eq!(acts.len(), 5 + 3 + 1 + 1, "every client step once, and the Act");
    let (client, server): (Vec<_>, Vec<_>) = acts.iter().partition(|a| a.client_mapped.is_some());
    assert_eq!(server.len(), 1, "an Act has no ClientMapped mark");
    let want: Vec<(&str, u64, &pb::StepRecord)> = first
        .iter()
        .map(|s| ("s", 1, s))
        .chain(second.iter().map(|s| ("s", 2, s)))
        .chain(second[..1].iter().map(|s| ("t", 1, s)))
        .collect();
    assert_eq!(client.len(), want.len());
    let mut index = 0;
    for (i, (rec, (sender, sequence, step))) in client.iter().zip(&want).enumerate() {
        let mark = rec.client_mapped.as_ref().unwrap();
        if i > 0 && (mark.sender_id.as_str(), mark.sequence) != (want[i - 1].0, want[i - 1].1) {
            index = 0;
        }
        assert_eq!((mark.sender_id.as_str(), mark.sequence, mark.index), (*sender, *sequence, index));
        assert_eq!(mark.client_time_unix_ns, step.time_unix_ns);
        index += 1;
        let (req, resp) = (rec.request.as_ref().unwrap(), rec.response.as_ref().unwrap());
        assert_eq!(
            (req.session_id.as_str(), req.episode_id.as_str(), req.step),
            (id.as_str(), step.episode_id.as_str(), step.step)
        );
        assert_eq!((resp.episode_id.as_str(), resp.step), (step.episode_id.as_str(), step.step));
        assert_eq!(req.tangent_action, step.tangent_action, "learner values exactly as sent");
        assert_eq!(resp.tangent_action, step.tangent_action);
        assert_points_close(&resp.action, &step.action, 1e-12);
        assert!(rec.error.is_none());
    }
    let returns: Vec<pb::ReturnRecord> = recording
        .messages
        .iter()
        .filter(|m| m.topic() == Some(Topic::Returns))
        .map(|m| m.decode::<pb::ReturnRecord>().unwrap())
        .collect();
    assert_eq!(returns.len(), 2);
    assert!(returns.iter().all(|r| r.client_mapped.is_some()));
    let last = returns[1].request.as_ref().unwrap();
    assert_eq!((last.session_id.as_str(), last.episode_id.as_str()), (id.as_str(), "c-2"));
    assert_eq!(last.rewards, rewards);
    let status = returns[1].response.as_ref().unwrap().status.unwrap();
    assert_eq!(status.evaluations, 2);
    assert_eq!(status.best_return, 5.0, "the first episode's return, the sum of its rewards");
}

/// Counts the batches an observer is given.
#[derive(Default, Clone)]
struct Batches(Arc<Mutex<usize>>);

impl EngineObserver for Batches {
    fn client_steps(&self, _steps: &ClientSteps<'_>) -> Result<(), Refused> {
        *self.0.lock().unwrap() += 1;
        Ok(())
    }
}

fn snapshot(e: &Engine) -> Vec<u8> {
    e.list_sessions(pb::ListSessionsRequest {}).unwrap().encode_to_vec()
}

#[test]
fn bad_batches_are_refused_whole_with_typed_errors_and_record_nothing() {
    let seen = Batches::default();
    let limits = Limits { max_record_items: 6, max_senders_per_session: 2, ..Limits::default() };
    let e = Engine::new(EngineConfig { limits, ..EngineConfig::default() }.observed_by(seen.clone()));
    let (id, map) = external_session(&e);
    let good = mapped_steps(&map, "c-1", 3);
    let quat = |w: f64| pb::ManifoldPoint {
        point: Some(pb::manifold_point::Point::Quaternion(pb::Quaternion { w, x: 0.0, y: 0.0, z: 0.0 })),
    };
    let spd = |entries: Vec<f64>| pb::ManifoldPoint {
        point: Some(pb::manifold_point::Point::Spd(pb::SpdMatrix { dim: 3, entries })),
    };
    let with = |change: &dyn Fn(&mut pb::StepRecord)| {
        let mut steps = good.clone();
        change(&mut steps[1]);
        batch(&id, "s", 1, steps, vec![])
    };
    let cases: Vec<(pb::RecordStepsRequest, StatusCode, &str)> = vec![
        (
            with(&|s| {
                s.tangent_action.pop();
            }),
            StatusCode::InvalidArgument,
            "steps[1].tangent_action has 8 values",
        ),
        (
            with(&|s| s.tangent_action[2] = f64::NAN),
            StatusCode::InvalidArgument,
            "steps[1].tangent_action[2] is not finite",
        ),
        (with(&|s| s.action[0] = quat(2.0)), StatusCode::InvalidArgument, "steps[1].action"),
        (
            with(&|s| s.action[1] = spd(vec![1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0])),
            StatusCode::InvalidArgument,
            "steps[1].action",
        ),
        (with(&|s| s.action.truncate(1)), StatusCode::InvalidArgument, "steps[1].action"),
        (
            with(&|s| s.reference = vec![s.action[1].clone(), s.action[0].clone()]),
            StatusCode::InvalidArgument,
            "steps[1].reference",
        ),
        (with(&|s| s.state = vec![quat(0.0)]), StatusCode::InvalidArgument, "steps[1].state"),
        (with(&|s| s.episode_id.clear()), StatusCode::InvalidArgument, "steps[1].episode_id is empty"),
        (with(&|s| s.episode_id = "e".repeat(257)), StatusCode::InvalidArgument, "steps[1].episode_id = 257 bytes"),
        (batch(&id, "", 1, good.clone(), vec![]), StatusCode::InvalidArgument, "sender_id is empty"),
        (batch(&id, "s", 0, good.clone(), vec![]), StatusCode::InvalidArgument, "sequence must be at least 1"),
        (
            batch(&id, "s", 1, good.clone(), vec![finished("c-1", vec![1.0]); 4]),
            StatusCode::InvalidArgument,
            "RecordSteps items (steps + returns) = 7 exceeds the limit of 6 (limits.max_record_items)",
        ),
        (
            batch(&id, "s", 1, good.clone(), vec![finished("c-1", vec![1.0, f64::INFINITY])]),
            StatusCode::InvalidArgument,
            "returns[0].rewards[1] is not finite",
        ),
        (
            batch(&id, "s", 1, good.clone(), vec![finished("c-1", vec![])]),
            StatusCode::InvalidArgument,
            "returns[0].episode_return is missing",
        ),
        (
            batch(
                &id,
                "s",
                1,
                good.clone(),
                vec![pb::ReportReturnRequest { session_id: "other".into(), ..finished("c-1", vec![1.0]) }],
            ),
            StatusCode::InvalidArgument,
            "returns[0].session_id 'other'",
        ),
        (batch("nope", "s", 1, good.clone(), vec![]), StatusCode::NotFound, "session 'nope' not found"),
    ];
    let before = snapshot(&e);
    for (req, code, needle) in cases {
        let err = e.record_steps(req).unwrap_err();
        assert_eq!(err.code, code, "{err}");
        assert!(err.message.contains(needle), "{:?} does not contain {needle:?}", err.message);
        assert_eq!(snapshot(&e), before, "a refused batch changes nothing ({needle})");
    }
    assert_eq!(*seen.0.lock().unwrap(), 0, "no refused batch reached an observer");
    // A server-side learner chooses its own actions.
    let cmaes = e.create_session(pb::CreateSessionRequest { spec: Some(cmaes_spec(1)) }).unwrap().session.unwrap();
    let err = e.record_steps(batch(&cmaes.session_id, "s", 1, vec![], vec![])).unwrap_err();
    assert_eq!(err.code, StatusCode::FailedPrecondition, "{err}");
    // Refusals did not consume sequence 1.
    let ok = e.record_steps(batch(&id, "s", 1, good.clone(), vec![])).unwrap();
    assert_eq!((ok.accepted_steps, ok.duplicate), (3, false));
    // Senders per session are bounded: a third one waits while the two are within their lease.
    e.record_steps(batch(&id, "t", 1, good.clone(), vec![])).unwrap();
    let err = e.record_steps(batch(&id, "u", 1, good, vec![])).unwrap_err();
    assert_eq!(err.code, StatusCode::ResourceExhausted, "{err}");
    assert!(err.message.contains("limits.max_senders_per_session"), "{err}");
    assert_eq!(*seen.0.lock().unwrap(), 2);
}

#[test]
fn a_full_recording_queue_refuses_batches_until_it_drains_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let recorder = Recorder::start(RecorderConfig {
        dir: dir.path().to_path_buf(),
        max_queue_bytes: 4 * 1024,
        ..RecorderConfig::default()
    })
    .unwrap();
    let e = Engine::new(EngineConfig::default().observed_by(recorder.clone()));
    let (id, map) = external_session(&e);
    let steps = mapped_steps(&map, "c-1", 20);
    // The writer stops (a disk that does not keep up): batch 1 fits into the empty queue, batch 2
    // does not, and is refused whole with UNAVAILABLE rather than dropped.
    recorder.flush().unwrap(); // the queue is empty: the session's record is on disk
    let pause = recorder.pause_for_test();
    assert_eq!(e.record_steps(batch(&id, "s", 1, steps[..10].to_vec(), vec![])).unwrap().accepted_steps, 10);
    let err = e.record_steps(batch(&id, "s", 2, steps[10..].to_vec(), vec![finished("c-1", vec![1.0])])).unwrap_err();
    assert_eq!(err.code, StatusCode::Unavailable, "{err}");
    assert!(err.message.contains("recording queue is full"), "{err}");
    assert_eq!(evaluations(&e, &id), 0, "a refused batch tells the learner nothing");
    drop(pause);
    // The client retries until the queue has room.
    let mut attempts = 0;
    let accepted = loop {
        attempts += 1;
        match e.record_steps(batch(&id, "s", 2, steps[10..].to_vec(), vec![finished("c-1", vec![1.0])])) {
            Ok(r) => break r,
            Err(err) if err.code == StatusCode::Unavailable && attempts < 1000 => {
                std::thread::sleep(Duration::from_millis(10))
            }
            Err(err) => panic!("{err}"),
        }
    };
    assert_eq!((accepted.accepted_steps, accepted.accepted_returns, accepted.duplicate), (10, 1, false));
    let summary = recorder.finish().unwrap();
    assert_eq!((summary.dropped, summary.dropped_queue_full), (0, 0));
    let recording = read_recording(&summary.files[0]).unwrap();
    let recorded: Vec<(u64, u32)> = recording
        .messages
        .iter()
        .filter(|m| m.topic() == Some(Topic::Act))
        .map(|m| {
            let a = m.decode::<pb::ActRecord>().unwrap();
            (a.client_mapped.unwrap().sequence, a.request.unwrap().step)
        })
        .collect();
    let want: Vec<(u64, u32)> = (0..20).map(|t| (if t < 10 { 1 } else { 2 }, t)).collect();
    assert_eq!(recorded, want, "every step exactly once, in order");
}

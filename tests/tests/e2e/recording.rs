//! The MCAP recording of a server killed with SIGKILL is readable up to the last `Checkpoint`
//! (which flushes it); after SIGTERM it is complete and holds every call.

use grl_client::{GrlClient, code};
use grl_proto::v1 as pb;
use grl_server::record::{Recording, Topic, read_recording};
use grl_tests::{
    ServerProcess, bounded, check_mcap, create_session, error_code, report_id, run_episode, topic_count,
    wahba_cmaes_spec,
};
use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::time::Duration;

/// Decodes every message of `rec` with its topic's type, checks the schema names and that each
/// topic's sequence numbers run 0, 1, 2, … without a gap, and returns the decoded Act and
/// ReportReturn records and the count per topic.
fn decode_all(rec: &Recording) -> (Vec<pb::ActRecord>, Vec<pb::ReturnRecord>, BTreeMap<&'static str, u64>) {
    let (mut acts, mut returns) = (Vec::new(), Vec::new());
    let mut counts = BTreeMap::new();
    for m in &rec.messages {
        let topic = m.topic().unwrap_or_else(|| panic!("unknown topic {}", m.topic));
        assert_eq!(m.schema_name, topic.schema_name());
        assert_eq!((m.schema_encoding.as_str(), m.message_encoding.as_str()), ("protobuf", "protobuf"));
        let n = counts.entry(topic.name()).or_insert(0u64);
        assert_eq!(u64::from(m.sequence), *n, "{} sequence numbers have a gap", topic.name());
        *n += 1;
        let what = format!("{} message {}", topic.name(), m.sequence);
        match topic {
            Topic::Act => acts.push(m.decode::<pb::ActRecord>().expect(&what)),
            Topic::Returns => returns.push(m.decode::<pb::ReturnRecord>().expect(&what)),
            Topic::Sessions => drop(m.decode::<pb::SessionRecord>().expect(&what)),
            Topic::Learner => drop(m.decode::<pb::LearnerUpdate>().expect(&what)),
        }
    }
    (acts, returns, counts)
}

/// The one recording file of `server`.
fn the_recording(server: &ServerProcess) -> PathBuf {
    let files = server.recordings();
    assert_eq!(files.len(), 1, "one MCAP file per run: {files:?}");
    files[0].clone()
}

/// Asserts that the Python reader counted what the server's reader read.
fn same_counts(report: &serde_json::Value, counts: &BTreeMap<&'static str, u64>) {
    for topic in Topic::ALL {
        let rust = counts.get(topic.name()).copied().unwrap_or(0);
        assert_eq!(topic_count(report, topic.name()), rust, "{} count: check_mcap.py vs read_recording", topic.name());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recording_survives_sigkill_and_closes_cleanly_on_sigterm() {
    bounded("recording after SIGKILL and SIGTERM", Duration::from_secs(180), async {
        // (a) SIGKILL after a Checkpoint: everything up to the Checkpoint is on disk.
        let mut server = ServerProcess::spawn(&["--checkpoint-interval", "0"]);
        let c = server.grpc().await;
        let id = create_session(&c, wahba_cmaes_spec("e2e-record-kill", 5)).await.session_id;
        let (mut acted, mut reported) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            let (rollout, _) = run_episode(&c, &id).await;
            acted.extend(rollout.steps.iter().map(|s| (s.episode_id.clone(), s.step)));
            reported.push(rollout.episode_id().to_string());
        }
        c.checkpoint(pb::CheckpointRequest {}).await.expect("Checkpoint");
        for _ in 0..3 {
            run_episode(&c, &id).await;
        }
        server.kill_hard();

        let file = the_recording(&server);
        let rec = read_recording(&file).expect("read_recording of the killed server's file");
        assert!(!rec.complete && rec.truncation.is_some(), "SIGKILL leaves no footer: {:?}", rec.truncation);
        let (acts, returns, counts) = decode_all(&rec);
        let recorded_acts: HashSet<(String, u32)> =
            acts.iter().filter_map(|a| a.response.as_ref()).map(|r| (r.episode_id.clone(), r.step)).collect();
        for act in &acted {
            assert!(recorded_acts.contains(act), "Act {act:?} before the Checkpoint is not in the recording");
        }
        let recorded_returns: HashSet<&str> = returns
            .iter()
            .filter(|r| r.response.is_some())
            .filter_map(|r| r.request.as_ref().map(|q| q.episode_id.as_str()))
            .collect();
        for episode in &reported {
            assert!(recorded_returns.contains(episode.as_str()), "return of {episode} is not in the recording");
        }
        assert_eq!(counts.get("/grl/sessions"), Some(&1), "{counts:?}");
        let report = check_mcap(std::slice::from_ref(&file), true);
        same_counts(&report, &counts);
        assert!(topic_count(&report, "/grl/act") >= acted.len() as u64, "{report}");
        assert_eq!(report["truncated"], serde_json::json!([file.to_str().unwrap()]), "{report}");

        // (b) SIGTERM: a complete file with every call.
        let mut server = ServerProcess::spawn(&["--checkpoint-interval", "0.5"]);
        let c = server.zenoh().await;
        let created = create_session(&c, wahba_cmaes_spec("e2e-record-term", 6)).await;
        let id = created.session_id;
        let lambda = created.status.unwrap().generation_size as usize;
        let (mut act_calls, mut report_calls, mut generations) = (0u64, 0u64, 0u64);
        for _ in 0..lambda + 2 {
            let (rollout, resp) = run_episode(&c, &id).await;
            act_calls += rollout.act_calls as u64;
            report_calls += 1;
            generations += u64::from(resp.generation_advanced);
        }
        // Failed calls are recorded too.
        let unknown = pb::ActRequest {
            session_id: id.clone(),
            episode_id: "no-such-episode".into(),
            step: 1,
            ..Default::default()
        };
        assert_eq!(error_code(c.act(unknown).await), code::NOT_FOUND);
        act_calls += 1;
        assert_eq!(error_code(report_id(&c, &id, "no-such-episode", 1.0).await), code::NOT_FOUND);
        report_calls += 1;

        let status = server.terminate();
        assert_eq!(status.code(), Some(0), "SIGTERM exits 0: {status}\n{}", server.output());
        assert!(server.stdout().contains("grl-server: stopped"), "{}", server.output());
        assert!(server.default_checkpoint().is_file(), "SIGTERM writes a final checkpoint");

        let file = the_recording(&server);
        let rec = read_recording(&file).expect("read_recording of the terminated server's file");
        assert!(rec.complete, "SIGTERM finishes the file: {:?}", rec.truncation);
        assert_eq!((rec.truncation.as_deref(), rec.valid_bytes), (None, rec.file_bytes));
        let (acts, returns, counts) = decode_all(&rec);
        assert_eq!(acts.len() as u64, act_calls, "one /grl/act message per Act call");
        assert_eq!(returns.len() as u64, report_calls, "one /grl/returns message per ReportReturn call");
        assert_eq!(acts.iter().filter(|a| a.error.is_some()).count(), 1);
        assert_eq!(counts.get("/grl/learner").copied(), Some(generations), "{counts:?}");
        assert_eq!(counts.get("/grl/sessions").copied(), Some(1), "{counts:?}");
        let report = check_mcap(std::slice::from_ref(&file), false);
        same_counts(&report, &counts);
        assert_eq!(topic_count(&report, "/grl/act"), act_calls, "{report}");
        assert_eq!(report["truncated"], serde_json::json!([]), "{report}");
    })
    .await;
}

//! SIGKILL in the middle of a generation, then `--resume`: the returns in the checkpoint are kept,
//! those reported after it come back from the return journal, the episode in flight is redone,
//! and none is counted twice, so the final CMA-ES state equals an uninterrupted run's bit for bit.

use grl_client::grpc::GrpcClient;
use grl_client::{GrlClient, StatusCode};
use grl_proto::v1 as pb;
use grl_server::record::{Topic, read_recording};
use grl_tests::{
    Rollout, ServerProcess, bounded, create_session, error_code, finish_rollout, get_session, report_id, run_episode,
    start_episode, status_of, wahba_cmaes_spec,
};
use std::time::Duration;

const SEED: u64 = 2024;
/// Generations of the whole run.
const GENERATIONS: u64 = 4;
/// Episodes of generation 2 reported before the Checkpoint call.
const BEFORE_CHECKPOINT: usize = 5;
/// Episodes of generation 2 reported after the Checkpoint call: only the journal holds them.
const LOST: usize = 3;

/// Runs sequential episodes until the session has completed `GENERATIONS` generations.
async fn train_to_end(c: &GrpcClient, id: &str) -> Vec<Rollout> {
    let mut rollouts = Vec::new();
    loop {
        let (rollout, resp) = run_episode(c, id).await;
        rollouts.push(rollout);
        if status_of(&resp).generation >= GENERATIONS {
            return rollouts;
        }
    }
}

/// What a learner update says, without the session id and time: `(status, mean bits, returns
/// bits)`.
type Update = (pb::LearnerStatus, Vec<u64>, Vec<u64>);

fn bits(x: &[f64]) -> Vec<u64> {
    x.iter().map(|v| v.to_bits()).collect()
}

/// The learner updates in the recording of `server`, and whether it recorded a resumed session.
fn recorded_updates(server: &ServerProcess) -> (Vec<Update>, bool) {
    let (mut updates, mut resumed) = (Vec::new(), false);
    for file in server.recordings() {
        for m in read_recording(&file).expect("read_recording").messages {
            match m.topic() {
                Some(Topic::Learner) => {
                    let u: pb::LearnerUpdate = m.decode().expect("a LearnerUpdate");
                    updates.push((u.status.unwrap(), bits(&u.mean), bits(&u.returns)));
                }
                Some(Topic::Sessions) => {
                    let r: pb::SessionRecord = m.decode().expect("a SessionRecord");
                    resumed |= r.event == pb::session_record::Event::Resumed as i32;
                }
                _ => {}
            }
        }
    }
    (updates, resumed)
}

/// Periodic checkpoints off, so the only checkpoints are the RPC's and the per-generation ones.
const ARGS: [&str; 2] = ["--checkpoint-interval", "0"];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_and_resume_loses_and_duplicates_nothing() {
    bounded("kill and resume", Duration::from_secs(180), async {
        // The reference: one process, uninterrupted.
        let (reference, reference_updates) = {
            let mut server = ServerProcess::spawn(&ARGS);
            let c = server.grpc().await;
            let id = create_session(&c, wahba_cmaes_spec("e2e-resume", SEED)).await.session_id;
            train_to_end(&c, &id).await;
            let info = get_session(&c, &id).await;
            assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
            (info, recorded_updates(&server).0)
        };
        assert_eq!(reference_updates.len() as u64, GENERATIONS, "one learner update per generation");
        let reference_status = reference.status.unwrap();
        assert_eq!(reference_status.generation, GENERATIONS);
        let lambda = reference_status.generation_size as usize;
        assert!(BEFORE_CHECKPOINT + LOST < lambda, "the journalled episodes stay inside generation 2 (λ = {lambda})");

        // The interrupted run, with its checkpoint file outside the processes' directories.
        let shared = tempfile::tempdir().unwrap();
        let ckpt = shared.path().join("session-checkpoint.json");
        let ckpt_arg = ckpt.to_str().unwrap();
        let mut first = ServerProcess::spawn(&[ARGS[0], ARGS[1], "--checkpoint", ckpt_arg]);
        let c = first.grpc().await;
        let id = create_session(&c, wahba_cmaes_spec("e2e-resume", SEED)).await.session_id;
        for _ in 0..2 * lambda + BEFORE_CHECKPOINT {
            run_episode(&c, &id).await;
        }
        let before = get_session(&c, &id).await.status.unwrap();
        assert_eq!((before.generation, before.pending as usize), (2, lambda - BEFORE_CHECKPOINT), "{before:?}");
        let written = c.checkpoint(pb::CheckpointRequest {}).await.expect("Checkpoint");
        assert_eq!((written.path.as_str(), written.sessions), (ckpt_arg, 1), "{written:?}");
        let checkpointed = std::fs::read(&ckpt).expect("the checkpoint file");

        // Reported but not checkpointed (only the return journal holds them); then one episode
        // in flight, never reported.
        let mut journalled = Vec::new();
        for _ in 0..LOST {
            let (rollout, resp) = run_episode(&c, &id).await;
            assert!(!resp.generation_advanced);
            journalled.push(rollout);
        }
        let (in_flight, calls) = start_episode(&c, &id).await.unwrap();
        let in_flight = finish_rollout(&c, &id, in_flight, calls).await;
        first.kill_hard();
        assert_eq!(std::fs::read(&ckpt).unwrap(), checkpointed, "nothing rewrote the checkpoint after the RPC");

        // Resume: the checkpoint's returns and the journal's, the in-flight candidate pending again.
        let mut second = ServerProcess::spawn(&[ARGS[0], ARGS[1], "--resume", ckpt_arg, "--checkpoint", ckpt_arg]);
        assert!(second.stdout().contains("resumed 1 session(s)"), "{}", second.output());
        let c = second.grpc().await;
        let resumed = get_session(&c, &id).await;
        let status = resumed.status.unwrap();
        assert_eq!(
            (status.generation, status.evaluations, status.pending as usize, resumed.open_episodes),
            (2, 2 * lambda as u64, lambda - BEFORE_CHECKPOINT - LOST, 0),
            "the resumed session holds every acknowledged return (checkpoint + journal): {resumed:?}"
        );
        // Episodes of the killed process are gone: reporting them again changes nothing, so no
        // return counts twice.
        for (episode, ret) in journalled.iter().chain([&in_flight]).map(|r| (r.episode_id(), r.episode_return)) {
            assert_eq!(error_code(report_id(&c, &id, episode, ret).await), StatusCode::NotFound, "{episode}");
        }
        assert_eq!(get_session(&c, &id).await, resumed, "a rejected report changed the session");

        // The in-flight candidate comes back with the same θ (so the same actions).
        let (again, resp) = run_episode(&c, &id).await;
        assert!(!resp.generation_advanced);
        assert_eq!((again.generation(), again.candidate()), (in_flight.generation(), in_flight.candidate()));
        let actions =
            |r: &Rollout| r.steps.iter().map(|s| (s.action.clone(), s.tangent_action.clone())).collect::<Vec<_>>();
        assert_eq!(actions(&again), actions(&in_flight), "candidate {} handed out with another θ", again.candidate());
        assert_eq!(again.episode_return.to_bits(), in_flight.episode_return.to_bits());
        assert_ne!(again.episode_id(), in_flight.episode_id(), "episode ids differ between runs");
        train_to_end(&c, &id).await;

        let end = get_session(&c, &id).await;
        let end_status = end.status.unwrap();
        assert_eq!(end_status, reference_status, "status after kill and resume differs from the uninterrupted run");
        assert_eq!(end.mean.len(), reference.mean.len());
        assert_eq!(
            bits(&end.mean),
            bits(&reference.mean),
            "mean after kill and resume differs from the uninterrupted run"
        );

        // Generation by generation, the updates (returns in candidate order, status, mean) of the
        // killed process and the resumed one are the uninterrupted run's.
        assert_eq!(second.terminate().code(), Some(0), "{}", second.output());
        let (mut updates, resumed_first) = recorded_updates(&first);
        let (resumed_updates, resumed_second) = recorded_updates(&second);
        assert!(!resumed_first && resumed_second, "the resumed process records the resume");
        assert_eq!(updates.len(), 2, "the killed process completed generations 1 and 2 (flushed by Checkpoint)");
        updates.extend(resumed_updates);
        assert_eq!(updates, reference_updates, "learner updates differ from the uninterrupted run");
    })
    .await;
}

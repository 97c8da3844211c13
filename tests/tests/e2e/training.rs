//! A CMA-ES session trained to completion by concurrent workers over one transport, then seen
//! through the other: both transports reach one engine.

use grl_client::GrlClient;
use grl_proto::v1 as pb;
use grl_tests::{
    ServerProcess, bounded, create_session, finish_rollout, get_session, report, start_episode, status_of,
    wahba_cmaes_spec,
};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

const GENERATIONS: u64 = 15;
const WORKERS: usize = 3;
const SEED: u64 = 11;

/// What the workers saw, in the responses to their reports.
#[derive(Default)]
struct Progress {
    /// Mean return of generation 1, from the report that completed it.
    first_mean: Option<f64>,
    /// The status reported by the report that completed generation `GENERATIONS`.
    last: Option<pb::LearnerStatus>,
}

/// Runs episodes until the session hands out an episode of generation `GENERATIONS` (which is
/// abandoned unreported, so no return beyond `GENERATIONS` generations is counted). Returns the
/// number of episodes this worker reported.
async fn worker<C: GrlClient>(c: C, id: String, progress: Arc<Mutex<Progress>>) -> u64 {
    let mut reported = 0;
    loop {
        let (first, calls) = start_episode(&c, &id).await.expect("starting an episode");
        if first.generation >= GENERATIONS {
            return reported;
        }
        let rollout = finish_rollout(&c, &id, first, calls).await;
        let resp = report(&c, &id, &rollout).await.expect("ReportReturn");
        reported += 1;
        let status = *status_of(&resp);
        if resp.generation_advanced {
            let mut p = progress.lock().unwrap_or_else(PoisonError::into_inner);
            assert_eq!(status.generation, rollout.generation() + 1, "{status:?}");
            if status.generation == 1 {
                p.first_mean = Some(status.mean_return);
            }
            if status.generation == GENERATIONS {
                p.last = Some(status);
            }
        } else {
            assert_eq!(status.generation, rollout.generation(), "{status:?}");
        }
    }
}

/// Trains over `a` with `WORKERS` concurrent workers, then checks the session over `a` and `b`.
async fn train_and_compare<A, B>(a: A, b: B)
where
    A: GrlClient + Clone + 'static,
    B: GrlClient,
{
    let created = create_session(&a, wahba_cmaes_spec("e2e-concurrent", SEED)).await;
    let id = created.session_id.clone();
    let params = created.policy_params;
    assert_eq!((created.action_dim, params), (3, 12), "{created:?}");
    let lambda = u64::from(created.status.as_ref().unwrap().generation_size);
    assert_eq!(lambda, 4 + (3.0 * f64::from(params).ln()).floor() as u64, "pycma's default population");

    let progress = Arc::new(Mutex::new(Progress::default()));
    let mut workers = tokio::task::JoinSet::new();
    for _ in 0..WORKERS {
        workers.spawn(worker(a.clone(), id.clone(), Arc::clone(&progress)));
    }
    let mut reported = 0;
    while let Some(n) = workers.join_next().await {
        reported += n.expect("a worker panicked");
    }
    assert_eq!(reported, GENERATIONS * lambda, "every candidate of {GENERATIONS} generations reported once");

    let (first_mean, last) = {
        let p = progress.lock().unwrap_or_else(PoisonError::into_inner);
        (p.first_mean, p.last)
    };
    let first_mean = first_mean.expect("a report completed the first generation");
    let last = last.expect("a report completed the last generation");
    assert_eq!(last.generation, GENERATIONS, "{last:?}");
    assert_eq!(last.evaluations, GENERATIONS * lambda, "{last:?}");
    assert!(last.best_return > first_mean, "best return {} <= first generation's mean {first_mean}", last.best_return);

    // Both transports reach the same engine and see the same state.
    let via_a = get_session(&a, &id).await;
    let via_b = get_session(&b, &id).await;
    assert_eq!(via_a, via_b, "GetSession differs between the transports");
    assert_eq!(via_b.status.as_ref(), Some(&last), "GetSession's status is the last report's");
    assert_eq!(via_b.open_episodes as usize, WORKERS, "each worker left one unreported episode");
    assert_eq!(via_b.mean.len(), params as usize);
    assert_ne!(via_b.mean, vec![0.0; params as usize], "the mean moved");
    let listed = b.list_sessions(pb::ListSessionsRequest {}).await.expect("ListSessions").sessions;
    assert_eq!(listed, vec![via_b]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cma_es_session_runs_to_completion_over_grpc() {
    let server = ServerProcess::spawn(&["--checkpoint-interval", "0.5"]);
    bounded("training over gRPC", Duration::from_secs(180), async {
        let (grpc, zenoh) = (server.grpc().await, server.zenoh().await);
        train_and_compare(grpc, zenoh).await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cma_es_session_runs_to_completion_over_zenoh() {
    let server = ServerProcess::spawn(&["--checkpoint-interval", "0.5"]);
    bounded("training over Zenoh", Duration::from_secs(180), async {
        let (grpc, zenoh) = (server.grpc().await, server.zenoh().await);
        train_and_compare(zenoh, grpc).await;
    })
    .await;
}

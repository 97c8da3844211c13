//! The rollout runner and `reproduce --quick` end to end over the embedded server.

use grl_client::inprocess::InProcessClient;
use grl_experiments::report;
use grl_experiments::reproduce::{self, ReproduceSettings};
use grl_experiments::runner::{self, RunSettings};
use grl_experiments::tasks::{LearnerKind, Method, Task, TaskKind};
use grl_server::engine::{Engine, EngineConfig};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

fn client() -> Arc<InProcessClient> {
    Arc::new(InProcessClient::new(Arc::new(Engine::new(EngineConfig::default()))))
}

fn settings(method: Method, learner: LearnerKind, workers: usize) -> RunSettings {
    RunSettings { method, learner, seed: 4, rollouts: 120, workers, record_errors: true, sigma0: None }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_spends_its_budget_and_is_the_same_for_any_number_of_workers() {
    let task = Arc::new(Task::generate(TaskKind::TrackQuat, 20, 2).unwrap());
    let counted = Arc::new(AtomicUsize::new(0));
    let tick = {
        let c = counted.clone();
        Arc::new(move || {
            c.fetch_add(1, Ordering::Relaxed);
        }) as Arc<dyn Fn() + Send + Sync>
    };
    let one =
        runner::run(client(), task.clone(), &settings(Method::Grl, LearnerKind::Cmaes, 1), tick.clone()).await.unwrap();
    let four = runner::run(client(), task.clone(), &settings(Method::Grl, LearnerKind::Cmaes, 4), tick).await.unwrap();
    assert_eq!(counted.load(Ordering::Relaxed), 240);
    assert_eq!(one.rollouts.len(), 120);
    assert_eq!(one.rollouts, four.rollouts, "workers change the order of arrival, not the results");
    assert_eq!(one.final_policy.episode_return, four.final_policy.episode_return);
    // Every rollout's return is the sum of exp(−d) over its recorded distances.
    for r in &one.rollouts {
        assert_eq!(r.errors.len(), 20);
        let sum: f64 = r.errors.iter().map(|d| (-d).exp()).sum();
        assert!((sum - r.episode_return).abs() < 1e-9);
        assert!(r.episode_return > 0.0 && r.episode_return <= 20.0);
    }
    // The greedy policy's actions are scored against the task's own targets.
    let fp = &one.final_policy;
    assert_eq!(fp.actions.len(), 20);
    for (t, a) in fp.actions.iter().enumerate() {
        assert!((task.distance(t, a).unwrap() - fp.errors[t]).abs() < 1e-12);
    }
    // CMA-ES improves on its first generation within the budget.
    let first = &one.rollouts[..10];
    let best_first = first.iter().map(|r| r.episode_return).fold(f64::MIN, f64::max);
    assert!(one.status.best_return > best_first, "{} vs {best_first}", one.status.best_return);
    // CSV rows: one per rollout; one per step of every rollout plus the greedy episode.
    let mut returns = String::new();
    let mut errors = String::new();
    let s = settings(Method::Grl, LearnerKind::Cmaes, 1);
    runner::returns_rows(&mut returns, &task, &s, &one);
    runner::error_rows(&mut errors, &task, &s, &one);
    assert_eq!(returns.lines().count(), 120);
    assert_eq!(errors.lines().count(), 121 * 20);
    assert!(returns.lines().all(|l| l.split(',').count() == runner::RETURNS_HEADER.split(',').count()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_settings_fail_before_training() {
    let task = Arc::new(Task::generate(TaskKind::WahbaQuat, 4, 0).unwrap());
    let tick = Arc::new(|| {}) as Arc<dyn Fn() + Send + Sync>;
    let mut s = settings(Method::Cholesky, LearnerKind::Power, 1);
    let e = runner::run(client(), task.clone(), &s, tick.clone()).await.unwrap_err();
    assert!(e.to_string().contains("does not support method cholesky"), "{e}");
    s.method = Method::Gpp;
    s.rollouts = 0;
    let e = runner::run(client(), task, &s, tick).await.unwrap_err();
    assert!(e.to_string().contains("at least 1"), "{e}");
}

/// The return of the zero policy θ = 0, which acts at the centre P = the start at every step.
fn zero_policy_return(exp: &report::ExperimentResult) -> f64 {
    let task = Task::generate(TaskKind::TrackQuat, exp.size, 0).unwrap();
    let start = task.start.clone().unwrap();
    (0..task.horizon()).map(|t| task.reward(t, &start).unwrap()).sum()
}

/// `reproduce --quick` for the quaternion experiments (the direction the paper reports) over the
/// embedded server, then the report files.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quick_reproduction_of_the_quaternion_experiments() {
    let plan: Vec<_> = reproduce::quick_plan()
        .into_iter()
        .filter(|e| matches!(e.task, TaskKind::WahbaQuat | TaskKind::TrackQuat))
        .collect();
    assert_eq!(plan.len(), 4, "both learners × both quaternion tasks");
    let settings = ReproduceSettings { seeds: vec![0, 1], task_seed: 0, workers: 2 };
    let dir = tempfile::tempdir().unwrap();
    let tick = Arc::new(|| {}) as Arc<dyn Fn() + Send + Sync>;
    let client = client();
    let mut results = vec![];
    for e in &plan {
        let exp = reproduce::run_experiment(client.clone(), e, &settings, tick.clone()).await.unwrap();
        let summary = report::summarize(&exp).unwrap();
        let (grl, gpp) = (&summary[0], &summary[1]);
        assert_eq!((grl.method.as_str(), gpp.method.as_str()), ("grl", "gpp"));
        eprintln!(
            "{}: grl {:.4} ± {:.4}, gpp {:.4} ± {:.4}",
            e.id(),
            grl.final_mean,
            grl.final_std,
            gpp.final_mean,
            gpp.final_std
        );
        if !(e.task == TaskKind::TrackQuat && e.learner == LearnerKind::Cmaes) {
            assert!(
                grl.final_mean > gpp.final_mean,
                "{}: G-RL {:.4} should beat GPP {:.4}",
                e.id(),
                grl.final_mean,
                gpp.final_mean
            );
        } else {
            // CMA-ES on orientation tracking does NOT show the paper's direction here: GPP
            // (absolute orientations around the start) ends above G-RL with L = previous action
            // (per-step increments) for every σ₀ tried (README "Reproducing the paper"); PoWER
            // does show it. What must hold is that both learn: the greedy policy beats the zero
            // policy's return.
            let zero = zero_policy_return(&exp);
            assert!(grl.final_mean > zero && gpp.final_mean > zero, "{}: zero policy {zero:.3}", e.id());
        }
        let files = report::write_experiment(dir.path(), &exp).unwrap();
        assert!(files.iter().all(|f| f.is_file()));
        results.push(exp);
    }
    let table =
        report::results_markdown(&results, &reproduce::notes(true, 2, std::time::Duration::from_secs(1), &plan));
    for e in &plan {
        assert!(table.contains(&e.id()), "{table}");
    }
}

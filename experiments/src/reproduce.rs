//! `grl-client reproduce`: the paper's PoWER and CMA-ES experiments (section V-A).
//!
//! An experiment is one task instance (task seed fixed, so every run sees the same targets and
//! one ground truth can be drawn), one size and one learner; it trains every method of the task
//! with each learner seed and hands the runs to [`crate::report`] for figures, CSVs and the
//! results table.
//!
//! | experiments | sizes | rollouts per run (full) |
//! |---|---|---|
//! | quaternion Wahba | 10, 12, 14, 16 | 1000 |
//! | SPD Wahba | 3, 6, 9, 12 | 1000 (3, 6), 1500 (9, 12; as the paper's figure note) |
//! | orientation tracking | T = 50 | 2000 |
//! | manipulability tracking | T = 50 | 2000 |
//!
//! each for CMA-ES and PoWER, with five learner seeds. `--quick` keeps one size per task, fewer
//! rollouts and two seeds.

use crate::report::{ExperimentKind, ExperimentResult, RunResult};
use crate::runner::{RunError, RunSettings, run};
use crate::tasks::{LearnerKind, Task, TaskKind};
use grl_client::GrlClient;
use std::sync::Arc;

/// One experiment to run.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentPlan {
    /// The task.
    pub task: TaskKind,
    /// Targets or steps.
    pub size: usize,
    /// The learner.
    pub learner: LearnerKind,
    /// Rollouts per run.
    pub rollouts: usize,
}

impl ExperimentPlan {
    /// File stem, e.g. `cmaes-wahba-quat-10`.
    #[must_use]
    pub fn id(&self) -> String {
        format!("{}-{}-{}", self.learner, self.task, self.size)
    }

    /// Figure title.
    #[must_use]
    pub fn title(&self) -> String {
        let what = match self.task {
            TaskKind::WahbaQuat => format!("quaternion Wahba, size {}", self.size),
            TaskKind::WahbaSpd => format!("SPD Wahba, size {}", self.size),
            TaskKind::TrackQuat => format!("orientation tracking, T = {}", self.size),
            TaskKind::TrackSpd => format!("TM5-900 manipulability tracking, T = {}", self.size),
        };
        format!("{}, {what}", self.learner.label())
    }
}

/// The full reproduction (see the module docs).
#[must_use]
pub fn full_plan() -> Vec<ExperimentPlan> {
    let mut plan = Vec::new();
    for learner in [LearnerKind::Cmaes, LearnerKind::Power] {
        for size in [10, 12, 14, 16] {
            plan.push(ExperimentPlan { task: TaskKind::WahbaQuat, size, learner, rollouts: 2000 });
        }
        for size in [3, 6, 9, 12] {
            let rollouts = if size >= 9 { 1500 } else { 1000 };
            plan.push(ExperimentPlan { task: TaskKind::WahbaSpd, size, learner, rollouts });
        }
        plan.push(ExperimentPlan { task: TaskKind::TrackQuat, size: 50, learner, rollouts: 2000 });
        plan.push(ExperimentPlan { task: TaskKind::TrackSpd, size: 50, learner, rollouts: 2000 });
    }
    plan
}

/// The reduced reproduction: the smallest size of each task, a third of the rollouts.
#[must_use]
pub fn quick_plan() -> Vec<ExperimentPlan> {
    let mut plan = Vec::new();
    for learner in [LearnerKind::Cmaes, LearnerKind::Power] {
        plan.push(ExperimentPlan { task: TaskKind::WahbaQuat, size: 10, learner, rollouts: 1200 });
        plan.push(ExperimentPlan { task: TaskKind::WahbaSpd, size: 3, learner, rollouts: 300 });
        plan.push(ExperimentPlan { task: TaskKind::TrackQuat, size: 50, learner, rollouts: 600 });
        plan.push(ExperimentPlan { task: TaskKind::TrackSpd, size: 50, learner, rollouts: 600 });
    }
    plan
}

/// How to run the plan.
#[derive(Debug, Clone)]
pub struct ReproduceSettings {
    /// Learner seeds (one run per method and seed).
    pub seeds: Vec<u64>,
    /// The seed of every task instance.
    pub task_seed: u64,
    /// Concurrent workers per run.
    pub workers: usize,
}

/// The kind of figure an experiment gets.
#[must_use]
pub fn figure_kind(task: TaskKind) -> ExperimentKind {
    match task {
        TaskKind::WahbaQuat | TaskKind::WahbaSpd => ExperimentKind::Wahba,
        TaskKind::TrackQuat => ExperimentKind::TrackQuat,
        TaskKind::TrackSpd => ExperimentKind::TrackSpd,
    }
}

/// Total rollouts of a plan (for a progress bar).
#[must_use]
pub fn total_rollouts(plan: &[ExperimentPlan], seeds: usize) -> u64 {
    plan.iter().map(|e| (e.rollouts * seeds * e.task.methods().len()) as u64).sum()
}

/// Runs one experiment: every method × seed.
///
/// # Errors
/// The first [`RunError`].
pub async fn run_experiment<C: GrlClient + 'static>(
    client: Arc<C>,
    plan: &ExperimentPlan,
    settings: &ReproduceSettings,
    on_rollout: Arc<dyn Fn() + Send + Sync>,
) -> Result<ExperimentResult, RunError> {
    let task = Arc::new(Task::generate(plan.task, plan.size, settings.task_seed)?);
    let mut runs = Vec::new();
    for &method in plan.task.methods() {
        for &seed in &settings.seeds {
            let run_settings = RunSettings {
                method,
                learner: plan.learner,
                seed,
                rollouts: plan.rollouts,
                workers: settings.workers,
                record_errors: false,
                sigma0: None,
            };
            let outcome = run(client.clone(), task.clone(), &run_settings, on_rollout.clone()).await?;
            tracing::info!(
                experiment = %plan.id(),
                %method,
                seed,
                final_return = outcome.final_policy.episode_return,
                seconds = outcome.elapsed.as_secs_f64(),
                "run finished"
            );
            runs.push(RunResult {
                method: method.name().to_string(),
                seed,
                returns: outcome.rollouts.iter().map(|r| r.episode_return).collect(),
                final_return: outcome.final_policy.episode_return,
                final_actions: outcome.final_policy.actions,
                final_errors: outcome.final_policy.errors,
            });
        }
    }
    Ok(ExperimentResult {
        id: plan.id(),
        title: plan.title(),
        kind: figure_kind(plan.task),
        learner: plan.learner.label().to_string(),
        task: plan.task.name().to_string(),
        size: plan.size,
        targets: task.targets.clone(),
        path: task.path.clone(),
        max_return: task.max_return(),
        methods: plan.task.methods().iter().map(|m| m.name().to_string()).collect(),
        runs,
    })
}

/// The CPU model and core count of this machine (Linux `/proc/cpuinfo`; "unknown" elsewhere).
#[must_use]
pub fn machine() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split(':').nth(1)))
        .map_or("unknown CPU".to_string(), |m| m.trim().to_string());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model}, {cores} cores available")
}

/// The notes under the results table: what was run, how long, on what, and how to read it.
#[must_use]
pub fn notes(quick: bool, seeds: u64, wall: std::time::Duration, plan: &[ExperimentPlan]) -> String {
    let command = if quick { "grl-client reproduce --quick" } else { "grl-client reproduce" };
    let budgets: Vec<String> = plan.iter().map(|e| format!("{} {}", e.id(), e.rollouts)).collect();
    format!(
        "Produced by `{command}` ({seeds} learner seeds per method, task seed 0, embedded server unless an \
         address was given) in {:.0} s wall time on {}.\n\n\
         *Final return*: the return of the learner's mean policy (no exploration) after the rollout budget, \
         mean ± sample std over seeds; a perfect policy returns the number of steps (every reward exp(−d) = 1). \
         *Rollouts to 90 %*: the first rollout at which the seed-mean learning curve (trailing moving average) \
         reaches 90 % of the best method's mean final return. *p*: two-sided Welch t-test of G-RL's final returns \
         against the baseline's. Every method of a task is centred at the same P (the identity for Wahba, the \
         trajectory's start for tracking), starts from the zero policy and uses the same σ₀ (0.3 Wahba, 0.03 \
         tracking). Rollout budgets: {}.\n",
        wall.as_secs_f64(),
        machine(),
        budgets.join(", ")
    )
}

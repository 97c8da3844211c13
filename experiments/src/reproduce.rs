//! `grl reproduce`: the paper's PoWER and CMA-ES experiments (section V-A) as a study
//! ([`crate::study`]): the main comparison with σ₀ chosen per method on a separate task seed,
//! and the ablation groups that explain it.
//!
//! | main group | sizes | rollouts per run (full) |
//! |---|---|---|
//! | quaternion Wahba | 10, 12, 14, 16 | 2000 |
//! | SPD Wahba | 3, 6, 9, 12 | 1000 (3, 6), 1500 (9, 12; as the paper's figure note) |
//! | orientation tracking | T = 50 | 2000 |
//! | manipulability tracking | T = 50 | 2000 |
//!
//! each for CMA-ES and PoWER, with five learner seeds (ten where a p-value lies in
//! (0.01, 0.2)). `--quick` keeps one size per task, fewer rollouts, two seeds, one selection
//! seed and only the main group.

use crate::report::{ExperimentKind, ReportError};
use crate::study::{self, Group, RunCache, StudyExperiment, StudyResult, StudySettings};
use crate::tasks::TaskKind;
use grl_client::GrlClient;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The kind of figure an experiment gets.
#[must_use]
pub fn figure_kind(task: TaskKind) -> ExperimentKind {
    match task {
        TaskKind::WahbaQuat | TaskKind::WahbaSpd => ExperimentKind::Wahba,
        TaskKind::TrackQuat => ExperimentKind::TrackQuat,
        TaskKind::TrackSpd => ExperimentKind::TrackSpd,
    }
}

/// Why a plan cannot be made.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    /// `--only` matched no group and no experiment id.
    #[error(
        "--only '{0}' matches no group (main, centre, spread, loop, local, transport, budget) and no experiment id"
    )]
    NoMatch(String),
}

/// The experiments to run: `only` = a group name selects that group; any other text selects
/// every experiment whose id contains it; none: every group (`quick`: the main group only, at
/// reduced sizes and budgets).
///
/// # Errors
/// [`PlanError::NoMatch`].
pub fn plan(only: Option<&str>, quick: bool) -> Result<Vec<StudyExperiment>, PlanError> {
    let plan: Vec<StudyExperiment> = match only {
        Some(name) if Group::from_name(name).is_some() => {
            study::group_plan(Group::from_name(name).expect("checked"), quick)
        }
        Some(text) => {
            Group::ALL.iter().flat_map(|&g| study::group_plan(g, quick)).filter(|e| e.id().contains(text)).collect()
        }
        None if quick => study::group_plan(Group::Main, true),
        None => Group::ALL.iter().flat_map(|&g| study::group_plan(g, false)).collect(),
    };
    if plan.is_empty() {
        return Err(PlanError::NoMatch(only.unwrap_or_default().to_string()));
    }
    Ok(plan)
}

/// Runs every experiment of `plan` in order over one shared [`RunCache`].
///
/// # Errors
/// The first [`crate::runner::RunError`].
pub async fn run_plan<C: GrlClient + 'static>(
    client: Arc<C>,
    plan: &[StudyExperiment],
    settings: &StudySettings,
    cache: &mut RunCache,
    tick: Arc<dyn Fn() + Send + Sync>,
    on_done: impl Fn(&StudyResult),
) -> Result<Vec<StudyResult>, crate::runner::RunError> {
    let mut results = Vec::new();
    for e in plan {
        let r = study::run_experiment(client.clone(), e, settings, cache, tick.clone()).await?;
        on_done(&r);
        results.push(r);
    }
    Ok(results)
}

/// Writes every group of `results` into its folder under `dir` ([`study::write_group`]) and
/// `dir/results.md`: the main table first, then one section per ablation group, then `notes`.
///
/// # Errors
/// [`ReportError`].
pub fn write_results(dir: &Path, results: &[StudyResult], notes: &str) -> Result<Vec<PathBuf>, ReportError> {
    let mut written = Vec::new();
    let mut md = String::from("# G-RL against the baselines: the study\n\n");
    for &g in Group::ALL {
        let of: Vec<&StudyResult> = results.iter().filter(|r| r.plan.group == g).collect();
        if of.is_empty() {
            continue;
        }
        written.extend(study::write_group(dir, g, &of)?);
        let _ = writeln!(md, "## `{}`: {}\n", g.name(), g.question());
        let _ = writeln!(md, "![{}]({}/{}.png)\n", g.name(), g.name(), g.name());
        md.push_str(&study::group_table(&of));
        md.push('\n');
    }
    md.push_str(TABLE_NOTES);
    md.push('\n');
    md.push_str(notes.trim_end());
    md.push('\n');
    let path = dir.join("results.md");
    std::fs::write(&path, md).map_err(|source| ReportError::Io { path: path.clone(), source })?;
    written.push(path);
    Ok(written)
}

/// How to read the tables.
pub const TABLE_NOTES: &str = "*G-RL*, *baseline*: the final return of the learner's mean policy (no exploration) \
after the rollout budget, mean ± sample std over the n learner seeds (a perfect policy returns the number of steps). \
*σ₀*: chosen per method from a five-value grid over two decades (Wahba 0.03–3, tracking 0.003–0.3) by the mean final \
return on another task instance (task seed 1, the selection learner seeds of the notes) with the same budget; the \
evaluation runs (task seed 0) never take part in it. *Δ [95 % CI]*: G-RL − baseline with Welch's interval; *p*: two-sided Welch \
t-test; *G-RL*: wins (interval above 0), **loses** (below 0) or ties. n = 10 where 5 seeds left a p in (0.01, 0.2).\n";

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

/// The notes under the tables: the command, the wall time, the machine, the budgets and the
/// cache.
#[must_use]
pub fn notes(
    command: &str,
    wall: std::time::Duration,
    plan: &[StudyExperiment],
    settings: &StudySettings,
    cache: &RunCache,
) -> String {
    let budgets: Vec<String> = plan.iter().map(|e| format!("{} {}", e.id(), e.rollouts)).collect();
    let sigma = match settings.sigma {
        study::SigmaChoice::Select => format!(
            "σ₀ selected on task seed {} with learner seeds {:?}",
            settings.selection_task_seed, settings.selection_seeds
        ),
        study::SigmaChoice::Fixed => "σ₀ fixed per task (0.3 Wahba, 0.03 tracking)".to_string(),
    };
    format!(
        "Produced by `{command}` (embedded server unless an address was given) in {:.0} s wall time on {}; \
         evaluation on task seed {} with learner seeds {:?} (+ {:?} where a p lay in (0.01, 0.2)); {sigma}; \
         {} runs trained, {} reused (a run two groups share is trained once). Every method of a task is centred \
         at the same P (the identity for Wahba, the trajectory's start for tracking, unless the condition says \
         otherwise) and starts from the zero policy. Rollout budgets: {}.\n",
        wall.as_secs_f64(),
        machine(),
        settings.task_seed,
        settings.seeds,
        settings.extra_seeds,
        cache.misses,
        cache.hits,
        budgets.join(", ")
    )
}

//! The two invariants a load run checks: the returns the server counted, and the calls its
//! recording holds.

use super::{LoadError, LoadRun, Rpc};
use grl_proto::v1 as pb;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Whether the number of returns the server holds matches the acknowledged reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReturnsCheck {
    /// `ReportReturn` calls answered OK.
    pub acknowledged: u64,
    /// How much the server's held returns grew over the run (summed over the sessions).
    pub counted: u64,
    /// Reports whose answer was lost in the transport.
    pub unresolved: u64,
    /// `acknowledged ≤ counted ≤ acknowledged + unresolved` (equality without transport errors).
    pub ok: bool,
}

/// Whether every acknowledged call is in the recording.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecordingCheck {
    /// The MCAP files read.
    pub files: usize,
    /// Of them, cut short (a server still running or killed).
    pub truncated: usize,
    /// Acknowledged `Act` calls.
    pub acts_acknowledged: u64,
    /// Of them, not found in the recording.
    pub acts_missing: u64,
    /// `Act` records of the run's sessions with a response.
    pub acts_recorded: u64,
    /// Acknowledged `ReportReturn` calls.
    pub returns_acknowledged: u64,
    /// Of them, not found in the recording.
    pub returns_missing: u64,
    /// `ReportReturn` records of the run's sessions with a response.
    pub returns_recorded: u64,
    /// A few missing calls, for the message.
    pub examples: Vec<String>,
    /// Nothing missing (and, for new sessions, nothing recorded as answered that the client
    /// did not see answered, beyond calls whose answer was lost in the transport).
    pub ok: bool,
}

/// Invariant (a): the server counted every acknowledged return, and nothing else.
#[must_use]
pub fn check_returns(run: &LoadRun) -> ReturnsCheck {
    let acknowledged = run.ledger.iter().filter(|e| e.returned).count() as u64;
    let unresolved = run.ledger.iter().filter(|e| e.report_unresolved).count() as u64;
    let counted: u64 = run.sessions.iter().map(|s| s.held_after.saturating_sub(s.held_before)).sum();
    let ok = acknowledged <= counted && counted <= acknowledged + unresolved;
    ReturnsCheck { acknowledged, counted, unresolved, ok }
}

/// The `.mcap` files in `dir`, sorted by name.
fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, LoadError> {
    let entries =
        std::fs::read_dir(dir).map_err(|e| LoadError::Recording { dir: dir.to_path_buf(), message: e.to_string() })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    Ok(files)
}

/// Invariant (b), read once: every acknowledged `Act` and `ReportReturn` of `run` is in the MCAP
/// files of `dir`.
///
/// # Errors
/// The directory or a file cannot be read, or a file is corrupt (a truncated tail is not an
/// error: it is read up to its last complete chunk).
pub fn check_recording(dir: &Path, run: &LoadRun) -> Result<RecordingCheck, LoadError> {
    use grl_server::record::{Topic, read_recording};
    let ours: HashMap<&str, usize> = run.sessions.iter().enumerate().map(|(i, s)| (s.id.as_str(), i)).collect();
    let mut acts: HashSet<(String, u32)> = HashSet::new();
    let mut returns: HashSet<String> = HashSet::new();
    let mut check = RecordingCheck::default();
    let bad = |message: String| LoadError::Recording { dir: dir.to_path_buf(), message };
    for file in mcap_files(dir)? {
        let rec = read_recording(&file).map_err(|e| bad(format!("{}: {e}", file.display())))?;
        check.files += 1;
        check.truncated += usize::from(!rec.complete);
        for m in &rec.messages {
            match m.topic() {
                Some(Topic::Act) => {
                    let r: pb::ActRecord = m.decode().map_err(|e| bad(format!("an ActRecord: {e}")))?;
                    let session = r.request.as_ref().map(|q| q.session_id.as_str()).unwrap_or_default();
                    if let (true, Some(resp), None) = (ours.contains_key(session), r.response, r.error) {
                        check.acts_recorded += 1;
                        acts.insert((resp.episode_id, resp.step));
                    }
                }
                Some(Topic::Returns) => {
                    let r: pb::ReturnRecord = m.decode().map_err(|e| bad(format!("a ReturnRecord: {e}")))?;
                    if let (Some(req), Some(_), None) = (r.request, r.response, r.error)
                        && ours.contains_key(req.session_id.as_str())
                    {
                        check.returns_recorded += 1;
                        returns.insert(req.episode_id);
                    }
                }
                _ => {}
            }
        }
    }
    let (mut act_unresolved, mut report_unresolved) = (0u64, 0u64);
    for e in &run.ledger {
        act_unresolved += u64::from(e.act_unresolved);
        report_unresolved += u64::from(e.report_unresolved);
        for step in 0..e.acked_steps {
            check.acts_acknowledged += 1;
            if !acts.contains(&(e.episode_id.clone(), step)) {
                check.acts_missing += 1;
                if check.examples.len() < 5 {
                    check.examples.push(format!("Act {} step {step}", e.episode_id));
                }
            }
        }
        if e.returned {
            check.returns_acknowledged += 1;
            if !returns.contains(&e.episode_id) {
                check.returns_missing += 1;
                if check.examples.len() < 5 {
                    check.examples.push(format!("ReportReturn {}", e.episode_id));
                }
            }
        }
    }
    // A start whose answer was lost in the transport may be recorded as answered; so may a
    // step or a report whose answer was lost.
    let start_unresolved = run.stats.get(&Rpc::ActStart).map_or(0, |s| s.errors.get("transport").copied().unwrap_or(0));
    let extra_acts = check.acts_recorded.saturating_sub(check.acts_acknowledged - check.acts_missing);
    let extra_returns = check.returns_recorded.saturating_sub(check.returns_acknowledged - check.returns_missing);
    let fresh = run.settings.attach.is_empty();
    check.ok = check.acts_missing == 0
        && check.returns_missing == 0
        && (!fresh || (extra_acts <= act_unresolved + start_unresolved && extra_returns <= report_unresolved));
    Ok(check)
}

/// [`check_recording`] until it passes or `wait` has passed (a running server flushes its
/// recording every second), re-reading the files every 500 ms.
///
/// # Errors
/// As [`check_recording`].
pub async fn check_recording_within(dir: &Path, run: &LoadRun, wait: Duration) -> Result<RecordingCheck, LoadError> {
    let deadline = Instant::now() + wait;
    loop {
        let (d, r) = (dir.to_path_buf(), run.clone());
        let check = tokio::task::spawn_blocking(move || check_recording(&d, &r))
            .await
            .map_err(|e| LoadError::Recording { dir: dir.to_path_buf(), message: e.to_string() })??;
        if check.ok || Instant::now() >= deadline {
            return Ok(check);
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

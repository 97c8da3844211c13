//! Checking recordings with the stock Python MCAP reader (`scripts/check_mcap.py`).

use crate::{EXIT_TIMEOUT, run_with_timeout};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The Python interpreter for `scripts/check_mcap.py` and the `rerun` CLI: `$GRL_PYTHON`, else
/// the project's test venv that `scripts/test.sh` creates (`$GRL_VENV`, default
/// `~/.cache/grl-venv`) when it exists, else `python3`. So a plain `cargo test` after one
/// `scripts/test.sh` finds the Python packages without further set-up.
#[must_use]
pub fn python() -> OsString {
    if let Some(p) = std::env::var_os("GRL_PYTHON").filter(|p| !p.is_empty()) {
        return p;
    }
    let venv = std::env::var_os("GRL_VENV")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache/grl-venv")));
    match venv.map(|v| v.join("bin/python")) {
        Some(p) if p.is_file() => p.into_os_string(),
        _ => "python3".into(),
    }
}

/// Runs `scripts/check_mcap.py` (with `--allow-truncated` when asked) on `files` and returns
/// its JSON report.
///
/// # Panics
///
/// If the script fails (its output is in the message) or prints no JSON.
#[must_use]
pub fn check_mcap(files: &[PathBuf], allow_truncated: bool) -> serde_json::Value {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/check_mcap.py");
    let mut cmd = Command::new(python());
    cmd.arg(script);
    if allow_truncated {
        cmd.arg("--allow-truncated");
    }
    cmd.args(files);
    let out = run_with_timeout(cmd, EXIT_TIMEOUT);
    let hint = if out.status.code() == Some(2) {
        " (the Python packages are missing: pip install -r scripts/requirements-test.txt, and set GRL_PYTHON)"
    } else {
        ""
    };
    assert!(
        out.status.success(),
        "check_mcap.py{} {files:?} failed ({}){hint}\nstdout:\n{}\nstderr:\n{}",
        if allow_truncated { " --allow-truncated" } else { "" },
        out.status,
        out.stdout,
        out.stderr
    );
    let json = out.stdout.lines().last().unwrap_or_default();
    serde_json::from_str(json).unwrap_or_else(|e| panic!("check_mcap.py printed no JSON ({e}):\n{}", out.stdout))
}

/// The count of `topic` in a [`check_mcap`] report (0 when absent).
#[must_use]
pub fn topic_count(report: &serde_json::Value, topic: &str) -> u64 {
    report["topics"][topic].as_u64().unwrap_or(0)
}

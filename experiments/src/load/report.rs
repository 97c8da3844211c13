//! The report of a load run: markdown tables and a JSON object.

use super::{LoadRun, RecordingCheck, ReturnsCheck, Rpc, RpcStats};
use crate::tasks::LearnerKind;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Duration;

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn errors_text(errors: &BTreeMap<String, u64>) -> String {
    if errors.is_empty() {
        return "—".into();
    }
    errors.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

/// The markdown report: settings, the per-RPC table, the sessions, both invariants.
#[must_use]
pub fn markdown(run: &LoadRun, returns: &ReturnsCheck, recording: Option<&RecordingCheck>) -> String {
    let mut s = String::new();
    let secs = run.elapsed.as_secs_f64();
    let _ = writeln!(
        s,
        "{} workers over {} on {} session(s) of {} (size {}), {:.1} s\n",
        run.settings.workers,
        run.transport,
        run.sessions.len(),
        run.settings.task,
        run.settings.size,
        secs
    );
    s.push_str(
        "| RPC | calls | OK calls/s | p50 µs | p99 µs | max µs | errors |\n|---|---:|---:|---:|---:|---:|---|\n",
    );
    for rpc in Rpc::ALL {
        let st = run.stats.get(&rpc).cloned().unwrap_or_default();
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {} |",
            rpc.name(),
            st.calls(),
            st.ok.count() as f64 / secs,
            us(st.ok.quantile(0.5)),
            us(st.ok.quantile(0.99)),
            us(st.ok.max()),
            errors_text(&st.errors)
        );
    }
    let total: u64 = run.stats.values().map(RpcStats::calls).sum();
    let episodes = run.ledger.iter().filter(|e| e.returned).count();
    let spread = run.spread();
    let _ = writeln!(
        s,
        "\n{total} calls ({:.0}/s), {episodes} episodes reported ({:.0}/s), {} backoffs after UNAVAILABLE, {} episodes abandoned\n",
        total as f64 / secs,
        episodes as f64 / secs,
        run.backoffs,
        run.ledger.iter().filter(|e| !e.returned).count()
    );
    let _ = writeln!(
        s,
        "starts waited up to {} ms; refused (UNAVAILABLE starts): {} = {:.2} % of all calls ({} at the run's end, where the waits are cut: {:.2} % before it); episodes per worker: min {} / median {} / max {}, σ/μ {:.3}\n",
        run.settings.wait_ms,
        run.refused(),
        100.0 * run.refused_share(),
        run.refused_at_end,
        100.0 * run.refused_share_before_end(),
        spread.min,
        spread.median,
        spread.max,
        spread.cv
    );
    s.push_str("| session | learner | generations | returns held (start → end) | open episodes at end |\n|---|---|---:|---:|---:|\n");
    for x in &run.sessions {
        let _ = writeln!(
            s,
            "| {} | {} | {} → {} | {} → {} | {} |",
            x.id,
            x.learner.map_or("?", LearnerKind::label),
            x.generation_before,
            x.generation_after,
            x.held_before,
            x.held_after,
            x.open_after
        );
    }
    let _ = writeln!(
        s,
        "\n- returns invariant: **{}** — {} ReportReturn acknowledged, the server's held returns grew by {}{}",
        if returns.ok { "OK" } else { "FAILED" },
        returns.acknowledged,
        returns.counted,
        if returns.unresolved > 0 {
            format!(" ({} reports with a lost answer)", returns.unresolved)
        } else {
            String::new()
        }
    );
    match recording {
        Some(r) => {
            let _ = writeln!(
                s,
                "- recording invariant: **{}** — {} files ({} truncated); Act: {} acknowledged, {} missing, {} recorded; ReportReturn: {} acknowledged, {} missing, {} recorded{}",
                if r.ok { "OK" } else { "FAILED" },
                r.files,
                r.truncated,
                r.acts_acknowledged,
                r.acts_missing,
                r.acts_recorded,
                r.returns_acknowledged,
                r.returns_missing,
                r.returns_recorded,
                if r.examples.is_empty() { String::new() } else { format!("; missing e.g. {}", r.examples.join(", ")) }
            );
        }
        None => s.push_str("- recording invariant: not checked (no --recording DIR for an external server)\n"),
    }
    s
}

fn stats_json(st: &RpcStats, secs: f64) -> serde_json::Value {
    serde_json::json!({
        "calls": st.calls(),
        "ok": st.ok.count(),
        "ok_per_s": st.ok.count() as f64 / secs,
        "p50_us": us(st.ok.quantile(0.5)),
        "p99_us": us(st.ok.quantile(0.99)),
        "max_us": us(st.ok.max()),
        "errors": st.errors,
    })
}

/// The machine-readable report (`--json`).
#[must_use]
pub fn json(run: &LoadRun, returns: &ReturnsCheck, recording: Option<&RecordingCheck>) -> serde_json::Value {
    let secs = run.elapsed.as_secs_f64();
    let rpcs: serde_json::Map<String, serde_json::Value> = Rpc::ALL
        .iter()
        .map(|r| (r.name().to_string(), stats_json(&run.stats.get(r).cloned().unwrap_or_default(), secs)))
        .collect();
    serde_json::json!({
        "transport": run.transport,
        "workers": run.settings.workers,
        "task": run.settings.task.name(),
        "size": run.settings.size,
        "elapsed_s": secs,
        "rpcs": rpcs,
        "calls": run.stats.values().map(RpcStats::calls).sum::<u64>(),
        "episodes_reported": returns.acknowledged,
        "episodes_abandoned": run.ledger.iter().filter(|e| !e.returned).count(),
        "backoffs": run.backoffs,
        "wait_ms": run.settings.wait_ms,
        "refused": run.refused(),
        "refused_share": run.refused_share(),
        "refused_at_end": run.refused_at_end,
        "refused_share_before_end": run.refused_share_before_end(),
        "episodes_per_worker": {
            "min": run.spread().min,
            "median": run.spread().median,
            "max": run.spread().max,
            "cv": run.spread().cv,
        },
        "sessions": run.sessions.iter().map(|s| serde_json::json!({
            "id": s.id,
            "learner": s.learner.map(LearnerKind::name),
            "generation_before": s.generation_before,
            "generation_after": s.generation_after,
            "held_before": s.held_before,
            "held_after": s.held_after,
            "open_after": s.open_after,
        })).collect::<Vec<_>>(),
        "returns_invariant": {
            "ok": returns.ok,
            "acknowledged": returns.acknowledged,
            "counted": returns.counted,
            "unresolved": returns.unresolved,
        },
        "recording_invariant": recording.map(|r| serde_json::json!({
            "ok": r.ok,
            "files": r.files,
            "truncated": r.truncated,
            "acts_acknowledged": r.acts_acknowledged,
            "acts_missing": r.acts_missing,
            "acts_recorded": r.acts_recorded,
            "returns_acknowledged": r.returns_acknowledged,
            "returns_missing": r.returns_missing,
            "returns_recorded": r.returns_recorded,
            "examples": r.examples,
        })),
    })
}

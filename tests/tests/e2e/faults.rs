//! Faults under load, with the real binaries on loopback:
//!
//! - `load_tool_invariants_hold_over_both_transports`: `grl load` (16 workers, 2 s per
//!   transport) against a real `grl-server`; the tool's two invariants (the server counted every
//!   acknowledged return; every acknowledged Act and ReportReturn is in the MCAP recording) hold,
//!   and the only errors are `UNAVAILABLE` starts.
//! - `killed_workers_leases_reissue_candidates`: a `grl load` process SIGKILLed with
//!   episodes in flight; their candidates are handed out again when the 2 s lease expires and a
//!   second load process trains the session three generations further.
//! - `server_killed_under_load_resumes_without_repeating_a_generation`: `grl-server` SIGKILLed
//!   under load by in-test workers, restarted with `--resume` on its checkpoint and journal; what
//!   is checked about generations and returns is spelled out on [`KillReport`].

use grl_client::grpc::GrpcClient;
use grl_client::{ClientError, GrlClient, StatusCode};
use grl_proto::v1 as pb;
use grl_tests::{
    ChildProcess, EXIT_TIMEOUT, ServerProcess, TARGETS, bounded, create_session, get_session, grl_binary, report_id,
    run_with_timeout, step_reward, wahba_cmaes_spec,
};
use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The returns a session holds: completed generations' plus those reported in the current one.
fn held(info: &pb::SessionInfo) -> u64 {
    let s = info.status.unwrap_or_default();
    s.evaluations + u64::from(s.generation_size - s.pending)
}

/// The JSON object `grl load --json` printed (its last stdout line).
fn load_json(stdout: &str) -> serde_json::Value {
    let line = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("grl load printed no JSON ({e}):\n{stdout}"))
}

fn load_command(args: &[&str]) -> Command {
    let mut cmd = Command::new(grl_binary());
    cmd.arg("load").args(args).env("RUST_LOG", "warn");
    cmd
}

#[test]
fn load_tool_invariants_hold_over_both_transports() {
    let mut server = ServerProcess::spawn(&[]);
    let record_dir = server.record_dir();
    let record_dir = record_dir.to_str().unwrap();
    for (transport, flag, target) in [
        ("grpc", "--server", server.grpc_addr().to_string()),
        ("zenoh", "--zenoh-connect", server.zenoh_endpoint().to_string()),
    ] {
        let args = [
            "--transport",
            transport,
            flag,
            &target,
            "--recording",
            record_dir,
            "--workers",
            "16",
            "--sessions",
            "2",
            "--duration",
            "2",
            "--json",
        ];
        let out = run_with_timeout(load_command(&args), Duration::from_secs(60));
        assert!(
            out.status.success(),
            "grl load over {transport} failed ({})\n{}\n{}",
            out.status,
            out.stdout,
            out.stderr
        );
        let report = load_json(&out.stdout);
        let returns = &report["returns_invariant"];
        assert_eq!(returns["ok"], true, "{transport}: {report}");
        let acknowledged = returns["acknowledged"].as_u64().unwrap();
        assert!(acknowledged > 0, "{transport}: no episode was reported: {report}");
        assert_eq!(returns["counted"].as_u64(), Some(acknowledged), "{transport}: {report}");
        let rec = &report["recording_invariant"];
        assert_eq!(rec["ok"], true, "{transport}: {report}");
        assert_eq!((rec["acts_missing"].as_u64(), rec["returns_missing"].as_u64()), (Some(0), Some(0)), "{report}");
        assert_eq!(rec["returns_acknowledged"].as_u64(), Some(acknowledged), "{report}");
        assert_eq!(rec["returns_recorded"].as_u64(), Some(acknowledged), "{report}");
        assert_eq!(rec["acts_recorded"], rec["acts_acknowledged"], "{report}");
        // With 16 workers on 2 sessions of ~10 candidates, starts wait; nothing else fails.
        for (rpc, stats) in report["rpcs"].as_object().unwrap() {
            for (code, n) in stats["errors"].as_object().unwrap() {
                assert!(
                    rpc == "Act (start)" && code == "UNAVAILABLE",
                    "{transport}: {rpc} failed {n} times with {code}"
                );
            }
        }
        let generations: Vec<u64> =
            report["sessions"].as_array().unwrap().iter().map(|s| s["generation_after"].as_u64().unwrap()).collect();
        assert!(generations.iter().all(|g| *g >= 1), "{transport}: a session did not complete a generation: {report}");
    }
    assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
}

#[test]
fn killed_workers_leases_reissue_candidates() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // `--log`: the expiry lines are info, whatever RUST_LOG the test runs with.
    let mut server = ServerProcess::spawn(&["--lease", "2", "--log", "info,zenoh=warn"]);
    let c = rt.block_on(server.grpc());
    let id = rt.block_on(create_session(&c, wahba_cmaes_spec("e2e-killed-workers", 7))).session_id;
    let addr = server.grpc_addr().to_string();
    // 32 workers for ~11 candidates, 5 ms per step: every candidate is in flight at any time.
    let args: Vec<String> =
        ["load", "--server", &addr, "--session", &id, "--workers", "32", "--duration", "60", "--think-ms", "5"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let mut first = ChildProcess::spawn(&grl_binary(), &args, server.dir());
    let deadline = Instant::now() + Duration::from_secs(30);
    // Killed mid-generation: at a generation's end every episode is closed until the workers'
    // next starts (they back off after UNAVAILABLE), so the kill waits for open episodes.
    loop {
        let info = rt.block_on(get_session(&c, &id));
        if info.status.unwrap().generation >= 2 && info.open_episodes >= 4 {
            break;
        }
        assert!(Instant::now() < deadline, "the first load process trained no 2 generations\n{}", first.output());
        std::thread::sleep(Duration::from_millis(5));
    }
    first.kill_hard();
    let at_kill = rt.block_on(get_session(&c, &id));
    let open = at_kill.open_episodes;
    assert!(open > 0, "no episode was in flight when the workers were killed: {at_kill:?}");
    let generation = at_kill.status.unwrap().generation;

    // A second load process: the killed episodes hold their candidates until the lease expires,
    // so its starts are refused (UNAVAILABLE: it polls, `--wait-ms 0`), then the candidates are
    // reissued and training goes on.
    let target = (generation + 3).to_string();
    let args = [
        "--server",
        &addr,
        "--session",
        &id,
        "--workers",
        "8",
        "--until-generation",
        &target,
        "--wait-ms",
        "0",
        "--json",
    ];
    let out = run_with_timeout(load_command(&args), Duration::from_secs(60));
    assert!(out.status.success(), "the second load process failed ({})\n{}\n{}", out.status, out.stdout, out.stderr);
    let report = load_json(&out.stdout);
    assert_eq!(report["returns_invariant"]["ok"], true, "{report}");
    assert!(
        report["rpcs"]["Act (start)"]["errors"]["UNAVAILABLE"].as_u64().unwrap_or(0) > 0,
        "the killed episodes' candidates were free at once, not held until their lease: {report}"
    );
    let end = rt.block_on(get_session(&c, &id));
    assert!(end.status.unwrap().generation >= generation + 3, "training did not go on: {end:?}");
    assert_eq!(end.open_episodes, 0, "expired or finished, no episode is left open: {end:?}");
    assert_eq!(server.terminate().code(), Some(0), "{}", server.output());
    let expired = server.stderr().lines().filter(|l| l.contains("expired after its lease")).count();
    assert!(expired >= open as usize, "{open} killed episodes, {expired} expiries logged\n{}", server.output());
}

// ---------------------------------------------------------------------------------------------
// Server killed under load

/// One episode as an in-test worker saw it.
#[derive(Debug, Clone)]
struct Seen {
    session: usize,
    generation: u64,
    candidate: u32,
    /// The learner values of every step answered OK.
    tangents: Vec<Vec<f64>>,
    /// The `ReportReturn` answer, when it was acknowledged.
    reported: Option<pb::ReportReturnResponse>,
    /// The report was sent but its answer lost (the server may or may not hold it).
    unresolved: bool,
}

/// Worker `w`: episodes on session `w % n` until `stop` or until the session has completed
/// `until[s]` generations; ends at its first failure other than `UNAVAILABLE`.
async fn worker(
    c: GrpcClient,
    sessions: Arc<Vec<String>>,
    w: usize,
    until: Option<Vec<u64>>,
    stop: Arc<AtomicBool>,
    log: Arc<Mutex<Vec<Seen>>>,
) {
    let s = w % sessions.len();
    let id = sessions[s].as_str();
    while !stop.load(Ordering::Relaxed) {
        let first = match c.act(pb::ActRequest { session_id: id.into(), ..Default::default() }).await {
            Ok(r) => r,
            Err(e) if e.code() == Some(StatusCode::Unavailable) => {
                tokio::time::sleep(Duration::from_millis(2)).await;
                continue;
            }
            Err(_) => return,
        };
        let mut seen = Seen {
            session: s,
            generation: first.generation,
            candidate: first.candidate,
            tangents: vec![first.tangent_action.clone()],
            reported: None,
            unresolved: false,
        };
        let mut ret = step_reward(0, &first.action);
        let mut failed = false;
        for k in 1..TARGETS {
            let req = pb::ActRequest {
                session_id: id.into(),
                episode_id: first.episode_id.clone(),
                step: k as u32,
                ..Default::default()
            };
            match c.act(req).await {
                Ok(r) => {
                    ret += step_reward(k, &r.action);
                    seen.tangents.push(r.tangent_action);
                }
                Err(_) => {
                    failed = true;
                    break;
                }
            }
        }
        if !failed {
            match report_id(&c, id, &first.episode_id, ret).await {
                Ok(r) => seen.reported = Some(r),
                Err(e) => {
                    seen.unresolved = matches!(e, ClientError::Transport(_));
                    failed = true;
                }
            }
        }
        let done = until
            .as_ref()
            .zip(seen.reported.as_ref())
            .is_some_and(|(until, r)| r.status.is_some_and(|st| st.generation >= until[s]));
        log.lock().unwrap().push(seen);
        if failed || done {
            return;
        }
    }
}

/// Runs `workers` in-test workers on `sessions` of the server at `addr` (see [`worker`]); the
/// returned flag stops them.
fn spawn_workers(
    rt: &tokio::runtime::Runtime,
    c: &GrpcClient,
    sessions: &Arc<Vec<String>>,
    workers: usize,
    until: Option<Vec<u64>>,
) -> (tokio::task::JoinSet<()>, Arc<AtomicBool>, Arc<Mutex<Vec<Seen>>>) {
    let (stop, log) = (Arc::new(AtomicBool::new(false)), Arc::new(Mutex::new(Vec::new())));
    let mut set = tokio::task::JoinSet::new();
    for w in 0..workers {
        set.spawn_on(worker(c.clone(), sessions.clone(), w, until.clone(), stop.clone(), log.clone()), rt.handle());
    }
    (set, stop, log)
}

/// What a SIGKILL under load and `--resume` did, per session.
///
/// Checked (a checkpoint holds every session, and the return journal every return acknowledged
/// since):
/// - `resumed_generation ≥ acked_generation`: no generation acknowledged as completed (a
///   `ReportReturn` answered `generation_advanced`) is lost, so none is completed twice;
/// - `held_after_resume ≤ acknowledged + unresolved`: the resumed server holds no return that
///   was not reported (a report whose answer the kill swallowed may be held or not);
/// - a candidate rolled out before the kill and again after the resume (same generation) has
///   the same θ: its learner values are equal bit for bit;
/// - `held_after_resume ≥ acknowledged` (`lost` = 0): no acknowledged return is lost.
#[derive(Debug)]
struct KillReport {
    acknowledged: u64,
    unresolved: u64,
    held_after_resume: u64,
    lost: u64,
    acked_generation: u64,
    resumed_generation: u64,
}

/// The scenario of both kill tests: 2 CMA-ES sessions, 8 workers, SIGKILL once each session has
/// completed 3 generations, `--resume`, then 2 more generations per session. Asserts what holds
/// today (see [`KillReport`]) and returns the per-session reports.
fn kill_under_load_and_resume() -> Vec<KillReport> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let shared = tempfile::tempdir().unwrap();
    let ckpt = shared.path().join("checkpoint.json");
    let ckpt = ckpt.to_str().unwrap();
    let args = ["--checkpoint-interval", "0", "--checkpoint", ckpt];
    let mut first = ServerProcess::spawn(&args);
    let c = rt.block_on(first.grpc());
    let sessions: Arc<Vec<String>> = Arc::new(
        (0..2u64)
            .map(|i| rt.block_on(create_session(&c, wahba_cmaes_spec(&format!("e2e-kill-{i}"), 100 + i))).session_id)
            .collect(),
    );
    let (mut set, stop, log) = spawn_workers(&rt, &c, &sessions, 8, None);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let advanced: BTreeSet<usize> = log
            .lock()
            .unwrap()
            .iter()
            .filter(|e| e.reported.as_ref().is_some_and(|r| r.status.unwrap().generation >= 3))
            .map(|e| e.session)
            .collect();
        if advanced.len() == sessions.len() {
            break;
        }
        assert!(Instant::now() < deadline, "the sessions did not reach 3 generations\n{}", first.output());
        std::thread::sleep(Duration::from_millis(5));
    }
    first.kill_hard();
    stop.store(true, Ordering::Relaxed);
    rt.block_on(bounded("the workers of the killed server", EXIT_TIMEOUT, async {
        while set.join_next().await.is_some() {}
    }));
    let before = std::mem::take(&mut *log.lock().unwrap());

    let resume_args = ["--checkpoint-interval", "0", "--checkpoint", ckpt, "--resume", ckpt];
    let mut second = ServerProcess::spawn(&resume_args);
    let c = rt.block_on(second.grpc());
    let resumed: Vec<pb::SessionInfo> = sessions.iter().map(|id| rt.block_on(get_session(&c, id))).collect();
    let until: Vec<u64> = resumed.iter().map(|i| i.status.unwrap().generation + 2).collect();
    let (mut set, _stop, log) = spawn_workers(&rt, &c, &sessions, 8, Some(until.clone()));
    rt.block_on(bounded("training after the resume", Duration::from_secs(60), async {
        while set.join_next().await.is_some() {}
    }));
    let after = std::mem::take(&mut *log.lock().unwrap());

    let mut reports = Vec::new();
    for (s, info) in resumed.iter().enumerate() {
        let status = info.status.unwrap();
        let mine = |v: &[Seen]| v.iter().filter(|e| e.session == s).cloned().collect::<Vec<_>>();
        let (b, a) = (mine(&before), mine(&after));
        let advanced = |v: &[Seen]| -> Vec<u64> {
            v.iter()
                .filter_map(|e| e.reported.as_ref())
                .filter(|r| r.generation_advanced)
                .map(|r| r.status.unwrap().generation)
                .collect()
        };
        let report = KillReport {
            acknowledged: b.iter().filter(|e| e.reported.is_some()).count() as u64,
            unresolved: b.iter().filter(|e| e.unresolved).count() as u64,
            held_after_resume: held(info),
            lost: 0,
            acked_generation: advanced(&b).into_iter().max().unwrap_or(0),
            resumed_generation: status.generation,
        };
        let report = KillReport { lost: report.acknowledged.saturating_sub(report.held_after_resume), ..report };
        eprintln!("session {s}: {report:?}");
        assert!(
            report.resumed_generation >= report.acked_generation,
            "an acknowledged generation was lost: {report:?}"
        );
        assert!(
            report.held_after_resume <= report.acknowledged + report.unresolved,
            "the resumed server holds returns nobody reported: {report:?}"
        );
        // Each generation is acknowledged as completed at most once over both processes, and
        // after the resume only generations after the checkpoint's complete.
        let mut all = advanced(&b);
        all.extend(advanced(&a));
        let distinct: BTreeSet<u64> = all.iter().copied().collect();
        assert_eq!(distinct.len(), all.len(), "a generation was completed twice: {all:?}");
        assert!(advanced(&a).iter().all(|g| *g > status.generation), "{all:?}");
        assert!(a.iter().all(|e| e.generation >= report.acked_generation), "an episode of an older generation");
        // The same candidate before and after: the same θ.
        let mut thetas: BTreeMap<(u64, u32), Vec<Vec<u64>>> = BTreeMap::new();
        let bits =
            |t: &[Vec<f64>]| t.iter().map(|x| x.iter().map(|v| v.to_bits()).collect()).collect::<Vec<Vec<u64>>>();
        for e in &b {
            thetas.entry((e.generation, e.candidate)).or_insert_with(|| bits(&e.tangents));
        }
        for e in &a {
            if let Some(old) = thetas.get(&(e.generation, e.candidate)) {
                let new = bits(&e.tangents);
                let n = old.len().min(new.len());
                assert_eq!(old[..n], new[..n], "candidate {} of generation {} changed θ", e.candidate, e.generation);
            }
        }
        let end = rt.block_on(get_session(&c, &sessions[s]));
        assert!(end.status.unwrap().generation >= until[s], "{end:?}");
        reports.push(report);
    }
    assert_eq!(second.terminate().code(), Some(0), "{}", second.output());
    reports
}

#[test]
fn server_killed_under_load_resumes_without_repeating_a_generation() {
    let reports = kill_under_load_and_resume();
    let acknowledged: u64 = reports.iter().map(|r| r.acknowledged).sum();
    eprintln!("{acknowledged} returns acknowledged before the SIGKILL; the resumed server held {reports:?}");
    // The return journal: every return acknowledged before the kill is held after the resume.
    for r in &reports {
        assert_eq!(r.lost, 0, "acknowledged returns lost across the SIGKILL: {r:?}");
    }
}

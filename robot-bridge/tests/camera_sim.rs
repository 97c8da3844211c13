//! The emulator's camera model ([`CameraSim`]): the lockstep camera's lost frames, latency and
//! noise against their settings (statistics with fixed seeds and bounds of 5–6 σ, so they cannot
//! flake), the picture of a rolling ball `latency` old against a second emulator stopped that
//! much earlier, the realtime stream's lost frames (gaps in `seq`) and latency, the presets, the
//! command line and refused settings.

use crate::support::{LOCKSTEP, Raw, WAIT, control, ptp_script, start_with, tilted, wire, zenoh_session};
use grl_robot_bridge::camera::{Camera, ball_key, now_ns};
use grl_robot_bridge::emulator::{
    self, CameraSim, Clock, DEFAULT_START_POSE, EmulatorConfig, EmulatorError, MAX_DROPS_IN_A_ROW,
};
use grl_robot_bridge::emulator_cli::{Args, Parser};
use std::time::Duration;

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, v.sqrt())
}

#[test]
fn lockstep_frames_are_lost_at_the_set_rate_and_shown_one_period_older_each() {
    let cam = CameraSim { rate_hz: 30.0, noise_m: 0.003, latency_s: 0.05, drop_rate: 0.1 };
    let n = 20_000u64;
    let frames: Vec<_> = (0..n).map(|v| cam.lockstep_frame(42, v)).collect();
    for f in &frames {
        // The age is the latency plus one frame period per frame lost.
        let want = 0.05 + f64::from(f.dropped) / 30.0;
        assert!((f.age_s - want).abs() < 1e-12, "{f:?}");
        assert!(f.dropped <= MAX_DROPS_IN_A_ROW);
    }
    // P(dropped ≥ k) = p^k: k = 1, 2 within 5 binomial standard deviations.
    for (k, p) in [(1u32, 0.1f64), (2, 0.01)] {
        let share = frames.iter().filter(|f| f.dropped >= k).count() as f64 / n as f64;
        let sigma = (p * (1.0 - p) / n as f64).sqrt();
        assert!((share - p).abs() < 5.0 * sigma, "P(dropped ≥ {k}) = {share}, set {p} (σ {sigma:e})");
    }
    // The noise: mean 0 and the set standard deviation per axis (relative error of a sample
    // std ≈ 1/√(2n) = 0.5 %; bound 3 %).
    for axis in 0..2 {
        let xs: Vec<f64> = frames.iter().map(|f| f.noise_m[axis]).collect();
        let (m, s) = mean_std(&xs);
        assert!(m.abs() < 5.0 * 0.003 / (n as f64).sqrt(), "axis {axis}: mean {m}");
        assert!((s / 0.003 - 1.0).abs() < 0.03, "axis {axis}: std {s}, set 0.003");
    }
    // Deterministic in (seed, version); another seed, other draws.
    assert_eq!(cam.lockstep_frame(42, 17), frames[17]);
    assert_ne!(cam.lockstep_frame(43, 17).noise_m, frames[17].noise_m);
}

#[test]
fn the_clean_camera_shows_the_present_and_loses_nothing() {
    let clean = CameraSim::clean();
    assert_eq!((clean.latency_s, clean.drop_rate), (0.0, 0.0));
    for v in 0..2000 {
        let f = clean.lockstep_frame(7, v);
        assert_eq!((f.age_s, f.dropped), (0.0, 0));
    }
    let r = CameraSim::realistic();
    assert!(r.latency_s >= 1.0 / r.rate_hz, "a frame or more of latency: {r:?}");
    assert!(r.drop_rate > 0.0 && r.noise_m > clean.noise_m, "{r:?}");
}

#[test]
fn camera_settings_outside_their_ranges_are_refused_with_a_message() {
    let ok = CameraSim::realistic();
    for (bad, what) in [
        (CameraSim { drop_rate: 0.7, ..ok }, "drop_rate"),
        (CameraSim { drop_rate: f64::NAN, ..ok }, "drop_rate"),
        (CameraSim { latency_s: -0.1, ..ok }, "latency_s"),
        (CameraSim { noise_m: f64::INFINITY, ..ok }, "noise_m"),
        (CameraSim { rate_hz: 0.0, ..ok }, "rate_hz"),
    ] {
        let e = bad.validate().expect_err("refused");
        assert!(e.contains(what), "{e}");
    }
    assert_eq!(ok.validate(), Ok(()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_emulator_refuses_a_drop_rate_above_one_half() {
    let config = EmulatorConfig {
        listen_node_addr: "127.0.0.1:0".into(),
        ethernet_slave_addr: "127.0.0.1:0".into(),
        zenoh_listen: vec!["tcp/127.0.0.1:0".into()],
        camera: CameraSim { drop_rate: 0.6, ..CameraSim::realistic() },
        ..EmulatorConfig::default()
    };
    match emulator::start(config).await {
        Err(EmulatorError::Config(m)) => assert!(m.contains("drop_rate"), "{m}"),
        Err(e) => panic!("another error: {e}"),
        Ok(_) => panic!("started with drop_rate 0.6"),
    }
}

#[test]
fn the_command_line_presets_and_overrides() {
    let args =
        Args::try_parse_from(["tm-emulator", "--camera", "realistic", "--camera-noise", "0.002"]).expect("parse");
    assert_eq!(args.camera_sim(), CameraSim { noise_m: 0.002, ..CameraSim::realistic() });
    let args = Args::try_parse_from(["tm-emulator", "--camera", "clean"]).expect("parse");
    assert_eq!(args.config().expect("config").camera, CameraSim::clean());
    let args = Args::try_parse_from(["tm-emulator", "--camera-drop", "0.1"]).expect("parse");
    assert_eq!(args.camera_sim(), CameraSim { drop_rate: 0.1, ..CameraSim::default() });
}

/// One tilting step in lockstep (dwell `dwell_s`) with `camera`; the first camera reading after
/// the tag and the true ball position.
async fn one_step(camera: CameraSim, dwell_s: f64) -> ([f64; 2], [f64; 2]) {
    let running =
        start_with(EmulatorConfig { clock: Clock::Lockstep { dwell_s }, camera, ..EmulatorConfig::default() }).await;
    let session = zenoh_session(&running).await;
    let mut cam = Camera::subscribe(&session, &ball_key("tm5")).await.expect("subscribe");
    let mut node = Raw::connect(running.listen_node_addr).await;
    let target = tilted(&DEFAULT_START_POSE, [1.0, 0.0, 0.0], 6.0);
    let replies = node.ask(&wire("TMSCT", &format!("m1,{}", ptp_script(&target, 50, 100, 1))), 2).await;
    assert_eq!(replies.len(), 2, "{replies:?}");
    let r = cam.fresh_after(now_ns(), WAIT).await.expect("a reading after the step");
    let truth = running.true_state().ball;
    session.close().await.expect("close");
    running.shutdown().await;
    ([r.x, r.y], truth)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lockstep_camera_shows_the_ball_where_it_was_the_latency_ago() {
    let latency = 0.05;
    let lagged = CameraSim { rate_hz: 30.0, noise_m: 0.0, latency_s: latency, drop_rate: 0.0 };
    let clean = CameraSim { noise_m: 0.0, ..CameraSim::clean() };
    let (seen, now) = one_step(lagged, 0.3).await;
    // The same step with the ball stopped `latency` earlier: where the lagged camera saw it.
    let (_, earlier) = one_step(clean, 0.3 - latency).await;
    let d = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    assert!(d(seen, earlier) < 1e-6, "seen {seen:?}, the ball {latency} s earlier {earlier:?}");
    assert!(d(now, earlier) > 1e-3, "the ball rolls: {now:?} now, {earlier:?} {latency} s before");
    // Without a lag, the clean camera shows the present.
    let (seen_clean, now_clean) = one_step(clean, 0.3).await;
    assert!(d(seen_clean, now_clean) < 1e-12 && d(now_clean, now) < 1e-6, "{seen_clean:?} {now_clean:?} {now:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lockstep_cameras_noise_has_the_set_standard_deviation() {
    let noise = 0.003;
    let camera = CameraSim { noise_m: noise, ..CameraSim::realistic() };
    let running = start_with(EmulatorConfig { clock: LOCKSTEP, camera, seed: 5, ..EmulatorConfig::default() }).await;
    let session = zenoh_session(&running).await;
    let mut cam = Camera::subscribe(&session, &ball_key("tm5")).await.expect("subscribe");
    let at = [0.02, -0.01];
    let mut errors = Vec::new();
    for _ in 0..150 {
        // Each placement is a new state of the world: a new noise draw (at rest, lag and losses
        // show the same place).
        control(&session, "place", &format!("{{\"x\":{},\"y\":{}}}", at[0], at[1])).await.expect("placed");
        let r = cam.fresh_after(now_ns(), WAIT).await.expect("a reading");
        errors.push(r.x - at[0]);
        errors.push(r.y - at[1]);
    }
    let (m, s) = mean_std(&errors);
    // 300 draws: the sample std's relative error is ≈ 4 %; bound 25 %.
    assert!((s / noise - 1.0).abs() < 0.25, "std {s} m, set {noise} m");
    assert!(m.abs() < 6.0 * noise / (errors.len() as f64).sqrt(), "mean {m}");
    session.close().await.expect("close");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_realtime_camera_loses_its_share_of_frames_and_publishes_after_the_latency() {
    let camera = CameraSim { rate_hz: 100.0, noise_m: 0.001, latency_s: 0.1, drop_rate: 0.2 };
    let running = start_with(EmulatorConfig {
        clock: Clock::Realtime { time_scale: 1.0 },
        camera,
        seed: 3,
        ..EmulatorConfig::default()
    })
    .await;
    let session = zenoh_session(&running).await;
    let sub = session.declare_subscriber(ball_key("tm5")).await.expect("subscribe");
    let mut seqs = Vec::new();
    let mut ages = Vec::new();
    // About 2 s at 100 frames/s; the deadline only guards against a camera that stopped.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while seqs.len() < 150 {
        let sample = tokio::time::timeout_at(deadline, sub.recv_async())
            .await
            .unwrap_or_else(|_| panic!("only {} readings in 20 s", seqs.len()))
            .expect("a sample");
        let r = grl_robot_bridge::camera::BallReading::parse(&sample.payload().to_bytes()).expect("a reading");
        ages.push(now_ns().saturating_sub(r.stamp_ns) as f64 * 1e-9);
        seqs.push(r.seq);
    }
    // Frames are numbered at capture; the lost ones leave gaps. With the seeded generator the
    // count is fixed; the bound (5 σ of a binomial of ≈ 190 frames) only states what it means.
    let span = (seqs[seqs.len() - 1] - seqs[0] + 1) as f64;
    let lost = 1.0 - seqs.len() as f64 / span;
    let sigma = (0.2 * 0.8 / span).sqrt();
    assert!((lost - 0.2).abs() < 5.0 * sigma, "lost {lost} of {span} frames, set 0.2");
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "in order");
    // Published the latency after capture (time scale 1). The emulated clock advances in 2 ms
    // ticks and may lag the wall clock a little at capture, so single readings can come a few ms
    // early; the median is the latency or more, and none comes near a camera without latency.
    ages.sort_by(f64::total_cmp);
    let median = ages[ages.len() / 2];
    assert!(median >= 0.1 - 0.005, "median {median} s after capture, latency 0.1 s");
    assert!(ages[0] >= 0.05, "a reading {} s after capture, latency 0.1 s", ages[0]);
    session.close().await.expect("close");
    running.shutdown().await;
}

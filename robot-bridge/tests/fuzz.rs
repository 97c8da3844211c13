//! Property tests in the manner of a fuzzer for the bridge's TOML configuration
//! ([`BridgeConfig::load`]): random keys and values are a typed [`ConfigError`], never a panic,
//! and an accepted file gives every derived setting without error; random configurations written
//! as TOML read back equal, accepted exactly when [`BridgeConfig::validate`] accepts them.
//!
//! The case count is this target's share (10 %) of `GRL_FUZZ_CASES` (default 20 000, shared with
//! the server's fuzz targets, see `server/tests/fuzz.rs`); `GRL_FUZZ_SEED` picks the random
//! stream (default 0). Each target prints `fuzz <target>: N cases …`.

use grl_robot_bridge::config::{Algorithm, BridgeConfig, ConfigError, Method, OnViolationSetting, Reset, Transport};
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use std::path::Path;
use std::time::Instant;

/// This binary's share of the fuzz total, in per mille (the server's targets have the rest).
const SHARE: u64 = 100;

fn run<S: Strategy>(name: &str, cases_per_mille: u64, strategy: S, test: impl Fn(S::Value) -> Result<(), TestCaseError>)
where
    S::Value: std::fmt::Debug,
{
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.trim().parse::<u64>().ok());
    let (total, seed) = (env("GRL_FUZZ_CASES").unwrap_or(20_000), env("GRL_FUZZ_SEED").unwrap_or(0));
    let cases = (total * cases_per_mille / 1000).max(1);
    let mut seed_bytes = [0u8; 32];
    seed_bytes[..8].copy_from_slice(&seed.to_le_bytes());
    let config =
        Config { cases: u32::try_from(cases).unwrap_or(u32::MAX), failure_persistence: None, ..Config::default() };
    let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed_bytes));
    let started = Instant::now();
    if let Err(e) = runner.run(&strategy, test) {
        panic!("fuzz {name} (seed {seed}) failed: {e}");
    }
    eprintln!("fuzz {name}: {cases} cases passed in {:.1} s (seed {seed})", started.elapsed().as_secs_f64());
}

const SECTIONS: [&str; 10] =
    ["robot", "server", "camera", "task", "learner", "motion", "envelope", "record", "", "nope"];
const KEYS: [&str; 44] = [
    "name",
    "listen_node",
    "ethernet_slave",
    "connect_timeout_s",
    "reply_timeout_s",
    "move_timeout_s",
    "transport",
    "grpc",
    "zenoh",
    "session_id",
    "call_timeout_s",
    "key",
    "settle_s",
    "timeout_s",
    "steps",
    "home_mm",
    "home_rxyz_deg",
    "hole_m",
    "ball_start_m",
    "reward_length_m",
    "success_radius_m",
    "state_scale_m",
    "reset",
    "method",
    "algorithm",
    "sigma0",
    "rollouts_per_generation",
    "seed",
    "step_duration_s",
    "speed_percent",
    "accel_ms",
    "max_tilt_deg",
    "max_step_deg",
    "max_step_mm",
    "box_min_mm",
    "box_max_mm",
    "max_deg_per_s",
    "max_mm_per_s",
    "on_violation",
    "robot",
    "unknown",
    "stepz",
    "\"\"",
    "a.b",
];

fn toml_value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|i| i.to_string()),
        prop_oneof![Just(0i64), Just(-1), Just(1), Just(200), Just(201), Just(10_001), Just(i64::MAX)]
            .prop_map(|i| i.to_string()),
        any::<f64>().prop_map(|x| format!("{x:?}")),
        prop_oneof![
            Just("nan"),
            Just("inf"),
            Just("-inf"),
            Just("0.0"),
            Just("3600.0"),
            Just("3600.5"),
            Just("1e-300")
        ]
        .prop_map(String::from),
        any::<bool>().prop_map(|b| b.to_string()),
        prop_oneof![
            Just("\"\""),
            Just("\"tm5\""),
            Just("\"a/b\""),
            Just("\"x*\""),
            Just("\"127.0.0.1:0\""),
            Just("\"not an address\""),
            Just("\"grpc\""),
            Just("\"zenoh\""),
            Just("\"refuse\""),
            Just("\"clamp\""),
            Just("\"operator\""),
            Just("\"cmaes\""),
            Just("\"gpp\""),
        ]
        .prop_map(String::from),
        Just("[]".to_string()),
        Just("[1.0, 2.0]".to_string()),
        Just("[1.0, 2.0, 3.0]".to_string()),
        Just("[1.0, 2.0, 3.0, 4.0]".to_string()),
        Just("[nan, 0.0, 0.0]".to_string()),
        Just("[\"tcp/127.0.0.1:1\"]".to_string()),
        Just("{ a = 1 }".to_string()),
    ]
}

fn toml_text() -> impl Strategy<Value = String> {
    let line = (0..SECTIONS.len(), 0..KEYS.len(), toml_value(), proptest::bool::weighted(0.4));
    let structured = vec(line, 0..10).prop_map(|lines| {
        let mut text = String::new();
        for (s, k, v, new_section) in lines {
            if new_section && !SECTIONS[s].is_empty() {
                text.push_str(&format!("[{}]\n", SECTIONS[s]));
            }
            text.push_str(&format!("{} = {v}\n", KEYS[k]));
        }
        text
    });
    prop_oneof![8 => structured, 1 => "\\PC{0,64}"]
}

/// Writes `text` and loads it.
fn load(dir: &Path, text: &str) -> Result<BridgeConfig, ConfigError> {
    let path = dir.join("bridge.toml");
    std::fs::write(&path, text).unwrap();
    BridgeConfig::load(&path)
}

/// Every setting derived from an accepted configuration is available.
fn derived_settings_work(c: &BridgeConfig) -> Result<(), TestCaseError> {
    let check = |what: &str, r: Result<(), ConfigError>| {
        r.map_err(|e| TestCaseError::fail(format!("accepted config, but {what} fails: {e}")))
    };
    check("connect_options", c.connect_options().map(drop))?;
    check("motion_settings", c.motion_settings().map(drop))?;
    check("home", c.home().map(drop))?;
    check("envelope_config", c.envelope_config().map(drop))?;
    prop_assert!(!c.camera_key().is_empty());
    Ok(())
}

#[test]
fn bridge_config_random_toml() {
    let dir = tempfile::tempdir().unwrap();
    run("bridge_config_random_toml", SHARE / 2, toml_text(), |text| {
        match load(dir.path(), &text) {
            Ok(c) => derived_settings_work(&c)?,
            Err(ConfigError::Parse { message, .. }) => prop_assert!(!message.is_empty()),
            Err(ConfigError::Invalid { key, why, .. }) => prop_assert!(!key.is_empty() && !why.is_empty()),
            Err(e @ ConfigError::Read { .. }) => prop_assert!(false, "the file was written: {e}"),
        }
        Ok(())
    });
}

fn finite(range: std::ops::RangeInclusive<f64>) -> impl Strategy<Value = f64> {
    prop_oneof![4 => range, 1 => Just(0.0), 1 => Just(-1.0), 1 => -1e6..1e6f64]
}

fn triple(range: std::ops::RangeInclusive<f64>) -> impl Strategy<Value = [f64; 3]> {
    (range.clone(), range.clone(), range).prop_map(|(a, b, c)| [a, b, c])
}

/// A configuration with random (finite) values, mostly in range, sometimes not.
fn random_config() -> impl Strategy<Value = BridgeConfig> {
    let robot = ("[a-z0-9]{0,6}", finite(0.01..=10.0), finite(0.01..=10.0), finite(0.01..=4000.0));
    let server = (any::<bool>(), "[a-z0-9-]{0,8}", finite(0.01..=10.0));
    let camera = (finite(0.0..=60.0), finite(0.01..=10.0), "[a-z/]{0,8}");
    let task = (
        prop_oneof![4 => 1..=200u32, 1 => any::<u32>()],
        triple(-500.0..=500.0),
        triple(-180.0..=180.0),
        (finite(0.001..=1.0), finite(0.001..=1.0), finite(0.001..=1.0)),
        0..3usize,
    );
    let learner = (
        any::<bool>(),
        any::<bool>(),
        finite(0.001..=1.0),
        prop_oneof![4 => 0..=10_000u32, 1 => any::<u32>()],
        any::<u64>(),
    );
    let motion = (
        finite(0.01..=10.0),
        prop_oneof![4 => 1..=100u32, 1 => any::<u32>()],
        prop_oneof![4 => 0..=10_000u32, 1 => any::<u32>()],
    );
    let envelope = (finite(0.0..=45.0), finite(0.0..=20.0), finite(0.0..=20.0), any::<bool>());
    (robot, server, camera, task, learner, motion, envelope).prop_map(|(r, s, c, t, l, m, e)| {
        let mut cfg = BridgeConfig::default();
        (cfg.robot.name, cfg.robot.connect_timeout_s, cfg.robot.reply_timeout_s, cfg.robot.move_timeout_s) = r;
        cfg.server.transport = if s.0 { Transport::Zenoh } else { Transport::Grpc };
        (cfg.server.session_id, cfg.server.call_timeout_s) = (s.1, s.2);
        (cfg.camera.settle_s, cfg.camera.timeout_s, cfg.camera.key) = c;
        (cfg.task.steps, cfg.task.home_mm, cfg.task.home_rxyz_deg) = (t.0, t.1, t.2);
        cfg.task.home_mm = [cfg.task.home_mm[0] + 400.0, cfg.task.home_mm[1] - 120.0, cfg.task.home_mm[2] + 400.0];
        (cfg.task.reward_length_m, cfg.task.success_radius_m, cfg.task.state_scale_m) = t.3;
        cfg.task.reset = [Reset::Emulator, Reset::Operator, Reset::None][t.4];
        cfg.learner.method = if l.0 { Method::Gpp } else { Method::Grl };
        cfg.learner.algorithm = if l.1 { Algorithm::Cmaes } else { Algorithm::Power };
        (cfg.learner.sigma0, cfg.learner.rollouts_per_generation, cfg.learner.seed) = (l.2, l.3, l.4);
        (cfg.motion.step_duration_s, cfg.motion.speed_percent, cfg.motion.accel_ms) = m;
        (cfg.envelope.max_tilt_deg, cfg.envelope.max_step_deg, cfg.envelope.max_step_mm) = (e.0, e.1, e.2);
        cfg.envelope.on_violation = if e.3 { OnViolationSetting::Refuse } else { OnViolationSetting::Clamp };
        cfg
    })
}

#[test]
fn bridge_config_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    run("bridge_config_round_trip", SHARE / 2, random_config(), |cfg| {
        let text = toml::to_string(&cfg).map_err(|e| TestCaseError::fail(format!("serialising: {e}")))?;
        match (cfg.validate(), load(dir.path(), &text)) {
            (Ok(()), Ok(back)) => {
                prop_assert_eq!(&back, &cfg);
                derived_settings_work(&back)?;
            }
            (Err(ConfigError::Invalid { key: want, .. }), Err(ConfigError::Invalid { key: got, .. })) => {
                prop_assert_eq!(want, got, "the file is refused for the same key as the value");
            }
            (want, got) => prop_assert!(false, "validate says {want:?}, load says {got:?}\n{text}"),
        }
        Ok(())
    });
}

//! The safety envelope: whatever the server asks for — huge, tiny, any direction, any duration —
//! the pose that reaches a script is inside every limit; refused poses produce no script.

use grl_manifold::UnitQuat;
use grl_robot_bridge::envelope::{Envelope, EnvelopeConfig, Limit, OnViolation, Violation, rotation_angle_deg};
use grl_robot_bridge::pose::TmPose;
use grl_robot_bridge::script::{self, MotionSettings, ScriptError};
use nalgebra::{Vector3, Vector4};
use proptest::prelude::*;

/// The envelope the tests use (also by `listen_node`).
pub fn config(on_violation: OnViolation) -> EnvelopeConfig {
    EnvelopeConfig {
        // Tool pointing down.
        home: UnitQuat::from_axis_angle([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2).unwrap(),
        max_tilt_deg: 20.0,
        max_step_deg: 5.0,
        max_step_mm: 10.0,
        box_min_mm: [300.0, -200.0, 200.0],
        box_max_mm: [600.0, 200.0, 500.0],
        max_deg_per_s: 30.0,
        max_mm_per_s: 100.0,
        on_violation,
    }
}

fn quat(v: [f64; 4]) -> Option<UnitQuat> {
    let v = Vector4::from(v);
    (v.norm() > 1e-6).then(|| UnitQuat::new_normalize(v).unwrap())
}

/// Asserts that `pose` reached from `from` in `dt` is inside every limit, with rounding slack.
fn assert_inside(env: &Envelope, from: &grl_robot_bridge::envelope::SafePose, pose: &TmPose, dt: f64) {
    let c = env.config();
    let q = pose.orientation().unwrap();
    assert!(rotation_angle_deg(&c.home, &q) <= c.max_tilt_deg + 1e-6, "tilt");
    let step_limit = c.max_step_deg.min(c.max_deg_per_s * dt);
    assert!(rotation_angle_deg(from.orientation(), &q) <= step_limit + 1e-6, "rotation");
    let p = Vector3::from(pose.position_mm);
    for i in 0..3 {
        assert!(p[i] >= c.box_min_mm[i] - 1e-6 && p[i] <= c.box_max_mm[i] + 1e-6, "box");
    }
    assert!((p - from.position_mm()).norm() <= c.max_step_mm.min(c.max_mm_per_s * dt) + 1e-6, "translation");
}

#[test]
fn a_pose_inside_passes_unchanged_and_one_outside_is_clamped_or_refused() {
    let env = Envelope::new(config(OnViolation::Clamp)).unwrap();
    let start = env.home_at([450.0, 0.0, 350.0]).unwrap();
    let small = UnitQuat::from_axis_angle([0.0, 1.0, 0.0], 0.02).unwrap().mul(&env.config().home);
    let target = TmPose::from_position_orientation(Vector3::new(0.452, 0.001, 0.350), &small);
    let ok = env.check(&start, &target, 0.5).unwrap();
    assert!(ok.clamped.is_empty());
    assert_eq!(ok.pose.pose(), &target);

    // 60° away and 1 m off: clamped on every limit.
    let far = UnitQuat::from_axis_angle([0.0, 1.0, 0.0], 1.05).unwrap().mul(&env.config().home);
    let wild = TmPose::from_position_orientation(Vector3::new(1.5, 0.0, 0.35), &far);
    let clamped = env.check(&start, &wild, 0.5).unwrap();
    assert_eq!(clamped.clamped, vec![Limit::Tilt, Limit::Rotation, Limit::Box, Limit::Translation]);
    assert_inside(&env, &start, clamped.pose.pose(), 0.5);
    // The clamped pose goes the way asked: towards +x, rotating about +y.
    assert!(clamped.pose.position_mm().x > 450.0);

    let refuse = Envelope::new(config(OnViolation::Refuse)).unwrap();
    let start = refuse.home_at([450.0, 0.0, 350.0]).unwrap();
    match refuse.check(&start, &wild, 0.5) {
        Err(Violation::Outside { limits }) => assert_eq!(limits.len(), 4),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn non_finite_poses_bad_durations_and_bad_configs_are_refused() {
    let env = Envelope::new(config(OnViolation::Clamp)).unwrap();
    let start = env.home_at([450.0, 0.0, 350.0]).unwrap();
    let nan = TmPose::from_values([f64::NAN, 0.0, 350.0, 90.0, 0.0, 0.0]);
    assert!(matches!(env.check(&start, &nan, 0.5), Err(Violation::NonFinite(_))));
    let fine = *start.pose();
    assert!(matches!(env.check(&start, &fine, 0.0), Err(Violation::BadDuration(_))));
    assert!(matches!(env.check(&start, &fine, f64::INFINITY), Err(Violation::BadDuration(_))));
    assert!(matches!(env.home_at([0.0, 0.0, 0.0]), Err(Violation::Outside { .. })), "start outside the box");
    let mut bad = config(OnViolation::Clamp);
    bad.max_step_deg = -1.0;
    assert_eq!(Envelope::new(bad), Err(Violation::BadConfig("max_step_deg")));
    let mut bad = config(OnViolation::Clamp);
    bad.box_min_mm[0] = 700.0;
    assert!(matches!(Envelope::new(bad), Err(Violation::BadConfig(_))));
}

#[test]
fn scripts_carry_the_checked_pose_and_a_queue_tag() {
    let env = Envelope::new(config(OnViolation::Clamp)).unwrap();
    let start = env.home_at([450.0, 0.0, 350.0]).unwrap();
    let s = script::step(&start, 3, &MotionSettings::default()).unwrap();
    let mut lines = s.split("\r\n");
    let ptp = script::ptp_pose(lines.next().unwrap()).unwrap();
    assert_eq!(lines.next(), Some("QueueTag(3)"));
    assert_eq!(lines.next(), None);
    for (a, b) in ptp.iter().zip(start.pose().values()) {
        assert!((a - b).abs() < 1e-4);
    }
    assert_eq!(script::step(&start, 0, &MotionSettings::default()), Err(ScriptError::BadTag(0)));
    assert_eq!(script::step(&start, 16, &MotionSettings::default()), Err(ScriptError::BadTag(16)));
    let fast = MotionSettings { speed_percent: 101, ..MotionSettings::default() };
    assert_eq!(script::step(&start, 1, &fast), Err(ScriptError::BadMotion("speed_percent")));
}

#[test]
fn joint_moves_write_shortest_decimals_and_refuse_bad_joints() {
    let m = MotionSettings::default();
    let j = [0.1 + 0.2, -22.5, 91.67, -0.0, 90.0, 1e-7];
    let s = script::joint_move(j, 4, &m).unwrap();
    assert_eq!(s, "PTP(\"JPP\",0.30000000000000004,-22.5,91.67,-0,90,0.0000001,20,200,0,false)\r\nQueueTag(4)");
    // Each angle reads back to the same f64.
    let args: Vec<f64> =
        s.split(['(', ')']).nth(1).unwrap().split(',').skip(1).take(6).map(|x| x.parse().unwrap()).collect();
    assert_eq!(args, j.to_vec());
    assert_eq!(script::joint_move(j, 0, &m), Err(ScriptError::BadTag(0)));
    let blend = MotionSettings { blend_percent: 101, ..m };
    assert_eq!(script::joint_move(j, 1, &blend), Err(ScriptError::BadMotion("blend_percent")));
    let mut far = j;
    far[2] = 156.0; // J3 ±155°
    assert_eq!(script::joint_move(far, 1, &m), Err(ScriptError::BadJoint { joint: 3, angle_deg: 156.0 }));
    let mut nan = j;
    nan[5] = f64::NAN;
    assert!(matches!(script::joint_move(nan, 1, &m), Err(ScriptError::BadJoint { joint: 6, .. })));
}

#[test]
fn the_home_joints_are_the_home_pose_or_the_bridge_refuses_to_start() {
    use grl_manifold::tm5;
    use grl_robot_bridge::bridge::{HomeJointsError, home_joints_deg};
    let home = grl_robot_bridge::config::BridgeConfig::default().home().unwrap();
    let joints = home_joints_deg(&home).unwrap();
    let q = nalgebra::Vector6::from(joints.map(f64::to_radians));
    let frame = tm5::forward_pose(&q);
    let p_mm = nalgebra::Vector3::new(frame[(0, 3)], frame[(1, 3)], frame[(2, 3)]) * 1000.0;
    assert!((p_mm - nalgebra::Vector3::from(home.position_mm)).norm() < 0.01, "{p_mm:?}");
    let r = frame.fixed_view::<3, 3>(0, 0).into_owned();
    assert!(tm5::rotation_vector(&(home.rotation() * r.transpose())).norm().to_degrees() < 0.001);
    for (i, (&(lo, hi), qi)) in tm5::JOINT_LIMITS.iter().zip(q.iter()).enumerate() {
        assert!((lo..=hi).contains(qi), "J{}", i + 1);
    }
    assert!(script::joint_move(joints, 1, &MotionSettings::default()).is_ok());
    // Out of reach (the TM5-900 reaches ~900 mm): refused, typed.
    let far = TmPose { position_mm: [2000.0, 0.0, 400.0], ..home };
    assert!(matches!(home_joints_deg(&far), Err(HomeJointsError::Unreachable { .. })), "{:?}", home_joints_deg(&far));
    let nan = TmPose { position_mm: [f64::NAN, 0.0, 400.0], ..home };
    assert!(home_joints_deg(&nan).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// The safety property: a chain of arbitrary targets (any orientation, positions up to
    /// kilometres away, durations from a millisecond to minutes) never yields a script whose
    /// pose leaves the envelope.
    #[test]
    fn no_script_ever_leaves_the_envelope(
        steps in prop::collection::vec(
            (prop::array::uniform4(-1.0_f64..1.0), prop::array::uniform3(-1e6_f64..1e6), 1e-3_f64..100.0),
            1..12,
        ),
        refuse in any::<bool>(),
    ) {
        let on = if refuse { OnViolation::Refuse } else { OnViolation::Clamp };
        let env = Envelope::new(config(on)).unwrap();
        let mut from = env.home_at([450.0, 0.0, 350.0]).unwrap();
        for (q, p, dt) in steps {
            let Some(q) = quat(q) else { continue };
            let target = TmPose::from_position_orientation(Vector3::from(p) / 1000.0, &q);
            match env.check(&from, &target, dt) {
                Ok(checked) => {
                    let text = script::step(&checked.pose, 1, &MotionSettings::default()).unwrap();
                    let sent = TmPose::from_values(script::ptp_pose(text.lines().next().unwrap()).unwrap());
                    // What is written is the checked pose (to the printed precision) …
                    prop_assert!((Vector3::from(sent.position_mm) - checked.pose.position_mm()).norm() < 1e-3);
                    prop_assert!(rotation_angle_deg(&sent.orientation().unwrap(), checked.pose.orientation()) < 1e-3);
                    // … and it is inside every limit.
                    assert_inside(&env, &from, checked.pose.pose(), dt);
                    prop_assert!(!refuse || checked.clamped.is_empty(), "refuse mode never clamps");
                    from = checked.pose;
                }
                Err(Violation::Outside { .. }) => {}
                Err(e) => prop_assert!(false, "unexpected {e}"),
            }
        }
    }
}

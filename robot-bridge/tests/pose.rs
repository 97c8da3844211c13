//! TM's (Rx, Ry, Rz) ⇄ rotation matrices and quaternions, checked against elementary rotations
//! built here (not the crate's) and against vectors rotated by the quaternion.

use grl_manifold::UnitQuat;
use grl_robot_bridge::pose::{TmPose, rotation_from_rxyz, rxyz_from_rotation};
use nalgebra::{Matrix3, Vector3, Vector4};
use proptest::prelude::*;

/// Rodrigues' formula about a unit axis: independent of the crate's elementary rotations.
fn about(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let k = Matrix3::new(0.0, -axis.z, axis.y, axis.z, 0.0, -axis.x, -axis.y, axis.x, 0.0);
    Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos())
}

#[test]
fn the_composition_is_z_after_y_after_x() {
    let (a, b, c) = (0.3, -0.7, 1.9);
    let want = about(Vector3::z(), c) * about(Vector3::y(), b) * about(Vector3::x(), a);
    assert!((rotation_from_rxyz(a, b, c) - want).amax() < 1e-14);
    // A pure Rz of 90° takes x to y (right-handed, counter-clockwise).
    let r = rotation_from_rxyz(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-15);
}

#[test]
fn a_known_pose_converts_both_ways() {
    // The manual's tool pose: tool pointing down (Rx = 180°), turned 90° about z.
    let p = TmPose::from_values([417.5, -122.3, 343.9, 180.0, 0.0, 90.0]);
    let q = p.orientation().unwrap();
    // R = Rz(90°)·Rx(180°): x ↦ y, y ↦ x, z ↦ −z.
    let r = q.to_rotation_matrix();
    assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-12);
    assert!((r * Vector3::y() - Vector3::x()).norm() < 1e-12);
    assert!((r * Vector3::z() + Vector3::z()).norm() < 1e-12);
    let back = TmPose::from_position_orientation(p.position_m(), &q);
    assert!((back.position_m() - Vector3::new(0.4175, -0.1223, 0.3439)).norm() < 1e-15);
    assert!((back.rotation() - p.rotation()).amax() < 1e-12, "{back:?}");
}

#[test]
fn gimbal_lock_gives_the_same_rotation() {
    for ry in [90.0_f64, -90.0] {
        for (rx, rz) in [(10.0, 20.0), (-35.0, 170.0), (0.0, 0.0)] {
            let p = TmPose::from_values([0.0, 0.0, 0.0, rx, ry, rz]);
            let [a, b, c] = rxyz_from_rotation(&p.rotation());
            assert_eq!(a, 0.0, "Rx is set to 0 at the lock");
            assert!((b.to_degrees() - ry).abs() < 1e-6);
            assert!((rotation_from_rxyz(a, b, c) - p.rotation()).amax() < 1e-9, "ry {ry} rx {rx} rz {rz}");
        }
    }
}

#[test]
fn non_finite_angles_are_typed_errors() {
    let p = TmPose::from_values([0.0, 0.0, 0.0, f64::NAN, 0.0, 0.0]);
    assert!(p.orientation().is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn angles_round_trip_through_the_matrix(
        a in -179.9_f64..179.9, b in -89.9_f64..89.9, c in -179.9_f64..179.9,
    ) {
        let p = TmPose::from_values([1.0, 2.0, 3.0, a, b, c]);
        let [x, y, z] = rxyz_from_rotation(&p.rotation()).map(f64::to_degrees);
        prop_assert!((x - a).abs() < 1e-7 && (y - b).abs() < 1e-7 && (z - c).abs() < 1e-7, "{:?}", (x, y, z));
    }

    #[test]
    fn quaternions_round_trip_through_tm_poses(w in -1.0_f64..1.0, x in -1.0_f64..1.0, y in -1.0_f64..1.0, z in -1.0_f64..1.0) {
        let v = Vector4::new(w, x, y, z);
        prop_assume!(v.norm() > 1e-3);
        let q = UnitQuat::new_normalize(v).unwrap();
        let pose = TmPose::from_position_orientation(Vector3::new(0.1, -0.2, 0.3), &q);
        let back = pose.orientation().unwrap();
        prop_assert!(back.antipodal_dist(&q) < 1e-7, "{:?} vs {:?}", back, q);
        // The pose's matrix rotates vectors as the quaternion does.
        let v = Vector3::new(0.3, -1.1, 0.7);
        prop_assert!((pose.rotation() * v - q.rotate(&v)).norm() < 1e-9);
    }
}

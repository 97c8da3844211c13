//! The TM5-900's full pose: the geometric Jacobian against finite differences of the tool
//! frame, full-pose IK round trips, and its errors (out of reach, joint limits, NaN).

use grl_manifold::tm5::{
    self, HOME, IkError, JOINT_LIMITS, MAX_JOINT_SPEED, forward_pose, geometric_jacobian, inverse_pose,
    rotation_vector, wrap_into_limits,
};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

fn split(t: &Matrix4<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    (t.fixed_view::<3, 1>(0, 3).into_owned(), t.fixed_view::<3, 3>(0, 0).into_owned())
}

/// `R = I + sin θ K + (1 − cos θ) K²` for the unit axis u (K = [u]ₓ).
fn rodrigues(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let u = axis.normalize();
    let k = Matrix3::new(0.0, -u[2], u[1], u[2], 0.0, -u[0], -u[1], u[0], 0.0);
    Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos())
}

/// A configuration inside the limits, kept a little away from the wrist (q5 = 0) and elbow
/// (q3 = 0) singularities so the IK's convergence test is about the solver, not the posture.
fn random_q(rng: &mut ChaCha8Rng) -> Vector6<f64> {
    loop {
        let q = Vector6::from_fn(|i, _| {
            let (lo, hi) = JOINT_LIMITS[i];
            rng.random_range(lo * 0.95..hi * 0.95)
        });
        if q[4].sin().abs() > 0.1 && q[2].sin().abs() > 0.1 {
            return q;
        }
    }
}

#[test]
fn limits_and_speeds_are_the_datasheet_values_in_radians() {
    let deg = [270.0, 180.0, 155.0, 180.0, 180.0, 270.0];
    for (i, &(lo, hi)) in JOINT_LIMITS.iter().enumerate() {
        assert!((hi.to_degrees() - deg[i]).abs() < 1e-12 && (lo + hi).abs() < 1e-15, "J{}", i + 1);
    }
    let speed = [180.0, 180.0, 180.0, 225.0, 225.0, 225.0];
    for (i, s) in MAX_JOINT_SPEED.iter().enumerate() {
        assert!((s.to_degrees() - speed[i]).abs() < 1e-12, "J{}", i + 1);
    }
}

#[test]
fn forward_pose_is_the_last_frame_and_agrees_with_forward() {
    let q = Vector6::from_column_slice(&HOME);
    let t = forward_pose(&q);
    assert_eq!(t, tm5::frames(&q)[6]);
    let (p, r) = split(&t);
    assert!((p - tm5::forward(&q)).norm() < 1e-15);
    assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12 && (r.determinant() - 1.0).abs() < 1e-12);
    assert_eq!(t.fixed_view::<1, 4>(3, 0).into_owned(), nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0));
}

#[test]
fn rotation_vector_inverts_rodrigues_including_tiny_angles_and_pi() {
    for (axis, angle) in [
        (Vector3::new(1.0, 0.0, 0.0), 0.3),
        (Vector3::new(1.0, 2.0, -2.0), 2.5),
        (Vector3::new(0.0, 1.0, 0.0), PI - 1e-9),
        (Vector3::new(-1.0, 0.5, 0.25), 1e-12),
        (Vector3::new(0.3, -0.2, 1.0), 1.0),
    ] {
        let v = rotation_vector(&rodrigues(axis, angle));
        let want = axis.normalize() * angle;
        assert!((v - want).norm() < 1e-12 * angle.max(1.0) + 1e-20, "{axis:?} {angle}: {v:?}");
    }
    // At exactly π the axis is defined up to sign.
    let v = rotation_vector(&rodrigues(Vector3::new(1.0, 1.0, 0.0), PI));
    assert!(
        (v.norm() - PI).abs() < 1e-12
            && (v.normalize().dot(&Vector3::new(1.0, 1.0, 0.0).normalize()).abs() - 1.0).abs() < 1e-12
    );
    assert_eq!(rotation_vector(&Matrix3::identity()), Vector3::zeros());
}

#[test]
fn geometric_jacobian_matches_finite_differences_of_the_tool_frame() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let h = 1e-6;
    for _ in 0..20 {
        let q = random_q(&mut rng);
        let j = geometric_jacobian(&q);
        let (_, r0) = split(&forward_pose(&q));
        for i in 0..6 {
            let mut qp = q;
            qp[i] += h;
            let mut qm = q;
            qm[i] -= h;
            let (pp, rp) = split(&forward_pose(&qp));
            let (pm, rm) = split(&forward_pose(&qm));
            let lin = (pp - pm) / (2.0 * h);
            assert!((j.fixed_view::<3, 1>(0, i) - lin).norm() < 1e-8, "linear column {i}");
            // R(q + h eᵢ) R(q)ᵀ = exp(h [ωᵢ]ₓ) + O(h²): its rotation vector / h.
            let ang = rotation_vector(&(rp * r0.transpose())) / h;
            assert!((j.fixed_view::<3, 1>(3, i) - ang).norm() < 1e-5, "angular column {i}: {ang}");
            // And the central version, O(h²).
            let ang_c = rotation_vector(&(rp * rm.transpose())) / (2.0 * h);
            assert!((j.fixed_view::<3, 1>(3, i) - ang_c).norm() < 1e-8, "angular column {i}");
        }
        // The position rows are the existing position Jacobian.
        assert!((j.fixed_view::<3, 6>(0, 0) - tm5::position_jacobian(&q)).amax() < 1e-15);
    }
}

#[test]
fn inverse_pose_reaches_random_reachable_poses_from_perturbed_guesses() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for case in 0..100 {
        let q = random_q(&mut rng);
        let (p, r) = split(&forward_pose(&q));
        let guess = q + Vector6::from_fn(|_, _| rng.random_range(-0.2..0.2));
        let sol = inverse_pose(&p, &r, &guess).unwrap_or_else(|e| panic!("case {case}: {e}"));
        let (ps, rs) = split(&forward_pose(&sol));
        assert!((ps - p).norm() < 1e-8, "case {case}: position");
        assert!((rs - r).amax() < 1e-8, "case {case}: rotation");
        for (i, &(lo, hi)) in JOINT_LIMITS.iter().enumerate() {
            assert!((lo..=hi).contains(&sol[i]), "case {case}: joint {i} = {}", sol[i]);
        }
    }
}

#[test]
fn inverse_pose_picks_the_representative_nearest_the_guess() {
    // J1 and J6 span 540°: for |q| in [π/2, 3π/2] both q and q ∓ 2π are inside; the guess decides.
    let mut q = Vector6::from_column_slice(&HOME);
    q[0] = 2.0;
    q[5] = -2.0;
    let (p, r) = split(&forward_pose(&q));
    let mut guess = q;
    guess[0] = 2.0 - 2.0 * PI + 0.05;
    guess[5] = -2.0 + 2.0 * PI - 0.05;
    let sol = inverse_pose(&p, &r, &guess).unwrap();
    assert!((sol[0] - (2.0 - 2.0 * PI)).abs() < 1e-6, "{}", sol[0]);
    assert!((sol[5] - (-2.0 + 2.0 * PI)).abs() < 1e-6, "{}", sol[5]);
    // From a guess near q itself, q.
    let sol_q = inverse_pose(&p, &r, &(q + Vector6::repeat(0.03))).unwrap();
    assert!((sol_q - q).amax() < 1e-6, "{sol_q}");
    // A guess beyond the limit (J1 guessed at 2 + 2π − 0.05 ≈ 8.23): the solver's own iterate
    // lands near 2 + 2π, outside the range, and the wrap picks, of 2 and 2 − 2π, the one nearer
    // the guess: 2.
    let mut far = q;
    far[0] = 2.0 + 2.0 * PI - 0.05;
    let sol_far = inverse_pose(&p, &r, &far).unwrap();
    assert!((sol_far[0] - 2.0).abs() < 1e-6, "{}", sol_far[0]);
    let (ps, rs) = split(&forward_pose(&sol));
    assert!((ps - p).norm() < 1e-8 && (rs - r).amax() < 1e-8);
}

#[test]
fn a_target_two_metres_away_is_unreachable() {
    let q = Vector6::from_column_slice(&HOME);
    let (_, r) = split(&forward_pose(&q));
    // The arm's reach is a₂ + a₃ + the wrist, well under 1.2 m from the shoulder.
    let far = Vector3::new(2.0, 0.0, 0.1452);
    match inverse_pose(&far, &r, &q) {
        Err(IkError::Unreachable { residual_m, residual_rad }) => {
            assert!(residual_m > 0.5, "{residual_m}");
            assert!(residual_rad.is_finite());
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_pose_that_needs_j3_past_its_limit_is_refused() {
    // J3 = 170° (limit 155°, and no q + 2πk is inside ±155°): the elbow folded back. The
    // other elbow branch, J3 = −170°, is outside too; DLS from the same guess stays on this one.
    let mut q = Vector6::from_column_slice(&HOME);
    q[2] = 170f64.to_radians();
    let (p, r) = split(&forward_pose(&q));
    let guess = q + Vector6::new(0.05, -0.04, 0.03, 0.05, -0.05, 0.04);
    match inverse_pose(&p, &r, &guess) {
        Err(IkError::JointLimit { joint, angle_rad }) => {
            assert_eq!(joint, 2);
            assert!((angle_rad - 170f64.to_radians()).abs() < 1e-6, "{angle_rad}");
        }
        other => panic!("{other:?}"),
    }
    // The check itself: inside passes unchanged, outside names the joint.
    let home = Vector6::from_column_slice(&HOME);
    assert_eq!(wrap_into_limits(&home, &home), Ok(home));
    let mut bad = home;
    bad[2] = -2.8;
    assert_eq!(wrap_into_limits(&bad, &home), Err(IkError::JointLimit { joint: 2, angle_rad: -2.8 }));
    // 3π/2 + 0.1 on J1 wraps to −π/2 + 0.1, inside.
    let mut wraps = home;
    wraps[0] = 1.5 * PI + 0.1;
    let w = wrap_into_limits(&wraps, &home).unwrap();
    assert!((w[0] - (0.1 - 0.5 * PI)).abs() < 1e-12);
    // J2 = 3.5 rad (> π) has the representative 3.5 − 2π inside.
    let mut j2 = home;
    j2[1] = 3.5;
    assert!((wrap_into_limits(&j2, &home).unwrap()[1] - (3.5 - 2.0 * PI)).abs() < 1e-12);
}

#[test]
fn nan_inputs_are_refused() {
    let q = Vector6::from_column_slice(&HOME);
    let (p, r) = split(&forward_pose(&q));
    let mut bad_p = p;
    bad_p[1] = f64::NAN;
    assert_eq!(inverse_pose(&bad_p, &r, &q), Err(IkError::NonFinite));
    let mut bad_r = r;
    bad_r[(2, 0)] = f64::INFINITY;
    assert_eq!(inverse_pose(&p, &bad_r, &q), Err(IkError::NonFinite));
    let mut bad_q = q;
    bad_q[4] = f64::NAN;
    assert_eq!(inverse_pose(&p, &r, &bad_q), Err(IkError::NonFinite));
    assert_eq!(wrap_into_limits(&bad_q, &q), Err(IkError::NonFinite));
}

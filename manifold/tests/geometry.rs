//! The geometry shared by tasks, dashboard and robot bridge: rotation matrix ⇄ quaternion, SPD
//! principal axes and task distances, each against an independent construction (Rodrigues'
//! formula, `q ⊗ v ⊗ q*`, nalgebra's `SymmetricEigen`, closed forms).

use grl_manifold::{ComponentPoint, ManifoldError, SpdMatrix, UnitQuat};
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen, Vector3, Vector4};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// `R = I + sin θ K + (1 − cos θ) K²` for the unit axis u (K = [u]ₓ): no quaternion involved.
fn rodrigues(axis: [f64; 3], angle: f64) -> (Vector3<f64>, Matrix3<f64>) {
    let u = Vector3::from(axis).normalize();
    let k = Matrix3::new(0.0, -u[2], u[1], u[2], 0.0, -u[0], -u[1], u[0], 0.0);
    (u, Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos()))
}

#[test]
fn quaternion_from_rotation_matrix_matches_axis_angle() {
    // Including angles near π, where a trace-only formula would cancel.
    for (axis, angle) in [
        ([1.0, 0.0, 0.0], 0.3),
        ([0.0, 1.0, 0.0], std::f64::consts::PI - 1e-9),
        ([1.0, 2.0, -2.0], 2.5),
        ([-1.0, 0.5, 0.25], std::f64::consts::PI),
        ([0.0, 0.0, 1.0], 1e-12),
    ] {
        let (u, r) = rodrigues(axis, angle);
        let q = UnitQuat::from_rotation_matrix(&r).unwrap().to_array();
        let (c, s) = ((angle / 2.0).cos(), (angle / 2.0).sin());
        let want = [c, s * u[0], s * u[1], s * u[2]];
        let dot: f64 = q.iter().zip(&want).map(|(a, b)| a * b).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-12, "{axis:?} {angle}: {q:?} vs {want:?}");
        assert!(q[0] >= 0.0, "the identity's hemisphere");
    }
}

#[test]
fn rotation_matrix_agrees_with_rotating_vectors_and_round_trips() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..200 {
        let v = Vector4::from_fn(|_, _| StandardNormal.sample(&mut rng));
        let q = UnitQuat::new_normalize(v).unwrap();
        let r = q.to_rotation_matrix();
        // The closed form R = (w² − vᵀv) I + 2 v vᵀ + 2 w [v]ₓ, written out independently.
        let [w, x, y, z] = q.to_array();
        let u = Vector3::new(x, y, z);
        let skew = Matrix3::new(0.0, -z, y, z, 0.0, -x, -y, x, 0.0);
        let closed = Matrix3::identity() * (w * w - u.dot(&u)) + u * u.transpose() * 2.0 + skew * (2.0 * w);
        assert!((r - closed).amax() < 1e-12, "{r} vs {closed}");
        for e in [Vector3::x(), Vector3::y(), Vector3::z(), Vector3::new(0.3, -1.2, 2.0)] {
            assert!((r * e - q.rotate(&e)).norm() < 1e-12, "R v = q v q*");
        }
        assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let back = UnitQuat::from_rotation_matrix(&r).unwrap();
        assert!(back.antipodal_dist(&q) < 1e-7, "±q back");
    }
}

#[test]
fn non_rotations_are_typed_errors() {
    let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
    assert!(matches!(UnitQuat::from_rotation_matrix(&reflection), Err(ManifoldError::NotRotation { .. })));
    let scaled = Matrix3::identity() * 2.0;
    assert!(matches!(UnitQuat::from_rotation_matrix(&scaled), Err(ManifoldError::NotRotation { .. })));
    let mut nan = Matrix3::identity();
    nan[(0, 1)] = f64::NAN;
    assert!(matches!(UnitQuat::from_rotation_matrix(&nan), Err(ManifoldError::NonFinite { .. })));
}

#[test]
fn principal_axes_rebuild_the_matrix_with_a_proper_rotation() {
    let cases: Vec<(usize, Vec<f64>)> = vec![
        (2, vec![3.0, 1.0, 1.0, 2.0]),
        (2, vec![1.0, -0.9, -0.9, 1.0]),
        (3, vec![4.0, -2.0, 1.0, -2.0, 5.0, 0.5, 1.0, 0.5, 2.0]),
        (3, vec![1e-3, 0.0, 0.0, 0.0, 1e3, 0.0, 0.0, 0.0, 1.0]),
        (1, vec![2.25]),
    ];
    for (d, m) in cases {
        let a = DMatrix::from_row_slice(d, d, &m);
        let s = SpdMatrix::try_from_row_major(d, &m).unwrap();
        let (vals, r) = s.principal_axes();
        assert!((r.determinant() - 1.0).abs() < 1e-12, "proper rotation, d = {d}");
        assert!(vals.windows(2).all(|w| w[0] <= w[1]), "ascending");
        let back = &r * DMatrix::from_diagonal(&DVector::from_vec(vals.clone())) * r.transpose();
        assert!((&back - &a).norm() < 1e-9 * a.norm(), "R diag(λ) Rᵀ = Σ for d = {d}");
        // The eigenvalues agree with nalgebra's independent solver.
        let mut want: Vec<f64> = SymmetricEigen::new(a.clone()).eigenvalues.iter().copied().collect();
        want.sort_by(f64::total_cmp);
        for (x, y) in vals.iter().zip(&want) {
            assert!((x - y).abs() < 1e-9 * y.abs().max(1.0));
        }
    }
}

#[test]
fn task_distances_are_the_documented_ones() {
    let id = UnitQuat::identity();
    let q = UnitQuat::from_axis_angle([0.0, 0.0, 1.0], 0.8).unwrap();
    let d = ComponentPoint::Quat(id).task_distance(&ComponentPoint::Quat(q)).unwrap();
    assert!((d - 0.4).abs() < 1e-12, "half the rotation angle on S³: {d}");
    let minus = ComponentPoint::Quat(q.antipode());
    assert!(ComponentPoint::Quat(q).task_distance(&minus).unwrap() < 1e-12, "q and −q are one orientation");
    // SPD: d(I, diag(e^a, e^b)) = √(a² + b²).
    let e = SpdMatrix::try_from_row_major(2, &[1.0_f64.exp(), 0.0, 0.0, (-2.0_f64).exp()]).unwrap();
    let d = ComponentPoint::Spd(SpdMatrix::identity(2)).task_distance(&ComponentPoint::Spd(e)).unwrap();
    assert!((d - 5.0_f64.sqrt()).abs() < 1e-10, "{d}");
    let v = |x: &[f64]| ComponentPoint::Vector(DVector::from_column_slice(x));
    assert!((v(&[0.0, 0.0]).task_distance(&v(&[3.0, 4.0])).unwrap() - 5.0).abs() < 1e-15);
    assert_eq!(v(&[0.0]).task_distance(&v(&[0.0, 1.0])), None, "different sizes");
    assert_eq!(ComponentPoint::Quat(id).task_distance(&v(&[1.0])), None, "different kinds");
}

//! The generic sphere Sⁿ beyond the law suite: its tangent frame (orthonormal, the standard basis
//! at the origin, smooth away from −o and discontinuous at −o as the hairy-ball theorem forces),
//! S² values known in closed form, agreement of the generic S³ with the quaternion `Sphere3`, and
//! the typed errors for bad input.

use grl_manifold::{Manifold, ManifoldError, Sphere, Sphere3, UnitQuat, UnitVector};
use nalgebra::{DMatrix, DVector, Matrix3, Vector4};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};

const EPS: f64 = f64::EPSILON;

fn sphere(n: usize) -> Sphere {
    Sphere::new(n).unwrap()
}

fn minus_o(n: usize) -> UnitVector {
    sphere(n).origin().antipode()
}

/// The point at distance `d` from −o towards the unit tangent direction `u` (at −o, tangent
/// vectors have u₀ = 0): `−o cos d + u sin d`.
fn near_minus_o(n: usize, u: &[f64], d: f64) -> UnitVector {
    let mut v = DVector::zeros(n + 1);
    v[0] = -d.cos();
    let un = DVector::from_column_slice(u).normalize();
    for j in 0..n {
        v[j + 1] = d.sin() * un[j];
    }
    UnitVector::try_new(v).unwrap()
}

fn orthonormality_defect(m: &Sphere, x: &UnitVector) -> (f64, f64) {
    let f = m.frame(x).unwrap();
    let gram = f.transpose() * &f - DMatrix::identity(m.n(), m.n());
    let tangency = (x.as_vector().transpose() * &f).amax();
    (gram.amax(), tangency)
}

#[test]
fn frame_is_the_standard_basis_at_the_origin() {
    for n in [1, 2, 3, 5, 8] {
        let m = sphere(n);
        let f = m.frame(&m.origin()).unwrap();
        let mut want = DMatrix::zeros(n + 1, n);
        for i in 0..n {
            want[(i + 1, i)] = 1.0;
        }
        assert_eq!(f, want, "S^{n}: frame at o");
        // so the coordinates at o are the vector part, as for Sphere3 at the identity
        let v = DVector::from_fn(n + 1, |j, _| if j == 0 { 0.0 } else { j as f64 * 0.1 });
        let c = m.to_coords(&m.origin(), &v);
        assert_eq!(c.as_slice(), &v.as_slice()[1..]);
    }
}

/// Orthonormal and tangent to rounding everywhere, including ever closer to −o, where
/// `β = 1/(1 + x₀)` grows like 2/d² (evaluated as `(1 − x₀)/s²`), at −o itself and within
/// 1e-150 of it (the fallback frame).
#[test]
fn frame_is_orthonormal_and_tangent_up_to_the_singular_point() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for n in [1, 2, 3, 5, 8] {
        let m = sphere(n);
        let mut points: Vec<UnitVector> = (0..50).map(|_| m.random_point(&mut rng)).collect();
        let u: Vec<f64> = (0..n).map(|j| 1.0 + j as f64).collect();
        for d in [1e-1, 1e-4, 1e-8, 1e-12, 1e-100, 1e-149, 1e-151, 1e-200, 0.0] {
            points.push(near_minus_o(n, &u, d));
        }
        points.push(minus_o(n));
        for x in &points {
            let (gram, tangency) = orthonormality_defect(&m, x);
            assert!(gram <= 8.0 * EPS, "S^{n}, x = {:?}: |FᵀF − I| = {gram:e}", x.as_slice());
            assert!(tangency <= 8.0 * EPS, "S^{n}, x = {:?}: |xᵀF| = {tangency:e}", x.as_slice());
        }
    }
}

/// Away from −o the frame is smooth: a step of δ moves it by at most `2(1 + tan(θ/2)) δ` (θ the
/// distance from o; moving x by δ turns the plane of o and x by δ / sin θ and the frame by
/// `(1 − cos θ)/sin θ · δ = tan(θ/2) δ`, plus δ along the plane).
#[test]
fn frame_is_smooth_away_from_minus_o() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for n in [2, 3, 5] {
        let m = sphere(n);
        for _ in 0..200 {
            let x = m.random_point(&mut rng);
            let theta = m.dist(&m.origin(), &x);
            if theta > PI - 0.05 {
                continue;
            }
            let delta = 1e-6;
            let u = m.random_tangent(&x, 1.0, &mut rng);
            let y = m.exp(&x, &(&u * (delta / m.norm(&x, &u)))).unwrap();
            let change = (m.frame(&y).unwrap() - m.frame(&x).unwrap()).norm();
            let bound = 2.0 * (1.0 + (theta / 2.0).tan()) * delta;
            assert!(change <= bound, "S^{n}, θ = {theta}: |ΔF| = {change:e} > {bound:e}");
        }
    }
}

/// At −o the frame cannot be continuous (S² has no continuous non-vanishing tangent field): it
/// tends to `e_i − 2u_i u` when x approaches −o along u, so different directions give different
/// limits, and the value at −o is the limit along `u = e_1`.
#[test]
fn frame_is_discontinuous_only_at_minus_o() {
    for n in [2, 3, 5] {
        let m = sphere(n);
        let limit = |u: &[f64]| {
            let un = DVector::from_column_slice(u).normalize();
            let mut f = DMatrix::zeros(n + 1, n);
            for i in 0..n {
                for j in 0..n {
                    f[(j + 1, i)] = if i == j { 1.0 } else { 0.0 } - 2.0 * un[i] * un[j];
                }
            }
            f
        };
        let mut e1 = vec![0.0; n];
        e1[0] = 1.0;
        let mut e2 = vec![0.0; n];
        e2[1] = 1.0;
        for u in [e1.clone(), e2.clone(), (0..n).map(|j| (j as f64 - 0.7).sin()).collect()] {
            let f = m.frame(&near_minus_o(n, &u, 1e-7)).unwrap();
            let err = (f - limit(&u)).amax();
            assert!(err < 1e-6, "S^{n}: frame near −o along {u:?} vs its limit: {err:e}");
        }
        let at = m.frame(&minus_o(n)).unwrap();
        assert!((&at - limit(&e1)).amax() == 0.0, "S^{n}: the frame at −o is the limit along e_1");
        let jump =
            (m.frame(&near_minus_o(n, &e1, 1e-9)).unwrap() - m.frame(&near_minus_o(n, &e2, 1e-9)).unwrap()).amax();
        assert!(jump > 1.9, "S^{n}: approaching −o along e_1 and e_2 gives the same frame (jump {jump})");
    }
}

/// S¹ is parallelizable and this frame is its global one, `E_1(x) = (−x₁, x₀)`: continuous
/// through −o as well.
#[test]
fn circle_frame_is_the_global_rotation_by_90_degrees() {
    let m = Sphere::S1;
    for k in 0..=400 {
        let t = PI * (k as f64 / 200.0 - 1.0); // the whole circle, through −o at t = ±π
        let x = m.point(&[t.cos(), t.sin()]).unwrap();
        let f = m.frame(&x).unwrap();
        let want = [-x.as_slice()[1], x.as_slice()[0]];
        let err = (f[(0, 0)] - want[0]).abs().max((f[(1, 0)] - want[1]).abs());
        assert!(err <= 4.0 * EPS, "t = {t}: {f} vs {want:?}: {err:e}");
    }
    for d in [1e-3, 1e-9, 1e-160] {
        for side in [1.0, -1.0] {
            let f = m.frame(&near_minus_o(1, &[side], d)).unwrap();
            assert!((f[(0, 0)].abs() + (f[(1, 0)] + 1.0).abs()) < 2.0 * d + 4.0 * EPS, "near −o: {f}");
        }
    }
    // angles: exp at (1, 0) with coordinate φ is (cos φ, sin φ)
    let p = m.exp(&m.origin(), &m.from_coords(&m.origin(), &[2.0]).unwrap()).unwrap();
    assert!((p.as_slice()[0] - 2f64.cos()).abs() < 1e-15 && (p.as_slice()[1] - 2f64.sin()).abs() < 1e-15);
}

/// S² as directions, against values known without any formula of the crate: the quarter circle
/// from the north pole to the equator, and transport along it (a vector normal to the great
/// circle's plane is unchanged; the velocity direction turns with the circle).
#[test]
fn s2_directions_closed_form_values() {
    let s2 = Sphere::S2;
    let north = s2.point(&[0.0, 0.0, 1.0]).unwrap();
    let east = s2.point(&[1.0, 0.0, 0.0]).unwrap();
    assert!((s2.dist(&north, &east) - FRAC_PI_2).abs() <= EPS);
    let l = s2.log(&north, &east).unwrap();
    assert!((l - DVector::from_column_slice(&[FRAC_PI_2, 0.0, 0.0])).amax() <= 2.0 * EPS);
    let along = s2.transport(&north, &east, &DVector::from_column_slice(&[1.0, 0.0, 0.0])).unwrap();
    assert!((along - DVector::from_column_slice(&[0.0, 0.0, -1.0])).amax() <= 2.0 * EPS);
    let normal = s2.transport(&north, &east, &DVector::from_column_slice(&[0.0, 0.7, 0.0])).unwrap();
    assert!((normal - DVector::from_column_slice(&[0.0, 0.7, 0.0])).amax() <= 2.0 * EPS);
    // a 30° turn about the y axis from the north pole
    let t = PI / 6.0;
    let q = s2.exp(&north, &DVector::from_column_slice(&[t, 0.0, 0.0])).unwrap();
    assert!((q.as_vector() - DVector::from_column_slice(&[t.sin(), 0.0, t.cos()])).amax() <= 2.0 * EPS);
}

/// The points, vectors and coordinates of `Sphere3` as the generic Sⁿ's at n = 3.
fn uv(q: &UnitQuat) -> UnitVector {
    UnitVector::try_from_slice(&q.to_array()).unwrap()
}

fn v4(v: &[f64]) -> Vector4<f64> {
    Vector4::new(v[0], v[1], v[2], v[3])
}

/// The change of basis at x from the generic frame to the quaternion frame: `M = Bᵀ F` with
/// `B = [x⊗i, x⊗j, x⊗k]`, so that `c_quat = M c_generic`.
fn basis_change(x: &UnitQuat) -> Matrix3<f64> {
    let f = sphere(3).frame(&uv(x)).unwrap();
    let b = Sphere3::basis(x);
    Matrix3::from_fn(|r, c| (0..4).map(|k| b[r][k] * f[(k, c)]).sum())
}

/// The generic S³ and `Sphere3` agree to rounding on the same points: exp, log, dist and
/// transport as ambient 4-vectors; the coordinates after the change of basis M(x) (orthogonal,
/// the identity at the identity quaternion); the fused G-RL map with coordinates changed at P.
#[test]
fn generic_s3_agrees_with_sphere3() {
    let (g, q) = (sphere(3), Sphere3);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut worst = [0.0f64; 6];
    assert_eq!(basis_change(&UnitQuat::identity()), Matrix3::identity());
    for _ in 0..500 {
        let (p, l) = (q.random_point(&mut rng), q.random_point(&mut rng));
        let v = q.random_tangent(&p, 1.0, &mut rng);
        let vg = DVector::from_column_slice(v.as_slice());
        // near the antipode log and transport are conditioned by 1/sin∠(p, l)
        let kappa = 1.0 / q.dist(&p, &l).sin().max(1e-3);
        let errs = [
            (q.exp(&p, &v).unwrap().as_vector() - v4(g.exp(&uv(&p), &vg).unwrap().as_slice())).amax(),
            (q.log(&p, &l).unwrap() - v4(g.log(&uv(&p), &uv(&l)).unwrap().as_slice())).amax() / kappa,
            (q.dist(&p, &l) - g.dist(&uv(&p), &uv(&l))).abs(),
            (q.transport(&p, &l, &v).unwrap() - v4(g.transport(&uv(&p), &uv(&l), &vg).unwrap().as_slice())).amax()
                / kappa,
            (q.to_coords(&p, &v)
                - basis_change(&p) * nalgebra::Vector3::from_column_slice(g.to_coords(&uv(&p), &vg).as_slice()))
            .amax(),
            {
                let c = g.to_coords(&uv(&p), &vg);
                let cq = basis_change(&p) * nalgebra::Vector3::from_column_slice(c.as_slice());
                let a = q.exp_transported_coords(&p, &l, cq.as_slice()).unwrap();
                let b = g.exp_transported_coords(&uv(&p), &uv(&l), c.as_slice()).unwrap();
                (a.as_vector() - v4(b.as_slice())).amax() / kappa
            },
        ];
        for (w, e) in worst.iter_mut().zip(errs) {
            *w = w.max(e);
        }
        let m = basis_change(&p);
        assert!((m.transpose() * m - Matrix3::identity()).amax() < 1e-14, "M(p) is not orthogonal");
    }
    println!("generic S^3 vs Sphere3, max errors (exp, log/κ, dist, transport/κ, coords, grl map/κ): {worst:?}");
    for (what, w) in ["exp", "log", "dist", "transport", "coords", "grl map"].iter().zip(worst) {
        assert!(w <= 20.0 * EPS, "{what}: generic S^3 and Sphere3 differ by {w:e}");
    }
}

/// Bad input is a typed error naming what is wrong, never a panic or a NaN point.
#[test]
fn bad_input_is_a_typed_error() {
    let s2 = Sphere::S2;
    let x = s2.origin();
    // S⁰ does not exist as a manifold with a tangent space
    let max = Sphere::MAX_N;
    assert_eq!(Sphere::new(0), Err(ManifoldError::InvalidDimension { what: "sphere S^n", got: 0, min: 1, max }));
    assert_eq!(
        Sphere::new(usize::MAX),
        Err(ManifoldError::InvalidDimension { what: "sphere S^n", got: usize::MAX, min: 1, max })
    );
    assert_eq!(Sphere::new(max).map(|s| s.ambient_dim()), Ok(max + 1));
    // a non-unit direction
    match s2.point(&[0.0, 0.0, 2.0]) {
        Err(e @ ManifoldError::NotUnitVector { what: "S^n point", norm, .. }) => {
            assert_eq!(norm, 2.0);
            assert!(e.to_string().starts_with("S^n point is not unit: norm 2"), "{e}");
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        UnitVector::new_normalize(DVector::zeros(3)),
        Err(ManifoldError::NotUnitVector { norm: 0.0, .. })
    ));
    for empty in [UnitVector::new_normalize(DVector::zeros(0)), UnitVector::try_from_slice(&[])] {
        assert!(matches!(empty, Err(ManifoldError::NotUnitVector { norm: 0.0, .. })), "{empty:?}");
    }
    // inside the tolerance a direction is re-normalised; any length is accepted by new_normalize
    let p = s2.point(&[0.0, 0.0, 1.0 + 5e-7]).unwrap();
    assert_eq!(p.as_slice(), &[0.0, 0.0, 1.0]);
    let big = UnitVector::new_normalize(DVector::from_column_slice(&[3e300, 4e300, 0.0])).unwrap();
    assert!((big.as_vector() - DVector::from_column_slice(&[0.6, 0.8, 0.0])).amax() <= EPS);
    // NaN
    assert_eq!(s2.point(&[f64::NAN, 0.0, 1.0]), Err(ManifoldError::NonFinite { what: "S^n point" }));
    let nan = DVector::from_column_slice(&[0.0, f64::NAN, 0.0]);
    assert_eq!(s2.exp(&x, &nan), Err(ManifoldError::NonFinite { what: "S^n tangent vector" }));
    assert_eq!(
        s2.from_coords(&x, &[f64::INFINITY, 0.0]),
        Err(ManifoldError::NonFinite { what: "S^n tangent coordinates" })
    );
    assert_eq!(
        s2.exp_transported_coords(&x, &x, &[0.0, f64::NAN]),
        Err(ManifoldError::NonFinite { what: "S^n tangent coordinates" })
    );
    // dimension mismatches: a point, a tangent or coordinates of another S^n
    let mismatch = |what, expected, got| Some(ManifoldError::DimensionMismatch { what, expected, got });
    assert_eq!(s2.point(&[1.0, 0.0]).err(), mismatch("S^n point", 3, 2));
    let x5 = sphere(5).origin();
    assert_eq!(s2.log(&x, &x5).err(), mismatch("S^n point", 3, 6));
    assert_eq!(s2.exp(&x5, &DVector::zeros(6)).err(), mismatch("S^n point", 3, 6));
    assert_eq!(s2.exp(&x, &DVector::zeros(4)).err(), mismatch("S^n tangent vector", 3, 4));
    assert_eq!(s2.transport(&x, &x, &DVector::zeros(2)).err(), mismatch("S^n tangent vector", 3, 2));
    assert_eq!(s2.from_coords(&x, &[0.1, 0.2, 0.3]).err(), mismatch("S^n tangent coordinates", 2, 3));
    assert_eq!(s2.exp_transported_coords(&x, &x5, &[0.1, 0.2]).err(), mismatch("S^n point", 3, 6));
    assert_eq!(s2.frame(&x5).err(), mismatch("S^n point", 3, 6));
    assert!(s2.dist(&x, &x5).is_nan(), "dist of points of different spheres is NaN, not a number");
    assert_eq!(s2.tangent_residual(&x, &DVector::zeros(6)), f64::INFINITY);
    let mut out = [0.0; 2];
    s2.write_coords(&x, &DVector::zeros(6), &mut out);
    assert!(out.iter().all(|c| c.is_nan()));
    // the antipode: log and transport have no unique geodesic
    assert_eq!(s2.log(&x, &x.antipode()), Err(ManifoldError::Antipodal));
    assert_eq!(
        s2.transport(&x, &x.antipode(), &DVector::from_column_slice(&[0.0, 1.0, 0.0])),
        Err(ManifoldError::Antipodal)
    );
    assert_eq!(s2.exp_transported_coords(&x, &x.antipode(), &[0.1, 0.0]), Err(ManifoldError::Antipodal));
    // validate_point re-checks what new_unchecked skipped
    let off = UnitVector::new_unchecked(DVector::from_column_slice(&[1.0, 1e-5, 0.0]));
    assert!(matches!(s2.validate_point(&off), Err(ManifoldError::NotUnitVector { .. })));
}

#[test]
fn serde_round_trips_and_rejects_invalid_spheres_and_points() {
    let s5 = sphere(5);
    let json = serde_json::to_string(&s5).unwrap();
    assert_eq!(json, r#"{"n":5}"#);
    assert_eq!(serde_json::from_str::<Sphere>(&json).unwrap(), s5);
    assert!(serde_json::from_str::<Sphere>(r#"{"n":0}"#).unwrap_err().to_string().contains("dimension 0"));
    let p = s5.random_point(&mut ChaCha8Rng::seed_from_u64(6));
    let back: UnitVector = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
    assert!((back.as_vector() - p.as_vector()).amax() <= EPS);
    let e = serde_json::from_str::<UnitVector>("[0.5, 0.5]").unwrap_err().to_string();
    assert!(e.contains("S^n point is not unit"), "{e}");
}

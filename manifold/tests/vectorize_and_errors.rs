//! Unit tests of the vectorisations (`grl_manifold::vectorize`), the point constructors and their
//! error variants, serde, SPD overflow, product error indices, and the two SPD transports.
//!
//! Random inputs come from `ChaCha8Rng` with fixed seeds; random SPD points have condition
//! numbers up to 1e3 (`Manifold::random_point`). Tolerances are relative to the size of the
//! compared quantity: `1e-13` for exact-algebra identities on O(1) data (a handful of roundings),
//! `1e-12 · κ`-style bounds where an eigendecomposition is involved.

use grl_manifold::vectorize::{
    cholesky_upper, inverse_mandel, mandel, mandel_off_diagonal_pairs, nearest_spd, sym_dim, upper_from_vec,
};
use grl_manifold::{
    Component, ComponentPoint, ComponentTangent, Euclidean, Manifold, ManifoldError, Product, Spd, SpdMatrix,
    SpdTransport, Sphere3, UNIT_NORM_TOLERANCE, UnitQuat,
};
use nalgebra::{DMatrix, DVector, Vector4};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::f64::consts::{PI, SQRT_2};

const EPS: f64 = f64::EPSILON;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng)
}

/// A random symmetric d×d matrix with N(0, 1) entries.
fn random_symmetric(d: usize, rng: &mut ChaCha8Rng) -> DMatrix<f64> {
    let g = DMatrix::from_fn(d, d, |_, _| gaussian(rng));
    (&g + g.transpose()) * 0.5
}

/// A random rotation (Q of a Gaussian matrix).
fn random_rotation(d: usize, rng: &mut ChaCha8Rng) -> DMatrix<f64> {
    DMatrix::from_fn(d, d, |_, _| gaussian(rng)).qr().q()
}

fn q_diag_qt(q: &DMatrix<f64>, lambdas: &[f64]) -> DMatrix<f64> {
    let m = q * DMatrix::from_diagonal(&DVector::from_column_slice(lambdas)) * q.transpose();
    (&m + m.transpose()) * 0.5
}

fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm()
}

// ---------------------------------------------------------------------------------------------
// Mandel
// ---------------------------------------------------------------------------------------------

#[test]
fn mandel_is_an_isometry_and_inverts_for_d_2_to_5() {
    let mut r = rng(1);
    for d in 2..=5 {
        for _ in 0..20 {
            let a = random_symmetric(d, &mut r);
            let m = mandel(&a);
            assert_eq!(m.len(), sym_dim(d));
            assert!(
                (m.norm() - a.norm()).abs() <= 1e-14 * a.norm(),
                "d = {d}: ‖mandel(A)‖ {} vs ‖A‖_F {}",
                m.norm(),
                a.norm()
            );
            let back = inverse_mandel(m.as_slice(), d).unwrap();
            assert!(rel(&back, &a) <= 1e-15, "d = {d}: inverse_mandel(mandel(A)) != A");
            // and the other way round: mandel ∘ inverse_mandel = id on R^{d(d+1)/2}
            let v = DVector::from_fn(sym_dim(d), |_, _| gaussian(&mut r));
            let again = mandel(&inverse_mandel(v.as_slice(), d).unwrap());
            assert!((&again - &v).amax() <= 4.0 * EPS * v.amax(), "d = {d}: mandel(inverse_mandel(v)) != v");
        }
        // Each off-diagonal pair appears once, with i < j.
        let pairs = mandel_off_diagonal_pairs(d);
        assert_eq!(pairs.len(), sym_dim(d) - d);
        let mut sorted = pairs.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), pairs.len(), "d = {d}: repeated pair");
        assert!(pairs.iter().all(|&(i, j)| i < j && j < d));
    }
}

#[test]
fn mandel_order_is_the_documented_one() {
    // d = 3: [Σ11, Σ22, Σ33, √2Σ23, √2Σ13, √2Σ12], with distinct entries so that any
    // permutation is visible.
    let a = DMatrix::from_row_slice(3, 3, &[1.0, 6.0, 5.0, 6.0, 2.0, 4.0, 5.0, 4.0, 3.0]);
    let want = [1.0, 2.0, 3.0, SQRT_2 * 4.0, SQRT_2 * 5.0, SQRT_2 * 6.0];
    assert_eq!(mandel(&a).as_slice(), &want);
    assert_eq!(mandel_off_diagonal_pairs(3), vec![(1, 2), (0, 2), (0, 1)]);
    // d = 2: [Σ11, Σ22, √2Σ12]
    let b = DMatrix::from_row_slice(2, 2, &[7.0, -3.0, -3.0, 8.0]);
    assert_eq!(mandel(&b).as_slice(), &[7.0, 8.0, -SQRT_2 * 3.0]);
    // the asymmetric input is read through its symmetric part
    let c = DMatrix::from_row_slice(2, 2, &[7.0, -1.0, -5.0, 8.0]);
    assert_eq!(mandel(&c).as_slice(), &[7.0, 8.0, -SQRT_2 * 3.0]);
    // wrong length and non-finite input are typed errors
    assert!(matches!(inverse_mandel(&[1.0; 5], 3), Err(ManifoldError::DimensionMismatch { expected: 6, got: 5, .. })));
    assert!(matches!(inverse_mandel(&[1.0, f64::NAN, 0.0], 2), Err(ManifoldError::NonFinite { .. })));
}

// ---------------------------------------------------------------------------------------------
// Cholesky
// ---------------------------------------------------------------------------------------------

#[test]
fn cholesky_known_value() {
    // [[4, 2], [2, 5]] = Uᵀ U with U = [[2, 1], [0, 2]].
    let s = SpdMatrix::try_from_row_major(2, &[4.0, 2.0, 2.0, 5.0]).unwrap();
    let c = cholesky_upper(&s);
    assert!((c - DVector::from_vec(vec![2.0, 1.0, 2.0])).amax() <= 4.0 * EPS);
    // d = 3, row-major upper triangle [U11, U12, U13, U22, U23, U33]
    let u = DMatrix::from_row_slice(3, 3, &[2.0, -1.0, 0.5, 0.0, 3.0, 1.0, 0.0, 0.0, 1.5]);
    let s = SpdMatrix::try_new(u.transpose() * &u).unwrap();
    let c = cholesky_upper(&s);
    assert!((c - DVector::from_vec(vec![2.0, -1.0, 0.5, 3.0, 1.0, 1.5])).amax() <= 1e-14);
}

#[test]
fn cholesky_reproduces_sigma_and_round_trips() {
    let mut r = rng(2);
    for d in 2..=5 {
        let spd = Spd::new(d);
        for _ in 0..20 {
            let s = spd.random_point(&mut r);
            let v = cholesky_upper(&s);
            assert_eq!(v.len(), sym_dim(d));
            let u = upper_from_vec(v.as_slice(), d).unwrap();
            for i in 0..d {
                assert!(u[(i, i)] > 0.0, "diagonal of U must be positive");
                for j in 0..i {
                    assert_eq!(u[(i, j)], 0.0, "U must be upper triangular");
                }
            }
            let back = u.transpose() * &u;
            assert!(rel(&back, s.matrix()) <= 1e-14, "d = {d}: UᵀU != Σ ({:e})", rel(&back, s.matrix()));
            // upper_from_vec ∘ cholesky_upper, then the vector again: exact
            let mut again = Vec::new();
            for i in 0..d {
                for j in i..d {
                    again.push(u[(i, j)]);
                }
            }
            assert_eq!(again.as_slice(), v.as_slice());
        }
    }
    assert!(matches!(upper_from_vec(&[1.0; 4], 2), Err(ManifoldError::DimensionMismatch { expected: 3, got: 4, .. })));
}

// ---------------------------------------------------------------------------------------------
// Nearest SPD
// ---------------------------------------------------------------------------------------------

#[test]
fn nearest_spd_of_an_spd_matrix_is_itself() {
    let mut r = rng(3);
    for d in 2..=5 {
        let s = Spd::new(d).random_point(&mut r); // eigenvalues ≥ 10^-1.5 ≫ the floor
        let n = nearest_spd(s.matrix(), 1e-9).unwrap();
        assert!(rel(n.matrix(), s.matrix()) <= 1e-13, "d = {d}: moved by {:e}", rel(n.matrix(), s.matrix()));
    }
}

#[test]
fn nearest_spd_clips_a_negative_eigenvalue_to_the_floor() {
    let mut r = rng(4);
    let q = random_rotation(3, &mut r);
    let a = q_diag_qt(&q, &[-1.0, 0.5, 2.0]);
    let floor = 0.1;
    let n = nearest_spd(&a, floor).unwrap();
    let (vals, _) = n.eigen();
    for (got, want) in vals.iter().zip([floor, 0.5, 2.0]) {
        assert!((got - want).abs() <= 1e-13, "eigenvalues {vals:?}, want [0.1, 0.5, 2]");
    }
    // the eigenvectors are kept: the result is Q diag(0.1, 0.5, 2) Qᵀ
    assert!(rel(n.matrix(), &q_diag_qt(&q, &[floor, 0.5, 2.0])) <= 1e-13);
    // only the symmetric part of the input matters
    let k = DMatrix::from_row_slice(3, 3, &[0.0, 0.3, -0.2, -0.3, 0.0, 0.7, 0.2, -0.7, 0.0]);
    assert!(rel(nearest_spd(&(&a + k), floor).unwrap().matrix(), n.matrix()) <= 1e-13);
}

#[test]
fn nearest_spd_is_frobenius_nearest_among_candidates() {
    let mut r = rng(5);
    let q = random_rotation(3, &mut r);
    let a = q_diag_qt(&q, &[-1.0, 0.5, 2.0]);
    let floor = 0.1;
    let best = nearest_spd(&a, floor).unwrap().matrix().clone();
    let d_best = (&a - &best).norm();
    assert!((d_best - 1.1).abs() < 1e-12, "‖A − X*‖ = {d_best}, want |−1 − 0.1| = 1.1");

    let min_eig = |m: &DMatrix<f64>| m.clone().symmetric_eigen().eigenvalues.min();
    let mut candidates = vec![
        q_diag_qt(&q, &[0.2, 0.5, 2.0]),                             // clipped to a higher value
        q_diag_qt(&q, &[1.0, 0.5, 2.0]),                             // |eigenvalues|
        &a + DMatrix::identity(3, 3) * (floor + 1.0),                // shifted until λ_min = floor
        DMatrix::from_diagonal(&a.diagonal().map(|x| x.max(floor))), // clipped diagonal
    ];
    for t in [1e-3, 1e-2, 1e-1, 0.5] {
        for _ in 0..25 {
            candidates.push(&best + random_symmetric(3, &mut r) * t);
        }
    }
    let mut checked = 0;
    for c in candidates.iter().filter(|c| min_eig(c) >= floor) {
        let dc = (&a - c).norm();
        assert!(dc > d_best, "candidate at distance {dc} beats nearest_spd at {d_best}");
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} feasible candidates were compared");
}

#[test]
fn nearest_spd_errors() {
    let mut a = DMatrix::identity(3, 3);
    a[(1, 2)] = f64::NAN;
    assert!(matches!(nearest_spd(&a, 1e-6), Err(ManifoldError::NonFinite { .. })));
    a[(1, 2)] = f64::INFINITY;
    assert!(matches!(nearest_spd(&a, 1e-6), Err(ManifoldError::NonFinite { .. })));
    assert!(matches!(nearest_spd(&DMatrix::identity(2, 3), 1e-6), Err(ManifoldError::DimensionMismatch { .. })));
    for bad_floor in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(nearest_spd(&DMatrix::identity(2, 2), bad_floor).is_err(), "floor {bad_floor} accepted");
    }
}

// ---------------------------------------------------------------------------------------------
// Unit quaternions
// ---------------------------------------------------------------------------------------------

#[test]
fn unit_quat_try_new_checks_the_norm() {
    let h = 0.5; // (0.5, 0.5, 0.5, 0.5) is unit
    match UnitQuat::try_new(1.1 * h, 1.1 * h, 1.1 * h, 1.1 * h) {
        Err(ManifoldError::NotUnit { norm, tolerance }) => {
            assert!((norm - 1.1).abs() < 1e-12, "reported norm {norm}");
            assert_eq!(tolerance, UNIT_NORM_TOLERANCE);
        }
        other => panic!("norm 1.1 accepted: {other:?}"),
    }
    // just outside the tolerance is rejected, just inside accepted
    let k = 1.0 + 2.0 * UNIT_NORM_TOLERANCE;
    assert!(matches!(UnitQuat::try_new(k, 0.0, 0.0, 0.0), Err(ManifoldError::NotUnit { .. })));
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        assert!(matches!(UnitQuat::try_new(1.0, bad, 0.0, 0.0), Err(ManifoldError::NonFinite { .. })), "{bad}");
    }
    // norm 1 + 1e-8 is accepted and re-normalised, keeping the direction
    let k = 1.0 + 1e-8;
    let q = UnitQuat::try_new(k * h, -k * h, k * h, k * h).unwrap();
    assert!((q.as_vector().norm() - 1.0).abs() <= 2.0 * EPS, "not renormalised: {}", q.as_vector().norm());
    assert!((q.as_vector() - Vector4::new(h, -h, h, h)).amax() <= 2.0 * EPS);
    Sphere3.validate_point(&q).unwrap();
    // the slice constructor checks the length
    assert!(matches!(
        UnitQuat::try_from_slice(&[1.0, 0.0, 0.0]),
        Err(ManifoldError::DimensionMismatch { expected: 4, got: 3, .. })
    ));
}

#[test]
fn unit_quat_new_normalize() {
    assert!(UnitQuat::new_normalize(Vector4::zeros()).is_err());
    assert!(matches!(
        UnitQuat::new_normalize(Vector4::new(f64::NAN, 1.0, 0.0, 0.0)),
        Err(ManifoldError::NonFinite { .. })
    ));
    // the squared norm of these overflows (1e300² = ∞) or underflows (1e-310 is subnormal)
    for s in [1e300, f64::MAX, 1e-310] {
        let q = UnitQuat::new_normalize(Vector4::new(s, -s, s, s)).unwrap_or_else(|e| panic!("{s}: {e}"));
        assert!((q.as_vector() - Vector4::new(0.5, -0.5, 0.5, 0.5)).amax() <= 2.0 * EPS, "{s}: {:?}", q);
        Sphere3.validate_point(&q).unwrap();
    }
    let q = UnitQuat::new_normalize(Vector4::new(0.0, 3.0, 0.0, 4.0)).unwrap();
    assert!((q.as_vector() - Vector4::new(0.0, 0.6, 0.0, 0.8)).amax() <= 2.0 * EPS);
}

#[test]
fn hemisphere_flip_and_antipodal_distance() {
    let s3 = Sphere3;
    let mut r = rng(6);
    for _ in 0..50 {
        let base = s3.random_point(&mut r);
        let q = s3.random_point(&mut r);
        let flipped = q.to_hemisphere_of(&base);
        assert!(flipped.as_vector().dot(base.as_vector()) >= 0.0);
        if q.as_vector().dot(base.as_vector()) >= 0.0 {
            assert_eq!(flipped, q);
        } else {
            assert_eq!(flipped, q.antipode());
        }
        // q and −q are the same rotation: antipodal distance 0, sphere distance π
        assert!(q.antipodal_dist(&q.antipode()) <= 1e-15);
        assert!((s3.dist(&q, &q.antipode()) - PI).abs() <= 1e-15);
        // in general it is the distance to the nearer of ±q
        let want = s3.dist(&base, &q).min(s3.dist(&base, &q.antipode()));
        assert!((base.antipodal_dist(&q) - want).abs() <= 1e-14);
        assert!((base.antipodal_dist(&q) - q.antipodal_dist(&base)).abs() <= 1e-14);
        assert!(base.antipodal_dist(&q) <= PI / 2.0 + 1e-15);
        assert!((base.antipodal_dist(&q) - s3.dist(&base, &flipped)).abs() <= 1e-14);
    }
}

// ---------------------------------------------------------------------------------------------
// SPD constructor
// ---------------------------------------------------------------------------------------------

#[test]
fn spd_matrix_try_new_variants() {
    assert!(matches!(
        SpdMatrix::try_new(DMatrix::from_element(2, 3, 1.0)),
        Err(ManifoldError::DimensionMismatch { .. })
    ));
    match SpdMatrix::try_new(DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.4, 2.0])) {
        Err(ManifoldError::NotSymmetric { asymmetry }) => assert!((asymmetry - 0.1).abs() < 1e-12),
        other => panic!("asymmetric accepted: {other:?}"),
    }
    match SpdMatrix::try_new(DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0])) {
        Err(ManifoldError::NotPositiveDefinite { min_eigenvalue }) => {
            assert!((min_eigenvalue + 1.0).abs() < 1e-12)
        }
        other => panic!("indefinite accepted: {other:?}"),
    }
    assert!(matches!(
        SpdMatrix::try_new(-DMatrix::<f64>::identity(3, 3)),
        Err(ManifoldError::NotPositiveDefinite { .. })
    ));
    let mut m = DMatrix::identity(3, 3);
    m[(0, 2)] = f64::NAN;
    m[(2, 0)] = f64::NAN;
    assert!(matches!(SpdMatrix::try_new(m), Err(ManifoldError::NonFinite { .. })));
    assert!(matches!(
        SpdMatrix::try_from_row_major(2, &[1.0, 0.0, 0.0]),
        Err(ManifoldError::DimensionMismatch { expected: 4, got: 3, .. })
    ));
    // an asymmetry within the relative tolerance is accepted and removed
    let s = SpdMatrix::try_new(DMatrix::from_row_slice(2, 2, &[2.0, 0.5 + 1e-12, 0.5, 2.0])).unwrap();
    assert_eq!(s.matrix()[(0, 1)], s.matrix()[(1, 0)]);
    Spd::new(2).validate_point(&s).unwrap();
}

// ---------------------------------------------------------------------------------------------
// serde
// ---------------------------------------------------------------------------------------------

#[test]
fn serde_round_trips_and_rejections() {
    let mut r = rng(7);
    let q = Sphere3.random_point(&mut r);
    let text = serde_json::to_string(&q).unwrap();
    // the wire format is the scalar-first array [w, x, y, z]
    let arr: Vec<f64> = serde_json::from_str(&text).unwrap();
    assert_eq!(arr.len(), 4);
    assert!((arr[0] - q.w()).abs() <= 2.0 * EPS);
    let back: UnitQuat = serde_json::from_str(&text).unwrap();
    assert!((back.as_vector() - q.as_vector()).amax() <= 4.0 * EPS);
    assert!(serde_json::from_str::<UnitQuat>("[1.0, 1.0, 0.0, 0.0]").is_err(), "non-unit quaternion accepted");
    assert!(serde_json::from_str::<UnitQuat>("[1.0, 0.0, 0.0]").is_err(), "3-vector accepted");

    let s = Spd::new(3).random_point(&mut r);
    let text = serde_json::to_string(&s).unwrap();
    let back: SpdMatrix = serde_json::from_str(&text).unwrap();
    assert!(rel(back.matrix(), s.matrix()) <= 4.0 * EPS);
    Spd::new(3).validate_point(&back).unwrap();
    // a deserialised matrix is re-validated (nalgebra's format: [column-major data, nrows, ncols])
    let identity: SpdMatrix = serde_json::from_str("[[1.0, 0.0, 0.0, 1.0], 2, 2]").unwrap();
    assert_eq!(identity, SpdMatrix::identity(2));
    for bad in [
        "[[1.0, 2.0, 2.0, 1.0], 2, 2]",           // indefinite
        "[[1.0, 0.5, 0.0, 1.0], 2, 2]",           // asymmetric
        "[[1.0, 0.0, 0.0, 1.0, 0.0, 0.0], 2, 3]", // not square
        "[[1.0, 0.0, 0.0], 2, 2]",                // wrong number of entries
    ] {
        assert!(serde_json::from_str::<SpdMatrix>(bad).is_err(), "{bad} accepted");
    }
    let err = serde_json::from_str::<SpdMatrix>("[[1.0, 2.0, 2.0, 1.0], 2, 2]").unwrap_err().to_string();
    assert!(err.contains("positive definite"), "error message: {err}");
}

// ---------------------------------------------------------------------------------------------
// SPD exp overflow
// ---------------------------------------------------------------------------------------------

#[test]
fn spd_exp_of_a_huge_tangent_is_an_overflow_error() {
    let mut r = rng(8);
    for d in [2, 3] {
        let spd = Spd::new(d);
        let base = spd.random_point(&mut r);
        // coordinates are the Mandel vector of the whitened tangent: eigenvalue coords[0]
        for big in [1e3, -1e3, 1e300] {
            let mut c = vec![0.0; sym_dim(d)];
            c[0] = big;
            c[1] = 0.3;
            let v = spd.from_coords(&base, &c).unwrap();
            match spd.exp(&base, &v) {
                Err(ManifoldError::Overflow { .. }) => {}
                Ok(p) => panic!("d = {d}, whitened eigenvalue {big}: exp returned {}", p.matrix()),
                Err(e) => panic!("d = {d}, whitened eigenvalue {big}: wrong error {e:?}"),
            }
        }
        // a moderate tangent is fine
        let mut c = vec![0.0; sym_dim(d)];
        c[0] = 5.0;
        let p = spd.exp(&base, &spd.from_coords(&base, &c).unwrap()).unwrap();
        spd.validate_point(&p).unwrap();
        // non-finite tangents are rejected
        let mut v = DMatrix::zeros(d, d);
        v[(0, 0)] = f64::NAN;
        assert!(matches!(spd.exp(&base, &v), Err(ManifoldError::NonFinite { .. })));
    }
}

// ---------------------------------------------------------------------------------------------
// SPD exp near the limit of f64: positive definite or a typed error, never an indefinite matrix
// ---------------------------------------------------------------------------------------------

/// Mandel coordinates of the whitened tangent `Q diag(λ) Qᵀ`, λ evenly spread over [−spread, spread].
fn spread_coords(r: &mut ChaCha8Rng, d: usize, spread: f64) -> DVector<f64> {
    let q = random_rotation(d, r);
    let l = DVector::from_fn(d, |i, _| spread * (2.0 * i as f64 / (d - 1) as f64 - 1.0));
    mandel(&(&q * DMatrix::from_diagonal(&l) * q.transpose()))
}

/// The independent check: nalgebra's own Cholesky factorisation succeeds.
fn cholesky_succeeds(m: &DMatrix<f64>) -> bool {
    m.clone().cholesky().is_some()
}

/// Large whitened tangents (eigenvalue spreads up to ±30, condition numbers up to e^60 ≈ 1e26)
/// through `exp` and through the fused G-RL map from an ill-conditioned local base (the
/// previous-action case of a trajectory): every matrix returned must pass nalgebra's Cholesky;
/// what cannot be positive definite in f64 is `NotRepresentable`. Before the certification the
/// Gram form `B Bᵀ` returned indefinite matrices here (smallest eigenvalue ≈ −ε·λ_max).
#[test]
fn spd_exp_of_large_tangents_is_positive_definite_or_not_representable() {
    let mut r = rng(31);
    let (mut ok_ill_conditioned, mut refused) = (0, 0);
    for d in [2, 3, 6] {
        let spd = Spd::new(d);
        for spread in [5.0, 10.0, 15.0, 18.0, 20.0, 22.0, 25.0, 30.0] {
            for _ in 0..12 {
                let p = spd.random_point(&mut r);
                let c = spread_coords(&mut r, d, spread);
                let v = spd.from_coords(&p, c.as_slice()).unwrap();
                // The fused map from P to an ill-conditioned L = Exp_P(spread-sized tangent).
                let l = spd.exp(&p, &v);
                let small = spread_coords(&mut r, d, 2.0);
                let fused = l.as_ref().ok().map(|l| spd.exp_transported_coords(&p, l, small.as_slice()));
                for (what, out) in [("exp", Some(l.clone())), ("exp_transported_coords", fused)] {
                    match out {
                        None => {}
                        Some(Ok(a)) => {
                            assert!(
                                cholesky_succeeds(a.matrix()),
                                "d = {d}, spread {spread}: {what} returned a matrix that is not positive definite: {}",
                                a.matrix()
                            );
                            if spread >= 15.0 {
                                ok_ill_conditioned += 1;
                            }
                        }
                        Some(Err(ManifoldError::NotRepresentable { scaled_min_eigenvalue, margin, .. })) => {
                            assert!(scaled_min_eigenvalue <= margin && spread >= 10.0, "d = {d}, spread {spread}");
                            refused += 1;
                        }
                        Some(Err(e)) => panic!("d = {d}, spread {spread}: {what}: unexpected error {e}"),
                    }
                }
            }
        }
    }
    // The scan reaches both sides of the limit.
    assert!(ok_ill_conditioned > 20 && refused > 20, "ok (spread ≥ 15) {ok_ill_conditioned}, refused {refused}");
}

/// Scale is not conditioning: `exp(I, diag(600, −600, 0))` = diag(e^600, e^−600, 1) has condition
/// number e^1200 but is exactly representable (unit diagonal after scaling), and is returned; a
/// rotated spread of ±12 (condition number e^24 ≈ 2.6e10) matches `Q diag(e^λ) Qᵀ` from
/// nalgebra's own eigendecomposition to 1e-12 of its norm.
#[test]
fn spd_exp_refuses_only_by_conditioning_at_unit_diagonal() {
    let spd = Spd::new(3);
    let id = SpdMatrix::identity(3);
    let w = DMatrix::from_diagonal(&DVector::from_vec(vec![600.0, -600.0, 0.0]));
    let a = spd.exp(&id, &w).unwrap();
    for (i, l) in [600.0f64, -600.0, 0.0].into_iter().enumerate() {
        assert!((a.matrix()[(i, i)] / l.exp() - 1.0).abs() < 1e-13, "{}", a.matrix());
    }
    assert!(cholesky_succeeds(a.matrix()));

    let mut r = rng(32);
    for _ in 0..20 {
        let c = spread_coords(&mut r, 3, 12.0);
        let w = inverse_mandel(c.as_slice(), 3).unwrap();
        let a = spd.exp(&id, &w).unwrap();
        let e = nalgebra::SymmetricEigen::new(w);
        let reference =
            &e.eigenvectors * DMatrix::from_diagonal(&e.eigenvalues.map(f64::exp)) * e.eigenvectors.transpose();
        let err = (a.matrix() - &reference).norm() / reference.norm();
        assert!(err < 1e-12, "relative error {err:e}");
        assert!(cholesky_succeeds(a.matrix()));
    }
}

#[test]
fn spd_not_representable_is_a_typed_error_that_names_the_bound() {
    // A near-singular Gram matrix (rank one plus 1e-18): its unit-diagonal scaling has λ_min ≈ 0.
    let v = DVector::from_vec(vec![1.0, 2.0, 3.0]);
    let a = &v * v.transpose() + DMatrix::identity(3, 3) * 1e-18;
    let e = grl_manifold::certify_spd(a, "test").unwrap_err();
    assert!(matches!(e, ManifoldError::NotRepresentable { margin, .. } if margin == grl_manifold::cholesky_margin(3)));
    assert!(e.to_string().contains("ill-conditioned"), "{e}");
    assert!(e.is_unrepresentable() && e.clone().in_component(1).is_unrepresentable());
    assert!(ManifoldError::Overflow { what: "x" }.is_unrepresentable());
    assert!(!ManifoldError::NotPositiveDefinite { min_eigenvalue: -1.0 }.is_unrepresentable());
    // Demmel's bound d·γ_{d+1}/(1 − γ_{d+1}), doubled: ≈ 2·3·4u = 24u ≈ 2.66e-15 for d = 3.
    let m = grl_manifold::cholesky_margin(3);
    assert!((m / (24.0 * f64::EPSILON / 2.0) - 1.0).abs() < 1e-12, "{m:e}");
    // A well-conditioned matrix passes and is the same matrix.
    let b = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
    assert_eq!(grl_manifold::certify_spd(b.clone(), "test").unwrap().matrix(), &b);
    // Underflow of a diagonal entry is an overflow error (the result is not representable).
    let tiny = DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, 1e-320]));
    assert!(matches!(grl_manifold::certify_spd(tiny, "test"), Err(ManifoldError::Overflow { .. })));
}

// ---------------------------------------------------------------------------------------------
// Product errors
// ---------------------------------------------------------------------------------------------

fn product() -> Product {
    Product::new(vec![
        Component::Sphere3(Sphere3),
        Component::Spd(Spd::new(3)),
        Component::Euclidean(Euclidean::new(2)),
    ])
}

#[test]
fn product_errors_name_the_component() {
    let m = product();
    let mut r = rng(9);
    let p = m.random_point(&mut r);
    let v = m.random_tangent(&p, 0.3, &mut r);
    m.exp(&p, &v).unwrap();

    // wrong kind of point in component 1 (a quaternion where an SPD matrix belongs)
    let mut bad = p.clone();
    bad[1] = ComponentPoint::Quat(UnitQuat::identity());
    let kind_error = ManifoldError::ComponentMismatch { index: 1, expected: "SPD matrix", got: "quaternion" };
    assert_eq!(m.exp(&bad, &v).unwrap_err(), kind_error);
    assert_eq!(m.log(&p, &bad).unwrap_err(), kind_error);
    assert_eq!(m.transport(&bad, &p, &v).unwrap_err(), kind_error);
    assert_eq!(m.check_point(&bad).unwrap_err(), kind_error);
    assert_eq!(m.validate_point(&bad).unwrap_err(), kind_error);
    assert!(m.dist(&p, &bad).is_nan());
    assert!(m.exp(&bad, &v).unwrap_err().to_string().starts_with("component 1: expected a SPD matrix"));

    // wrong size of point in component 1 (2×2 where 3×3 belongs) and in component 2 (R³ for R²)
    let mut bad = p.clone();
    bad[1] = ComponentPoint::Spd(SpdMatrix::identity(2));
    match m.exp(&bad, &v).unwrap_err() {
        ManifoldError::InComponent { index: 1, source } => {
            assert!(matches!(*source, ManifoldError::DimensionMismatch { expected: 9, got: 4, .. }), "{source:?}");
        }
        e => panic!("{e:?}"),
    }
    let mut bad = p.clone();
    bad[2] = ComponentPoint::Vector(DVector::zeros(3));
    match m.log(&p, &bad).unwrap_err() {
        ManifoldError::InComponent { index: 2, source } => {
            assert!(matches!(*source, ManifoldError::DimensionMismatch { expected: 2, got: 3, .. }), "{source:?}");
        }
        e => panic!("{e:?}"),
    }

    // wrong kind of tangent in component 2
    let mut bad_v = v.clone();
    bad_v[2] = ComponentTangent::Quat(Vector4::zeros());
    assert!(matches!(
        m.exp(&p, &bad_v).unwrap_err(),
        ManifoldError::ComponentMismatch { index: 2, expected: "Euclidean vector", got: "quaternion tangent" }
    ));
    // wrong size of tangent in component 1
    let mut bad_v = v.clone();
    bad_v[1] = ComponentTangent::Spd(DMatrix::zeros(2, 2));
    assert!(matches!(m.transport(&p, &p, &bad_v).unwrap_err(), ManifoldError::ComponentMismatch { index: 1, .. }));

    // an error inside a component keeps its own variant: S³ log at the antipode of component 0
    let mut anti = p.clone();
    if let ComponentPoint::Quat(q) = &p[0] {
        anti[0] = ComponentPoint::Quat(q.antipode());
    }
    match m.log(&p, &anti).unwrap_err() {
        ManifoldError::InComponent { index: 0, source } => {
            assert_eq!(*source, ManifoldError::Antipodal)
        }
        e => panic!("{e:?}"),
    }

    // wrong number of components, and coordinates of the wrong length
    assert!(matches!(m.exp(&p[..2].to_vec(), &v), Err(ManifoldError::DimensionMismatch { expected: 3, got: 2, .. })));
    assert!(matches!(
        m.from_coords(&p, &[0.0; 10]),
        Err(ManifoldError::DimensionMismatch { expected: 11, got: 10, .. })
    ));
    let mut c = vec![0.0; 11];
    c[9] = f64::NAN; // inside the R² block
    match m.from_coords(&p, &c).unwrap_err() {
        ManifoldError::InComponent { index: 2, source } => {
            assert!(matches!(*source, ManifoldError::NonFinite { .. }))
        }
        e => panic!("{e:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// The two SPD transports
// ---------------------------------------------------------------------------------------------

#[test]
fn paper_transport_equals_parallel_only_for_commuting_points() {
    let mut r = rng(10);
    for d in [2, 3, 4] {
        let parallel = Spd::with_transport(d, SpdTransport::Parallel);
        let paper = Spd::with_transport(d, SpdTransport::PaperIsometry);
        assert_eq!(Spd::new(d).transport_kind(), SpdTransport::Parallel);
        for _ in 0..10 {
            let q = random_rotation(d, &mut r);
            let lam: Vec<f64> = (0..d).map(|i| 0.2 * 4f64.powi(i as i32)).collect();
            let mu: Vec<f64> = (0..d).map(|i| 3.0 / 2.5f64.powi(i as i32)).collect();
            let s = SpdMatrix::try_new(q_diag_qt(&q, &lam)).unwrap();
            let w_commuting = SpdMatrix::try_new(q_diag_qt(&q, &mu)).unwrap();
            let w_generic = parallel.random_point(&mut r);
            let u = parallel.random_tangent(&s, 1.0, &mut r);
            let v = parallel.random_tangent(&s, 1.0, &mut r);

            let a = parallel.transport(&s, &w_commuting, &v).unwrap();
            let b = paper.transport(&s, &w_commuting, &v).unwrap();
            assert!(rel(&b, &a) <= 1e-12, "d = {d}, commuting: paper vs parallel {:e}", rel(&b, &a));

            let a = parallel.transport(&s, &w_generic, &v).unwrap();
            let b = paper.transport(&s, &w_generic, &v).unwrap();
            assert!(rel(&b, &a) > 1e-3, "d = {d}, non-commuting: paper = parallel ({:e})", rel(&b, &a));

            // both are isometries T_Σ → T_W
            for m in [&parallel, &paper] {
                let before = m.inner(&s, &u, &v);
                let tu = m.transport(&s, &w_generic, &u).unwrap();
                let tv = m.transport(&s, &w_generic, &v).unwrap();
                let after = m.inner(&w_generic, &tu, &tv);
                let scale = m.norm(&s, &u) * m.norm(&s, &v);
                assert!(
                    (before - after).abs() <= 1e-10 * scale,
                    "{:?}: ⟨u, v⟩ {before} became {after}",
                    m.transport_kind()
                );
                let nu = m.norm(&w_generic, &tu);
                assert!((nu - m.norm(&s, &u)).abs() <= 1e-10 * nu, "{:?}: norm not kept", m.transport_kind());
            }

            // but only parallel transport carries the geodesic's velocity: Γ(log_Σ W) = −log_W Σ
            let l = parallel.log(&s, &w_generic).unwrap();
            let minus_back = -parallel.log(&w_generic, &s).unwrap();
            let a = parallel.transport(&s, &w_generic, &l).unwrap();
            let b = paper.transport(&s, &w_generic, &l).unwrap();
            assert!(rel(&a, &minus_back) <= 1e-9, "parallel: {:e}", rel(&a, &minus_back));
            assert!(rel(&b, &minus_back) > 1e-4, "paper transport unexpectedly parallel along the geodesic");
        }
    }
}

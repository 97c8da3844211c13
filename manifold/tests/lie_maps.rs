//! The Lie-group structure of S³ and the three local maps of G-RL (docs/geometry.md, "Lie-group
//! local maps"), as property tests over random P, L and coordinates c:
//!
//! * transported: `a_Γ = Exp_L(Γ_{P→L}(v))`, `v = Σ cᵢ P⊗eᵢ`;
//! * left-translated (body frame): `a_λ = L ⊗ Exp(c)`;
//! * right-translated (space frame): `a_ρ = Exp(Ad_P c) ⊗ L`.
//!
//! Laws: the group axioms and `g ⊗ Exp(τ) ⊗ g⁻¹ = Exp(Ad_g τ)`; the quaternion frame is
//! left-trivialised; at L = P all three maps are `Exp_P(v)`; for any L all three steps have the
//! length ‖c‖ (`d(L, a) = ‖c‖`), and in L's body coordinates they are
//! `c`, `Ad_h c` with `h = (L⁻¹P)^{1/2}` and `Ad_{L⁻¹P} c`; hence
//! `‖c_Γ − c‖ = 2 sin(d(P, L)/2)‖c_⊥‖ ≤ d(P, L)‖c‖` and `d(a_Γ, a_λ) ≤ d(P, L)‖c‖`.
//! The square root h is built here from the axis and angle of `L⁻¹P`, not by the crate.

use grl_manifold::{Euclidean, LieGroup, Manifold, Sphere3, UnitQuat};
use nalgebra::{DVector, Vector3, Vector4};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

const TOL: f64 = 1e-12;

struct Case {
    p: UnitQuat,
    l: UnitQuat,
    c: Vector3<f64>,
}

/// Random P, L (L never within 0.05 of −P, where transport is undefined) and c with
/// `‖c‖ < π` (inside the injectivity radius, so `Log_L` recovers the step).
fn case(seed: u64) -> Case {
    let m = Sphere3;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p = m.random_point(&mut rng);
    let mut l = m.random_point(&mut rng);
    while m.dist(&p, &l) > PI - 0.05 {
        l = m.random_point(&mut rng);
    }
    let c = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
    let c = c * (rng.random_range(0.0..0.95 * PI) / c.norm());
    Case { p, l, c }
}

fn pure(v: &Vector3<f64>) -> UnitQuat {
    UnitQuat::new_unchecked(Vector4::new(0.0, v.x, v.y, v.z))
}

/// L's body coordinates of the step from L to a: `coords_L(Log_L(a))`.
fn body_step(l: &UnitQuat, a: &UnitQuat) -> Vector3<f64> {
    let m = Sphere3;
    let c = m.to_coords(l, &m.log(l, a).unwrap());
    Vector3::new(c[0], c[1], c[2])
}

/// `h = (L⁻¹P)^{1/2}`: for `L⁻¹P = (cos φ, sin φ m̂)`, the rotation of angle φ about m̂,
/// `(cos φ/2, sin φ/2 m̂)`.
fn half_relative(p: &UnitQuat, l: &UnitQuat) -> UnitQuat {
    let g = l.conjugate().mul(p);
    let [w, x, y, z] = g.to_array();
    let axis = Vector3::new(x, y, z);
    let phi = axis.norm().atan2(w);
    if axis.norm() == 0.0 {
        return UnitQuat::identity();
    }
    UnitQuat::from_axis_angle([axis.x, axis.y, axis.z], phi).unwrap()
}

fn maps(k: &Case) -> [UnitQuat; 3] {
    let m = Sphere3;
    let c = k.c.as_slice();
    [
        m.exp_transported_coords(&k.p, &k.l, c).unwrap(),
        m.left_translated_exp(&k.l, c).unwrap(),
        m.right_translated_exp(&k.p, &k.l, c).unwrap(),
    ]
}

fn group_axioms(seed: u64) {
    let m = Sphere3;
    let k = case(seed);
    let (a, b, g) = (k.p, k.l, m.compose(&k.p, &k.l));
    // associativity, identity, inverse
    let lhs = m.compose(&m.compose(&a, &b), &g);
    let rhs = m.compose(&a, &m.compose(&b, &g));
    assert!(m.dist(&lhs, &rhs) < TOL);
    assert!(m.dist(&m.compose(&a, &m.identity()), &a) < TOL);
    assert!(m.dist(&m.compose(&a, &m.inverse(&a)), &m.identity()) < TOL);
    // Exp is the Riemannian exp at the identity; Log inverts it inside the injectivity radius
    let e = m.exp_group(k.c.as_slice()).unwrap();
    let riemann = m.exp(&m.identity(), &m.from_coords(&m.identity(), k.c.as_slice()).unwrap()).unwrap();
    assert!(m.dist(&e, &riemann) < TOL);
    assert!((m.log_group(&e).unwrap() - DVector::from_column_slice(k.c.as_slice())).amax() < 1e-10);
    // g Exp(τ) g⁻¹ = Exp(Ad_g τ), and Ad_g is the rotation matrix R(g)
    let ad = m.adjoint(&a, k.c.as_slice()).unwrap();
    let conj = m.compose(&m.compose(&a, &e), &m.inverse(&a));
    assert!(m.dist(&conj, &m.exp_group(ad.as_slice()).unwrap()) < TOL);
    assert!((a.to_rotation_matrix() * k.c - Vector3::from_column_slice(ad.as_slice())).amax() < TOL);
}

/// The quaternion frame is left-trivialised: the tangent with coordinates τ at x is `x ⊗ (0, τ)`,
/// so `x ⊗ Exp(τ) = Exp_x(from_coords(x, τ))`.
fn frame_is_left_trivialised(seed: u64) {
    let m = Sphere3;
    let k = case(seed);
    let v = m.from_coords(&k.p, k.c.as_slice()).unwrap();
    assert!((v - k.p.mul(&pure(&k.c)).as_vector()).amax() < TOL);
    let a = m.left_translated_exp(&k.p, k.c.as_slice()).unwrap();
    assert!(m.dist(&a, &m.exp(&k.p, &v).unwrap()) < TOL);
}

/// At L = P the three maps coincide with `Exp_P(v)`; with L = e (and P = e) left translation is
/// the group exponential.
fn all_coincide_at_l_equal_p(seed: u64) {
    let m = Sphere3;
    let k = case(seed);
    let at_p = Case { p: k.p, l: k.p, c: k.c };
    let exp_p = m.exp(&k.p, &m.from_coords(&k.p, k.c.as_slice()).unwrap()).unwrap();
    for (name, a) in ["transport", "left", "right"].iter().zip(maps(&at_p)) {
        assert!(m.dist(&a, &exp_p) < TOL, "{name} at L = P: {}", m.dist(&a, &exp_p));
    }
    let e = m.identity();
    let left_e = m.left_translated_exp(&e, k.c.as_slice()).unwrap();
    assert!(m.dist(&left_e, &m.exp_group(k.c.as_slice()).unwrap()) < TOL);
    let right_e = m.right_translated_exp(&e, &k.l, k.c.as_slice()).unwrap();
    assert!(m.dist(&right_e, &m.exp_group(k.c.as_slice()).unwrap().mul(&k.l)) < TOL, "P = e: Exp(c) ⊗ L");
}

/// For any L the three steps have the same length: `d(L, a) = ‖c‖` (transport is an isometry,
/// translations are isometries of the bi-invariant metric).
fn same_step_length(seed: u64) {
    let m = Sphere3;
    let k = case(seed);
    for (name, a) in ["transport", "left", "right"].iter().zip(maps(&k)) {
        let d = m.dist(&k.l, &a);
        assert!((d - k.c.norm()).abs() < TOL, "{name}: d(L, a) = {d} vs ‖c‖ = {}", k.c.norm());
    }
}

/// In L's body coordinates the steps are c (left), `Ad_h c` (transport, h = (L⁻¹P)^{1/2}) and
/// `Ad_{L⁻¹P} c` (right): the transported step's axis is turned by the angle d(P, L) about the
/// axis of L⁻¹P, half way to the right-translated one.
fn body_axes_differ_by_the_adjoint(seed: u64) {
    let k = case(seed);
    let [tr, left, right] = maps(&k);
    let h = half_relative(&k.p, &k.l);
    let g = k.l.conjugate().mul(&k.p);
    let expect = [(h.rotate(&k.c), tr, "transport"), (k.c, left, "left"), (g.rotate(&k.c), right, "right")];
    for (want, a, name) in expect {
        let got = body_step(&k.l, &a);
        assert!((got - want).amax() < 1e-10, "{name}: body step {got} vs {want}");
    }
    // Ad_h ∘ Ad_h = Ad_{L⁻¹P}: transport is exactly half way between the two translations
    assert!((h.rotate(&h.rotate(&k.c)) - g.rotate(&k.c)).amax() < TOL);
}

/// First order: `‖c_Γ − c‖ = 2 sin(φ/2)‖c_⊥‖ ≤ φ‖c‖` with φ = d(P, L) and c_⊥ the part of c
/// normal to the axis of L⁻¹P, and `d(a_Γ, a_λ) ≤ ‖c_Γ − c‖` (Exp is 1-Lipschitz for equal
/// lengths: the chord is `sin‖c‖ ‖ĉ_Γ − ĉ‖`).
fn transport_and_left_translation_agree_to_first_order(seed: u64) {
    let m = Sphere3;
    let k = case(seed);
    let [tr, left, _] = maps(&k);
    let phi = m.dist(&k.p, &k.l);
    let g = k.l.conjugate().mul(&k.p);
    let axis = Vector3::new(g.to_array()[1], g.to_array()[2], g.to_array()[3]);
    let perp = if axis.norm() > 0.0 { k.c - axis * (axis.dot(&k.c) / axis.norm_squared()) } else { k.c };
    let diff = (body_step(&k.l, &tr) - k.c).norm();
    assert!((diff - 2.0 * (phi / 2.0).sin() * perp.norm()).abs() < 1e-10, "‖c_Γ − c‖ = {diff}");
    assert!(diff <= phi * k.c.norm() + 1e-12);
    assert!(m.dist(&tr, &left) <= diff + 1e-12, "d(a_Γ, a_λ) = {} > {diff}", m.dist(&tr, &left));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]
    #[test] fn s3_group_axioms(seed in any::<u64>()) { group_axioms(seed) }
    #[test] fn s3_frame_is_left_trivialised(seed in any::<u64>()) { frame_is_left_trivialised(seed) }
    #[test] fn s3_maps_coincide_at_l_equal_p(seed in any::<u64>()) { all_coincide_at_l_equal_p(seed) }
    #[test] fn s3_maps_have_the_same_step_length(seed in any::<u64>()) { same_step_length(seed) }
    #[test] fn s3_body_axes_differ_by_the_adjoint(seed in any::<u64>()) { body_axes_differ_by_the_adjoint(seed) }
    #[test] fn s3_transport_and_left_translation_agree_to_first_order(seed in any::<u64>()) {
        transport_and_left_translation_agree_to_first_order(seed)
    }
}

/// The same laws at fixed seeds, so a plain run always covers them.
#[test]
fn s3_lie_laws_fixed_seeds() {
    for seed in 0..64 {
        group_axioms(seed);
        frame_is_left_trivialised(seed);
        all_coincide_at_l_equal_p(seed);
        same_step_length(seed);
        body_axes_differ_by_the_adjoint(seed);
        transport_and_left_translation_agree_to_first_order(seed);
    }
}

/// A worked example: for L ≠ P (and c not along the axis of L⁻¹P) the three actions are
/// different points, with the body steps the derivation gives.
#[test]
fn s3_maps_differ_when_l_is_not_p() {
    let m = Sphere3;
    let p = UnitQuat::identity();
    let l = UnitQuat::from_axis_angle([0.0, 0.0, 1.0], 1.0).unwrap(); // L⁻¹P: 1 rad about −z
    let c = [0.4, 0.0, 0.0];
    let [tr, left, right] = maps(&Case { p, l, c: Vector3::from(c) });
    // L⁻¹P = (cos 0.5, 0, 0, −sin 0.5), d(P, L) = 0.5: the body steps are c (left), c turned by
    // 0.5 rad about −z (transport, h = (L⁻¹P)^{1/2}) and by 1 rad about −z (right).
    let turn = |a: f64| Vector3::new(0.4 * a.cos(), -0.4 * a.sin(), 0.0);
    assert!((body_step(&l, &tr) - turn(0.5)).amax() < 1e-12);
    assert!((body_step(&l, &left) - turn(0.0)).amax() < 1e-12);
    assert!((body_step(&l, &right) - turn(1.0)).amax() < 1e-12);
    assert!(m.dist(&tr, &left) > 0.1 && m.dist(&tr, &right) > 0.1);
}

/// Bad coordinates are typed errors.
#[test]
fn lie_maps_reject_bad_coordinates() {
    use grl_manifold::ManifoldError;
    let m = Sphere3;
    let e = m.identity();
    let len = Err(ManifoldError::DimensionMismatch { what: "S^3 group coordinates", expected: 3, got: 2 });
    assert_eq!(m.left_translated_exp(&e, &[0.1, 0.2]), len);
    assert_eq!(m.right_translated_exp(&e, &e, &[0.1, 0.2]), len);
    let nan = Err(ManifoldError::NonFinite { what: "S^3 group coordinates" });
    assert_eq!(m.left_translated_exp(&e, &[0.1, f64::NAN, 0.0]), nan);
    assert_eq!(m.log_group(&e.antipode()), Err(ManifoldError::Antipodal));
}

/// Rⁿ is abelian with `Ad = id`: all three local maps are `L + c`.
#[test]
fn euclidean_maps_all_give_l_plus_c() {
    let m = Euclidean::new(3);
    let p = DVector::from_column_slice(&[1.0, -2.0, 0.5]);
    let l = DVector::from_column_slice(&[0.3, 0.1, -4.0]);
    let c = [0.25, -0.5, 2.0];
    let want = &l + DVector::from_column_slice(&c);
    assert_eq!(m.exp_transported_coords(&p, &l, &c).unwrap(), want);
    assert_eq!(m.left_translated_exp(&l, &c).unwrap(), want);
    assert_eq!(m.right_translated_exp(&p, &l, &c).unwrap(), want);
    assert_eq!(m.log_group(&m.compose(&p, &m.inverse(&p))).unwrap(), DVector::zeros(3));
}

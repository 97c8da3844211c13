//! The parameterizations: G-RL against closed forms computed here independently, the moving
//! local base, and the baselines' validity on extreme inputs.

use grl_manifold::vectorize::inverse_mandel;
use grl_manifold::{Component, ComponentPoint, Euclidean, Manifold, Product, Spd, SpdMatrix, Sphere3, UnitQuat};
use grl_server::parameterization::{ActionMap, ComponentParam, LocalBase, MappingError};
use nalgebra::{DMatrix, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn quat(p: &ComponentPoint) -> UnitQuat {
    match p {
        ComponentPoint::Quat(q) => *q,
        other => panic!("expected a quaternion, got {other:?}"),
    }
}

fn spd(p: &ComponentPoint) -> &SpdMatrix {
    match p {
        ComponentPoint::Spd(s) => s,
        other => panic!("expected an SPD matrix, got {other:?}"),
    }
}

/// Matrix exponential by its Taylor series with scaling and squaring — independent of the
/// eigendecomposition the library uses.
fn expm_series(a: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    let s = (a.norm().log2().ceil().max(0.0)) as i32 + 1;
    let b = a / 2f64.powi(s);
    let mut term = DMatrix::identity(n, n);
    let mut sum = DMatrix::identity(n, n);
    for k in 1..30 {
        term = &term * &b / k as f64;
        sum += &term;
    }
    for _ in 0..s {
        sum = &sum * &sum;
    }
    sum
}

/// Symmetric square root by Denman–Beavers iteration (independent of eigen).
fn sqrtm_db(a: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    let (mut y, mut z) = (a.clone(), DMatrix::identity(n, n));
    for _ in 0..60 {
        let yi = y.clone().try_inverse().unwrap();
        let zi = z.clone().try_inverse().unwrap();
        y = (&y + zi) * 0.5;
        z = (&z + yi) * 0.5;
    }
    y
}

fn s3_map(local: LocalBase, base: UnitQuat) -> ActionMap {
    ActionMap::new(
        Product::new(vec![Component::Sphere3(Sphere3)]),
        vec![ComponentParam::Grl { base: ComponentPoint::Quat(base), local }],
    )
    .unwrap()
}

fn spd3_map(param: ComponentParam) -> ActionMap {
    ActionMap::new(Product::new(vec![Component::Spd(Spd::new(3))]), vec![param]).unwrap()
}

#[test]
fn grl_fixed_sphere_is_exp_at_p_in_closed_form() {
    // With L = P, a = Exp_P(a_P). With the basis P ⊗ (i, j, k): a = P ⊗ (cos‖c‖, ĉ sin‖c‖).
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..100 {
        let p = Sphere3.random_point(&mut rng);
        let map = s3_map(LocalBase::Fixed, p);
        let c: [f64; 3] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        let r =
            UnitQuat::new_unchecked(Vector4::new(n.cos(), c[0] / n * n.sin(), c[1] / n * n.sin(), c[2] / n * n.sin()));
        let want = p.mul(&r).to_hemisphere_of(&p);
        let mut bases = map.start_episode();
        for _ in 0..3 {
            // Fixed local base: repeated steps give the same action.
            let a = quat(&map.map(&c, &mut bases, None).unwrap()[0]);
            assert!((a.as_vector() - want.as_vector()).amax() < 1e-12, "{a:?} vs {want:?}");
        }
    }
}

#[test]
fn grl_fixed_spd_is_exp_at_p_in_closed_form() {
    // a = P^{1/2} expm(mandel⁻¹(x)) P^{1/2}, evaluated with Denman–Beavers and a Taylor series.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for _ in 0..30 {
        let p = Spd::new(3).random_point(&mut rng);
        let map = spd3_map(ComponentParam::Grl { base: ComponentPoint::Spd(p.clone()), local: LocalBase::Fixed });
        let x: Vec<f64> = (0..6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ps = sqrtm_db(p.matrix());
        let want = &ps * expm_series(&inverse_mandel(&x, 3).unwrap()) * &ps;
        let a = map.map(&x, &mut map.start_episode(), None).unwrap();
        let err = (spd(&a[0]).matrix() - &want).amax() / want.amax();
        assert!(err < 1e-9, "relative error {err:e}");
    }
}

#[test]
fn grl_previous_action_walks_the_geodesic() {
    // L_{t+1} = a_t: with a constant output v the transported action is the geodesic velocity,
    // so a_t = Exp_P((t+1) v) — the local base moves and the action moves with it.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..20 {
        let p = Sphere3.random_point(&mut rng);
        let map = s3_map(LocalBase::PreviousAction { initial: None }, p);
        let c = [0.05, -0.1, 0.07];
        let v = Sphere3.from_coords(&p, &c).unwrap();
        let mut bases = map.start_episode();
        for t in 0..8 {
            let a = quat(&map.map(&c, &mut bases, None).unwrap()[0]);
            let want = Sphere3.exp(&p, &(v * (t + 1) as f64)).unwrap();
            assert!(a.antipodal_dist(&want) < 1e-10, "t = {t}");
            assert_eq!(quat(bases.get(0).unwrap()), a, "L must follow the action");
        }
    }
    let s = Spd::new(3);
    for _ in 0..10 {
        let p = s.random_point(&mut rng);
        let map = spd3_map(ComponentParam::Grl {
            base: ComponentPoint::Spd(p.clone()),
            local: LocalBase::PreviousAction { initial: None },
        });
        let x = [0.1, -0.05, 0.08, 0.03, -0.02, 0.04];
        let v = s.from_coords(&p, &x).unwrap();
        let mut bases = map.start_episode();
        for t in 0..6 {
            let a = map.map(&x, &mut bases, None).unwrap();
            let want = s.exp(&p, &(&v * (t + 1) as f64)).unwrap();
            assert!(s.dist(spd(&a[0]), &want) < 1e-9, "t = {t}");
        }
    }
}

#[test]
fn grl_previous_action_differs_from_fixed_and_uses_initial_base() {
    let p = UnitQuat::identity();
    let l0 = UnitQuat::from_axis_angle([0.0, 1.0, 0.0], 1.0).unwrap();
    let moving = s3_map(LocalBase::PreviousAction { initial: Some(ComponentPoint::Quat(l0)) }, p);
    let c = [0.2, 0.0, 0.0];
    let a0 = quat(&moving.map(&c, &mut moving.start_episode(), None).unwrap()[0]);
    // a0 = Exp_{L0}(Γ_{P→L0} v): at distance ‖v‖ from L0, not from P.
    assert!((Sphere3.dist(&l0, &a0) - 0.2).abs() < 1e-12);
    let fixed = s3_map(LocalBase::Fixed, p);
    let f0 = quat(&fixed.map(&c, &mut fixed.start_episode(), None).unwrap()[0]);
    assert!((Sphere3.dist(&p, &f0) - 0.2).abs() < 1e-12);
    assert!(a0.antipodal_dist(&f0) > 0.1);
}

#[test]
fn grl_state_local_base_reads_the_state() {
    let p = UnitQuat::identity();
    let map = s3_map(LocalBase::State { state_index: 1 }, p);
    let s = UnitQuat::from_axis_angle([1.0, 0.0, 0.0], 0.7).unwrap();
    let state = vec![ComponentPoint::Vector(nalgebra::DVector::zeros(2)), ComponentPoint::Quat(s)];
    let a = quat(&map.map(&[0.0, 0.0, 0.0], &mut map.start_episode(), Some(&state)).unwrap()[0]);
    assert!(a.antipodal_dist(&s) < 1e-12, "a zero output must return the state's orientation");
    let err = map.map(&[0.0; 3], &mut map.start_episode(), None).unwrap_err();
    assert!(matches!(err, MappingError::MissingState { state_index: 1, .. }), "{err}");
    let wrong = vec![ComponentPoint::Quat(s)];
    assert!(matches!(
        map.map(&[0.0; 3], &mut map.start_episode(), Some(&wrong)),
        Err(MappingError::MissingState { .. })
    ));
}

#[test]
fn grl_inverse_recovers_the_learner_values() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let p = Sphere3.random_point(&mut rng);
    let l0 = Sphere3.random_point(&mut rng).to_hemisphere_of(&p);
    let map = s3_map(LocalBase::PreviousAction { initial: Some(ComponentPoint::Quat(l0)) }, p);
    let c = [0.3, -0.2, 0.1];
    let a = map.map(&c, &mut map.start_episode(), None).unwrap();
    let back = map.grl_coords_of(0, &ComponentPoint::Quat(l0), &a[0]).unwrap().unwrap();
    assert!((back - nalgebra::DVector::from_row_slice(&c)).amax() < 1e-10);
}

fn baselines() -> Vec<(&'static str, ActionMap)> {
    let q = Product::new(vec![Component::Sphere3(Sphere3)]);
    let s = || Product::new(vec![Component::Spd(Spd::new(3))]);
    let base = SpdMatrix::try_from_row_major(3, &[2.0, 0.3, 0.0, 0.3, 1.0, 0.1, 0.0, 0.1, 0.5]).unwrap();
    vec![
        ("gpp", ActionMap::new(q, vec![ComponentParam::Gpp { base: UnitQuat::identity() }]).unwrap()),
        ("cholesky", ActionMap::new(s(), vec![ComponentParam::Cholesky { base: base.clone(), floor: 1e-6 }]).unwrap()),
        ("mandel", ActionMap::new(s(), vec![ComponentParam::Mandel { base, floor: 1e-6 }]).unwrap()),
    ]
}

#[test]
fn baselines_return_the_base_for_zero_output() {
    for (name, map) in baselines() {
        let zero = vec![0.0; map.input_dim()];
        let a = map.map(&zero, &mut map.start_episode(), None).unwrap();
        let dist = match &a[0] {
            ComponentPoint::Quat(q) => q.antipodal_dist(&UnitQuat::identity()),
            ComponentPoint::Spd(m) => {
                let base = SpdMatrix::try_from_row_major(3, &[2.0, 0.3, 0.0, 0.3, 1.0, 0.1, 0.0, 0.1, 0.5]).unwrap();
                Spd::new(3).dist(m, &base)
            }
            other => panic!("{other:?}"),
        };
        // Cholesky adds floor·I, so allow that much.
        assert!(dist < 1e-5, "{name}: zero output is {dist} away from the base");
    }
}

#[test]
fn baselines_stay_valid_on_extreme_inputs() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (name, map) in baselines() {
        let n = map.input_dim();
        let m = map.space();
        let mut inputs: Vec<Vec<f64>> =
            vec![vec![0.0; n], vec![1e6; n], vec![-1e6; n], vec![1e100; n], vec![1e-300; n]];
        // The GPP zero crossing: x = −P exactly.
        if name == "gpp" {
            inputs.push(vec![-1.0, 0.0, 0.0, 0.0]);
        }
        for _ in 0..200 {
            let scale = 10f64.powf(rng.random_range(-3.0..3.0));
            inputs.push((0..n).map(|_| scale * rng.random_range(-1.0..1.0)).collect());
        }
        for x in inputs {
            let a = map.map(&x, &mut map.start_episode(), None).unwrap_or_else(|e| panic!("{name} {x:?}: {e}"));
            m.validate_point(&a).unwrap_or_else(|e| panic!("{name} {x:?}: invalid action {e}"));
            if let ComponentPoint::Quat(q) = &a[0] {
                assert!(q.w() >= 0.0, "{name}: quaternion not on the base hemisphere");
            }
        }
        let mut nan = vec![0.0; n];
        nan[1] = f64::NAN;
        assert_eq!(map.map(&nan, &mut map.start_episode(), None), Err(MappingError::NonFinite { index: 1 }), "{name}");
        let mut inf = vec![0.0; n];
        inf[0] = f64::INFINITY;
        assert_eq!(map.map(&inf, &mut map.start_episode(), None), Err(MappingError::NonFinite { index: 0 }), "{name}");
        assert_eq!(
            map.map(&vec![0.0; n + 1], &mut map.start_episode(), None),
            Err(MappingError::InputLength { expected: n, got: n + 1 })
        );
    }
}

#[test]
fn grl_extreme_inputs_are_valid_or_typed_errors() {
    let s3 = s3_map(LocalBase::PreviousAction { initial: None }, UnitQuat::identity());
    for x in [[1e6, 0.0, 0.0], [1e100, -1e100, 3.0], [0.0; 3]] {
        let a = s3.map(&x, &mut s3.start_episode(), None).unwrap();
        Sphere3.validate_point(&quat(&a[0])).unwrap();
    }
    let spd = spd3_map(ComponentParam::Grl {
        base: ComponentPoint::Spd(SpdMatrix::identity(3)),
        local: LocalBase::PreviousAction { initial: None },
    });
    let mut bases = spd.start_episode();
    let before = bases.clone();
    let err = spd.map(&[1e3, 0.0, 0.0, 0.0, 0.0, 0.0], &mut bases, None).unwrap_err();
    assert!(matches!(err, MappingError::Manifold { component: 0, .. }), "{err}");
    assert_eq!(bases, before, "a failed mapping must not move the local base");
}

#[test]
fn invalid_configurations_are_rejected() {
    let q = Product::new(vec![Component::Sphere3(Sphere3)]);
    let s = Product::new(vec![Component::Spd(Spd::new(2))]);
    let r = Product::new(vec![Component::Euclidean(Euclidean::new(2))]);
    let cases = vec![
        (s.clone(), ComponentParam::Gpp { base: UnitQuat::identity() }),
        (q.clone(), ComponentParam::Cholesky { base: SpdMatrix::identity(2), floor: 1e-6 }),
        (q.clone(), ComponentParam::Passthrough),
        (r.clone(), ComponentParam::Gpp { base: UnitQuat::identity() }),
        (s.clone(), ComponentParam::Mandel { base: SpdMatrix::identity(3), floor: 1e-6 }),
        (s.clone(), ComponentParam::Mandel { base: SpdMatrix::identity(2), floor: 0.0 }),
        (s.clone(), ComponentParam::Grl { base: ComponentPoint::Quat(UnitQuat::identity()), local: LocalBase::Fixed }),
        (s, ComponentParam::Grl { base: ComponentPoint::Spd(SpdMatrix::identity(3)), local: LocalBase::Fixed }),
    ];
    for (space, param) in cases {
        let err = ActionMap::new(space, vec![param.clone()]).unwrap_err();
        assert!(matches!(err, MappingError::InvalidConfig { component: 0, .. }), "{param:?}: {err}");
    }
    assert!(ActionMap::new(q, vec![]).is_err());
}

#[test]
fn product_actions_concatenate_in_component_order() {
    let space = Product::new(vec![
        Component::Sphere3(Sphere3),
        Component::Spd(Spd::new(3)),
        Component::Euclidean(Euclidean::new(2)),
    ]);
    let map = ActionMap::grl(space.clone(), LocalBase::Fixed).unwrap();
    assert_eq!(map.input_dim(), 3 + 6 + 2);
    let x = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, -7.0];
    let a = map.map(&x, &mut map.start_episode(), None).unwrap();
    space.validate_point(&a).unwrap();
    assert!((Sphere3.dist(&UnitQuat::identity(), &quat(&a[0])) - (0.14f64).sqrt()).abs() < 1e-12);
    assert!(Spd::new(3).dist(spd(&a[1]), &SpdMatrix::identity(3)) < 1e-12);
    assert_eq!(a[2], ComponentPoint::Vector(nalgebra::DVector::from_row_slice(&[5.0, -7.0])));
}

//! Linear policies and their feature maps.

use grl_manifold::{Component, ComponentPoint, Euclidean, Manifold, Product, Sphere3, UnitQuat};
use grl_server::policy::{Features, LinearPolicy, Observation, PolicyError, StateEncoder};
use nalgebra::DVector;

#[test]
fn one_hot_policy_is_a_table_of_rows() {
    let p = LinearPolicy::new(Features::OneHot { n: 3 }, 2).unwrap();
    assert_eq!(p.n_params(), 6);
    let theta = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    for k in 0..3 {
        let a = p.act(&theta, &Observation { step: k, horizon: 3, ..Default::default() }).unwrap();
        assert_eq!(a.as_slice(), &theta[2 * k..2 * k + 2], "row {k}");
    }
    // An explicit discrete index wins over the step.
    let a = p.act(&theta, &Observation { step: 0, discrete: Some(2), ..Default::default() }).unwrap();
    assert_eq!(a.as_slice(), &[5.0, 6.0]);
    assert!(matches!(
        p.act(&theta, &Observation { step: 3, ..Default::default() }),
        Err(PolicyError::BadObservation(_))
    ));
    assert_eq!(p.act(&theta[..5], &Observation::default()), Err(PolicyError::ParamLength { expected: 6, got: 5 }));
}

#[test]
fn rbf_time_features_are_normalised_and_peak_at_their_centres() {
    let f = Features::RbfTime { n: 5, width: 0.1 };
    let horizon = 101;
    for step in 0..horizon {
        let phi = f.eval(&Observation { step, horizon, ..Default::default() }).unwrap();
        assert!((phi.sum() - 1.0).abs() < 1e-12);
        assert!(phi.iter().all(|&x| x >= 0.0));
    }
    // Step 50 of 101 is phase 0.5, the centre of basis 2.
    let phi = f.eval(&Observation { step: 50, horizon, ..Default::default() }).unwrap();
    assert_eq!(phi.imax(), 2);
    // Symmetric about the middle.
    let a = f.eval(&Observation { step: 10, horizon, ..Default::default() }).unwrap();
    let b = f.eval(&Observation { step: 90, horizon, ..Default::default() }).unwrap();
    for i in 0..5 {
        assert!((a[i] - b[4 - i]).abs() < 1e-12);
    }
    // A linear policy on RBFs interpolates: equal rows give that row everywhere.
    let p = LinearPolicy::new(f, 3).unwrap();
    let theta: Vec<f64> = (0..5).flat_map(|_| [0.1, -0.2, 0.3]).collect();
    let out = p.act(&theta, &Observation { step: 33, horizon, ..Default::default() }).unwrap();
    assert!((out - DVector::from_row_slice(&[0.1, -0.2, 0.3])).amax() < 1e-12);
    assert!(matches!(
        p.act(&theta, &Observation { step: 101, horizon, ..Default::default() }),
        Err(PolicyError::BadObservation(_))
    ));
    assert!(LinearPolicy::new(Features::RbfTime { n: 3, width: 0.0 }, 1).is_err());
    assert!(LinearPolicy::new(Features::RbfTime { n: 3, width: f64::NAN }, 1).is_err());
}

#[test]
fn state_features_are_log_coordinates_plus_bias() {
    let space = Product::new(vec![Component::Sphere3(Sphere3), Component::Euclidean(Euclidean::new(2))]);
    let base = vec![ComponentPoint::Quat(UnitQuat::identity()), ComponentPoint::Vector(DVector::zeros(2))];
    let enc = StateEncoder::new(space.clone(), base.clone()).unwrap();
    assert_eq!(enc.dim(), 5);
    // A rotation of 0.6 rad about y is the quaternion (cos 0.3, 0, sin 0.3, 0): log coords (0, 0.3, 0).
    let q = UnitQuat::from_axis_angle([0.0, 1.0, 0.0], 0.6).unwrap();
    let state = vec![ComponentPoint::Quat(q), ComponentPoint::Vector(DVector::from_row_slice(&[2.0, -1.0]))];
    let c = enc.encode(&state).unwrap();
    assert!((c.clone() - DVector::from_row_slice(&[0.0, 0.3, 0.0, 2.0, -1.0])).amax() < 1e-12, "{c}");
    // Round trip through exp.
    let back = space.exp(&base, &space.from_coords(&base, c.as_slice()).unwrap()).unwrap();
    assert!(space.dist(&back, &state) < 1e-12);

    let p = LinearPolicy::new(Features::State { dim: 5 }, 1).unwrap();
    let theta = [1.0, 1.0, 1.0, 1.0, 1.0, 10.0];
    let a = p.act(&theta, &Observation { state_coords: Some(c.as_slice()), ..Default::default() }).unwrap();
    assert!((a[0] - (0.3 + 2.0 - 1.0 + 10.0)).abs() < 1e-12);
    assert!(matches!(p.act(&theta, &Observation::default()), Err(PolicyError::BadObservation(_))));
    let nan = [f64::NAN; 5];
    assert!(matches!(
        p.act(&theta, &Observation { state_coords: Some(&nan), ..Default::default() }),
        Err(PolicyError::BadObservation(_))
    ));
    let wrong = vec![ComponentPoint::Quat(q)];
    assert!(enc.encode(&wrong).is_err());
}

#[test]
fn state_rbf_time_features_concatenate_the_time_basis_and_the_state() {
    let (n, width, dim, horizon) = (4, 0.15, 3, 21);
    let f = Features::StateRbfTime { n, width, dim };
    assert_eq!(f.dim(), n + dim);
    let x = [0.2, -0.5, 0.05];
    for step in [0, 7, 20] {
        let phi = f.eval(&Observation { step, horizon, state_coords: Some(&x), ..Default::default() }).unwrap();
        // Direct formula: ψᵢ = exp(−(s − i/(n−1))² / (2 w²)), s = t/(T−1), φ = [ψ/Σψ, x].
        let s = step as f64 / (horizon - 1) as f64;
        let psi: Vec<f64> =
            (0..n).map(|i| (-(s - i as f64 / (n - 1) as f64).powi(2) / (2.0 * width * width)).exp()).collect();
        let sum: f64 = psi.iter().sum();
        for i in 0..n {
            assert!((phi[i] - psi[i] / sum).abs() < 1e-15, "step {step}, basis {i}");
        }
        assert_eq!(&phi.as_slice()[n..], &x, "the state coordinates follow the time basis unchanged");
    }
    // The state is required, of the right length and finite; the step must lie in the horizon.
    let obs = |state_coords| Observation { step: 3, horizon, state_coords, ..Default::default() };
    assert!(matches!(f.eval(&obs(None)), Err(PolicyError::BadObservation(_))));
    assert!(matches!(f.eval(&obs(Some(&[0.0; 2]))), Err(PolicyError::BadObservation(_))));
    assert!(matches!(f.eval(&obs(Some(&[f64::INFINITY, 0.0, 0.0]))), Err(PolicyError::BadObservation(_))));
    assert!(matches!(
        f.eval(&Observation { step: 21, horizon, state_coords: Some(&x), ..Default::default() }),
        Err(PolicyError::BadObservation(_))
    ));
    assert!(LinearPolicy::new(Features::StateRbfTime { n: 0, width, dim }, 1).is_err());
    assert!(LinearPolicy::new(Features::StateRbfTime { n, width: -1.0, dim }, 1).is_err());
}

#[test]
fn a_state_feedback_policy_with_zero_gains_is_the_open_loop_policy() {
    let (n, width, dim, out, horizon) = (5, 0.1, 6, 6, 50);
    let open = LinearPolicy::new(Features::RbfTime { n, width }, out).unwrap();
    let closed = LinearPolicy::new(Features::StateRbfTime { n, width, dim }, out).unwrap();
    assert_eq!(closed.n_params(), open.n_params() + dim * out);
    // θ feature-major: the time rows first (the same B as the open-loop policy), then K = 0.
    let b: Vec<f64> = (0..n * out).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect();
    let mut theta = b.clone();
    theta.extend(std::iter::repeat_n(0.0, dim * out));
    for step in 0..horizon {
        let x: Vec<f64> = (0..dim).map(|j| (step * (j + 1)) as f64 * 0.01 - 0.2).collect();
        let a = open.act(&b, &Observation { step, horizon, ..Default::default() }).unwrap();
        let c =
            closed.act(&theta, &Observation { step, horizon, state_coords: Some(&x), ..Default::default() }).unwrap();
        assert_eq!(a, c, "step {step}: K = 0 ignores the state");
    }
    // A gain K = −I on top of B = 0 outputs −x (the feedback term alone).
    let mut theta = vec![0.0; n * out];
    for j in 0..dim {
        theta.extend((0..out).map(|k| if k == j { -1.0 } else { 0.0 }));
    }
    let x = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let a =
        closed.act(&theta, &Observation { step: 9, horizon, state_coords: Some(&x), ..Default::default() }).unwrap();
    assert!((a + DVector::from_row_slice(&x)).amax() < 1e-15);
}

//! The ball on the plate: rolling from rest against `s = ½ k g sin θ t²`, the rolling-resistance
//! threshold, the rim (containment, restitution, energy), the hole, substep independence and
//! every refused input.

use grl_robot_bridge::plate::{Ball, BallState, Plate, PlateConfig, PlateError, inplane_gravity};
use nalgebra::{Matrix3, Vector2, Vector3};
use proptest::prelude::*;

/// The home orientation, tool z down: `Rx(180°)`.
fn home() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
}

/// `R = I + sin θ K + (1 − cos θ) K²` for the unit axis u (K = [u]ₓ).
fn rodrigues(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let u = axis.normalize();
    let k = Matrix3::new(0.0, -u[2], u[1], u[2], 0.0, -u[0], -u[1], u[0], 0.0);
    Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos())
}

/// Home, then tilted by `angle` about the tool's own axis `axis` (in the plate plane).
fn tilted(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    home() * rodrigues(axis, angle)
}

/// No rolling resistance, no capture: free rolling.
fn free(ball: Ball) -> PlateConfig {
    PlateConfig { rolling_resistance: 0.0, capture_speed_m_s: 0.0, ball, ..PlateConfig::default() }
}

fn kinetic(s: &BallState) -> f64 {
    0.5 * s.velocity_m_s.norm_squared()
}

#[test]
fn inplane_gravity_at_home_tilts_and_any_rotation() {
    let g = 9.81;
    let (gi, c) = inplane_gravity(&home(), g);
    assert_eq!(gi, Vector2::zeros());
    assert_eq!(c, 1.0);
    // Tilt θ about the tool x axis: gravity, straight along +z_tool at home, gets the in-plane
    // component g sin θ along z × x = +y.
    let th = 0.3;
    let (gi, c) = inplane_gravity(&tilted(Vector3::x(), th), g);
    assert!((gi - Vector2::new(0.0, g * th.sin())).norm() < 1e-14, "{gi}");
    assert!((c - th.cos()).abs() < 1e-15);
    // About y: along z × y = −x.
    let (gi, _) = inplane_gravity(&tilted(Vector3::y(), th), g);
    assert!((gi - Vector2::new(-g * th.sin(), 0.0)).norm() < 1e-14, "{gi}");
    // Upright tool (R = I): the plate is level too, upside down.
    let (gi, c) = inplane_gravity(&Matrix3::identity(), g);
    assert_eq!((gi, c), (Vector2::zeros(), -1.0));
    // Any rotation: |g_inplane|² + (g cos θ)² = g².
    for (axis, angle) in [(Vector3::new(1.0, 2.0, 3.0), 0.7), (Vector3::new(-1.0, 0.0, 0.5), 2.9)] {
        let (gi, c) = inplane_gravity(&rodrigues(axis, angle), g);
        assert!((gi.norm_squared() + (g * c).powi(2) - g * g).abs() < 1e-12);
    }
}

#[test]
fn inertia_factors() {
    assert_eq!(Ball::Solid.inertia_factor(), 5.0 / 7.0);
    assert_eq!(Ball::Shell.inertia_factor(), 3.0 / 5.0);
    // k = 1 / (1 + I/(m r²)) with I/(m r²) = 2/5 and 2/3.
    assert!((Ball::Solid.inertia_factor() - 1.0 / (1.0 + 0.4)).abs() < 1e-15);
    assert!((Ball::Shell.inertia_factor() - 1.0 / (1.0 + 2.0 / 3.0)).abs() < 1e-15);
    assert_eq!(PlateConfig::default().ball, Ball::Shell);
}

#[test]
fn a_ball_from_rest_follows_the_closed_form_downhill() {
    let g = 9.81;
    for ball in [Ball::Solid, Ball::Shell] {
        let k = ball.inertia_factor();
        for (axis, angle) in [(Vector3::x(), 0.1), (Vector3::x(), -0.07), (Vector3::y(), 0.08), (Vector3::y(), -0.1)] {
            // Downhill, independently: the tilt about in-plane axis u by θ turns the plate
            // normal towards sign(θ) · (z × u).
            let d3 = Vector3::z().cross(&axis) * f64::signum(angle);
            let dir = Vector2::new(d3[0], d3[1]);
            let start = -dir * 0.08;
            let mut plate = Plate::new(free(ball), start).unwrap();
            let r = tilted(axis, angle);
            for i in 1..=10 {
                // Steps of 0.05 s, not a multiple of anything in particular of the substep.
                plate.step(&r, 0.05).unwrap();
                let t = 0.05 * f64::from(i);
                let s = 0.5 * k * g * angle.abs().sin() * t * t;
                let moved = plate.state().position_m - start;
                assert!((moved - dir * s).norm() <= 1e-6 * s, "{ball:?} {axis:?} {angle} t={t}: {moved} vs {s}");
                let v = k * g * angle.abs().sin() * t;
                assert!((plate.state().velocity_m_s - dir * v).norm() <= 1e-6 * v);
                assert!(plate.state().position_m.norm() < plate.rim_limit_m(), "still before the rim");
            }
        }
    }
}

#[test]
fn solid_and_shell_distances_are_in_the_ratio_of_their_factors() {
    let r = tilted(Vector3::new(1.0, 1.0, 0.0), 0.05);
    let run = |ball| {
        // Downhill is (−1, 1)/√2: start on the other side.
        let mut p = Plate::new(free(ball), Vector2::new(0.05, -0.05)).unwrap();
        p.step(&r, 0.4).unwrap();
        assert!(p.state().position_m.norm() < p.rim_limit_m());
        (p.state().position_m - Vector2::new(0.05, -0.05)).norm()
    };
    let ratio = run(Ball::Solid) / run(Ball::Shell);
    assert!((ratio - (5.0 / 7.0) / (3.0 / 5.0)).abs() < 1e-9, "{ratio}");
}

#[test]
fn a_level_plate_leaves_the_ball_where_it_is() {
    let start = Vector2::new(0.03, -0.04);
    // Home, home turned about the tool z (the plate spins in its plane), and the base yawed.
    for r in [home(), home() * rodrigues(Vector3::z(), 1.1), rodrigues(Vector3::z(), -0.6) * home()] {
        for cfg in [free(Ball::Shell), PlateConfig::default()] {
            let mut plate = Plate::new(cfg, start).unwrap();
            plate.step(&r, 10.0).unwrap();
            assert!((plate.state().position_m - start).norm() < 1e-15);
            assert!(plate.state().velocity_m_s.norm() < 1e-15);
        }
    }
}

#[test]
fn rolling_resistance_holds_a_ball_below_the_threshold_and_slows_it_above() {
    let cfg = PlateConfig { capture_speed_m_s: 0.0, ..PlateConfig::default() };
    let (k, c_rr, g) = (cfg.ball.inertia_factor(), cfg.rolling_resistance, cfg.gravity_m_s2);
    // At rest while k sin θ ≤ c_rr cos θ: tan θ* = c_rr / k.
    let threshold = (c_rr / k).atan();
    let start = Vector2::new(0.0, -0.06);
    let mut plate = Plate::new(cfg.clone(), start).unwrap();
    let below = tilted(Vector3::x(), 0.9 * threshold);
    for _ in 0..100 {
        plate.step(&below, 0.05).unwrap();
        assert_eq!(plate.state().position_m, start, "no jitter");
        assert_eq!(plate.state().velocity_m_s, Vector2::zeros());
    }
    // Above: rolls downhill (+y) with a = g (k sin θ − c_rr cos θ).
    let th = 1.5 * threshold;
    let mut plate = Plate::new(cfg.clone(), start).unwrap();
    plate.step(&tilted(Vector3::x(), th), 1.0).unwrap();
    let s = 0.5 * g * (k * th.sin() - c_rr * th.cos());
    let moved = plate.state().position_m - start;
    assert!((moved - Vector2::new(0.0, s)).norm() <= 1e-6 * s, "{moved} vs {s}");
    // Then levelled: it decelerates at c_rr g and stops after v / (c_rr g), then stays.
    let v = plate.state().velocity_m_s.norm();
    let at = plate.state().position_m;
    plate.step(&home(), v / (c_rr * g) + 0.01).unwrap();
    assert_eq!(plate.state().velocity_m_s, Vector2::zeros());
    let coast = (plate.state().position_m - at).norm();
    let want = v * v / (2.0 * c_rr * g);
    assert!((coast - want).abs() < 1e-3 * want, "{coast} vs {want}");
    let stopped = plate.state().position_m;
    plate.step(&home(), 5.0).unwrap();
    assert_eq!(plate.state().position_m, stopped);
}

#[test]
fn a_radial_bounce_keeps_e_squared_of_the_energy() {
    // Roll along +y from the centre, then level the plate: the motion stays on the y axis and
    // every rim bounce multiplies the kinetic energy by e².
    let cfg = free(Ball::Shell);
    let e = cfg.restitution;
    let mut plate = Plate::new(cfg, Vector2::zeros()).unwrap();
    plate.step(&tilted(Vector3::x(), 0.1), 0.2).unwrap();
    let mut ke = kinetic(plate.state());
    let mut bounces = 0;
    for _ in 0..1000 {
        plate.step(&home(), 0.01).unwrap();
        let now = kinetic(plate.state());
        assert_eq!(plate.state().position_m[0], 0.0);
        if now < ke * (1.0 - 1e-9) {
            assert!((now / ke - e * e).abs() < 1e-9, "{}", now / ke);
            bounces += 1;
        } else {
            assert!((now - ke).abs() <= 1e-12 * ke, "free flight keeps the energy");
        }
        assert!(plate.state().position_m.norm() <= plate.rim_limit_m() * (1.0 + 1e-12));
        ke = now;
    }
    assert!(bounces >= 3, "{bounces} bounces");
}

#[test]
fn on_a_level_plate_the_energy_never_increases_across_bounces() {
    for (restitution, rolling_resistance) in [(1.0, 0.0), (0.89, 0.0), (0.5, 0.01), (0.0, 0.0)] {
        let cfg = PlateConfig { restitution, rolling_resistance, capture_speed_m_s: 0.0, ..PlateConfig::default() };
        let mut plate = Plate::new(cfg, Vector2::new(0.02, -0.01)).unwrap();
        // Set it moving obliquely, so it bounces off the rim at varying angles.
        plate.step(&tilted(Vector3::new(1.0, 0.4, 0.0), 0.2), 0.15).unwrap();
        let ke0 = kinetic(plate.state());
        assert!(ke0 > 1e-3);
        let mut ke = ke0;
        let mut reversals = 0;
        let mut radial_before = plate.state().position_m.dot(&plate.state().velocity_m_s);
        for _ in 0..2000 {
            plate.step(&home(), 0.005).unwrap();
            let now = kinetic(plate.state());
            assert!(now <= ke * (1.0 + 1e-12), "e = {restitution}: {ke} → {now}");
            ke = now;
            let radial = plate.state().position_m.dot(&plate.state().velocity_m_s);
            if radial_before > 0.0 && radial < 0.0 {
                reversals += 1;
            }
            radial_before = radial;
        }
        if restitution > 0.0 {
            assert!(
                reversals >= if rolling_resistance == 0.0 { 3 } else { 1 },
                "e = {restitution}: {reversals} bounces"
            );
        }
        if restitution == 1.0 && rolling_resistance == 0.0 {
            assert!((ke - ke0).abs() < 1e-9 * ke0, "elastic: energy kept");
        } else {
            assert!(ke < 0.9 * ke0, "e = {restitution}: {ke} of {ke0}");
        }
    }
}

#[test]
fn a_slow_ball_is_captured_and_stays_while_a_fast_one_rolls_over() {
    let cfg = PlateConfig::default();
    let hole_r = cfg.hole_radius_m;
    // Slow: just above the rolling-resistance threshold, from 5 cm, towards the hole (−x).
    let mut plate = Plate::new(cfg.clone(), Vector2::new(0.05, 0.0)).unwrap();
    let gentle = tilted(Vector3::y(), 0.02);
    let mut captured_at = None;
    for i in 0..400 {
        plate.step(&gentle, 0.01).unwrap();
        if plate.state().in_hole {
            captured_at = Some(i);
            break;
        }
        assert!(plate.distance_to_hole_m() >= hole_r || plate.state().velocity_m_s.norm() >= cfg.capture_speed_m_s);
    }
    assert!(captured_at.is_some(), "not captured: {:?}", plate.state());
    assert_eq!(plate.state().position_m, Vector2::zeros());
    assert_eq!(plate.state().velocity_m_s, Vector2::zeros());
    assert_eq!(plate.distance_to_hole_m(), 0.0);
    // Tilting hard afterwards does not get it out.
    for axis in [Vector3::x(), Vector3::y(), Vector3::new(1.0, -1.0, 0.0)] {
        plate.step(&tilted(axis, 0.5), 1.0).unwrap();
        assert!(plate.state().in_hole);
        assert_eq!(plate.state().position_m, Vector2::zeros());
    }
    // Placing releases it.
    plate.place(Vector2::new(0.08, 0.0)).unwrap();
    assert!(!plate.state().in_hole);

    // Fast: a steep tilt from the far side; it crosses the hole at more than the capture speed.
    let mut plate = Plate::new(cfg.clone(), Vector2::new(-0.09, 0.0)).unwrap();
    let steep = tilted(Vector3::y(), -0.3);
    let mut fastest_near_hole: f64 = 0.0;
    while plate.state().position_m[0] < hole_r + 0.005 {
        plate.step(&steep, 0.002).unwrap();
        assert!(!plate.state().in_hole, "{:?}", plate.state());
        if plate.distance_to_hole_m() < hole_r {
            fastest_near_hole = fastest_near_hole.max(plate.state().velocity_m_s.norm());
        }
    }
    assert!(fastest_near_hole > cfg.capture_speed_m_s, "it did cross the hole, fast");
}

#[test]
fn splitting_a_step_does_not_change_the_result() {
    let r = tilted(Vector3::new(0.3, 1.0, 0.0), 0.25);
    let mut one = Plate::new(PlateConfig::default(), Vector2::new(0.05, 0.03)).unwrap();
    let mut ten = one.clone();
    let mut hundred = one.clone();
    // 2 s: rim contacts along the way.
    let mut touched = false;
    for _ in 0..20 {
        one.step(&r, 0.1).unwrap();
        for _ in 0..10 {
            ten.step(&r, 0.01).unwrap();
        }
        for _ in 0..100 {
            hundred.step(&r, 0.001).unwrap();
            touched |= hundred.state().position_m.norm() >= hundred.rim_limit_m() * (1.0 - 1e-12);
        }
        for other in [&ten, &hundred] {
            assert!((one.state().position_m - other.state().position_m).norm() < 1e-9);
            assert!((one.state().velocity_m_s - other.state().velocity_m_s).norm() < 1e-9);
        }
    }
    assert!(touched, "the run went through the rim");
    // Zero is a no-op.
    let before = one.state().clone();
    one.step(&r, 0.0).unwrap();
    assert_eq!(one.state(), &before);
}

/// Makes one field of a good configuration bad.
type Spoil = fn(&mut PlateConfig);

#[test]
fn every_bad_field_and_input_is_refused() {
    let good = PlateConfig::default();
    let start = Vector2::new(0.01, 0.0);
    let cases: Vec<(&str, Spoil)> = vec![
        ("plate_radius_m", |c| c.plate_radius_m = 0.0),
        ("plate_radius_m", |c| c.plate_radius_m = f64::NAN),
        ("ball_radius_m", |c| c.ball_radius_m = -0.01),
        ("ball_radius_m", |c| c.ball_radius_m = 0.2),
        ("ball_radius_m", |c| c.ball_radius_m = f64::INFINITY),
        ("rolling_resistance", |c| c.rolling_resistance = -0.1),
        ("rolling_resistance", |c| c.rolling_resistance = f64::NAN),
        ("restitution", |c| c.restitution = 1.01),
        ("restitution", |c| c.restitution = -0.1),
        ("restitution", |c| c.restitution = f64::NAN),
        ("hole_radius_m", |c| c.hole_radius_m = 0.0),
        ("hole_radius_m", |c| c.hole_radius_m = 0.2),
        ("capture_speed_m_s", |c| c.capture_speed_m_s = -1.0),
        ("capture_speed_m_s", |c| c.capture_speed_m_s = f64::NAN),
        ("hole_m", |c| c.hole_m = [0.1, 0.0]),
        ("hole_m", |c| c.hole_m = [f64::NAN, 0.0]),
        ("gravity_m_s2", |c| c.gravity_m_s2 = 0.0),
        ("gravity_m_s2", |c| c.gravity_m_s2 = f64::NAN),
        ("max_substep_s", |c| c.max_substep_s = 0.0),
        ("max_substep_s", |c| c.max_substep_s = f64::INFINITY),
    ];
    for (field, spoil) in &cases {
        let mut c = good.clone();
        spoil(&mut c);
        assert_eq!(Plate::new(c.clone(), start).err(), Some(PlateError::BadConfig(field)), "{c:?}");
        assert_eq!(c.validate(), Err(PlateError::BadConfig(field)));
    }
    // An offset hole inside the plate is fine.
    assert!(Plate::new(PlateConfig { hole_m: [0.05, -0.03], ..good.clone() }, start).is_ok());

    let mut plate = Plate::new(good.clone(), start).unwrap();
    assert_eq!(Plate::new(good.clone(), Vector2::new(f64::NAN, 0.0)).err(), Some(PlateError::NonFinite("position_m")));
    let limit = plate.rim_limit_m();
    assert!((limit - 0.0925).abs() < 1e-15);
    assert_eq!(
        Plate::new(good.clone(), Vector2::new(0.0, 0.1)).err(),
        Some(PlateError::OffPlate { radius_m: 0.1, limit_m: limit })
    );
    assert!(Plate::new(good.clone(), Vector2::new(0.0, limit)).is_ok(), "on the rim circle is on the plate");
    assert_eq!(plate.place(Vector2::new(0.0, f64::INFINITY)), Err(PlateError::NonFinite("position_m")));
    assert!(matches!(plate.place(Vector2::new(0.08, 0.08)), Err(PlateError::OffPlate { .. })));
    assert_eq!(plate.state().position_m, start, "refused placements change nothing");

    let mut bad_r = home();
    bad_r[(1, 2)] = f64::NAN;
    assert_eq!(plate.step(&bad_r, 0.01), Err(PlateError::NonFinite("tool_rotation")));
    assert!(matches!(plate.step(&home(), f64::NAN), Err(PlateError::BadStep(d)) if d.is_nan()));
    assert_eq!(plate.step(&home(), -0.01), Err(PlateError::BadStep(-0.01)));
    assert_eq!(plate.step(&home(), f64::INFINITY), Err(PlateError::BadStep(f64::INFINITY)));
    assert_eq!(plate.step(&home(), 1e6), Err(PlateError::BadStep(1e6)), "10⁹ substeps");
    assert_eq!(plate.state().position_m, start);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn the_ball_never_leaves_the_rim_circle(
        start in (0.0..1.0f64, 0.0..std::f64::consts::TAU),
        restitution in 0.0..=1.0f64,
        solid in any::<bool>(),
        moves in prop::collection::vec(((-1.0..1.0f64, -1.0..1.0f64, -0.3..0.3f64), 0.0..1.2f64, 0.0..0.3f64), 1..60),
    ) {
        let cfg = PlateConfig {
            restitution,
            ball: if solid { Ball::Solid } else { Ball::Shell },
            capture_speed_m_s: 0.05,
            ..PlateConfig::default()
        };
        let limit = cfg.rim_limit_m();
        let (rho, phi) = start;
        let mut plate = Plate::new(cfg, Vector2::new(phi.cos(), phi.sin()) * (rho * limit)).unwrap();
        for ((ax, ay, az), angle, dt) in moves {
            let axis = Vector3::new(ax, ay, az);
            let r = if axis.norm() > 1e-3 { tilted(axis, angle) } else { home() };
            plate.step(&r, dt).unwrap();
            let s = plate.state();
            prop_assert!(s.position_m.iter().chain(s.velocity_m_s.iter()).all(|v| v.is_finite()));
            prop_assert!(s.position_m.norm() <= limit * (1.0 + 1e-12), "{:?}", s);
            if s.in_hole {
                prop_assert_eq!(s.velocity_m_s, Vector2::zeros());
            }
        }
    }
}

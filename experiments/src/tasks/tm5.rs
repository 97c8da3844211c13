//! The TM5-900 side of the manipulability-tracking task: the C-shaped path the task follows. The
//! kinematics themselves live in `grl_manifold::tm5` (shared with the robot bridge) and are
//! re-exported here.

pub use grl_manifold::tm5::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_4, PI};

/// A C-shaped path of `points` points in the horizontal plane z = 0.35 m in front of the robot:
/// an arc of 270° (opening towards +x) around a centre near (0.45, 0, 0.35) m with radius near
/// 0.15 m; the seed moves the centre by up to ±3 cm, the radius by ±2 cm and the arc's start by
/// ±0.1 rad.
pub fn c_path(rng: &mut ChaCha8Rng, points: usize) -> Vec<[f64; 3]> {
    let cx = 0.45 + rng.random_range(-0.03..0.03);
    let cy = rng.random_range(-0.03..0.03);
    let r = 0.15 + rng.random_range(-0.02..0.02);
    let phi0 = FRAC_PI_4 + rng.random_range(-0.1..0.1);
    let span = 1.5 * PI;
    (0..points)
        .map(|i| {
            let phi = phi0 + span * i as f64 / (points - 1).max(1) as f64;
            [cx + r * phi.cos(), cy + r * phi.sin(), 0.35]
        })
        .collect()
}

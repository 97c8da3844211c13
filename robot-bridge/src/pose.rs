//! TM poses ⇄ G-RL's points: a TM Cartesian pose is `(x, y, z, Rx, Ry, Rz)` in millimetres and
//! degrees; G-RL works in metres and unit quaternions `(w, x, y, z)`.
//!
//! TM's angles are taken as fixed-axis X–Y–Z rotations, `R = Rz(Rz)·Ry(Ry)·Rx(Rx)` — the
//! official ROS driver converts a TM pose with `setRPY(Rx, Ry, Rz)`, which is this
//! composition. Both directions go through the rotation matrix:
//!
//! - to a quaternion: build `R` from the three elementary rotations, then
//!   [`UnitQuat::from_rotation_matrix`] (Shepperd's method);
//! - from a quaternion: `Ry = asin(−R₂₀)`, `Rx = atan2(R₂₁, R₂₂)`, `Rz = atan2(R₁₀, R₀₀)`; at the
//!   gimbal lock (`|R₂₀| ≈ 1`, `Ry = ±90°`) only `Rz ∓ Rx` is defined, and `Rx = 0`,
//!   `Rz = atan2(−R₀₁, R₁₁)` is returned (the same rotation).

use grl_manifold::{ManifoldError, UnitQuat};
use nalgebra::{Matrix3, Vector3};

/// Below this distance of `|R₂₀|` from 1 the angles are treated as gimbal-locked.
pub const GIMBAL_LOCK_EPS: f64 = 1e-9;

/// A TM Cartesian pose: position in mm, orientation as TM's (Rx, Ry, Rz) in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TmPose {
    /// x, y, z in millimetres.
    pub position_mm: [f64; 3],
    /// Rx, Ry, Rz in degrees, `R = Rz·Ry·Rx`.
    pub rotation_deg: [f64; 3],
}

/// The elementary rotations.
fn rx(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}
fn ry(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `Rz(rz)·Ry(ry)·Rx(rx)` for angles in radians.
#[must_use]
pub fn rotation_from_rxyz(rx_rad: f64, ry_rad: f64, rz_rad: f64) -> Matrix3<f64> {
    rz(rz_rad) * ry(ry_rad) * rx(rx_rad)
}

/// TM's (Rx, Ry, Rz) in radians of a rotation matrix (see the module docs for the gimbal lock);
/// `Ry ∈ [−π/2, π/2]`, `Rx, Rz ∈ (−π, π]`.
#[must_use]
pub fn rxyz_from_rotation(r: &Matrix3<f64>) -> [f64; 3] {
    let s = (-r[(2, 0)]).clamp(-1.0, 1.0);
    let ry = s.asin();
    if 1.0 - s.abs() < GIMBAL_LOCK_EPS {
        [0.0, ry, (-r[(0, 1)]).atan2(r[(1, 1)])]
    } else {
        [r[(2, 1)].atan2(r[(2, 2)]), ry, r[(1, 0)].atan2(r[(0, 0)])]
    }
}

impl TmPose {
    /// The pose of a position in metres and an orientation.
    #[must_use]
    pub fn from_position_orientation(position_m: Vector3<f64>, q: &UnitQuat) -> TmPose {
        let [a, b, c] = rxyz_from_rotation(&q.to_rotation_matrix());
        TmPose {
            position_mm: [position_m.x * 1000.0, position_m.y * 1000.0, position_m.z * 1000.0],
            rotation_deg: [a.to_degrees(), b.to_degrees(), c.to_degrees()],
        }
    }

    /// The position in metres.
    #[must_use]
    pub fn position_m(&self) -> Vector3<f64> {
        Vector3::new(self.position_mm[0], self.position_mm[1], self.position_mm[2]) / 1000.0
    }

    /// The rotation matrix `Rz·Ry·Rx`.
    #[must_use]
    pub fn rotation(&self) -> Matrix3<f64> {
        let [a, b, c] = self.rotation_deg.map(f64::to_radians);
        rotation_from_rxyz(a, b, c)
    }

    /// The orientation as a unit quaternion with `w ≥ 0`.
    ///
    /// # Errors
    /// [`ManifoldError::NonFinite`] for NaN/∞ angles.
    pub fn orientation(&self) -> Result<UnitQuat, ManifoldError> {
        UnitQuat::from_rotation_matrix(&self.rotation())
    }

    /// The six values in TM's order `x, y, z, Rx, Ry, Rz`.
    #[must_use]
    pub fn values(&self) -> [f64; 6] {
        let [x, y, z] = self.position_mm;
        let [a, b, c] = self.rotation_deg;
        [x, y, z, a, b, c]
    }

    /// From TM's six values.
    #[must_use]
    pub fn from_values(v: [f64; 6]) -> TmPose {
        TmPose { position_mm: [v[0], v[1], v[2]], rotation_deg: [v[3], v[4], v[5]] }
    }
}

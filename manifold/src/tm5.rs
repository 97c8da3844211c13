//! Kinematics of the Techman TM5-900: forward kinematics, the position Jacobian, translational
//! manipulability and damped-least-squares IK — shared by the simulated manipulability-tracking
//! task and the robot bridge. Pure math on nalgebra, like the rest of this crate.
//!
//! The arm is described by Techman's published standard Denavit–Hartenberg table (the values of
//! TM's robot description for the TM5-900; the TM5-700 differs only in a₂ = 0.329 m and
//! a₃ = 0.3115 m):
//!
//! | joint | αᵢ | aᵢ (m) | dᵢ (m) | θ offset |
//! |---|---|---|---|---|
//! | 1 | −π/2 | 0 | 0.1452 | 0 |
//! | 2 | 0 | 0.429 | 0 | −π/2 |
//! | 3 | 0 | 0.4115 | 0 | 0 |
//! | 4 | π/2 | 0 | −0.1223 | π/2 |
//! | 5 | π/2 | 0 | 0.106 | 0 |
//! | 6 | 0 | 0 | 0.11315 | 0 |
//!
//! with `ᶦ⁻¹Tᵢ = Rz(θᵢ + offsetᵢ) Tz(dᵢ) Tx(aᵢ) Rx(αᵢ)`. The translational manipulability
//! ellipsoid at a configuration q is `M = J_p(q) J_p(q)ᵀ` (Yoshikawa 1985), where the column of
//! revolute joint i of the position Jacobian is `zᵢ₋₁ × (p − oᵢ₋₁)`. Along a Cartesian
//! path, [`manipulability_along`] solves damped-least-squares inverse kinematics (Wampler 1986)
//! warm started from the previous point, so the joint trajectory — and so the ellipsoids — are
//! smooth.

use crate::SpdMatrix;
use nalgebra::{DMatrix, Matrix3, Matrix3x6, Matrix4, Vector3, Vector6};
use std::f64::consts::FRAC_PI_2;

/// One row of a standard DH table.
#[derive(Debug, Clone, Copy)]
pub struct DhJoint {
    /// Link twist αᵢ (rad).
    pub alpha: f64,
    /// Link length aᵢ (m).
    pub a: f64,
    /// Link offset dᵢ (m).
    pub d: f64,
    /// Joint angle offset (rad).
    pub offset: f64,
}

/// The TM5-900's DH table (see the module docs).
pub const TM5_900: [DhJoint; 6] = [
    DhJoint { alpha: -FRAC_PI_2, a: 0.0, d: 0.1452, offset: 0.0 },
    DhJoint { alpha: 0.0, a: 0.429, d: 0.0, offset: -FRAC_PI_2 },
    DhJoint { alpha: 0.0, a: 0.4115, d: 0.0, offset: 0.0 },
    DhJoint { alpha: FRAC_PI_2, a: 0.0, d: -0.1223, offset: FRAC_PI_2 },
    DhJoint { alpha: FRAC_PI_2, a: 0.0, d: 0.106, offset: 0.0 },
    DhJoint { alpha: 0.0, a: 0.0, d: 0.11315, offset: 0.0 },
];

fn dh(j: &DhJoint, theta: f64) -> Matrix4<f64> {
    let (st, ct) = (theta + j.offset).sin_cos();
    let (sa, ca) = j.alpha.sin_cos();
    Matrix4::new(ct, -st * ca, st * sa, j.a * ct, st, ct * ca, -ct * sa, j.a * st, 0.0, sa, ca, j.d, 0.0, 0.0, 0.0, 1.0)
}

/// The frames `⁰T₀ = I, ⁰T₁, …, ⁰T₆` of configuration `q`.
#[must_use]
pub fn frames(q: &Vector6<f64>) -> [Matrix4<f64>; 7] {
    let mut out = [Matrix4::identity(); 7];
    for i in 0..6 {
        out[i + 1] = out[i] * dh(&TM5_900[i], q[i]);
    }
    out
}

/// The flange position (m, base frame).
#[must_use]
pub fn forward(q: &Vector6<f64>) -> Vector3<f64> {
    frames(q)[6].fixed_view::<3, 1>(0, 3).into_owned()
}

/// The position Jacobian `∂p/∂q` (3 × 6).
#[must_use]
pub fn position_jacobian(q: &Vector6<f64>) -> Matrix3x6<f64> {
    let f = frames(q);
    let p = f[6].fixed_view::<3, 1>(0, 3).into_owned();
    let mut j = Matrix3x6::zeros();
    for (i, frame) in f.iter().take(6).enumerate() {
        let z = frame.fixed_view::<3, 1>(0, 2).into_owned();
        let o = frame.fixed_view::<3, 1>(0, 3).into_owned();
        j.set_column(i, &z.cross(&(p - o)));
    }
    j
}

/// The translational manipulability `J_p Jₚᵀ`.
#[must_use]
pub fn manipulability(q: &Vector6<f64>) -> Matrix3<f64> {
    let j = position_jacobian(q);
    j * j.transpose()
}

/// A working posture in front of the robot (elbow up, wrist down), the IK's first guess.
pub const HOME: [f64; 6] = [0.0, 0.4, 1.6, -0.4, FRAC_PI_2, 0.0];

/// Damped least squares: `Δq = Jᵀ(JJᵀ + λ²I)⁻¹ e` until `|e| < 1e-9` m.
///
/// # Errors
/// When 500 iterations do not reach the point (out of reach or stuck at a singularity).
pub fn inverse_position(target: &Vector3<f64>, guess: &Vector6<f64>) -> Result<Vector6<f64>, String> {
    const LAMBDA: f64 = 0.02;
    let mut q = *guess;
    for _ in 0..500 {
        let e = target - forward(&q);
        if e.norm() < 1e-9 {
            return Ok(q);
        }
        let j = position_jacobian(&q);
        let a = j * j.transpose() + Matrix3::identity() * (LAMBDA * LAMBDA);
        let y = a.lu().solve(&e).ok_or("singular damped system")?;
        q += j.transpose() * y;
    }
    Err(format!("did not reach {:?} (residual {:.2e} m)", target.as_slice(), (target - forward(&q)).norm()))
}

/// The manipulability ellipsoid at every point of `path`, following it with IK from [`HOME`].
///
/// # Errors
/// When the IK fails or an ellipsoid is not SPD (a singular configuration).
pub fn manipulability_along(path: &[[f64; 3]]) -> Result<Vec<SpdMatrix>, String> {
    let mut q = Vector6::from_column_slice(&HOME);
    path.iter()
        .enumerate()
        .map(|(i, p)| {
            q = inverse_position(&Vector3::new(p[0], p[1], p[2]), &q).map_err(|e| format!("point {i}: {e}"))?;
            let m = manipulability(&q);
            let m = (m + m.transpose()) * 0.5;
            SpdMatrix::try_new(DMatrix::from_fn(3, 3, |r, c| m[(r, c)])).map_err(|e| format!("point {i}: {e}"))
        })
        .collect()
}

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
//!
//! ## Full pose
//!
//! The tool (flange) frame is `⁰T₆` ([`forward_pose`]). The geometric Jacobian
//! ([`geometric_jacobian`], Siciliano et al., *Robotics: Modelling, Planning and Control*, 2009,
//! eq. 3.30) stacks, for revolute joint i, the linear column `zᵢ₋₁ × (p − oᵢ₋₁)` over the angular
//! column `zᵢ₋₁`, both in the base frame, so that `(ṗ, ω) = J(q) q̇`. [`inverse_pose`] runs damped
//! least squares on the 6-D error `e = (p* − p(q), log(R* R(q)ᵀ))`, where `log` is the rotation
//! vector (axis · angle, [`rotation_vector`]) — the base-frame angular error that `ω` integrates
//! to. The solution is then wrapped, joint by joint, to the representative `qᵢ + 2πk` nearest the
//! guess inside [`JOINT_LIMITS`].
//!
//! Joint ranges and speeds are the Techman TM5-900 datasheet's: J1 ±270°, J2 ±180°, J3 ±155°,
//! J4–J5 ±180°, J6 ±270°; 180°/s for J1–J3 and 225°/s for J4–J6.

use crate::SpdMatrix;
use nalgebra::{DMatrix, Matrix3, Matrix3x6, Matrix4, Matrix6, Vector3, Vector6};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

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

/// Joint ranges `(min, max)` in radians, J1 first (Techman TM5-900 datasheet: J1 ±270°,
/// J2 ±180°, J3 ±155°, J4 ±180°, J5 ±180°, J6 ±270°).
pub const JOINT_LIMITS: [(f64, f64); 6] = [
    (-1.5 * PI, 1.5 * PI),
    (-PI, PI),
    (-155.0 * PI / 180.0, 155.0 * PI / 180.0),
    (-PI, PI),
    (-PI, PI),
    (-1.5 * PI, 1.5 * PI),
];

/// Maximum joint speeds in rad/s, J1 first (Techman TM5-900 datasheet: J1–J3 180°/s,
/// J4–J6 225°/s).
pub const MAX_JOINT_SPEED: [f64; 6] = [PI, PI, PI, 225.0 * PI / 180.0, 225.0 * PI / 180.0, 225.0 * PI / 180.0];

/// Why [`inverse_pose`] (or [`wrap_into_limits`]) found no configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The iterations ended with the pose still off (out of reach or stuck at a singularity).
    #[error("pose not reached: residual {residual_m:.3e} m, {residual_rad:.3e} rad")]
    Unreachable {
        /// The remaining position error `|p* − p(q)|` (m).
        residual_m: f64,
        /// The remaining orientation error, the angle of `R* R(q)ᵀ` (rad).
        residual_rad: f64,
    },
    /// The pose is reached but a joint has no representative `qᵢ + 2πk` inside its range.
    #[error("joint {joint} (0-based) at {angle_rad} rad is outside its limits")]
    JointLimit {
        /// The joint's index, 0-based (`0` is J1).
        joint: usize,
        /// The joint's angle, the representative nearest the limits (rad).
        angle_rad: f64,
    },
    /// The target or the guess holds NaN/∞, or the iteration produced them.
    #[error("non-finite target, guess or iterate")]
    NonFinite,
}

/// The tool (flange) frame `⁰T₆` of configuration `q`: rotation and position (m) in the base frame.
#[must_use]
pub fn forward_pose(q: &Vector6<f64>) -> Matrix4<f64> {
    frames(q)[6]
}

/// The geometric Jacobian (6 × 6): column i is `(zᵢ₋₁ × (p − oᵢ₋₁), zᵢ₋₁)`, linear rows 0..3 over
/// angular rows 3..6, base frame (Siciliano et al. 2009, eq. 3.30), so that `(ṗ, ω) = J q̇`.
#[must_use]
pub fn geometric_jacobian(q: &Vector6<f64>) -> Matrix6<f64> {
    let f = frames(q);
    let p = f[6].fixed_view::<3, 1>(0, 3).into_owned();
    let mut j = Matrix6::zeros();
    for (i, frame) in f.iter().take(6).enumerate() {
        let z = frame.fixed_view::<3, 1>(0, 2).into_owned();
        let o = frame.fixed_view::<3, 1>(0, 3).into_owned();
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&z.cross(&(p - o)));
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// The rotation vector `θ u` of a rotation matrix (the matrix logarithm `log R` as a 3-vector),
/// with `θ ∈ [0, π]`.
///
/// Computed through the unit quaternion `(w, v)` of `R` (Shepperd's method: the largest of
/// `1 + tr R`, `1 + 2Rᵢᵢ − tr R` is the divisor, so no branch cancels) as
/// `θ u = 2 atan2(|v|, w) v/|v|` with `w ≥ 0` — accurate at tiny angles, where `acos` of the trace
/// loses half the digits, and near π, where the skew part of R vanishes. For a matrix that is not
/// exactly orthonormal this is the rotation vector of its normalised quaternion.
#[must_use]
pub fn rotation_vector(r: &Matrix3<f64>) -> Vector3<f64> {
    let t = r.trace();
    let (w, x, y, z);
    if t >= r[(0, 0)] && t >= r[(1, 1)] && t >= r[(2, 2)] {
        let s = (1.0 + t).max(0.0).sqrt() * 2.0; // s = 4w
        w = s / 4.0;
        x = (r[(2, 1)] - r[(1, 2)]) / s;
        y = (r[(0, 2)] - r[(2, 0)]) / s;
        z = (r[(1, 0)] - r[(0, 1)]) / s;
    } else if r[(0, 0)] >= r[(1, 1)] && r[(0, 0)] >= r[(2, 2)] {
        let s = (1.0 + 2.0 * r[(0, 0)] - t).max(0.0).sqrt() * 2.0; // s = 4x
        w = (r[(2, 1)] - r[(1, 2)]) / s;
        x = s / 4.0;
        y = (r[(0, 1)] + r[(1, 0)]) / s;
        z = (r[(0, 2)] + r[(2, 0)]) / s;
    } else if r[(1, 1)] >= r[(2, 2)] {
        let s = (1.0 + 2.0 * r[(1, 1)] - t).max(0.0).sqrt() * 2.0; // s = 4y
        w = (r[(0, 2)] - r[(2, 0)]) / s;
        x = (r[(0, 1)] + r[(1, 0)]) / s;
        y = s / 4.0;
        z = (r[(1, 2)] + r[(2, 1)]) / s;
    } else {
        let s = (1.0 + 2.0 * r[(2, 2)] - t).max(0.0).sqrt() * 2.0; // s = 4z
        w = (r[(1, 0)] - r[(0, 1)]) / s;
        x = (r[(0, 2)] + r[(2, 0)]) / s;
        y = (r[(1, 2)] + r[(2, 1)]) / s;
        z = s / 4.0;
    }
    let sign = if w < 0.0 { -1.0 } else { 1.0 };
    let v = Vector3::new(x, y, z) * sign;
    let n = v.norm();
    if n == 0.0 {
        return Vector3::zeros();
    }
    v * (2.0 * n.atan2(w * sign) / n)
}

/// Wraps every joint of `q` to the representative `qᵢ + 2πk` nearest `guessᵢ` inside
/// [`JOINT_LIMITS`] (the pose is unchanged: each joint is a rotation about its axis).
///
/// # Errors
/// [`IkError::JointLimit`] for the first joint without a representative inside its range (the
/// reported angle is the representative nearest the range); [`IkError::NonFinite`] for NaN/∞.
pub fn wrap_into_limits(q: &Vector6<f64>, guess: &Vector6<f64>) -> Result<Vector6<f64>, IkError> {
    if !q.iter().chain(guess.iter()).all(|v| v.is_finite()) {
        return Err(IkError::NonFinite);
    }
    let mut out = *q;
    for (i, &(lo, hi)) in JOINT_LIMITS.iter().enumerate() {
        // The candidates q + 2πk inside [lo, hi]: k from ⌈(lo − q)/2π⌉ to ⌊(hi − q)/2π⌋.
        let k_lo = ((lo - q[i]) / TAU).ceil();
        let k_hi = ((hi - q[i]) / TAU).floor();
        let mut best: Option<f64> = None;
        let mut k = k_lo;
        while k <= k_hi {
            let c = q[i] + TAU * k;
            if (lo..=hi).contains(&c) && best.is_none_or(|b| (c - guess[i]).abs() < (b - guess[i]).abs()) {
                best = Some(c);
            }
            k += 1.0;
        }
        match best {
            Some(c) => out[i] = c,
            None => {
                // Report the representative nearest the range's centre.
                let mid = 0.5 * (lo + hi);
                let angle_rad = q[i] + TAU * ((mid - q[i]) / TAU).round();
                return Err(IkError::JointLimit { joint: i, angle_rad });
            }
        }
    }
    Ok(out)
}

/// Full-pose inverse kinematics: the configuration whose tool frame has position `position_m`
/// (m, base frame) and rotation `rotation` (tool → base), iterated from `guess`.
///
/// Damped least squares (Wampler 1986; Nakamura & Hanafusa 1986):
/// `Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e` with the geometric Jacobian J and
/// `e = (p* − p(q), log(R* R(q)ᵀ))`, until `|e_pos| < 1e-9` m and `|e_rot| < 1e-9` rad, at most
/// 1000 iterations. The damping shrinks with the error, `λ = 0.05 · min(1, |e|) + 1e-6`, so far
/// from the target the step is robust and near it the convergence is quadratic-like; a step is
/// scaled down so that no joint moves more than 0.3 rad. The result is wrapped with
/// [`wrap_into_limits`].
///
/// # Errors
/// [`IkError::NonFinite`] for a NaN/∞ input, [`IkError::Unreachable`] when the iterations end
/// off the pose, [`IkError::JointLimit`] when the pose needs a joint outside its range.
pub fn inverse_pose(
    position_m: &Vector3<f64>,
    rotation: &Matrix3<f64>,
    guess: &Vector6<f64>,
) -> Result<Vector6<f64>, IkError> {
    const MAX_ITER: usize = 1000;
    const TOL: f64 = 1e-9;
    const MAX_JOINT_STEP: f64 = 0.3;
    if !position_m.iter().chain(rotation.iter()).chain(guess.iter()).all(|v| v.is_finite()) {
        return Err(IkError::NonFinite);
    }
    let error = |q: &Vector6<f64>| {
        let t = forward_pose(q);
        let p = t.fixed_view::<3, 1>(0, 3).into_owned();
        let r = t.fixed_view::<3, 3>(0, 0).into_owned();
        (position_m - p, rotation_vector(&(rotation * r.transpose())))
    };
    let mut q = *guess;
    for _ in 0..MAX_ITER {
        let (ep, er) = error(&q);
        if !(ep.iter().chain(er.iter()).all(|v| v.is_finite())) {
            return Err(IkError::NonFinite);
        }
        if ep.norm() < TOL && er.norm() < TOL {
            return wrap_into_limits(&q, guess);
        }
        let e = Vector6::new(ep[0], ep[1], ep[2], er[0], er[1], er[2]);
        let lambda = 0.05 * e.norm().min(1.0) + 1e-6;
        let j = geometric_jacobian(&q);
        let a = j * j.transpose() + Matrix6::identity() * (lambda * lambda);
        let Some(y) = a.lu().solve(&e) else {
            return Err(IkError::NonFinite);
        };
        let mut dq = j.transpose() * y;
        let largest = dq.amax();
        if largest > MAX_JOINT_STEP {
            dq *= MAX_JOINT_STEP / largest;
        }
        q += dq;
    }
    let (ep, er) = error(&q);
    Err(IkError::Unreachable { residual_m: ep.norm(), residual_rad: er.norm() })
}

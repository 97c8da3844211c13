//! The unit-quaternion sphere S³ ⊂ R⁴ with the round metric.
//!
//! Formulas are those of the paper (§IV-A, eqs. (13)–(16)), which match Absil et al.,
//! *Optimization Algorithms on Matrix Manifolds* (2008), and geomstats' `Hypersphere`.

pub(crate) mod kind;

use crate::error::{ensure_finite, ensure_len};
use crate::{Manifold, ManifoldError};
use nalgebra::Vector4;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// How far the norm of a quaternion given by a user may be from 1 before it is rejected
/// (inside it, the quaternion is re-normalised).
pub const UNIT_NORM_TOLERANCE: f64 = 1e-6;

/// Below this `‖y − (xᵀy)x‖` with `xᵀy < 0`, `x` and `y` count as antipodal.
const ANTIPODAL_TOLERANCE: f64 = 1e-9;

/// A unit quaternion, stored **scalar-first** `(w, x, y, z)` as in the paper, Hamilton product.
///
/// The norm is 1 up to rounding; constructors check it. Serialised as `[w, x, y, z]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 4]", into = "[f64; 4]")]
pub struct UnitQuat(Vector4<f64>);

impl UnitQuat {
    /// The identity rotation `(1, 0, 0, 0)`.
    #[must_use]
    pub fn identity() -> Self {
        UnitQuat(Vector4::new(1.0, 0.0, 0.0, 0.0))
    }

    /// A unit quaternion from `(w, x, y, z)` whose norm is within [`UNIT_NORM_TOLERANCE`] of 1;
    /// it is re-normalised exactly.
    pub fn try_new(w: f64, x: f64, y: f64, z: f64) -> Result<Self, ManifoldError> {
        Self::try_from_vector(Vector4::new(w, x, y, z))
    }

    /// Like [`UnitQuat::try_new`] from a scalar-first 4-vector.
    pub fn try_from_vector(v: Vector4<f64>) -> Result<Self, ManifoldError> {
        ensure_finite("quaternion", v.iter())?;
        let norm = v.norm();
        if (norm - 1.0).abs() > UNIT_NORM_TOLERANCE {
            return Err(ManifoldError::NotUnit { norm, tolerance: UNIT_NORM_TOLERANCE });
        }
        Ok(UnitQuat(v / norm))
    }

    /// A unit quaternion from a slice `[w, x, y, z]` (length and norm checked).
    pub fn try_from_slice(s: &[f64]) -> Result<Self, ManifoldError> {
        ensure_len("quaternion", 4, s.len())?;
        Self::try_new(s[0], s[1], s[2], s[3])
    }

    /// Normalises any finite non-zero 4-vector (the "normalisation" used by the GPP baseline).
    pub fn new_normalize(v: Vector4<f64>) -> Result<Self, ManifoldError> {
        ensure_finite("quaternion", v.iter())?;
        let norm = v.norm();
        if !(norm > f64::MIN_POSITIVE && norm.is_finite()) {
            // Rescale before normalising to survive overflow of the squared norm.
            let m = v.amax();
            if m == 0.0 {
                return Err(ManifoldError::NotUnit { norm, tolerance: UNIT_NORM_TOLERANCE });
            }
            let s = v / m;
            return Ok(UnitQuat(s / s.norm()));
        }
        Ok(UnitQuat(v / norm))
    }

    /// Wraps a 4-vector that the caller guarantees to be unit (used inside this crate after
    /// operations that preserve the norm; it is not re-checked).
    #[must_use]
    pub fn new_unchecked(v: Vector4<f64>) -> Self {
        UnitQuat(v)
    }

    /// The rotation of `angle` radians about `axis` (normalised here):
    /// `(cos(angle/2), sin(angle/2) axis)`.
    pub fn from_axis_angle(axis: [f64; 3], angle: f64) -> Result<Self, ManifoldError> {
        ensure_finite("axis-angle", axis.iter().chain([angle].iter()))?;
        let a = nalgebra::Vector3::from(axis);
        let n = a.norm();
        if n == 0.0 {
            return Ok(Self::identity());
        }
        let (s, c) = (angle / 2.0).sin_cos();
        let u = a * (s / n);
        Ok(UnitQuat(Vector4::new(c, u.x, u.y, u.z)))
    }

    /// The scalar part `w`.
    #[must_use]
    pub fn w(&self) -> f64 {
        self.0[0]
    }

    /// The scalar-first 4-vector `(w, x, y, z)`.
    #[must_use]
    pub fn as_vector(&self) -> &Vector4<f64> {
        &self.0
    }

    /// `[w, x, y, z]`.
    #[must_use]
    pub fn to_array(&self) -> [f64; 4] {
        [self.0[0], self.0[1], self.0[2], self.0[3]]
    }

    /// `−q`, the same rotation on the other hemisphere.
    #[must_use]
    pub fn antipode(&self) -> Self {
        UnitQuat(-self.0)
    }

    /// `q` or `−q`, whichever lies on the hemisphere of `base` (`baseᵀq ≥ 0`); the paper learns
    /// on one hemisphere and flips predictions on the other (§IV-A).
    #[must_use]
    #[inline]
    pub fn to_hemisphere_of(&self, base: &UnitQuat) -> Self {
        if self.0.dot(&base.0) < 0.0 { self.antipode() } else { *self }
    }

    /// The Hamilton product `self ⊗ other`.
    #[must_use]
    pub fn mul(&self, other: &UnitQuat) -> UnitQuat {
        UnitQuat(hamilton(&self.0, &other.0))
    }

    /// The conjugate (inverse rotation) `(w, −x, −y, −z)`.
    #[must_use]
    pub fn conjugate(&self) -> UnitQuat {
        UnitQuat(Vector4::new(self.0[0], -self.0[1], -self.0[2], -self.0[3]))
    }

    /// Rotates a 3-vector: the vector part of `q ⊗ (0, v) ⊗ q*`.
    #[must_use]
    pub fn rotate(&self, v: &nalgebra::Vector3<f64>) -> nalgebra::Vector3<f64> {
        let p = Vector4::new(0.0, v.x, v.y, v.z);
        let r = hamilton(&hamilton(&self.0, &p), &self.conjugate().0);
        nalgebra::Vector3::new(r[1], r[2], r[3])
    }

    /// The rotation distance used for orientation *tasks*: `arccos |q₁ᵀq₂|`, i.e. the S³
    /// distance to the nearer of `±q₂`, so `q` and `−q` (the same rotation) are at distance 0.
    #[must_use]
    pub fn antipodal_dist(&self, other: &UnitQuat) -> f64 {
        let c = self.0.dot(&other.0);
        let s = (other.0 - self.0 * c).norm();
        s.atan2(c.abs())
    }

    /// The rotation matrix `R(q)`: its columns are the rotated axes `R eᵢ = q ⊗ (0, eᵢ) ⊗ q*`
    /// ([`UnitQuat::rotate`]), so `R v = q ⊗ v ⊗ q*` for every v.
    #[must_use]
    pub fn to_rotation_matrix(&self) -> nalgebra::Matrix3<f64> {
        use nalgebra::Vector3;
        nalgebra::Matrix3::from_columns(&[
            self.rotate(&Vector3::x()),
            self.rotate(&Vector3::y()),
            self.rotate(&Vector3::z()),
        ])
    }

    /// The unit quaternion of a proper rotation matrix, with `w ≥ 0` (of `±q`, the one on the
    /// identity's hemisphere). Shepperd's method (J. Guidance and Control 1(3), 1978): the
    /// largest of `1 + tr R` and `1 + 2Rᵢᵢ − tr R` goes under the square root, so nothing cancels.
    ///
    /// # Errors
    ///
    /// [`ManifoldError::NonFinite`] for NaN/∞ entries; [`ManifoldError::NotRotation`] when `R` is
    /// not orthonormal with determinant +1 within `1e-6`.
    pub fn from_rotation_matrix(m: &nalgebra::Matrix3<f64>) -> Result<Self, ManifoldError> {
        ensure_finite("rotation matrix", m.as_slice())?;
        let orthogonality = (m.transpose() * m - nalgebra::Matrix3::identity()).amax();
        let det = m.determinant();
        if orthogonality > 1e-6 || (det - 1.0).abs() > 1e-6 {
            return Err(ManifoldError::NotRotation { orthogonality, det });
        }
        let tr = m[(0, 0)] + m[(1, 1)] + m[(2, 2)];
        let cands = [1.0 + tr, 1.0 + 2.0 * m[(0, 0)] - tr, 1.0 + 2.0 * m[(1, 1)] - tr, 1.0 + 2.0 * m[(2, 2)] - tr];
        let k = (0..4).max_by(|&a, &b| cands[a].total_cmp(&cands[b])).unwrap_or(0);
        let s = cands[k].max(0.0).sqrt() * 2.0; // 4·|q_k|
        let q = match k {
            0 => [s / 4.0, (m[(2, 1)] - m[(1, 2)]) / s, (m[(0, 2)] - m[(2, 0)]) / s, (m[(1, 0)] - m[(0, 1)]) / s],
            1 => [(m[(2, 1)] - m[(1, 2)]) / s, s / 4.0, (m[(0, 1)] + m[(1, 0)]) / s, (m[(0, 2)] + m[(2, 0)]) / s],
            2 => [(m[(0, 2)] - m[(2, 0)]) / s, (m[(0, 1)] + m[(1, 0)]) / s, s / 4.0, (m[(1, 2)] + m[(2, 1)]) / s],
            _ => [(m[(1, 0)] - m[(0, 1)]) / s, (m[(0, 2)] + m[(2, 0)]) / s, (m[(1, 2)] + m[(2, 1)]) / s, s / 4.0],
        };
        let v = Vector4::from(q);
        let v = if v[0] < 0.0 { -v } else { v };
        UnitQuat::new_normalize(v)
    }
}

impl TryFrom<[f64; 4]> for UnitQuat {
    type Error = ManifoldError;
    fn try_from(a: [f64; 4]) -> Result<Self, Self::Error> {
        Self::try_new(a[0], a[1], a[2], a[3])
    }
}

impl From<UnitQuat> for [f64; 4] {
    fn from(q: UnitQuat) -> Self {
        q.to_array()
    }
}

/// Hamilton product of scalar-first quaternions.
fn hamilton(a: &Vector4<f64>, b: &Vector4<f64>) -> Vector4<f64> {
    let (a0, a1, a2, a3) = (a[0], a[1], a[2], a[3]);
    let (b0, b1, b2, b3) = (b[0], b[1], b[2], b[3]);
    Vector4::new(
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )
}

/// `x cos‖v‖ + v sin‖v‖/‖v‖` (Taylor series of `sin t / t` below 1e-4), re-normalised; `v` must be
/// finite.
fn exp_unchecked(base: &UnitQuat, v: &Vector4<f64>) -> UnitQuat {
    let n = v.norm();
    let (c, sinc) = cos_sinc(n);
    let q = base.0 * c + v * sinc;
    UnitQuat(q * (1.0 / q.norm()))
}

/// The factor `θ / sin θ` of a sphere's log `Log_x(y) = u θ / sin θ`, given `c = xᵀy = cos θ` and
/// `s = ‖u‖ = ‖y − c x‖ = sin θ`, with `θ = atan2(s, c)` (1 when `s < 1e-12`, its limit);
/// [`ManifoldError::Antipodal`] when `c < 0` and `s < 1e-9`.
#[inline]
pub(crate) fn log_scale(c: f64, s: f64) -> Result<f64, ManifoldError> {
    if c < 0.0 && s < ANTIPODAL_TOLERANCE {
        return Err(ManifoldError::Antipodal);
    }
    Ok(if s < 1e-12 { 1.0 } else { s.atan2(c) / s })
}

/// `1 + cos θ`, the denominator of a sphere's transport, given `c = cos θ = xᵀy`: `1 + c` for
/// `c ≥ 0`, else `sin²θ / (1 − c)` with `sin θ = ‖y − c x‖` from `sin` (no cancellation near the
/// antipode); [`ManifoldError::Antipodal`] when `sin θ < 1e-9` there.
#[inline]
pub(crate) fn one_plus_cos(c: f64, sin: impl FnOnce() -> f64) -> Result<f64, ManifoldError> {
    if c >= 0.0 {
        return Ok(1.0 + c);
    }
    let s = sin();
    if s < ANTIPODAL_TOLERANCE {
        return Err(ManifoldError::Antipodal);
    }
    Ok(s * s / (1.0 - c))
}

/// `(cos t, sin t / t)` for `t ≥ 0`, with `sin t / t = 1 − t²/6 + t⁴/120` below `t = 1e-4`
/// (the next term, `t⁶/5040`, is below 1e-27 there): the two factors of a sphere's exponential
/// map `Exp_x(v) = x cos‖v‖ + v sin‖v‖/‖v‖`.
#[inline]
pub(crate) fn cos_sinc(t: f64) -> (f64, f64) {
    let (s, c) = t.sin_cos();
    let sinc = if t < 1e-4 { 1.0 - t * t / 6.0 + t.powi(4) / 120.0 } else { s / t };
    (c, sinc)
}

/// The 3-sphere of unit quaternions with the metric induced by R⁴.
///
/// Tangent vectors at `q` are 4-vectors orthogonal to `q`. Intrinsic coordinates use the
/// orthonormal basis `q ⊗ i, q ⊗ j, q ⊗ k` (Hamilton product with the pure unit quaternions), so
/// at the identity the coordinates are the vector part: `exp_1(c) = (cos‖c‖, sin‖c‖ ĉ)`, the
/// rotation of angle `2‖c‖` about `ĉ`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sphere3;

impl Sphere3 {
    /// The three orthonormal basis vectors of `T_q S³`: `q ⊗ i`, `q ⊗ j`, `q ⊗ k`.
    #[must_use]
    pub fn basis(q: &UnitQuat) -> [Vector4<f64>; 3] {
        let [w, x, y, z] = q.to_array();
        [Vector4::new(-x, w, z, -y), Vector4::new(-y, -z, w, x), Vector4::new(-z, y, -x, w)]
    }

    /// Parallel transport exactly as printed in the paper (eq. (16)):
    /// `Γ(v) = (−x sin‖u‖ ūᵀ + ū cos‖u‖ ūᵀ + (I − ūūᵀ)) v` with `u = Log_x(y)`, `ū = u/‖u‖`.
    /// [`Manifold::transport`] uses the equivalent closed form; this is kept as a reference.
    pub fn transport_paper(
        &self,
        from: &UnitQuat,
        to: &UnitQuat,
        v: &Vector4<f64>,
    ) -> Result<Vector4<f64>, ManifoldError> {
        let u = self.log(from, to)?;
        let n = u.norm();
        if n < 1e-15 {
            return Ok(*v);
        }
        let ub = u / n;
        let p = ub.dot(v);
        let (s, c) = n.sin_cos();
        Ok(v - ub * p + (-from.0 * s + ub * c) * p)
    }
}

impl Manifold for Sphere3 {
    type Point = UnitQuat;
    type Tangent = Vector4<f64>;

    fn dim(&self) -> usize {
        3
    }

    /// `Exp_x(v) = x cos‖v‖ + (v/‖v‖) sin‖v‖` (paper eq. (15)), with `sin t / t` by its Taylor
    /// series near 0; the result is re-normalised.
    fn exp(&self, base: &UnitQuat, v: &Vector4<f64>) -> Result<UnitQuat, ManifoldError> {
        ensure_finite("tangent vector", v.iter())?;
        Ok(exp_unchecked(base, v))
    }

    /// `Log_x(y) = (y − (xᵀy)x)/‖y − (xᵀy)x‖ · d(x, y)` (paper eq. (13)); the angle is taken as
    /// `atan2(‖y − (xᵀy)x‖, xᵀy)`, which equals `arccos(xᵀy)` but stays accurate near 0 and π.
    /// At the antipode `y = −x` it is an [`ManifoldError::Antipodal`] error.
    fn log(&self, base: &UnitQuat, y: &UnitQuat) -> Result<Vector4<f64>, ManifoldError> {
        let c = base.0.dot(&y.0);
        let u = y.0 - base.0 * c;
        Ok(u * log_scale(c, u.norm())?)
    }

    /// `d(x, y) = arccos(xᵀy)` (paper eq. (14)), computed as `atan2(‖y − (xᵀy)x‖, xᵀy)`.
    fn dist(&self, x: &UnitQuat, y: &UnitQuat) -> f64 {
        let c = x.0.dot(&y.0);
        (y.0 - x.0 * c).norm().atan2(c)
    }

    /// Parallel transport along the minimising geodesic,
    /// `Γ_{x→y}(v) = v − (yᵀv)/(1 + xᵀy) · (x + y)`.
    ///
    /// This is algebraically identical to the paper's eq. (16) for `v ⟂ x` (substitute
    /// `y = x cos θ + ū sin θ`; see [`Sphere3::transport_paper`], checked equal in the tests) but
    /// needs no `log`, trigonometry or small-angle branch. Antipodal `x, y` (the same criterion as
    /// [`Manifold::log`]) are an error.
    ///
    /// For `xᵀy < 0` the denominator is evaluated as `1 + cos θ = sin²θ / (1 − cos θ)` with
    /// `sin θ = ‖y − (xᵀy)x‖`: near the antipode `1 + xᵀy` cancels, and the ~ε norm error of
    /// `x` and `y` alone would give it a relative error `ε/(1 + cos θ)` (3e-4 absolute error in
    /// the result at `θ = π − 1e-6`, against a reference); this form is accurate to `ε/sin θ`.
    fn transport(&self, from: &UnitQuat, to: &UnitQuat, v: &Vector4<f64>) -> Result<Vector4<f64>, ManifoldError> {
        let c = from.0.dot(&to.0);
        let denom = one_plus_cos(c, || (to.0 - from.0 * c).norm())?;
        Ok(v - (from.0 + to.0) * (to.0.dot(v) / denom))
    }

    fn inner(&self, _base: &UnitQuat, u: &Vector4<f64>, v: &Vector4<f64>) -> f64 {
        u.dot(v)
    }

    /// The composition `Exp_L(Γ_{P→L}(v))`, with the coordinates checked once.
    fn exp_transported_coords(
        &self,
        from: &UnitQuat,
        to: &UnitQuat,
        coords: &[f64],
    ) -> Result<UnitQuat, ManifoldError> {
        let v = self.from_coords(from, coords)?;
        let w = self.transport(from, to, &v)?;
        Ok(exp_unchecked(to, &w))
    }

    fn write_coords(&self, base: &UnitQuat, v: &Vector4<f64>, out: &mut [f64]) {
        for (o, e) in out.iter_mut().zip(Self::basis(base)) {
            *o = e.dot(v);
        }
    }

    fn from_coords(&self, base: &UnitQuat, coords: &[f64]) -> Result<Vector4<f64>, ManifoldError> {
        ensure_len("S^3 tangent coordinates", 3, coords.len())?;
        ensure_finite("S^3 tangent coordinates", coords.iter())?;
        let [e1, e2, e3] = Self::basis(base);
        Ok(e1 * coords[0] + e2 * coords[1] + e3 * coords[2])
    }

    fn validate_point(&self, p: &UnitQuat) -> Result<(), ManifoldError> {
        ensure_finite("quaternion", p.0.iter())?;
        let norm = p.0.norm();
        if (norm - 1.0).abs() > 1e-12 {
            return Err(ManifoldError::NotUnit { norm, tolerance: 1e-12 });
        }
        Ok(())
    }

    fn tangent_residual(&self, base: &UnitQuat, v: &Vector4<f64>) -> f64 {
        base.0.dot(v).abs()
    }

    fn injectivity_radius(&self) -> f64 {
        std::f64::consts::PI
    }

    /// Uniform on S³ (a normalised standard Gaussian 4-vector).
    fn random_point(&self, rng: &mut dyn RngCore) -> UnitQuat {
        loop {
            let v = Vector4::from_fn(|_, _| <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng));
            let n = v.norm();
            if n > 1e-6 {
                return UnitQuat(v / n);
            }
        }
    }
}

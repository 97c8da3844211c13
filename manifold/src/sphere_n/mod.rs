//! The sphere Sⁿ ⊂ Rⁿ⁺¹ for any n ≥ 1 with the round metric (S¹ angles, S² directions, S⁵, …).
//!
//! The formulas are the ones of [`crate::Sphere3`] written for any n (Absil, Mahony & Sepulchre,
//! *Optimization Algorithms on Matrix Manifolds*, 2008, Example 5.4.1 and §8.1; geomstats'
//! `Hypersphere`): `Exp_x(v) = x cos‖v‖ + v sin‖v‖/‖v‖`, `d(x, y) = arccos(xᵀy)`,
//! `Log_x(y) = (y − (xᵀy)x) d(x, y)/‖y − (xᵀy)x‖` and the transport
//! `Γ_{x→y}(v) = v − (yᵀv)/(1 + xᵀy) (x + y)`.
//!
//! # The tangent frame, and where it cannot be smooth
//!
//! Intrinsic coordinates at x are taken in the frame `E_i(x) = Γ_{o→x}(e_i)`, i = 1..n: the
//! standard basis `e_1..e_n` of `T_o Sⁿ` at the *origin* `o = e_0 = (1, 0, …, 0)`, parallel-
//! transported along the minimising geodesic from o to x. Written out (with `β = 1/(1 + x₀)`):
//!
//! ```text
//! E_i(x)₀ = −x_i,     E_i(x)_j = δ_ij − β x_i x_j     (i, j = 1..n)
//! ```
//!
//! It is orthonormal and tangent (transport is an isometry), equals the standard basis at o (so
//! coordinates at o are the vector part, as for `Sphere3` at the identity), and is smooth — even
//! analytic — on all of Sⁿ except the single point `−o`, where the geodesic from o is not unique
//! and the frame has no limit (approaching −o along the direction u, `E_i → e_i − 2u_i u`).
//! No frame can do better for even n: by the hairy-ball theorem (Brouwer 1912; an analytic
//! proof in J. Milnor, *Analytic proofs of the "hairy ball theorem" and the Brouwer fixed point
//! theorem*, Amer. Math. Monthly 85, 1978) S^{2k} has no continuous non-vanishing tangent field at
//! all, so every tangent frame is discontinuous somewhere; and of the odd spheres only S¹, S³ and
//! S⁷ have a continuous frame at all (they alone are parallelizable: Bott & Milnor 1958,
//! Kervaire 1958; also a corollary of J. F. Adams, *Vector fields on spheres*, Ann. Math. 75,
//! 1962). For n = 1 this frame *is* the global one,
//! `E_1(x) = (−x₁, x₀)` (rotation by 90°), continuous through −o too; for S³ the quaternion
//! frame `q ⊗ i, q ⊗ j, q ⊗ k` of [`crate::Sphere3`] is global, and the two differ by a rotation
//! of the coordinates (a test compares them).
//!
//! What the code does near −o: for `x₀ < 0`, `β` is evaluated as `(1 − x₀)/s²` with
//! `s² = Σ_{j≥1} x_j²` (no cancellation in `1 + x₀`), which keeps the frame orthonormal and
//! tangent to rounding however close x is to −o. Only when `s < 1e-150` (x is −o to working
//! precision, and `s²` would underflow) does it use the limit along `u = e_1`:
//! `E_1(−o) = −e_1`, `E_i(−o) = e_i` for i ≥ 2 — a valid orthonormal basis, but it is the
//! discontinuity the topology forces.

pub(crate) mod kind;

use crate::error::{ensure_finite, ensure_len};
use crate::sphere3::{cos_sinc, log_scale, one_plus_cos};
use crate::{Manifold, ManifoldError, UNIT_NORM_TOLERANCE};
use nalgebra::{DMatrix, DVector};
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Below this `s = ‖(x₁, …, x_n)‖` (with `x₀ < 0`) a point is the antipode −o of the origin
/// to working precision and the frame uses its limit along `e_1` (see the module docs).
const FRAME_SINGULAR_TAIL: f64 = 1e-150;

/// A unit vector of Rⁿ⁺¹: a point of the sphere Sⁿ (a direction on S², an angle on S¹).
///
/// The norm is 1 up to rounding; constructors check it. Serialised as the list of its entries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<f64>", into = "Vec<f64>")]
pub struct UnitVector(DVector<f64>);

impl UnitVector {
    /// A unit vector whose norm is within [`UNIT_NORM_TOLERANCE`] of 1; it is re-normalised
    /// exactly.
    ///
    /// # Errors
    ///
    /// [`ManifoldError::NonFinite`] for NaN/∞ entries, [`ManifoldError::NotUnitVector`] for a
    /// norm further than the tolerance from 1 (including the empty vector, of norm 0).
    pub fn try_new(v: DVector<f64>) -> Result<Self, ManifoldError> {
        ensure_finite("S^n point", v.iter())?;
        let norm = v.norm();
        if (norm - 1.0).abs() > UNIT_NORM_TOLERANCE {
            return Err(ManifoldError::NotUnitVector { what: "S^n point", norm, tolerance: UNIT_NORM_TOLERANCE });
        }
        Ok(UnitVector(v / norm))
    }

    /// Like [`UnitVector::try_new`] from a slice.
    pub fn try_from_slice(s: &[f64]) -> Result<Self, ManifoldError> {
        Self::try_new(DVector::from_column_slice(s))
    }

    /// Normalises any finite non-zero vector (a direction given with any length).
    ///
    /// # Errors
    ///
    /// [`ManifoldError::NonFinite`] for NaN/∞ entries, [`ManifoldError::NotUnitVector`] for the
    /// zero vector, which has no direction.
    pub fn new_normalize(v: DVector<f64>) -> Result<Self, ManifoldError> {
        ensure_finite("S^n point", v.iter())?;
        // Scale by the largest entry first so that the squared norm neither overflows nor
        // underflows.
        let m = v.amax();
        if m == 0.0 {
            return Err(ManifoldError::NotUnitVector { what: "S^n point", norm: 0.0, tolerance: UNIT_NORM_TOLERANCE });
        }
        let s = v / m;
        let n = s.norm();
        Ok(UnitVector(s / n))
    }

    /// Wraps a vector that the caller guarantees to be unit (not re-checked).
    #[must_use]
    pub fn new_unchecked(v: DVector<f64>) -> Self {
        UnitVector(v)
    }

    /// The ambient length n + 1.
    #[must_use]
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Always `false` for a valid point (kept for the `len` / `is_empty` pair).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The entries.
    #[must_use]
    pub fn as_vector(&self) -> &DVector<f64> {
        &self.0
    }

    /// The entries as a slice.
    #[must_use]
    pub fn as_slice(&self) -> &[f64] {
        self.0.as_slice()
    }

    /// `−x`.
    #[must_use]
    pub fn antipode(&self) -> Self {
        UnitVector(-&self.0)
    }
}

impl TryFrom<Vec<f64>> for UnitVector {
    type Error = ManifoldError;
    fn try_from(v: Vec<f64>) -> Result<Self, Self::Error> {
        Self::try_new(DVector::from_vec(v))
    }
}

impl From<UnitVector> for Vec<f64> {
    fn from(x: UnitVector) -> Self {
        x.0.as_slice().to_vec()
    }
}

/// The sphere Sⁿ = {x ∈ Rⁿ⁺¹ : ‖x‖ = 1}, n ≥ 1, with the metric induced by Rⁿ⁺¹.
///
/// Points are [`UnitVector`]s of length n + 1, tangent vectors at x are `DVector`s of length
/// n + 1 orthogonal to x, and intrinsic coordinates (n numbers) are taken in the frame
/// `E_i(x) = Γ_{o→x}(e_i)` of the module docs. For S³ as rotations, [`crate::Sphere3`] is the
/// fast special case with the quaternion frame.
///
/// ```
/// use grl_manifold::{Manifold, Sphere, UnitVector};
/// let s2 = Sphere::S2;
/// let north = UnitVector::try_from_slice(&[0.0, 0.0, 1.0]).unwrap();
/// let east = UnitVector::try_from_slice(&[1.0, 0.0, 0.0]).unwrap();
/// assert!((s2.dist(&north, &east) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "SphereRepr", into = "SphereRepr")]
pub struct Sphere {
    n: usize,
}

#[derive(Serialize, Deserialize)]
struct SphereRepr {
    n: usize,
}

impl TryFrom<SphereRepr> for Sphere {
    type Error = ManifoldError;
    fn try_from(r: SphereRepr) -> Result<Self, Self::Error> {
        Sphere::new(r.n)
    }
}

impl From<Sphere> for SphereRepr {
    fn from(s: Sphere) -> Self {
        SphereRepr { n: s.n }
    }
}

impl Sphere {
    /// The circle S¹ (angles).
    pub const S1: Sphere = Sphere { n: 1 };
    /// The sphere S² (directions in R³).
    pub const S2: Sphere = Sphere { n: 2 };

    /// Sⁿ for n ≥ 1.
    ///
    /// # Errors
    ///
    /// [`ManifoldError::InvalidDimension`] for n = 0 (S⁰ is two points, with no tangent space)
    /// and above [`Sphere::MAX_N`].
    pub fn new(n: usize) -> Result<Self, ManifoldError> {
        if n == 0 || n > Self::MAX_N {
            return Err(ManifoldError::InvalidDimension { what: "sphere S^n", got: n, min: 1, max: Self::MAX_N });
        }
        Ok(Sphere { n })
    }

    /// The largest n: a point's n + 1 entries of 8 bytes must fit one allocation (at most
    /// `isize::MAX` bytes). Any practical limit is lower and belongs to the caller (e.g. a size
    /// limit on the wire).
    pub const MAX_N: usize = isize::MAX as usize / 8 - 1;

    /// n.
    #[must_use]
    pub fn n(&self) -> usize {
        self.n
    }

    /// The ambient length n + 1 of points and tangent vectors.
    #[must_use]
    pub fn ambient_dim(&self) -> usize {
        self.n + 1
    }

    /// The origin `o = e_0 = (1, 0, …, 0)`, where the frame is the standard basis (for n = 3,
    /// the identity quaternion).
    #[must_use]
    pub fn origin(&self) -> UnitVector {
        let mut v = DVector::zeros(self.n + 1);
        v[0] = 1.0;
        UnitVector(v)
    }

    /// A point of this sphere from its n + 1 entries (length and norm checked; re-normalised).
    ///
    /// # Errors
    ///
    /// [`ManifoldError::DimensionMismatch`], or the errors of [`UnitVector::try_new`].
    pub fn point(&self, values: &[f64]) -> Result<UnitVector, ManifoldError> {
        ensure_len("S^n point", self.n + 1, values.len())?;
        UnitVector::try_from_slice(values)
    }

    /// Checks that `p` has this sphere's length n + 1 (points are unit by construction).
    pub fn check_point(&self, p: &UnitVector) -> Result<(), ManifoldError> {
        ensure_len("S^n point", self.n + 1, p.len())
    }

    fn check_tangent(&self, v: &DVector<f64>) -> Result<(), ManifoldError> {
        ensure_len("S^n tangent vector", self.n + 1, v.len())?;
        ensure_finite("S^n tangent vector", v.iter())
    }

    /// The frame `E_1(x), …, E_n(x)` of the module docs as the columns of an (n + 1) × n
    /// matrix: orthonormal, tangent at x, the standard basis at the origin.
    pub fn frame(&self, x: &UnitVector) -> Result<DMatrix<f64>, ManifoldError> {
        self.check_point(x)?;
        let mut f = DMatrix::zeros(self.n + 1, self.n);
        let mut e = vec![0.0; self.n];
        for i in 0..self.n {
            e[i] = 1.0;
            frame_apply(x.as_slice(), &e, f.column_mut(i).as_mut_slice());
            e[i] = 0.0;
        }
        Ok(f)
    }
}

/// `β = 1/(1 + x₀)` of the frame at x, evaluated as `(1 − x₀)/s²` (`s² = Σ_{j≥1} x_j²`) when
/// `x₀ < 0` to avoid the cancellation in `1 + x₀`; `None` at −o (`s < 1e-150`).
#[inline]
fn frame_beta(x: &[f64]) -> Option<f64> {
    let x0 = x[0];
    if x0 >= 0.0 {
        return Some(1.0 / (1.0 + x0));
    }
    let s2: f64 = x[1..].iter().map(|t| t * t).sum();
    if s2 < FRAME_SINGULAR_TAIL * FRAME_SINGULAR_TAIL { None } else { Some((1.0 - x0) / s2) }
}

/// `out = Σ_i c_i E_i(x)`: with `τ = Σ_{j≥1} x_j c_j`, `out₀ = −τ` and `out_j = c_j − β τ x_j`;
/// at −o, `c` with its first entry negated (`E_1(−o) = −e_1`).
#[inline]
fn frame_apply(x: &[f64], c: &[f64], out: &mut [f64]) {
    let tail = &x[1..];
    match frame_beta(x) {
        Some(beta) => {
            let tau: f64 = tail.iter().zip(c).map(|(a, b)| a * b).sum();
            out[0] = -tau;
            for ((o, &cj), &xj) in out[1..].iter_mut().zip(c).zip(tail) {
                *o = cj - beta * tau * xj;
            }
        }
        None => {
            out[0] = 0.0;
            out[1..].copy_from_slice(c);
            out[1] = -out[1];
        }
    }
}

/// `out_i = ⟨E_i(x), v⟩ = v_i − x_i (v₀ + β Σ_{j≥1} x_j v_j)`; at −o, `v₁..v_n` with the first
/// negated.
#[inline]
fn frame_coords(x: &[f64], v: &[f64], out: &mut [f64]) {
    let tail = &x[1..];
    match frame_beta(x) {
        Some(beta) => {
            let t: f64 = tail.iter().zip(&v[1..]).map(|(a, b)| a * b).sum();
            let k = v[0] + beta * t;
            for ((o, &vi), &xi) in out.iter_mut().zip(&v[1..]).zip(tail) {
                *o = vi - xi * k;
            }
        }
        None => {
            out.copy_from_slice(&v[1..]);
            out[0] = -out[0];
        }
    }
}

/// `‖y − c x‖` for `c = xᵀy`: `sin θ` for unit x, y.
fn sin_between(x: &[f64], y: &[f64], c: f64) -> f64 {
    x.iter().zip(y).map(|(a, b)| (b - c * a).powi(2)).sum::<f64>().sqrt()
}

/// `v ← v − (yᵀv)/(1 + xᵀy) (x + y)`, in place, with `1 + xᵀy` from `one_plus_cos` (no
/// cancellation near the antipode; `Antipodal` there).
fn transport_in_place(x: &[f64], y: &[f64], v: &mut [f64]) -> Result<(), ManifoldError> {
    let c = dot(x, y);
    let denom = one_plus_cos(c, || sin_between(x, y, c))?;
    let k = dot(y, v) / denom;
    for ((vi, &xi), &yi) in v.iter_mut().zip(x).zip(y) {
        *vi -= k * (xi + yi);
    }
    Ok(())
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(s, t)| s * t).sum()
}

fn norm(v: &[f64]) -> f64 {
    dot(v, v).sqrt()
}

/// `v ← Exp_x(v) = x cos t + v sin t / t` for `t = ‖v‖` (given, so that the fused map can pass
/// `‖c‖`, equal by isometry, without waiting for v), re-normalised, in place; `v` must be finite.
fn exp_in_place(x: &[f64], v: &mut [f64], t: f64) {
    let (c, sinc) = cos_sinc(t);
    for (vi, &xi) in v.iter_mut().zip(x) {
        *vi = xi * c + *vi * sinc;
    }
    let k = 1.0 / norm(v);
    for vi in v.iter_mut() {
        *vi *= k;
    }
}

impl Manifold for Sphere {
    type Point = UnitVector;
    type Tangent = DVector<f64>;

    fn dim(&self) -> usize {
        self.n
    }

    /// `Exp_x(v) = x cos‖v‖ + (v/‖v‖) sin‖v‖`, with `sin t / t` by its Taylor series near 0;
    /// the result is re-normalised.
    fn exp(&self, base: &UnitVector, v: &DVector<f64>) -> Result<UnitVector, ManifoldError> {
        self.check_point(base)?;
        self.check_tangent(v)?;
        let mut out = v.clone();
        exp_in_place(base.as_slice(), out.as_mut_slice(), v.norm());
        Ok(UnitVector(out))
    }

    /// `Log_x(y) = (y − (xᵀy)x)/‖y − (xᵀy)x‖ · d(x, y)`, the angle as
    /// `atan2(‖y − (xᵀy)x‖, xᵀy)`; [`ManifoldError::Antipodal`] when `xᵀy < 0` and
    /// `‖y − (xᵀy)x‖ < 1e-9`.
    fn log(&self, base: &UnitVector, y: &UnitVector) -> Result<DVector<f64>, ManifoldError> {
        self.check_point(base)?;
        self.check_point(y)?;
        let c = base.0.dot(&y.0);
        let u = &y.0 - &base.0 * c;
        let scale = log_scale(c, u.norm())?;
        Ok(u * scale)
    }

    /// `d(x, y) = arccos(xᵀy)`, computed as `atan2(‖y − (xᵀy)x‖, xᵀy)`; NaN for points of
    /// another length.
    fn dist(&self, x: &UnitVector, y: &UnitVector) -> f64 {
        if self.check_point(x).is_err() || self.check_point(y).is_err() {
            return f64::NAN;
        }
        let c = x.0.dot(&y.0);
        sin_between(x.as_slice(), y.as_slice(), c).atan2(c)
    }

    /// `Γ_{x→y}(v) = v − (yᵀv)/(1 + xᵀy) · (x + y)`, with `1 + xᵀy = sin²θ/(1 − cos θ)` for
    /// `xᵀy < 0` (see [`crate::Sphere3`]); antipodal points are an error.
    fn transport(&self, from: &UnitVector, to: &UnitVector, v: &DVector<f64>) -> Result<DVector<f64>, ManifoldError> {
        self.check_point(from)?;
        self.check_point(to)?;
        self.check_tangent(v)?;
        let mut out = v.clone();
        transport_in_place(from.as_slice(), to.as_slice(), out.as_mut_slice())?;
        Ok(out)
    }

    fn inner(&self, _base: &UnitVector, u: &DVector<f64>, v: &DVector<f64>) -> f64 {
        if u.len() != v.len() {
            return f64::NAN;
        }
        u.dot(v)
    }

    /// `Exp_L(Γ_{P→L}(Σ c_i E_i(P)))` in one buffer: frame, transport and exp in place.
    fn exp_transported_coords(
        &self,
        from: &UnitVector,
        to: &UnitVector,
        coords: &[f64],
    ) -> Result<UnitVector, ManifoldError> {
        self.check_point(from)?;
        self.check_point(to)?;
        ensure_len("S^n tangent coordinates", self.n, coords.len())?;
        ensure_finite("S^n tangent coordinates", coords.iter())?;
        let mut w = DVector::zeros(self.n + 1);
        frame_apply(from.as_slice(), coords, w.as_mut_slice());
        transport_in_place(from.as_slice(), to.as_slice(), w.as_mut_slice())?;
        // ‖Γ(Σ cᵢ Eᵢ)‖ = ‖c‖: the frame is orthonormal and transport an isometry
        exp_in_place(to.as_slice(), w.as_mut_slice(), norm(coords));
        Ok(UnitVector(w))
    }

    /// `c_i = ⟨E_i(x), v⟩`; NaN when `base` or `v` has another length.
    fn write_coords(&self, base: &UnitVector, v: &DVector<f64>, out: &mut [f64]) {
        if base.len() != self.n + 1 || v.len() != self.n + 1 || out.len() != self.n {
            out.fill(f64::NAN);
            return;
        }
        frame_coords(base.as_slice(), v.as_slice(), out);
    }

    fn from_coords(&self, base: &UnitVector, coords: &[f64]) -> Result<DVector<f64>, ManifoldError> {
        self.check_point(base)?;
        ensure_len("S^n tangent coordinates", self.n, coords.len())?;
        ensure_finite("S^n tangent coordinates", coords.iter())?;
        let mut v = DVector::zeros(self.n + 1);
        frame_apply(base.as_slice(), coords, v.as_mut_slice());
        Ok(v)
    }

    fn validate_point(&self, p: &UnitVector) -> Result<(), ManifoldError> {
        self.check_point(p)?;
        ensure_finite("S^n point", p.0.iter())?;
        let norm = p.0.norm();
        if (norm - 1.0).abs() > 1e-12 {
            return Err(ManifoldError::NotUnitVector { what: "S^n point", norm, tolerance: 1e-12 });
        }
        Ok(())
    }

    /// `|xᵀv|`; ∞ for a vector of another length.
    fn tangent_residual(&self, base: &UnitVector, v: &DVector<f64>) -> f64 {
        if base.len() != v.len() {
            return f64::INFINITY;
        }
        base.0.dot(v).abs()
    }

    fn injectivity_radius(&self) -> f64 {
        std::f64::consts::PI
    }

    /// Uniform on Sⁿ (a normalised standard Gaussian vector).
    fn random_point(&self, rng: &mut dyn RngCore) -> UnitVector {
        loop {
            let v = DVector::from_fn(self.n + 1, |_, _| {
                <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng)
            });
            let n = v.norm();
            if n > 1e-6 {
                return UnitVector(v / n);
            }
        }
    }
}

//! What a manifold registers to become a session's action (or state) space.
//!
//! A manifold kind is one folder of this crate (`src/<kind>/`): its math (`mod.rs`, the
//! [`Manifold`] implementation) and its registration (`kind.rs`, the [`Kind`] implementation
//! below), plus one line in [`crate::registry`]. From that line the crate generates the
//! run-time enums [`crate::Component`], [`crate::ComponentPoint`] and
//! [`crate::ComponentTangent`] and every dispatch over them; the wire (`grl-proto`'s named
//! manifolds and points), the Python extension's configuration and the law suite
//! (`tests/manifold_laws.rs`, every registered kind) reach a kind only through this trait, so
//! none of them changes when a kind is added (docs/geometry.md, "Adding a manifold").

use crate::{Manifold, ManifoldError};
use nalgebra::DVector;

/// A manifold that a session can use: names, parameters and flat values on the wire, and the
/// hooks of the parameterizations that are not plain G-RL.
///
/// Flat values are a point's ambient coordinates in numpy (row-major) order, the layout of the
/// wire and of the Python package: `(w, x, y, z)` for a quaternion, the d·d entries of an SPD
/// matrix, the n + 1 entries of a point of Sⁿ.
pub trait Kind: Manifold + Copy + Sized {
    /// The name on the wire (`NamedManifold.name`, `NamedPoint.manifold`), in the Python
    /// package (`spec.manifold(name, …)`) and in the extension's JSON (`"kind"`).
    const NAME: &'static str;
    /// What the parameters are, for `--help`-style messages (e.g. `"[n]: S^n, n in 1..=64"`).
    const PARAMS: &'static str;
    /// The kind of point, for error messages (e.g. `"quaternion"`).
    const POINT_KIND: &'static str;
    /// The kind of tangent vector, for error messages.
    const TANGENT_KIND: &'static str;
    /// The most flat values a point of any instance has within the session limits (a wire
    /// point is refused above it before anything is allocated).
    const MAX_VALUES: usize;
    /// Whether the kind is a Lie group whose coordinates are left-trivialised, so that the
    /// translated local maps ([`Kind::left_translated_exp`], …) apply.
    const LIE_GROUP: bool = false;

    /// The instance from its wire parameters, within the session limits.
    ///
    /// # Errors
    ///
    /// [`ManifoldError::InvalidParams`] for a wrong count or a value out of range.
    fn from_params(params: &[u32]) -> Result<Self, ManifoldError>;

    /// The wire parameters ([`Kind::from_params`] of them gives `self` back).
    fn params(&self) -> Vec<u32>;

    /// The natural origin (identity quaternion, identity matrix, zero vector, e₀): a G-RL base P
    /// or a baseline's centre when none is given.
    fn origin(&self) -> Self::Point;

    /// The shape of a point's flat values (`[4]`, `[d, d]`, `[n]`, `[n + 1]`).
    fn point_shape(&self) -> Vec<usize>;

    /// Appends `p`'s flat values to `out`.
    fn write_values(p: &Self::Point, out: &mut Vec<f64>);

    /// A point from flat values whose instance is not known yet (a self-describing wire point):
    /// the size is read from the number of values, at most [`Kind::MAX_VALUES`].
    ///
    /// # Errors
    ///
    /// The point constructor's [`ManifoldError`] (non-finite, non-unit, not SPD, a length that
    /// no instance has).
    fn point_from_values(values: &[f64]) -> Result<Self::Point, ManifoldError>;

    /// The instance a point belongs to, read from its size (for the distance between two points
    /// of a task, [`crate::ComponentPoint::task_distance`]); options that do not change the
    /// metric (e.g. SPD's transport) are their defaults.
    fn of_point(p: &Self::Point) -> Self;

    /// Checks that `p` is a point of this instance (its size); points are valid by construction.
    fn check_point(&self, p: &Self::Point) -> Result<(), ManifoldError>;

    /// Whether `v` has the size of this instance's tangent vectors.
    fn tangent_fits(&self, v: &Self::Tangent) -> bool;

    /// The instances the generic law suite checks, each with the standard deviation of its
    /// random tangent coordinates.
    fn law_instances() -> Vec<(Self, f64)>;

    /// The distance a *task* measures (rewards, tracking errors); the geodesic distance unless
    /// the kind identifies points (S³: `q` and `−q` are one orientation).
    fn task_distance(&self, a: &Self::Point, b: &Self::Point) -> f64 {
        self.dist(a, b)
    }

    /// The representative of `p` a G-RL action is returned as, given its local base (S³: the
    /// hemisphere of the base, as the paper learns on one hemisphere); `p` itself by default.
    fn near(&self, p: Self::Point, _reference: &Self::Point) -> Self::Point {
        p
    }

    /// Whether the kind's learner values *are* its points (Rⁿ): its default parameterization is
    /// then passthrough, and G-RL reduces to it.
    fn is_vector_space(&self) -> bool {
        false
    }

    /// The normalisation baseline (GPP) `x ↦ π(P + x)`, for kinds that are a level set of their
    /// flat values' space: the learner gives as many values as a point has, and the result is
    /// the nearest point of the manifold to `P + x` (on spheres `(P + x)/‖P + x‖`, P when that
    /// is 0). `None`: the kind has no such baseline.
    fn normalized(&self, _centre: &Self::Point, _x: &[f64]) -> Option<Result<Self::Point, ManifoldError>> {
        None
    }

    /// Lie-group kinds: the body-frame step `L · Exp(c)` of the coordinates c
    /// (`grl-actions`' left-translation local map). `None` for kinds that are not groups.
    fn left_translated_exp(&self, _l: &Self::Point, _c: &[f64]) -> Option<Result<Self::Point, ManifoldError>> {
        None
    }

    /// Lie-group kinds: the space-frame step `Exp(Ad_P c) · L`.
    fn right_translated_exp(
        &self,
        _p: &Self::Point,
        _l: &Self::Point,
        _c: &[f64],
    ) -> Option<Result<Self::Point, ManifoldError>> {
        None
    }

    /// Lie-group kinds: the inverse of [`Kind::left_translated_exp`], `Log(L⁻¹ · t)`.
    fn left_translated_log(&self, _l: &Self::Point, _t: &Self::Point) -> Option<Result<DVector<f64>, ManifoldError>> {
        None
    }

    /// Lie-group kinds: the inverse of [`Kind::right_translated_exp`], `Ad_{P⁻¹} Log(t · L⁻¹)`.
    fn right_translated_log(
        &self,
        _p: &Self::Point,
        _l: &Self::Point,
        _t: &Self::Point,
    ) -> Option<Result<DVector<f64>, ManifoldError>> {
        None
    }
}

/// Reads exactly `N` parameters, or says how many the kind takes.
pub(crate) fn params_exactly<const N: usize>(kind: &'static str, params: &[u32]) -> Result<[u32; N], ManifoldError> {
    <[u32; N]>::try_from(params).map_err(|_| ManifoldError::InvalidParams {
        kind,
        message: format!("takes {N} parameter(s), got {}", params.len()),
    })
}

/// A size parameter in `1..=max`.
pub(crate) fn size_param(kind: &'static str, what: &'static str, value: u32, max: u32) -> Result<usize, ManifoldError> {
    if value == 0 || value > max {
        return Err(ManifoldError::InvalidParams {
            kind,
            message: format!("{what} must be in 1..={max}, got {value}"),
        });
    }
    Ok(value as usize)
}

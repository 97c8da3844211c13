//! Products of S³, SPD(d) and Rⁿ, chosen at run time (e.g. from a session's configuration).
//!
//! A [`Component`] is any one of the three manifolds; it implements [`Manifold`] by dispatching
//! on its kind, with points and tangents as the enums [`ComponentPoint`] and
//! [`ComponentTangent`]. A [`Product`] of components is again a [`Manifold`] whose points and
//! tangents are vectors of those, operations act component-wise, the metric is the sum, and
//! coordinates are concatenated in component order (paper eq. (5)–(7)).

use crate::{Euclidean, Manifold, ManifoldError, Spd, SpdMatrix, Sphere3, UnitQuat};
use nalgebra::{DMatrix, DVector, Vector4};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// One factor of a product manifold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Component {
    /// Unit quaternions.
    Sphere3(Sphere3),
    /// SPD(d) matrices.
    Spd(Spd),
    /// Rⁿ.
    Euclidean(Euclidean),
}

/// A point of one [`Component`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComponentPoint {
    /// A unit quaternion.
    Quat(UnitQuat),
    /// An SPD matrix.
    Spd(SpdMatrix),
    /// A Euclidean vector.
    Vector(DVector<f64>),
}

/// A tangent vector of one [`Component`].
#[derive(Debug, Clone, PartialEq)]
pub enum ComponentTangent {
    /// A 4-vector orthogonal to the base quaternion.
    Quat(Vector4<f64>),
    /// A symmetric matrix.
    Spd(DMatrix<f64>),
    /// A Euclidean vector.
    Vector(DVector<f64>),
}

impl ComponentPoint {
    /// The kind of value, for error messages.
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            ComponentPoint::Quat(_) => "quaternion",
            ComponentPoint::Spd(_) => "SPD matrix",
            ComponentPoint::Vector(_) => "Euclidean vector",
        }
    }

    /// The distance a *task* measures between two points of the same kind, or `None` for points
    /// of different kinds or sizes: on S³ the rotation angle `arccos |⟨q₁, q₂⟩|`
    /// ([`UnitQuat::antipodal_dist`]: `q` and `−q` are the same orientation); on SPD(d) the
    /// affine-invariant distance `‖log(Σ₁^{-1/2} Σ₂ Σ₁^{-1/2})‖_F`; on Rⁿ the Euclidean distance.
    /// Rewards `exp(−d)` and tracking errors use it.
    #[must_use]
    pub fn task_distance(&self, other: &ComponentPoint) -> Option<f64> {
        match (self, other) {
            (ComponentPoint::Quat(a), ComponentPoint::Quat(b)) => Some(a.antipodal_dist(b)),
            (ComponentPoint::Spd(a), ComponentPoint::Spd(b)) if a.d() == b.d() => Some(Spd::new(a.d()).dist(a, b)),
            (ComponentPoint::Vector(a), ComponentPoint::Vector(b)) if a.len() == b.len() => Some((a - b).norm()),
            _ => None,
        }
    }
}

impl ComponentTangent {
    fn kind(&self) -> &'static str {
        match self {
            ComponentTangent::Quat(_) => "quaternion tangent",
            ComponentTangent::Spd(_) => "symmetric matrix",
            ComponentTangent::Vector(_) => "Euclidean vector",
        }
    }
}

impl Component {
    /// The kind of point this component takes, for error messages.
    #[must_use]
    pub fn point_kind(&self) -> &'static str {
        match self {
            Component::Sphere3(_) => "quaternion",
            Component::Spd(_) => "SPD matrix",
            Component::Euclidean(_) => "Euclidean vector",
        }
    }

    /// Checks that a tangent has this component's kind and size.
    fn check_tangent_size(&self, v: &ComponentTangent) -> Result<(), ManifoldError> {
        let ok = match (self, v) {
            (Component::Sphere3(_), ComponentTangent::Quat(_)) => true,
            (Component::Spd(m), ComponentTangent::Spd(t)) => t.nrows() == m.d() && t.ncols() == m.d(),
            (Component::Euclidean(m), ComponentTangent::Vector(t)) => t.len() == m.dim(),
            _ => false,
        };
        if ok { Ok(()) } else { Err(mismatch(tangent_kind(self), v.kind())) }
    }

    /// Checks that `p` is a point of this component (kind and size).
    pub fn check_point(&self, p: &ComponentPoint) -> Result<(), ManifoldError> {
        match (self, p) {
            (Component::Sphere3(_), ComponentPoint::Quat(_)) => Ok(()),
            (Component::Spd(m), ComponentPoint::Spd(s)) => m.check_point(s),
            (Component::Euclidean(m), ComponentPoint::Vector(v)) => m.check_point(v),
            _ => Err(mismatch(self.point_kind(), p.kind())),
        }
    }
}

fn mismatch(expected: &'static str, got: &'static str) -> ManifoldError {
    ManifoldError::ComponentMismatch { index: 0, expected, got }
}

fn tangent_kind(c: &Component) -> &'static str {
    match c {
        Component::Sphere3(_) => "quaternion tangent",
        Component::Spd(_) => "symmetric matrix",
        Component::Euclidean(_) => "Euclidean vector",
    }
}

impl Manifold for Component {
    type Point = ComponentPoint;
    type Tangent = ComponentTangent;

    fn dim(&self) -> usize {
        match self {
            Component::Sphere3(m) => m.dim(),
            Component::Spd(m) => m.dim(),
            Component::Euclidean(m) => m.dim(),
        }
    }

    fn exp(&self, base: &ComponentPoint, v: &ComponentTangent) -> Result<ComponentPoint, ManifoldError> {
        self.check_point(base)?;
        self.check_tangent_size(v)?;
        match (self, base, v) {
            (Component::Sphere3(m), ComponentPoint::Quat(b), ComponentTangent::Quat(v)) => {
                m.exp(b, v).map(ComponentPoint::Quat)
            }
            (Component::Spd(m), ComponentPoint::Spd(b), ComponentTangent::Spd(v)) => {
                m.exp(b, v).map(ComponentPoint::Spd)
            }
            (Component::Euclidean(m), ComponentPoint::Vector(b), ComponentTangent::Vector(v)) => {
                m.exp(b, v).map(ComponentPoint::Vector)
            }
            (c, b, v) => {
                self.check_point(b)?;
                Err(mismatch(tangent_kind(c), v.kind()))
            }
        }
    }

    fn log(&self, base: &ComponentPoint, y: &ComponentPoint) -> Result<ComponentTangent, ManifoldError> {
        self.check_point(base)?;
        self.check_point(y)?;
        match (self, base, y) {
            (Component::Sphere3(m), ComponentPoint::Quat(b), ComponentPoint::Quat(y)) => {
                m.log(b, y).map(ComponentTangent::Quat)
            }
            (Component::Spd(m), ComponentPoint::Spd(b), ComponentPoint::Spd(y)) => {
                m.log(b, y).map(ComponentTangent::Spd)
            }
            (Component::Euclidean(m), ComponentPoint::Vector(b), ComponentPoint::Vector(y)) => {
                m.log(b, y).map(ComponentTangent::Vector)
            }
            (_, b, y) => {
                self.check_point(b)?;
                self.check_point(y)?;
                Err(mismatch(self.point_kind(), y.kind()))
            }
        }
    }

    fn dist(&self, x: &ComponentPoint, y: &ComponentPoint) -> f64 {
        if self.check_point(x).is_err() || self.check_point(y).is_err() {
            return f64::NAN;
        }
        match (self, x, y) {
            (Component::Sphere3(m), ComponentPoint::Quat(x), ComponentPoint::Quat(y)) => m.dist(x, y),
            (Component::Spd(m), ComponentPoint::Spd(x), ComponentPoint::Spd(y)) => m.dist(x, y),
            (Component::Euclidean(m), ComponentPoint::Vector(x), ComponentPoint::Vector(y)) => m.dist(x, y),
            _ => f64::NAN,
        }
    }

    fn transport(
        &self,
        from: &ComponentPoint,
        to: &ComponentPoint,
        v: &ComponentTangent,
    ) -> Result<ComponentTangent, ManifoldError> {
        self.check_point(from)?;
        self.check_point(to)?;
        self.check_tangent_size(v)?;
        match (self, from, to, v) {
            (Component::Sphere3(m), ComponentPoint::Quat(a), ComponentPoint::Quat(b), ComponentTangent::Quat(v)) => {
                m.transport(a, b, v).map(ComponentTangent::Quat)
            }
            (Component::Spd(m), ComponentPoint::Spd(a), ComponentPoint::Spd(b), ComponentTangent::Spd(v)) => {
                m.transport(a, b, v).map(ComponentTangent::Spd)
            }
            (
                Component::Euclidean(m),
                ComponentPoint::Vector(a),
                ComponentPoint::Vector(b),
                ComponentTangent::Vector(v),
            ) => m.transport(a, b, v).map(ComponentTangent::Vector),
            (c, a, b, v) => {
                self.check_point(a)?;
                self.check_point(b)?;
                Err(mismatch(tangent_kind(c), v.kind()))
            }
        }
    }

    fn exp_transported_coords(
        &self,
        from: &ComponentPoint,
        to: &ComponentPoint,
        coords: &[f64],
    ) -> Result<ComponentPoint, ManifoldError> {
        self.check_point(from)?;
        self.check_point(to)?;
        match (self, from, to) {
            (Component::Sphere3(m), ComponentPoint::Quat(a), ComponentPoint::Quat(b)) => {
                m.exp_transported_coords(a, b, coords).map(ComponentPoint::Quat)
            }
            (Component::Spd(m), ComponentPoint::Spd(a), ComponentPoint::Spd(b)) => {
                m.exp_transported_coords(a, b, coords).map(ComponentPoint::Spd)
            }
            (Component::Euclidean(m), ComponentPoint::Vector(a), ComponentPoint::Vector(b)) => {
                m.exp_transported_coords(a, b, coords).map(ComponentPoint::Vector)
            }
            (c, a, _) => Err(mismatch(c.point_kind(), a.kind())),
        }
    }

    fn inner(&self, base: &ComponentPoint, u: &ComponentTangent, v: &ComponentTangent) -> f64 {
        match (self, base, u, v) {
            (Component::Sphere3(m), ComponentPoint::Quat(b), ComponentTangent::Quat(u), ComponentTangent::Quat(v)) => {
                m.inner(b, u, v)
            }
            (Component::Spd(m), ComponentPoint::Spd(b), ComponentTangent::Spd(u), ComponentTangent::Spd(v)) => {
                m.inner(b, u, v)
            }
            (
                Component::Euclidean(m),
                ComponentPoint::Vector(b),
                ComponentTangent::Vector(u),
                ComponentTangent::Vector(v),
            ) => m.inner(b, u, v),
            _ => f64::NAN,
        }
    }

    fn write_coords(&self, base: &ComponentPoint, v: &ComponentTangent, out: &mut [f64]) {
        match (self, base, v) {
            (Component::Sphere3(m), ComponentPoint::Quat(b), ComponentTangent::Quat(v)) => m.write_coords(b, v, out),
            (Component::Spd(m), ComponentPoint::Spd(b), ComponentTangent::Spd(v)) => m.write_coords(b, v, out),
            (Component::Euclidean(m), ComponentPoint::Vector(b), ComponentTangent::Vector(v)) => {
                m.write_coords(b, v, out)
            }
            _ => out.fill(f64::NAN),
        }
    }

    fn from_coords(&self, base: &ComponentPoint, coords: &[f64]) -> Result<ComponentTangent, ManifoldError> {
        match (self, base) {
            (Component::Sphere3(m), ComponentPoint::Quat(b)) => m.from_coords(b, coords).map(ComponentTangent::Quat),
            (Component::Spd(m), ComponentPoint::Spd(b)) => m.from_coords(b, coords).map(ComponentTangent::Spd),
            (Component::Euclidean(m), ComponentPoint::Vector(b)) => {
                m.from_coords(b, coords).map(ComponentTangent::Vector)
            }
            (c, b) => Err(mismatch(c.point_kind(), b.kind())),
        }
    }

    fn validate_point(&self, p: &ComponentPoint) -> Result<(), ManifoldError> {
        match (self, p) {
            (Component::Sphere3(m), ComponentPoint::Quat(x)) => m.validate_point(x),
            (Component::Spd(m), ComponentPoint::Spd(x)) => m.validate_point(x),
            (Component::Euclidean(m), ComponentPoint::Vector(x)) => m.validate_point(x),
            (c, p) => Err(mismatch(c.point_kind(), p.kind())),
        }
    }

    fn tangent_residual(&self, base: &ComponentPoint, v: &ComponentTangent) -> f64 {
        match (self, base, v) {
            (Component::Sphere3(m), ComponentPoint::Quat(b), ComponentTangent::Quat(v)) => m.tangent_residual(b, v),
            (Component::Spd(m), ComponentPoint::Spd(b), ComponentTangent::Spd(v)) => m.tangent_residual(b, v),
            (Component::Euclidean(m), ComponentPoint::Vector(b), ComponentTangent::Vector(v)) => {
                m.tangent_residual(b, v)
            }
            _ => f64::INFINITY,
        }
    }

    fn injectivity_radius(&self) -> f64 {
        match self {
            Component::Sphere3(m) => m.injectivity_radius(),
            Component::Spd(m) => m.injectivity_radius(),
            Component::Euclidean(m) => m.injectivity_radius(),
        }
    }

    fn random_point(&self, rng: &mut dyn RngCore) -> ComponentPoint {
        match self {
            Component::Sphere3(m) => ComponentPoint::Quat(m.random_point(rng)),
            Component::Spd(m) => ComponentPoint::Spd(m.random_point(rng)),
            Component::Euclidean(m) => ComponentPoint::Vector(m.random_point(rng)),
        }
    }
}

/// The product `M₁ × … × Mₖ` of components, in order.
///
/// Points and tangents are `Vec`s with one entry per component; the metric is the sum of the
/// components' metrics; intrinsic coordinates are the components' coordinates concatenated in
/// component order. Errors name the component they come from ([`ManifoldError::InComponent`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Product {
    components: Vec<Component>,
    /// `offsets[i]..offsets[i + 1]` are component i's coordinates.
    offsets: Vec<usize>,
}

impl Product {
    /// The product of `components` (at least one).
    #[must_use]
    pub fn new(components: Vec<Component>) -> Self {
        let mut offsets = Vec::with_capacity(components.len() + 1);
        offsets.push(0);
        for c in &components {
            offsets.push(offsets.last().copied().unwrap_or(0) + c.dim());
        }
        Product { components, offsets }
    }

    /// The factors.
    #[must_use]
    pub fn components(&self) -> &[Component] {
        &self.components
    }

    /// The coordinate range of component `i`.
    #[must_use]
    pub fn coord_range(&self, i: usize) -> std::ops::Range<usize> {
        self.offsets[i]..self.offsets[i + 1]
    }

    /// Checks that `p` has one valid point per component.
    pub fn check_point(&self, p: &[ComponentPoint]) -> Result<(), ManifoldError> {
        self.check_len("product point", p.len())?;
        for (i, (c, x)) in self.components.iter().zip(p).enumerate() {
            c.check_point(x).map_err(|e| e.in_component(i))?;
        }
        Ok(())
    }

    fn check_len(&self, what: &'static str, got: usize) -> Result<(), ManifoldError> {
        crate::error::ensure_len(what, self.components.len(), got)
    }
}

impl Manifold for Product {
    type Point = Vec<ComponentPoint>;
    type Tangent = Vec<ComponentTangent>;

    fn dim(&self) -> usize {
        self.offsets.last().copied().unwrap_or(0)
    }

    fn exp(&self, base: &Self::Point, v: &Self::Tangent) -> Result<Self::Point, ManifoldError> {
        self.check_len("product point", base.len())?;
        self.check_len("product tangent", v.len())?;
        self.components
            .iter()
            .zip(base.iter().zip(v))
            .enumerate()
            .map(|(i, (c, (b, v)))| c.exp(b, v).map_err(|e| e.in_component(i)))
            .collect()
    }

    fn log(&self, base: &Self::Point, y: &Self::Point) -> Result<Self::Tangent, ManifoldError> {
        self.check_len("product point", base.len())?;
        self.check_len("product point", y.len())?;
        self.components
            .iter()
            .zip(base.iter().zip(y))
            .enumerate()
            .map(|(i, (c, (b, y)))| c.log(b, y).map_err(|e| e.in_component(i)))
            .collect()
    }

    /// `sqrt(Σᵢ dᵢ²)`.
    fn dist(&self, x: &Self::Point, y: &Self::Point) -> f64 {
        if x.len() != self.components.len() || y.len() != self.components.len() {
            return f64::NAN;
        }
        self.components.iter().zip(x.iter().zip(y)).map(|(c, (x, y))| c.dist(x, y).powi(2)).sum::<f64>().sqrt()
    }

    fn transport(
        &self,
        from: &Self::Point,
        to: &Self::Point,
        v: &Self::Tangent,
    ) -> Result<Self::Tangent, ManifoldError> {
        self.check_len("product point", from.len())?;
        self.check_len("product point", to.len())?;
        self.check_len("product tangent", v.len())?;
        (0..self.components.len())
            .map(|i| self.components[i].transport(&from[i], &to[i], &v[i]).map_err(|e| e.in_component(i)))
            .collect()
    }

    fn exp_transported_coords(
        &self,
        from: &Self::Point,
        to: &Self::Point,
        coords: &[f64],
    ) -> Result<Self::Point, ManifoldError> {
        self.check_len("product point", from.len())?;
        self.check_len("product point", to.len())?;
        crate::error::ensure_len("product tangent coordinates", self.dim(), coords.len())?;
        (0..self.components.len())
            .map(|i| {
                self.components[i]
                    .exp_transported_coords(&from[i], &to[i], &coords[self.coord_range(i)])
                    .map_err(|e| e.in_component(i))
            })
            .collect()
    }

    fn inner(&self, base: &Self::Point, u: &Self::Tangent, v: &Self::Tangent) -> f64 {
        (0..self.components.len()).map(|i| self.components[i].inner(&base[i], &u[i], &v[i])).sum()
    }

    fn write_coords(&self, base: &Self::Point, v: &Self::Tangent, out: &mut [f64]) {
        for (i, c) in self.components.iter().enumerate() {
            c.write_coords(&base[i], &v[i], &mut out[self.coord_range(i)]);
        }
    }

    fn from_coords(&self, base: &Self::Point, coords: &[f64]) -> Result<Self::Tangent, ManifoldError> {
        self.check_len("product point", base.len())?;
        crate::error::ensure_len("product tangent coordinates", self.dim(), coords.len())?;
        self.components
            .iter()
            .enumerate()
            .map(|(i, c)| c.from_coords(&base[i], &coords[self.coord_range(i)]).map_err(|e| e.in_component(i)))
            .collect()
    }

    fn validate_point(&self, p: &Self::Point) -> Result<(), ManifoldError> {
        self.check_len("product point", p.len())?;
        for (i, (c, x)) in self.components.iter().zip(p).enumerate() {
            c.validate_point(x).map_err(|e| e.in_component(i))?;
        }
        Ok(())
    }

    fn tangent_residual(&self, base: &Self::Point, v: &Self::Tangent) -> f64 {
        (0..self.components.len()).map(|i| self.components[i].tangent_residual(&base[i], &v[i])).fold(0.0, f64::max)
    }

    fn injectivity_radius(&self) -> f64 {
        self.components.iter().map(Manifold::injectivity_radius).fold(f64::INFINITY, f64::min)
    }

    fn random_point(&self, rng: &mut dyn RngCore) -> Self::Point {
        self.components.iter().map(|c| c.random_point(rng)).collect()
    }
}

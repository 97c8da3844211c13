//! Products of registered manifold kinds, chosen at run time (e.g. from a session's
//! configuration).
//!
//! A [`Component`] is any one registered kind ([`crate::registry`]); it implements [`Manifold`]
//! by dispatching on its kind, with points and tangents as the enums [`ComponentPoint`] and
//! [`ComponentTangent`]. A [`Product`] of components is again a [`Manifold`] whose points and
//! tangents are vectors of those, operations act component-wise, the metric is the sum, and
//! coordinates are concatenated in component order (paper eq. (5)–(7)).

use crate::{Component, ComponentPoint, ComponentTangent, Manifold, ManifoldError};
use rand::RngCore;
use serde::{Deserialize, Serialize};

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

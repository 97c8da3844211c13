//! Rⁿ, the flat manifold: every operation is vector arithmetic.

pub(crate) mod kind;

use crate::error::{ensure_finite, ensure_len};
use crate::{Manifold, ManifoldError};
use nalgebra::DVector;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Euclidean space Rⁿ: `exp(x, v) = x + v`, `log(x, y) = y − x`, transport is the identity and
/// coordinates are the vector itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Euclidean {
    n: usize,
}

impl Euclidean {
    /// Rⁿ.
    #[must_use]
    pub fn new(n: usize) -> Self {
        Euclidean { n }
    }

    /// Checks a point's length and finiteness.
    pub fn check_point(&self, p: &DVector<f64>) -> Result<(), ManifoldError> {
        ensure_len("Euclidean point", self.n, p.len())?;
        ensure_finite("Euclidean point", p.iter())
    }
}

impl Manifold for Euclidean {
    type Point = DVector<f64>;
    type Tangent = DVector<f64>;

    fn dim(&self) -> usize {
        self.n
    }

    fn exp(&self, base: &DVector<f64>, v: &DVector<f64>) -> Result<DVector<f64>, ManifoldError> {
        ensure_finite("Euclidean tangent", v.iter())?;
        let out = base + v;
        ensure_finite("Euclidean exp result", out.iter()).map_err(|_| ManifoldError::Overflow { what: "R^n exp" })?;
        Ok(out)
    }

    fn log(&self, base: &DVector<f64>, y: &DVector<f64>) -> Result<DVector<f64>, ManifoldError> {
        Ok(y - base)
    }

    fn dist(&self, x: &DVector<f64>, y: &DVector<f64>) -> f64 {
        (y - x).norm()
    }

    fn transport(
        &self,
        _from: &DVector<f64>,
        _to: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<DVector<f64>, ManifoldError> {
        Ok(v.clone())
    }

    fn inner(&self, _base: &DVector<f64>, u: &DVector<f64>, v: &DVector<f64>) -> f64 {
        u.dot(v)
    }

    fn write_coords(&self, _base: &DVector<f64>, v: &DVector<f64>, out: &mut [f64]) {
        out.copy_from_slice(v.as_slice());
    }

    fn from_coords(&self, _base: &DVector<f64>, coords: &[f64]) -> Result<DVector<f64>, ManifoldError> {
        ensure_len("R^n tangent coordinates", self.n, coords.len())?;
        ensure_finite("R^n tangent coordinates", coords.iter())?;
        Ok(DVector::from_column_slice(coords))
    }

    fn validate_point(&self, p: &DVector<f64>) -> Result<(), ManifoldError> {
        self.check_point(p)
    }

    fn tangent_residual(&self, _base: &DVector<f64>, _v: &DVector<f64>) -> f64 {
        0.0
    }

    fn injectivity_radius(&self) -> f64 {
        f64::INFINITY
    }

    /// Standard Gaussian entries.
    fn random_point(&self, rng: &mut dyn RngCore) -> DVector<f64> {
        DVector::from_fn(self.n, |_, _| <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng))
    }
}

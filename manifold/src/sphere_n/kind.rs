//! Sⁿ's registration: parameter `[n]` (S² = `[2]`, directions), a point on the wire as its
//! n + 1 entries, the origin e₀, and the normalisation baseline `(P + x)/‖P + x‖`.

use crate::kind::{Kind, params_exactly, size_param};
use crate::{Manifold, ManifoldError, Sphere, UnitVector};
use nalgebra::DVector;

/// Largest Sⁿ a session may use (a point has n + 1 values).
pub const MAX_SPHERE_N: u32 = 1023;

impl Kind for Sphere {
    const NAME: &'static str = "sphere";
    const PARAMS: &'static str = "[n]: S^n, n in 1..=1023 (S^2: directions); points are unit vectors of n + 1 values";
    const POINT_KIND: &'static str = "unit vector";
    const TANGENT_KIND: &'static str = "S^n tangent vector";
    const MAX_VALUES: usize = MAX_SPHERE_N as usize + 1;

    fn from_params(params: &[u32]) -> Result<Self, ManifoldError> {
        let [n] = params_exactly::<1>(Self::NAME, params)?;
        Sphere::new(size_param(Self::NAME, "n", n, MAX_SPHERE_N)?)
    }

    fn params(&self) -> Vec<u32> {
        vec![self.n() as u32]
    }

    fn origin(&self) -> UnitVector {
        Sphere::origin(self)
    }

    fn point_shape(&self) -> Vec<usize> {
        vec![self.ambient_dim()]
    }

    fn write_values(p: &UnitVector, out: &mut Vec<f64>) {
        out.extend_from_slice(p.as_slice());
    }

    fn point_from_values(values: &[f64]) -> Result<UnitVector, ManifoldError> {
        if values.len() < 2 || values.len() > Self::MAX_VALUES {
            return Err(ManifoldError::InvalidParams {
                kind: Self::NAME,
                message: format!("a point has n + 1 values, n in 1..={MAX_SPHERE_N}; got {} values", values.len()),
            });
        }
        UnitVector::try_from_slice(values)
    }

    fn of_point(p: &UnitVector) -> Self {
        Sphere::new(p.len().saturating_sub(1).max(1)).expect("a unit vector has at least 2 entries")
    }

    fn check_point(&self, p: &UnitVector) -> Result<(), ManifoldError> {
        Sphere::check_point(self, p)
    }

    fn tangent_fits(&self, v: &DVector<f64>) -> bool {
        v.len() == self.ambient_dim()
    }

    fn law_instances() -> Vec<(Self, f64)> {
        vec![(Sphere::S1, 0.8), (Sphere::S2, 0.8), (Sphere::new(5).expect("S^5"), 0.8)]
    }

    /// `x ↦ (P + x)/‖P + x‖` (P when `P + x = 0`): the direction nearest to `P + x`.
    fn normalized(&self, centre: &UnitVector, x: &[f64]) -> Option<Result<UnitVector, ManifoldError>> {
        if x.len() != self.ambient_dim() {
            return Some(Err(ManifoldError::DimensionMismatch {
                what: "normalisation values",
                expected: self.ambient_dim(),
                got: x.len(),
            }));
        }
        let v = centre.as_vector() + DVector::from_column_slice(x);
        Some(Ok(UnitVector::new_normalize(v).unwrap_or_else(|_| centre.clone())))
    }
}

// `Manifold` is used through the trait bound of `Kind`.
const _: fn(&Sphere) -> usize = <Sphere as Manifold>::dim;

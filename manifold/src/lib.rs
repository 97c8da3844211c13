//! # grl-manifold: the Riemannian geometry of G-RL
//!
//! Geometric Reinforcement Learning (G-RL; N. Alhousani, M. Saveriano, I. Sevinc, T. Abdulkuddus,
//! H. Kose, F. J. Abu-Dakka, "Geometric Reinforcement Learning for Robotic Manipulation", IEEE
//! Access 11, 2023, doi:10.1109/ACCESS.2023.3322654, arXiv:2210.08126 — "the paper" below) lets a Euclidean learner act on a Riemannian manifold without approximation: the learner's
//! output is a tangent vector in a *fixed* tangent space at P, which is parallel-transported to
//! a *local* tangent space at L and mapped onto the manifold with the exponential map there
//! (paper, Algorithm 1 and eqs. (8)–(10)). This crate is the pure math behind it.
//!
//! ## One interface
//!
//! Every manifold implements [`Manifold`]: a small required core — `exp`, `log`, `dist`,
//! `transport`, `inner`, the intrinsic dimension, and the conversion between *ambient* tangent
//! vectors and *intrinsic coordinates* in an orthonormal basis of the tangent space — plus a few
//! provided methods. Learners only ever see intrinsic coordinates: 3 numbers for S³, d(d+1)/2
//! for SPD(d), n for Rⁿ; a [`Product`] concatenates them in component order.
//!
//! | manifold | point type | ambient tangent | coordinates |
//! |---|---|---|---|
//! | [`Sphere3`] (unit quaternions) | [`UnitQuat`], scalar-first `(w, x, y, z)` | `Vector4` ⟂ q | 3: basis `q ⊗ i, q ⊗ j, q ⊗ k` |
//! | [`Sphere`] Sⁿ, n ≥ 1 (S¹ angles, S² directions, …) | [`UnitVector`] of length n + 1 | `DVector` ⟂ x | n: frame `E_i(x) = Γ_{o→x}(e_i)`, o = e₀ |
//! | [`Spd`] (affine-invariant metric) | [`SpdMatrix`] | symmetric `DMatrix` | d(d+1)/2: Mandel of `Σ^{-1/2} V Σ^{-1/2}` |
//! | [`Euclidean`] | `DVector` | `DVector` | n: the vector itself |
//! | [`Product`] of [`Component`]s | `Vec<ComponentPoint>` | `Vec<ComponentTangent>` | concatenation |
//!
//! ## Invariants
//!
//! Points are valid by construction: [`UnitQuat::try_new`], [`UnitVector::try_new`] and
//! [`SpdMatrix::try_new`] return a typed [`ManifoldError`] for NaN/∞, a non-unit quaternion or
//! vector beyond tolerance, an asymmetric or non-positive-definite matrix. Operations keep their results on the manifold (quaternions are
//! re-normalised, SPD results re-symmetrised) and report a `log` at the antipode of a sphere, an
//! overflowing SPD `exp`, or an SPD `exp` too ill-conditioned to be a positive-definite `f64`
//! matrix ([`certify_spd`]) as an error rather than a NaN or an indefinite matrix. One generic test suite
//! (`tests/manifold_laws.rs`) checks, for every manifold and for a product, that
//! `exp(x, log(x, y)) = y`, `log(x, exp(x, v)) = v` inside the injectivity radius,
//! `dist(x, y) = ‖log(x, y)‖`, that transport is an isometry with
//! `transport(x, y, log(x, y)) = −log(y, x)` and `transport(x, x, v) = v`, and that results stay on
//! the manifold; `tests/reference_values.rs` compares against values computed independently
//! with numpy/scipy.
//!
//! ## Example
//!
//! ```
//! use grl_manifold::{Manifold, Sphere3, UnitQuat};
//! let s3 = Sphere3;
//! let p = UnitQuat::identity();
//! // Intrinsic coordinates at the identity are half a rotation vector: angle 2‖c‖ about c.
//! let v = s3.from_coords(&p, &[0.0, 0.0, std::f64::consts::FRAC_PI_4]).unwrap();
//! let q = s3.exp(&p, &v).unwrap(); // 90° about z
//! assert!((q.w() - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
//! assert!((s3.dist(&p, &q) - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
//! ```
#![deny(missing_docs)]

mod error;
mod kind;
mod lie;
mod linalg;
mod product;
pub mod registry;
pub mod tm5;
pub mod vectorize;

// One folder per manifold kind: its math (`mod.rs`) and its registration (`kind.rs`).
mod euclidean;
mod spd;
mod sphere3;
mod sphere_n;

pub use error::ManifoldError;
pub use euclidean::Euclidean;
pub use euclidean::kind::MAX_EUCLIDEAN_DIM;
pub use kind::Kind;
pub use lie::LieGroup;
pub use product::Product;
pub use registry::{Component, ComponentPoint, ComponentTangent, KIND_NAMES, KIND_PARAMS};
pub use spd::kind::MAX_SPD_DIM;
pub use spd::{Spd, SpdMatrix, SpdTransport, certify_spd, cholesky_margin};
pub use sphere_n::kind::MAX_SPHERE_N;
pub use sphere_n::{Sphere, UnitVector};
pub use sphere3::{Sphere3, UNIT_NORM_TOLERANCE, UnitQuat};

use nalgebra::DVector;
use rand::RngCore;

/// A Riemannian manifold with the operations G-RL needs.
///
/// Implementors provide the core; `norm` and the coordinate helpers come for free. Tangent
/// vectors are *ambient* (embedded) vectors; [`Manifold::to_coords`] and
/// [`Manifold::from_coords`] convert them to and from intrinsic coordinates in an orthonormal
/// basis of the tangent space at `base`, which is what learners see.
pub trait Manifold {
    /// A point of the manifold, valid by construction.
    type Point: Clone + std::fmt::Debug;
    /// An ambient tangent vector.
    type Tangent: Clone + std::fmt::Debug;

    /// Intrinsic dimension: the number of tangent coordinates.
    fn dim(&self) -> usize;

    /// The exponential map `Exp_base(v)`: the point reached after unit time along the geodesic
    /// from `base` with initial velocity `v`.
    fn exp(&self, base: &Self::Point, v: &Self::Tangent) -> Result<Self::Point, ManifoldError>;

    /// The logarithmic map `Log_base(y)`: the initial velocity of the minimising geodesic from
    /// `base` to `y` (the inverse of `exp` inside the injectivity radius).
    fn log(&self, base: &Self::Point, y: &Self::Point) -> Result<Self::Tangent, ManifoldError>;

    /// The geodesic distance.
    fn dist(&self, x: &Self::Point, y: &Self::Point) -> f64;

    /// Parallel transport of `v ∈ T_from M` along the minimising geodesic to `T_to M`.
    fn transport(
        &self,
        from: &Self::Point,
        to: &Self::Point,
        v: &Self::Tangent,
    ) -> Result<Self::Tangent, ManifoldError>;

    /// The Riemannian inner product `⟨u, v⟩_base`.
    fn inner(&self, base: &Self::Point, u: &Self::Tangent, v: &Self::Tangent) -> f64;

    /// Intrinsic coordinates of the tangent vector `v` at `base`, written into `out`
    /// (`out.len() == self.dim()`); the basis is orthonormal, so `‖coords‖ = ‖v‖_base`.
    fn write_coords(&self, base: &Self::Point, v: &Self::Tangent, out: &mut [f64]);

    /// The tangent vector at `base` with intrinsic coordinates `coords`.
    #[allow(clippy::wrong_self_convention)] // the pair `to_coords` / `from_coords` reads best
    fn from_coords(&self, base: &Self::Point, coords: &[f64]) -> Result<Self::Tangent, ManifoldError>;

    /// Re-checks that `p` lies on the manifold to working precision (unit norm within 1e-12;
    /// symmetric with positive eigenvalues; finite; the right size and kind). Points built by
    /// this crate always pass; tests use it to check that results stay on the manifold.
    fn validate_point(&self, p: &Self::Point) -> Result<(), ManifoldError>;

    /// How far `v` is from the tangent space at `base` (0 for an exact tangent vector).
    fn tangent_residual(&self, base: &Self::Point, v: &Self::Tangent) -> f64;

    /// The injectivity radius: `log(x, exp(x, v)) = v` holds for `‖v‖` below it.
    fn injectivity_radius(&self) -> f64;

    /// A random point; for SPD the condition number is at most `1e3` (used by tests/benches).
    fn random_point(&self, rng: &mut dyn RngCore) -> Self::Point;

    /// `Exp_to(Γ_{from→to}(v))` for the tangent `v ∈ T_from M` with intrinsic coordinates
    /// `coords`: transport to `to` and follow the geodesic there — the G-RL action map (paper
    /// eqs. (8)–(9), P = `from`, L = `to`). Manifolds may override it with a fused formula that
    /// is cheaper than the composition; the law suite checks that both agree.
    fn exp_transported_coords(
        &self,
        from: &Self::Point,
        to: &Self::Point,
        coords: &[f64],
    ) -> Result<Self::Point, ManifoldError> {
        let v = self.from_coords(from, coords)?;
        let w = self.transport(from, to, &v)?;
        self.exp(to, &w)
    }

    /// Intrinsic coordinates of the tangent vector `v` at `base`.
    fn to_coords(&self, base: &Self::Point, v: &Self::Tangent) -> DVector<f64> {
        let mut out = DVector::zeros(self.dim());
        self.write_coords(base, v, out.as_mut_slice());
        out
    }

    /// The Riemannian norm `‖v‖_base`.
    fn norm(&self, base: &Self::Point, v: &Self::Tangent) -> f64 {
        self.inner(base, v, v).max(0.0).sqrt()
    }

    /// A random tangent vector at `base` whose coordinates are i.i.d. `N(0, scale²)`.
    fn random_tangent(&self, base: &Self::Point, scale: f64, rng: &mut dyn RngCore) -> Self::Tangent {
        use rand_distr::{Distribution, StandardNormal};
        let coords: Vec<f64> = (0..self.dim())
            .map(|_| scale * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng))
            .collect();
        self.from_coords(base, &coords).expect("coordinates of the right length are always accepted")
    }
}

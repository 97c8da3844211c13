//! The error type of every manifold operation.

/// Why a manifold operation or a point/tangent constructor refused its input.
///
/// Every variant names what was wrong so that a server can pass the message on to the client
/// unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ManifoldError {
    /// A vector or matrix had the wrong size.
    #[error("{what}: expected {expected} values, got {got}")]
    DimensionMismatch {
        /// What was being read (e.g. "quaternion", "tangent coordinates").
        what: &'static str,
        /// The length the manifold needs.
        expected: usize,
        /// The length that was given.
        got: usize,
    },
    /// An input contained NaN or ±∞.
    #[error("{what} contains NaN or infinite values")]
    NonFinite {
        /// What was being read.
        what: &'static str,
    },
    /// A quaternion whose norm is further from 1 than the tolerance.
    #[error("quaternion is not unit: norm {norm} (tolerance {tolerance})")]
    NotUnit {
        /// The Euclidean norm of the 4-vector.
        norm: f64,
        /// The allowed deviation of the norm from 1.
        tolerance: f64,
    },
    /// A vector that should be a unit vector (a point of a sphere Sⁿ, e.g. a direction on S²)
    /// whose norm is further from 1 than the tolerance.
    #[error("{what} is not unit: norm {norm} (tolerance {tolerance})")]
    NotUnitVector {
        /// What was being read (e.g. "S^2 point").
        what: &'static str,
        /// The Euclidean norm of the vector.
        norm: f64,
        /// The allowed deviation of the norm from 1.
        tolerance: f64,
    },
    /// A manifold asked for with a dimension it does not have (e.g. the sphere S⁰).
    #[error("{what}: dimension {got} is not supported (it must be from {min} to {max})")]
    InvalidDimension {
        /// The manifold (e.g. "sphere S^n").
        what: &'static str,
        /// The dimension that was asked for.
        got: usize,
        /// The smallest dimension it supports.
        min: usize,
        /// The largest dimension it supports.
        max: usize,
    },
    /// A matrix that is not symmetric within tolerance.
    #[error("matrix is not symmetric: max |A - Aᵀ| = {asymmetry}")]
    NotSymmetric {
        /// The largest absolute difference between mirrored entries.
        asymmetry: f64,
    },
    /// A symmetric matrix with an eigenvalue that is not (numerically) positive.
    #[error("matrix is not positive definite: smallest eigenvalue {min_eigenvalue}")]
    NotPositiveDefinite {
        /// The smallest eigenvalue found.
        min_eigenvalue: f64,
    },
    /// `log` or parallel transport between (numerically) antipodal points of a sphere, where
    /// the minimising geodesic is not unique.
    #[error("points are antipodal: the geodesic between them is not unique")]
    Antipodal,
    /// A vector that does not lie in the tangent space at its base point.
    #[error("vector is not tangent at its base point: normal component {residual}")]
    NotTangent {
        /// The size of the component outside the tangent space.
        residual: f64,
    },
    /// A 3×3 matrix that is not a proper rotation (orthonormal, determinant +1).
    #[error("matrix is not a rotation: max |RᵀR − I| = {orthogonality}, det {det}")]
    NotRotation {
        /// The largest entry of `RᵀR − I`.
        orthogonality: f64,
        /// The determinant.
        det: f64,
    },
    /// A result that cannot be represented in floating point (e.g. `expm` of a huge tangent):
    /// an entry overflows to ±∞, or a diagonal entry of an SPD result underflows to 0.
    #[error("{what}: result overflows (or underflows) floating point")]
    Overflow {
        /// The operation that overflowed.
        what: &'static str,
    },
    /// An SPD result that is positive definite in exact arithmetic but, as a matrix of `f64`
    /// numbers, cannot be certified positive definite: its condition number (after scaling to
    /// unit diagonal) is beyond what `f64` represents, about `1/(d·u)` (see
    /// [`crate::certify_spd`]).
    #[error(
        "{what}: the result is too ill-conditioned to be a positive-definite f64 matrix (smallest eigenvalue of its unit-diagonal scaling {scaled_min_eigenvalue:e}, needed > {margin:e})"
    )]
    NotRepresentable {
        /// The operation.
        what: &'static str,
        /// `λ_min(D^{-1/2} A D^{-1/2})`, `D = diag(A)`, as computed.
        scaled_min_eigenvalue: f64,
        /// The bound it must exceed ([`crate::cholesky_margin`]).
        margin: f64,
    },
    /// Wire parameters a manifold kind does not take (a wrong count, a size out of range).
    #[error("manifold {kind}: {message}")]
    InvalidParams {
        /// The kind's wire name ([`crate::Kind::NAME`]).
        kind: &'static str,
        /// What is wrong, with the accepted range.
        message: String,
    },
    /// A manifold name that no registered kind has ([`crate::registry`]).
    #[error("unknown manifold '{name}' (registered: {registered})")]
    UnknownKind {
        /// The name given.
        name: String,
        /// The registered names, comma-separated.
        registered: String,
    },
    /// A product-manifold point or tangent whose parts do not match the components.
    #[error("component {index}: expected a {expected}, got a {got}")]
    ComponentMismatch {
        /// Index of the component in the product.
        index: usize,
        /// The kind of value the component needs.
        expected: &'static str,
        /// The kind of value that was given.
        got: &'static str,
    },
    /// An error inside one component of a product manifold.
    #[error("component {index}: {source}")]
    InComponent {
        /// Index of the component in the product.
        index: usize,
        /// The component's own error.
        source: Box<ManifoldError>,
    },
}

impl ManifoldError {
    /// Whether the operation's *result* cannot be formed in floating point
    /// ([`ManifoldError::Overflow`], [`ManifoldError::NotRepresentable`], also inside a product
    /// component), as opposed to an invalid input.
    #[must_use]
    pub fn is_unrepresentable(&self) -> bool {
        match self {
            ManifoldError::Overflow { .. } | ManifoldError::NotRepresentable { .. } => true,
            ManifoldError::InComponent { source, .. } => source.is_unrepresentable(),
            _ => false,
        }
    }

    /// Wraps an error of component `index` of a product. A [`ManifoldError::ComponentMismatch`]
    /// (raised by a lone [`crate::Component`], which does not know its position) is not wrapped
    /// but gets `index` as its own index, so that the message names the component only once,
    /// and correctly.
    #[must_use]
    pub fn in_component(self, index: usize) -> Self {
        match self {
            ManifoldError::ComponentMismatch { expected, got, .. } => {
                ManifoldError::ComponentMismatch { index, expected, got }
            }
            e => ManifoldError::InComponent { index, source: Box::new(e) },
        }
    }
}

/// Checks that every value is finite.
pub(crate) fn ensure_finite<'a>(
    what: &'static str,
    values: impl IntoIterator<Item = &'a f64>,
) -> Result<(), ManifoldError> {
    if values.into_iter().all(|v| v.is_finite()) { Ok(()) } else { Err(ManifoldError::NonFinite { what }) }
}

/// Checks a length.
pub(crate) fn ensure_len(what: &'static str, expected: usize, got: usize) -> Result<(), ManifoldError> {
    if expected == got { Ok(()) } else { Err(ManifoldError::DimensionMismatch { what, expected, got }) }
}

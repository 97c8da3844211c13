//! SPD(d), symmetric positive-definite matrices with the affine-invariant metric.
//!
//! Formulas from Pennec, Fillard & Ayache, *A Riemannian Framework for Tensor Computing*
//! (IJCV 2006) and the paper §IV-B, eqs. (17)–(20); every matrix function is evaluated through a
//! symmetric eigendecomposition (see `linalg`).

mod fixed;
pub(crate) mod kind;

use crate::error::{ensure_finite, ensure_len};
use crate::linalg::{asymmetry, congruence, sym_apply, sym_eigen, sym_eigenvalues, sym_fn, symmetrize};
use crate::vectorize::{inverse_mandel, sym_dim, write_mandel};
use crate::{Manifold, ManifoldError};
use nalgebra::DMatrix;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// Relative tolerance on `|A − Aᵀ|` for a matrix given by a user (inside it, the matrix is
/// symmetrised).
pub const SYMMETRY_TOLERANCE: f64 = 1e-9;

/// `Σ^{1/2}` and `Σ^{-1/2}`, computed once per point when first needed.
#[derive(Debug, Clone)]
struct Roots {
    sqrt: DMatrix<f64>,
    inv_sqrt: DMatrix<f64>,
}

impl Roots {
    fn from_eigen(vals: &nalgebra::DVector<f64>, vecs: &DMatrix<f64>) -> Self {
        Roots { sqrt: sym_apply(vals, vecs, f64::sqrt), inv_sqrt: sym_apply(vals, vecs, |l| 1.0 / l.sqrt()) }
    }
}

/// A symmetric positive-definite d×d matrix (column-major `DMatrix`), valid by construction.
///
/// The square root and inverse square root are cached after first use, so a point used as a
/// base many times (the parameterization base P, a local base L) is factorised once.
/// Serialised as its matrix (rows of columns as nalgebra does), re-validated on load.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "DMatrix<f64>", into = "DMatrix<f64>")]
pub struct SpdMatrix {
    matrix: DMatrix<f64>,
    #[serde(skip)]
    roots: OnceLock<Box<Roots>>,
}

impl PartialEq for SpdMatrix {
    fn eq(&self, other: &Self) -> bool {
        self.matrix == other.matrix
    }
}

impl SpdMatrix {
    /// Checks that `m` is square, finite, symmetric within [`SYMMETRY_TOLERANCE`] (relative to
    /// its largest entry) and positive definite, and symmetrises it.
    pub fn try_new(m: DMatrix<f64>) -> Result<Self, ManifoldError> {
        if m.nrows() != m.ncols() {
            return Err(ManifoldError::DimensionMismatch {
                what: "square matrix",
                expected: m.nrows() * m.nrows(),
                got: m.nrows() * m.ncols(),
            });
        }
        ensure_finite("SPD matrix", m.iter())?;
        let scale = m.amax().max(f64::MIN_POSITIVE);
        let asym = asymmetry(&m);
        if asym > SYMMETRY_TOLERANCE * scale {
            return Err(ManifoldError::NotSymmetric { asymmetry: asym });
        }
        let m = symmetrize(&m);
        let (vals, vecs) = sym_eigen(&m);
        let min = vals.min();
        if min.is_nan() || min <= 0.0 {
            return Err(ManifoldError::NotPositiveDefinite { min_eigenvalue: min });
        }
        let roots = OnceLock::new();
        let _ = roots.set(Box::new(Roots::from_eigen(&vals, &vecs)));
        Ok(SpdMatrix { matrix: m, roots })
    }

    /// A d×d SPD matrix from its entries in row-major order (length d²).
    pub fn try_from_row_major(d: usize, entries: &[f64]) -> Result<Self, ManifoldError> {
        ensure_len("SPD matrix entries", d * d, entries.len())?;
        Self::try_new(DMatrix::from_row_slice(d, d, entries))
    }

    /// The d×d identity.
    #[must_use]
    pub fn identity(d: usize) -> Self {
        Self::try_new(DMatrix::identity(d, d)).expect("the identity is SPD")
    }

    /// Wraps a matrix that the caller guarantees to be symmetric positive definite.
    #[must_use]
    pub fn new_unchecked(m: DMatrix<f64>) -> Self {
        SpdMatrix { matrix: m, roots: OnceLock::new() }
    }

    /// The matrix.
    #[must_use]
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.matrix
    }

    /// The size d.
    #[must_use]
    pub fn d(&self) -> usize {
        self.matrix.nrows()
    }

    fn roots(&self) -> &Roots {
        self.roots.get_or_init(|| {
            let (vals, vecs) = sym_eigen(&self.matrix);
            Box::new(Roots::from_eigen(&vals.map(|l| l.max(f64::MIN_POSITIVE)), &vecs))
        })
    }

    /// `Σ^{1/2}`, the symmetric square root.
    #[must_use]
    pub fn sqrt(&self) -> &DMatrix<f64> {
        &self.roots().sqrt
    }

    /// `Σ^{-1/2}`.
    #[must_use]
    pub fn inv_sqrt(&self) -> &DMatrix<f64> {
        &self.roots().inv_sqrt
    }

    /// Eigenvalues (ascending) and the matching orthonormal eigenvectors (columns).
    #[must_use]
    pub fn eigen(&self) -> (Vec<f64>, DMatrix<f64>) {
        let (vals, vecs) = sym_eigen(&self.matrix);
        let mut idx: Vec<usize> = (0..vals.len()).collect();
        idx.sort_by(|&a, &b| vals[a].total_cmp(&vals[b]));
        let sorted = DMatrix::from_fn(vecs.nrows(), vecs.ncols(), |r, c| vecs[(r, idx[c])]);
        (idx.iter().map(|&i| vals[i]).collect(), sorted)
    }

    /// The principal axes of the ellipsoid `{x : xᵀ Σ⁻¹ x ≤ 1}`: the eigenvalues `λ₁ ≤ … ≤ λ_d`
    /// (the half-axes are `√λᵢ`) and an orthonormal matrix of eigenvectors (column i belongs to
    /// `λᵢ`) with determinant +1 — an eigenvector's sign is arbitrary, so the last column is
    /// flipped when needed to make the matrix a proper rotation. `Σ = R diag(λ) Rᵀ`.
    #[must_use]
    pub fn principal_axes(&self) -> (Vec<f64>, DMatrix<f64>) {
        let (vals, mut vecs) = self.eigen();
        let d = vecs.ncols();
        if d > 0 && vecs.determinant() < 0.0 {
            vecs.column_mut(d - 1).neg_mut();
        }
        (vals, vecs)
    }
}

impl TryFrom<DMatrix<f64>> for SpdMatrix {
    type Error = ManifoldError;
    fn try_from(m: DMatrix<f64>) -> Result<Self, Self::Error> {
        Self::try_new(m)
    }
}

impl From<SpdMatrix> for DMatrix<f64> {
    fn from(s: SpdMatrix) -> Self {
        s.matrix
    }
}

/// Which parallel transport [`Spd`] uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpdTransport {
    /// True parallel transport along the affine-invariant geodesic:
    /// `Γ_{Σ→W}(V) = E V Eᵀ`, `E = (W Σ^{-1})^{1/2} = Σ^{1/2} (Σ^{-1/2} W Σ^{-1/2})^{1/2} Σ^{-1/2}`
    /// (Sra & Hosseini 2015, *Conic geometric optimization on the manifold of positive definite
    /// matrices*, eq. (3.4)).
    #[default]
    Parallel,
    /// The map printed in the paper, eq. (19): `W^{1/2} Σ^{-1/2} V Σ^{-1/2} W^{1/2}`. It is an
    /// isometry `T_Σ → T_W` but equals parallel transport only when Σ and W commute.
    PaperIsometry,
}

/// The manifold SPD(d) with the affine-invariant metric `⟨U, V⟩_Σ = tr(Σ⁻¹ U Σ⁻¹ V)`.
///
/// Tangent vectors are symmetric d×d matrices. Intrinsic coordinates are the Mandel vector of
/// the whitened tangent `Σ^{-1/2} V Σ^{-1/2}` (an orthonormal basis; see [`crate::vectorize`]).
/// SPD(d) has no cut locus: `exp`/`log` are global inverses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Spd {
    d: usize,
    transport: SpdTransport,
}

impl Spd {
    /// SPD(d) with true parallel transport.
    #[must_use]
    pub fn new(d: usize) -> Self {
        Spd { d, transport: SpdTransport::Parallel }
    }

    /// SPD(d) with the chosen transport.
    #[must_use]
    pub fn with_transport(d: usize, transport: SpdTransport) -> Self {
        Spd { d, transport }
    }

    /// The matrix size d.
    #[must_use]
    pub fn d(&self) -> usize {
        self.d
    }

    /// The transport in use.
    #[must_use]
    pub fn transport_kind(&self) -> SpdTransport {
        self.transport
    }

    /// Checks that a point has this manifold's size.
    pub fn check_point(&self, p: &SpdMatrix) -> Result<(), ManifoldError> {
        ensure_len("SPD matrix entries", self.d * self.d, p.d() * p.d())
    }

    /// The eigenvalues of `Σ^{-1/2} W Σ^{-1/2}` (the generalised eigenvalues of (W, Σ)).
    fn whitened_eigen(&self, s: &SpdMatrix, w: &SpdMatrix) -> (nalgebra::DVector<f64>, DMatrix<f64>) {
        sym_eigen(&congruence(s.inv_sqrt(), w.matrix()))
    }
}

/// The unit roundoff of `f64`, `u = 2⁻⁵³`.
const UNIT_ROUNDOFF: f64 = f64::EPSILON / 2.0;

/// The margin [`certify_spd`] requires of `λ_min(D^{-1/2} A D^{-1/2})` for a d×d matrix:
/// twice Demmel's bound `d·γ_{d+1}/(1 − γ_{d+1})`, `γ_k = k·u/(1 − k·u)`, above which Cholesky
/// factorisation of `A` succeeds in floating point whatever the order of its operations
/// (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., Theorem 10.7). The factor
/// 2 covers the error of computing `λ_min` itself. About `2.7e-15` for d = 3, `8.6e-15` for d = 6.
#[must_use]
pub fn cholesky_margin(d: usize) -> f64 {
    let gamma = |k: f64| k * UNIT_ROUNDOFF / (1.0 - k * UNIT_ROUNDOFF);
    let n = d as f64;
    2.0 * n * gamma(n + 1.0) / (1.0 - gamma(n + 1.0))
}

/// Certifies that `a`, a matrix that is symmetric positive definite in exact arithmetic (e.g.
/// computed as a Gram matrix `B Bᵀ`), is positive definite as the `f64` numbers it holds.
///
/// A Gram matrix is PSD only in exact arithmetic: rounding perturbs entry (i, j) by up to
/// `~d·u·√(a_ii a_jj)`, so once the condition number of `H = D^{-1/2} A D^{-1/2}`
/// (`D = diag(A)`) approaches `1/(d·u)` the stored matrix may be indefinite, and no formula
/// can do better — rounding the exact result's entries to `f64` alone perturbs `H` that much.
/// So the result is refused, never clamped, unless
///
/// 1. every entry is finite and every diagonal entry a normal positive number, else
///    [`ManifoldError::Overflow`];
/// 2. `λ_min(H) > `[`cholesky_margin`]`(d)` (Jacobi eigenvalues of H), so that Cholesky
///    succeeds on it in any floating-point implementation, else
///    [`ManifoldError::NotRepresentable`];
/// 3. it passes [`SpdMatrix::try_new`] — the very check a client applies to a received
///    matrix, on the same bits — else [`ManifoldError::NotRepresentable`].
///
/// A scale alone (a diagonal `A` with entries 1e-300 and 1e300) is no reason to refuse: only
/// the condition number after scaling to unit diagonal counts.
///
/// # Errors
/// As listed; `what` names the operation in the error.
pub fn certify_spd(a: DMatrix<f64>, what: &'static str) -> Result<SpdMatrix, ManifoldError> {
    // A Gram matrix's diagonal is a sum of squares: below the normal range it has underflowed.
    if !a.iter().all(|x| x.is_finite()) || a.diagonal().iter().any(|&x| x < f64::MIN_POSITIVE) {
        return Err(ManifoldError::Overflow { what });
    }
    let d = a.nrows();
    let s: Vec<f64> = a.diagonal().iter().map(|x| 1.0 / x.sqrt()).collect();
    let h = DMatrix::from_fn(d, d, |i, j| if i == j { 1.0 } else { a[(i, j)] * s[i] * s[j] });
    let scaled_min_eigenvalue = sym_eigenvalues(&h).min();
    let margin = cholesky_margin(d);
    let refused = ManifoldError::NotRepresentable { what, scaled_min_eigenvalue, margin };
    if scaled_min_eigenvalue.is_nan() || scaled_min_eigenvalue <= margin {
        return Err(refused);
    }
    SpdMatrix::try_new(a).map_err(|_| refused)
}

/// `G expm(Ŵ) Gᵀ` for symmetric `Ŵ`, computed as `B Bᵀ` with `B = G U e^{Λ/2}` (`Ŵ = U Λ Uᵀ`):
/// positive semi-definite in exact arithmetic and the most accurate form in floating point (the
/// rounding of a Gram matrix is bounded by `√(a_ii a_jj)` entrywise), then certified
/// ([`certify_spd`]). An eigenvalue of `Ŵ` above ~709 overflows, and a result whose condition
/// number (at unit diagonal) is beyond `~1/(d·u)` is not representable: both are errors.
fn exp_whitened(g: &DMatrix<f64>, white: &DMatrix<f64>) -> Result<SpdMatrix, ManifoldError> {
    let (vals, vecs) = sym_eigen(white);
    let mut b = g * vecs;
    for (j, l) in vals.iter().enumerate() {
        let e = (0.5 * l).exp();
        if !(e.is_finite() && e * e > 0.0 && (e * e).is_finite()) {
            return Err(ManifoldError::Overflow { what: "SPD exp" });
        }
        b.column_mut(j).scale_mut(e);
    }
    certify_spd(symmetrize(&(&b * b.transpose())), "SPD exp")
}

/// The heap path of [`Manifold::exp_transported_coords`] for [`Spd`] (every d; the stack path
/// `fixed::grl_map` computes the same for d ≤ 4): `G expm(Ŵ) Gᵀ` with `G = P^{1/2}` when `same`
/// (L = P), else `G = P^{1/2} M^{1/2}`, `M = P^{-1/2} L P^{-1/2}`.
fn exp_transported_coords_dyn(
    from: &SpdMatrix,
    to: &SpdMatrix,
    coords: &[f64],
    d: usize,
    same: bool,
) -> Result<SpdMatrix, ManifoldError> {
    let white = inverse_mandel(coords, d)?;
    if same {
        return exp_whitened(from.sqrt(), &white);
    }
    let (vals, vecs) = sym_eigen(&congruence(from.inv_sqrt(), to.matrix()));
    // G = P^{1/2} M^{1/2} = (P^{1/2} U) √Λ Uᵀ.
    let mut pu = from.sqrt() * &vecs;
    for (j, l) in vals.iter().enumerate() {
        pu.column_mut(j).scale_mut(l.max(0.0).sqrt());
    }
    exp_whitened(&(pu * vecs.transpose()), &white)
}

impl Manifold for Spd {
    type Point = SpdMatrix;
    type Tangent = DMatrix<f64>;

    fn dim(&self) -> usize {
        sym_dim(self.d)
    }

    /// `Exp_Σ(V) = Σ^{1/2} expm(Σ^{-1/2} V Σ^{-1/2}) Σ^{1/2}` (paper eq. (17)). An eigenvalue of
    /// the whitened tangent above ~709 overflows `exp` and is an error, and so is a result too
    /// ill-conditioned to be a positive-definite `f64` matrix ([`certify_spd`]).
    fn exp(&self, base: &SpdMatrix, v: &DMatrix<f64>) -> Result<SpdMatrix, ManifoldError> {
        ensure_finite("SPD tangent", v.iter())?;
        exp_whitened(base.sqrt(), &congruence(base.inv_sqrt(), v))
    }

    /// Fused G-RL map for [`SpdTransport::Parallel`]. With `M = P^{-1/2} L P^{-1/2}` and the
    /// whitened tangent `Ŵ = P^{-1/2} V P^{-1/2} = mandel⁻¹(coords)`,
    /// `Exp_L(E V Eᵀ) = G expm(Ŵ) Gᵀ` with `G = P^{1/2} M^{1/2}`, because `L^{-1/2} E P^{1/2}` is
    /// orthogonal. Two eigendecompositions (M and Ŵ) instead of four, and L's own square roots
    /// are never needed; the result is certified as [`Manifold::exp`]'s ([`certify_spd`]).
    /// For d ≤ 4 it runs on stack matrices (`SMatrix`, no allocation but the result's), the same
    /// formulas and the same Jacobi eigensolver as the heap path of every other d; the result's
    /// square roots are computed on first use.
    fn exp_transported_coords(
        &self,
        from: &SpdMatrix,
        to: &SpdMatrix,
        coords: &[f64],
    ) -> Result<SpdMatrix, ManifoldError> {
        if self.transport == SpdTransport::PaperIsometry {
            let v = self.from_coords(from, coords)?;
            let w = self.transport(from, to, &v)?;
            return self.exp(to, &w);
        }
        let same = from.matrix == to.matrix;
        if from.d() == self.d && to.d() == self.d {
            let to = if same { None } else { Some(to) };
            match self.d {
                2 => return fixed::grl_map::<2>(from, to, coords),
                3 => return fixed::grl_map::<3>(from, to, coords),
                4 => return fixed::grl_map::<4>(from, to, coords),
                _ => {}
            }
        }
        exp_transported_coords_dyn(from, to, coords, self.d, same)
    }

    /// `Log_Σ(W) = Σ^{1/2} logm(Σ^{-1/2} W Σ^{-1/2}) Σ^{1/2}` (paper eq. (18)).
    fn log(&self, base: &SpdMatrix, y: &SpdMatrix) -> Result<DMatrix<f64>, ManifoldError> {
        let (vals, vecs) = self.whitened_eigen(base, y);
        let l = sym_apply(&vals, &vecs, |x| x.max(f64::MIN_POSITIVE).ln());
        Ok(congruence(base.sqrt(), &l))
    }

    /// `d(Σ, W) = ‖logm(Σ^{-1/2} W Σ^{-1/2})‖_F = sqrt(Σᵢ ln² λᵢ)` (paper eq. (20)).
    fn dist(&self, x: &SpdMatrix, y: &SpdMatrix) -> f64 {
        let (vals, _) = self.whitened_eigen(x, y);
        vals.iter().map(|l| l.max(f64::MIN_POSITIVE).ln().powi(2)).sum::<f64>().sqrt()
    }

    /// See [`SpdTransport`] for the two formulas. Transport from a point to itself returns `v`.
    fn transport(&self, from: &SpdMatrix, to: &SpdMatrix, v: &DMatrix<f64>) -> Result<DMatrix<f64>, ManifoldError> {
        if from.matrix == to.matrix {
            return Ok(v.clone());
        }
        let e = match self.transport {
            SpdTransport::Parallel => {
                let mid = sym_fn(&congruence(from.inv_sqrt(), to.matrix()), |l| l.max(0.0).sqrt());
                from.sqrt() * mid * from.inv_sqrt()
            }
            SpdTransport::PaperIsometry => to.sqrt() * from.inv_sqrt(),
        };
        Ok(symmetrize(&(&e * v * e.transpose())))
    }

    /// `⟨U, V⟩_Σ = tr(Σ⁻¹ U Σ⁻¹ V) = ⟨Σ^{-1/2} U Σ^{-1/2}, Σ^{-1/2} V Σ^{-1/2}⟩_F`.
    fn inner(&self, base: &SpdMatrix, u: &DMatrix<f64>, v: &DMatrix<f64>) -> f64 {
        let s = base.inv_sqrt();
        congruence(s, u).dot(&congruence(s, v))
    }

    fn write_coords(&self, base: &SpdMatrix, v: &DMatrix<f64>, out: &mut [f64]) {
        write_mandel(&congruence(base.inv_sqrt(), v), out);
    }

    fn from_coords(&self, base: &SpdMatrix, coords: &[f64]) -> Result<DMatrix<f64>, ManifoldError> {
        let white = inverse_mandel(coords, self.d)?;
        Ok(congruence(base.sqrt(), &white))
    }

    fn validate_point(&self, p: &SpdMatrix) -> Result<(), ManifoldError> {
        self.check_point(p)?;
        ensure_finite("SPD matrix", p.matrix.iter())?;
        let asym = asymmetry(&p.matrix);
        if asym != 0.0 {
            return Err(ManifoldError::NotSymmetric { asymmetry: asym });
        }
        let min = sym_eigenvalues(&p.matrix).min();
        if min.is_nan() || min <= 0.0 {
            return Err(ManifoldError::NotPositiveDefinite { min_eigenvalue: min });
        }
        Ok(())
    }

    fn tangent_residual(&self, _base: &SpdMatrix, v: &DMatrix<f64>) -> f64 {
        asymmetry(v)
    }

    fn injectivity_radius(&self) -> f64 {
        f64::INFINITY
    }

    /// `Q diag(λ) Qᵀ` with a Haar-random rotation Q and `log₁₀ λ` uniform in [−1.5, 1.5], so the
    /// condition number is at most 1e3.
    fn random_point(&self, rng: &mut dyn RngCore) -> SpdMatrix {
        let d = self.d;
        let g = DMatrix::from_fn(d, d, |_, _| <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng));
        let q = g.qr().q();
        let lambdas: Vec<f64> =
            (0..d).map(|_| 10f64.powf(-1.5 + 3.0 * (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64)).collect();
        let m = &q * DMatrix::from_diagonal(&nalgebra::DVector::from_vec(lambdas)) * q.transpose();
        SpdMatrix::try_new(symmetrize(&m)).expect("a well-conditioned random matrix is SPD")
    }
}

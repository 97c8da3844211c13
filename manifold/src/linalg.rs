//! Symmetric-matrix functions through the symmetric eigendecomposition `A = U Λ Uᵀ`.
//!
//! Every SPD operation of the crate goes through here, so that `expm`, `logm` and square roots
//! are always computed as `U f(Λ) Uᵀ` (never a general `expm`/`logm`) and re-symmetrised.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// Eigenvalues and orthonormal eigenvectors of the symmetric part of `a`.
pub(crate) fn sym_eigen(a: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
    let e = SymmetricEigen::new(symmetrize(a));
    (e.eigenvalues, e.eigenvectors)
}

/// `U diag(f(λ)) Uᵀ`, exactly symmetric.
pub(crate) fn sym_apply(vals: &DVector<f64>, vecs: &DMatrix<f64>, f: impl Fn(f64) -> f64) -> DMatrix<f64> {
    let n = vals.len();
    let mut scaled = vecs.clone();
    for j in 0..n {
        let fj = f(vals[j]);
        scaled.column_mut(j).scale_mut(fj);
    }
    symmetrize(&(scaled * vecs.transpose()))
}

/// `f(A)` for symmetric `A`.
pub(crate) fn sym_fn(a: &DMatrix<f64>, f: impl Fn(f64) -> f64) -> DMatrix<f64> {
    let (vals, vecs) = sym_eigen(a);
    sym_apply(&vals, &vecs, f)
}

/// `(A + Aᵀ)/2`.
pub(crate) fn symmetrize(a: &DMatrix<f64>) -> DMatrix<f64> {
    let mut s = a.clone();
    let n = s.nrows();
    for i in 0..n {
        for j in (i + 1)..n {
            let m = 0.5 * (s[(i, j)] + s[(j, i)]);
            s[(i, j)] = m;
            s[(j, i)] = m;
        }
    }
    s
}

/// `B A B` for symmetric `B` (the "whitening" congruence), re-symmetrised.
pub(crate) fn congruence(b: &DMatrix<f64>, a: &DMatrix<f64>) -> DMatrix<f64> {
    symmetrize(&(b * a * b))
}

/// The largest `|A_ij − A_ji|`.
pub(crate) fn asymmetry(a: &DMatrix<f64>) -> f64 {
    let n = a.nrows();
    let mut m: f64 = 0.0;
    for i in 0..n {
        for j in (i + 1)..n {
            m = m.max((a[(i, j)] - a[(j, i)]).abs());
        }
    }
    m
}

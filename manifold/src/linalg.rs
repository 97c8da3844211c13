//! Symmetric-matrix functions through the symmetric eigendecomposition `A = U Λ Uᵀ`.
//!
//! Every SPD operation of the crate goes through here, so that `expm`, `logm` and square roots
//! are always computed as `U f(Λ) Uᵀ` (never a general `expm`/`logm`) and re-symmetrised.
//!
//! The eigendecomposition is the cyclic Jacobi method (Golub & Van Loan, *Matrix Computations*,
//! 4th ed., §8.5.2): for the small matrices of robotics (d = 2, 3, 6) it is several times faster
//! than a tridiagonal QR on heap matrices, and with the relative stopping rule below it computes
//! small eigenvalues to high *relative* accuracy (Demmel & Veselić 1992), which matters for
//! ill-conditioned stiffness matrices.

use nalgebra::{DMatrix, DVector};

/// A rotation is skipped when `|a_pq| ≤ JACOBI_TOL · sqrt(|a_pp a_qq|)`.
const JACOBI_TOL: f64 = 1e-17;
/// More sweeps than this never happen in practice (quadratic convergence); it bounds the loop.
const JACOBI_MAX_SWEEPS: usize = 64;

/// Eigenvalues and orthonormal eigenvectors (columns) of the symmetric part of `a`, by cyclic
/// Jacobi rotations `A ← JᵀAJ`, `V ← VJ`, with `t = tan φ` chosen to zero `a_pq`:
/// `θ = (a_qq − a_pp)/(2a_pq)`, `t = sgn θ/(|θ| + √(θ² + 1))`, `c = 1/√(t² + 1)`, `s = tc`.
pub(crate) fn sym_eigen(a: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let mut m = symmetrize(a);
    let mut v = DMatrix::<f64>::identity(n, n);
    jacobi(n, m.as_mut_slice(), v.as_mut_slice());
    (m.diagonal(), v)
}

/// Cyclic Jacobi on column-major `n×n` buffers: `m` becomes diagonal, `v` accumulates the
/// rotations (it must start as the identity).
fn jacobi(n: usize, m: &mut [f64], v: &mut [f64]) {
    for _ in 0..JACOBI_MAX_SWEEPS {
        let mut rotated = false;
        for p in 0..n {
            for q in (p + 1)..n {
                let (ip, iq) = (p * n, q * n);
                let apq = m[iq + p];
                let (app, aqq) = (m[ip + p], m[iq + q]);
                if apq == 0.0 || apq.abs() <= JACOBI_TOL * (app * aqq).abs().sqrt() {
                    m[iq + p] = 0.0;
                    m[ip + q] = 0.0;
                    continue;
                }
                rotated = true;
                let theta = (aqq - app) / (2.0 * apq);
                // For huge θ, t ≈ 1/(2θ) (avoids overflow of θ²).
                let t = if theta.abs() > 1e150 {
                    0.5 / theta
                } else {
                    theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt())
                };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // Columns p and q (A ← AJ), then rows p and q (A ← JᵀA); A stays symmetric, so
                // the row update mirrors the column update.
                for k in 0..n {
                    let (akp, akq) = (m[ip + k], m[iq + k]);
                    m[ip + k] = c * akp - s * akq;
                    m[iq + k] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (m[k * n + p], m[k * n + q]);
                    m[k * n + p] = c * apk - s * aqk;
                    m[k * n + q] = s * apk + c * aqk;
                }
                m[iq + p] = 0.0;
                m[ip + q] = 0.0;
                for k in 0..n {
                    let (vkp, vkq) = (v[ip + k], v[iq + k]);
                    v[ip + k] = c * vkp - s * vkq;
                    v[iq + k] = s * vkp + c * vkq;
                }
            }
        }
        if !rotated {
            break;
        }
    }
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

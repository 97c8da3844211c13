//! Symmetric-matrix functions through the symmetric eigendecomposition `A = U Λ Uᵀ`.
//!
//! Every SPD operation of the crate goes through here, so that `expm`, `logm` and square roots
//! are always computed as `U f(Λ) Uᵀ` (never a general `expm`/`logm`) and re-symmetrised.
//!
//! The eigendecomposition is the cyclic Jacobi method (Golub & Van Loan, *Matrix Computations*,
//! 4th ed., §8.5): for the small matrices of robotics (d = 2, 3, 6) it is several times faster
//! than a tridiagonal QR on heap matrices, and with the relative stopping rule below it computes
//! small eigenvalues to high *relative* accuracy (Demmel & Veselić 1992), which matters for
//! ill-conditioned stiffness matrices.

use nalgebra::{DMatrix, DVector};

/// A rotation is skipped when `|a_pq| ≤ JACOBI_TOL · sqrt(|a_pp a_qq|)`.
const JACOBI_TOL: f64 = 1e-17;
/// More sweeps than this never happen in practice (quadratic convergence); it bounds the loop.
const JACOBI_MAX_SWEEPS: usize = 64;

/// Eigenvalues and orthonormal eigenvectors (columns) of the symmetric part of `a`, by cyclic
/// Jacobi rotations (see [`jacobi`]).
pub(crate) fn sym_eigen(a: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let mut m = symmetrize(a);
    let mut v = DMatrix::<f64>::identity(n, n);
    if n == 3 {
        jacobi3(m.as_mut_slice(), Some(v.as_mut_slice()));
    } else {
        jacobi(n, m.as_mut_slice(), Some(v.as_mut_slice()));
    }
    (m.diagonal(), v)
}

/// The eigenvalues of the symmetric part of `a`: those of [`sym_eigen`], bit for bit (the
/// rotations never read the eigenvectors), without accumulating the eigenvectors.
pub(crate) fn sym_eigenvalues(a: &DMatrix<f64>) -> DVector<f64> {
    let n = a.nrows();
    let mut m = symmetrize(a);
    if n == 3 {
        jacobi3(m.as_mut_slice(), None);
    } else {
        jacobi(n, m.as_mut_slice(), None);
    }
    m.diagonal()
}

/// Below this `|a_pq / (a_qq − a_pp)|` a rotation is computed from the series of its angle
/// (see [`jacobi`]); the first omitted terms are below `2·r⁴ < 1e-18` relative.
const SMALL_ANGLE_RATIO: f64 = 2.5e-5;

/// The rotation `(t, c, s)`, `t = tan φ`, `c = cos φ`, `s = sin φ`, that zeroes `a_pq` of the
/// symmetric 2×2 block `[[a_pp, a_pq], [a_pq, a_qq]]`: with `d = a_qq − a_pp`,
/// `θ = d/(2a_pq) = cot 2φ`, `t = sgn θ/(|θ| + √(θ² + 1))`, `c = 1/√(t² + 1)`, `s = tc`
/// (Golub & Van Loan, Algorithm 8.5.1), computed as
///
/// * `r = a_pq/d`, `t = r − r³`, `c = 1 − t²/2` when `|r| < `[`SMALL_ANGLE_RATIO`] (the series of
///   `t = (√(1 + 4r²) − 1)/(2r) = r − r³ + 2r⁵ − …` and of `c`, exact to rounding: no square
///   root, the rotations of the last sweeps);
/// * `h = √(d² + 4a_pq²)`, `u = |d| + h`, `t = ±2a_pq/u`, `c = u/√(2hu)`, `s = ±2a_pq/√(2hu)`
///   (± the sign of d; the same t, since `1 + t² = 2h/u`), two square roots and two divisions
///   instead of three divisions, when `d² + 4a_pq²` can neither overflow nor underflow;
/// * else the formula above.
#[inline(always)]
fn rotation(app: f64, aqq: f64, apq: f64) -> (f64, f64, f64) {
    let d = aqq - app;
    if d.abs() * SMALL_ANGLE_RATIO > apq.abs() {
        let r = apq / d;
        let t = r * (1.0 - r * r);
        let c = 1.0 - 0.5 * (t * t);
        (t, c, t * c)
    } else if apq.abs() > 1e-140 && apq.abs() < 1e140 {
        // Here |d| ≤ 4e4·|a_pq|, so d² + 4a_pq² is a normal number.
        let a2 = if d < 0.0 { -2.0 * apq } else { 2.0 * apq };
        let h = (d * d + a2 * a2).sqrt();
        let u = d.abs() + h;
        let inv = 1.0 / (2.0 * h * u).sqrt();
        (a2 / u, u * inv, a2 * inv)
    } else {
        let theta = d / (2.0 * apq);
        let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
        let c = 1.0 / (t * t + 1.0).sqrt();
        (t, c, t * c)
    }
}

/// Cyclic Jacobi on column-major `n×n` buffers (Golub & Van Loan, *Matrix Computations*, 4th
/// ed., §8.5): `m` (symmetric) becomes diagonal, `v` (when given; it must start as the
/// identity) accumulates the rotations `V ← VJ`. Each rotation `A ← JᵀAJ` ([`rotation`]) updates
/// rows and columns p and q of the symmetric `m` once, the diagonal as
/// `a_pp ← a_pp − t·a_pq`, `a_qq ← a_qq + t·a_pq` (Rutishauser's form), and sets `a_pq = 0`.
/// Always inlined, so that a caller with a constant `n` (the stack matrices of `spd::fixed`)
/// gets it unrolled for its size.
#[inline(always)]
pub(crate) fn jacobi(n: usize, m: &mut [f64], mut v: Option<&mut [f64]>) {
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
                let (t, c, s) = rotation(app, aqq, apq);
                for k in 0..n {
                    if k == p || k == q {
                        continue;
                    }
                    let (akp, akq) = (m[ip + k], m[iq + k]);
                    let (x, y) = (c * akp - s * akq, s * akp + c * akq);
                    m[ip + k] = x;
                    m[k * n + p] = x;
                    m[iq + k] = y;
                    m[k * n + q] = y;
                }
                m[ip + p] = app - t * apq;
                m[iq + q] = aqq + t * apq;
                m[iq + p] = 0.0;
                m[ip + q] = 0.0;
                if let Some(v) = v.as_deref_mut() {
                    for k in 0..n {
                        let (vkp, vkq) = (v[ip + k], v[iq + k]);
                        v[ip + k] = c * vkp - s * vkq;
                        v[iq + k] = s * vkp + c * vkq;
                    }
                }
            }
        }
        if !rotated {
            break;
        }
    }
}

/// One rotation of [`jacobi3`] on the pair (p, q) of the entries held in locals: `akp`, `akq`
/// are the entries (k, p), (k, q) of the third index k, as in [`jacobi`]'s loop over k.
macro_rules! jacobi3_rotate {
    ($v:ident, $rotated:ident, $app:ident, $aqq:ident, $apq:ident, $akp:ident, $akq:ident, $p:literal, $q:literal) => {
        if $apq == 0.0 || $apq.abs() <= JACOBI_TOL * ($app * $aqq).abs().sqrt() {
            $apq = 0.0;
        } else {
            $rotated = true;
            let (t, c, s) = rotation($app, $aqq, $apq);
            let (x, y) = (c * $akp - s * $akq, s * $akp + c * $akq);
            $akp = x;
            $akq = y;
            $app -= t * $apq;
            $aqq += t * $apq;
            $apq = 0.0;
            if let Some(v) = $v.as_deref_mut() {
                for k in 0..3 {
                    let (vkp, vkq) = (v[$p * 3 + k], v[$q * 3 + k]);
                    v[$p * 3 + k] = c * vkp - s * vkq;
                    v[$q * 3 + k] = s * vkp + c * vkq;
                }
            }
        }
    };
}

/// [`jacobi`] for n = 3 with the six distinct entries of `m` held in locals: the same rotations
/// in the same order with the same arithmetic, so the same bits (the unit tests compare them),
/// without the index arithmetic and the stores of the mirrored entries.
#[inline(always)]
pub(crate) fn jacobi3(m: &mut [f64], mut v: Option<&mut [f64]>) {
    let (mut a00, mut a11, mut a22, mut a01, mut a02, mut a12) = (m[0], m[4], m[8], m[3], m[6], m[7]);
    for _ in 0..JACOBI_MAX_SWEEPS {
        let mut rotated = false;
        jacobi3_rotate!(v, rotated, a00, a11, a01, a02, a12, 0, 1);
        jacobi3_rotate!(v, rotated, a00, a22, a02, a01, a12, 0, 2);
        jacobi3_rotate!(v, rotated, a11, a22, a12, a01, a02, 1, 2);
        if !rotated {
            break;
        }
    }
    (m[0], m[4], m[8]) = (a00, a11, a22);
    (m[1], m[3], m[2], m[6], m[5], m[7]) = (a01, a01, a02, a02, a12, a12);
}

/// [`jacobi3`] on two matrices at once, their rotations interleaved: each matrix gets exactly
/// the rotations (and the bits) it gets alone, and stops after its own first sweep without a
/// rotation. A rotation is a chain of dependent square roots and divisions; two independent
/// chains run side by side in the processor's pipelines in little more than the time of one.
#[inline(always)]
pub(crate) fn jacobi3_pair(m: &mut [f64], mut v: Option<&mut [f64]>, n: &mut [f64], mut w: Option<&mut [f64]>) {
    let (mut a00, mut a11, mut a22, mut a01, mut a02, mut a12) = (m[0], m[4], m[8], m[3], m[6], m[7]);
    let (mut b00, mut b11, mut b22, mut b01, mut b02, mut b12) = (n[0], n[4], n[8], n[3], n[6], n[7]);
    let (mut done_a, mut done_b) = (false, false);
    for _ in 0..JACOBI_MAX_SWEEPS {
        let (mut rotated_a, mut rotated_b) = (false, false);
        if !done_a {
            jacobi3_rotate!(v, rotated_a, a00, a11, a01, a02, a12, 0, 1);
        }
        if !done_b {
            jacobi3_rotate!(w, rotated_b, b00, b11, b01, b02, b12, 0, 1);
        }
        if !done_a {
            jacobi3_rotate!(v, rotated_a, a00, a22, a02, a01, a12, 0, 2);
        }
        if !done_b {
            jacobi3_rotate!(w, rotated_b, b00, b22, b02, b01, b12, 0, 2);
        }
        if !done_a {
            jacobi3_rotate!(v, rotated_a, a11, a22, a12, a01, a02, 1, 2);
        }
        if !done_b {
            jacobi3_rotate!(w, rotated_b, b11, b22, b12, b01, b02, 1, 2);
        }
        done_a |= !rotated_a;
        done_b |= !rotated_b;
        if done_a && done_b {
            break;
        }
    }
    (m[0], m[4], m[8]) = (a00, a11, a22);
    (m[1], m[3], m[2], m[6], m[5], m[7]) = (a01, a01, a02, a02, a12, a12);
    (n[0], n[4], n[8]) = (b00, b11, b22);
    (n[1], n[3], n[2], n[6], n[5], n[7]) = (b01, b01, b02, b02, b12, b12);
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

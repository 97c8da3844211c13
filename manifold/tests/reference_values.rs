//! Fixed values against an independent reference computed with numpy/scipy/mpmath by
//! `tests/reference/make_reference.py` (stored in `tests/reference/reference_values.json`; this
//! test needs no Python). The script implements the textbook formulas itself: S³ at 50 digits,
//! SPD with scipy's Schur-based `expm`/`logm`/`sqrtm` (transport through `sqrtm` of the
//! non-symmetric `W Σ⁻¹`), so it shares no code path with our eigendecomposition-based formulas.
//!
//! # Tolerances
//!
//! `ε = f64::EPSILON ≈ 2.2e-16`. Every check is listed with its observed error when run with
//! `--nocapture`, and all failures are reported together.
//!
//! * **S³**, absolute Euclidean error of 4-vectors and of the distance, `≤ S3_ABS · κ`. The inputs
//!   are float64 vectors with representation error ~ε, so absolute error is what is meaningful
//!   (a relative bound on the 1e-7-long `log` of the near-identity case would only measure the
//!   rounding of `y`). `κ = 1` for `∠(x, y) ≤ π/2`, and `κ = 1/sin ∠(x, y)` beyond: near the
//!   antipode, `log` and transport depend on the direction of `y − (xᵀy)x`, whose length is
//!   `sin ∠`, so an input perturbation of ε moves them by `ε / sin ∠` (1e3 · ε for the
//!   `π − 1e-3` case, 1e6 · ε for `π − 1e-6`). The reference itself is exact to ~1e-50 on the
//!   stored inputs. (These two cases exposed the cancellation in `1 + xᵀy` that
//!   `Sphere3::transport` had: errors 2e-9 and 3e-4, i.e. ∝ `ε / (1 + cos ∠)`.)
//! * **SPD**, relative Frobenius error (relative error for `dist`), `≤ SPD_REL · κ + 4 · r`, with
//!   `κ = max(cond Σ, cond W)` and `r` the case's recorded discrepancy between scipy and a
//!   40-digit mpmath evaluation (the accuracy of the reference itself: at most 4.1e-13, and
//!   checked below to stay under 1e-11). Forming `Σ^{±1/2}` and the congruence
//!   `Σ^{-1/2} X Σ^{-1/2}` in float64 costs a relative error of order `cond(Σ)·ε`, and the
//!   eigen-solver's error on the whitened `Σ^{-1/2} W Σ^{-1/2}` is relative to its largest
//!   eigenvalue, which dominates the Frobenius norms compared here — hence a linear factor κ
//!   (the observed worst case is ≈ 8 κ ε, for `log` at κ = 1e3).
//! * **Sⁿ** (`Sphere`, n = 1, 2, 3, 5, 7; `reference/sphere_n_values.json`), absolute error of
//!   every entry `≤ 1e-12`, or `S3_ABS · κ` with the same κ as S³ where that is larger (the
//!   `π − 1e-3` cases: 1e-11; observed 2e-12). The reference is the 50-digit value on the stored
//!   inputs, and the script's independent float64 route agrees with it to below 1e-11 (checked).
//! * **Mandel**: `≤ 4ε` relative — it is a permutation and a product by √2, exact up to one
//!   rounding (plus one ulp of JSON parsing, which serde_json does not guarantee to round
//!   correctly without its `float_roundtrip` feature).
//! * **Cholesky**: `≤ CHOL_REL · cond(Σ)` relative; the Cholesky factor is backward stable and its
//!   forward error is bounded by `cond(Σ)·ε` up to a small constant; numpy (LAPACK `potrf`) and
//!   nalgebra order their operations differently.

use grl_manifold::vectorize::{cholesky_upper, mandel};
use grl_manifold::{Manifold, Spd, SpdMatrix, SpdTransport, Sphere, Sphere3, UnitQuat, UnitVector};
use nalgebra::{DMatrix, DVector, Vector4};
use serde::Deserialize;
use std::collections::BTreeMap;

const EPS: f64 = f64::EPSILON;
/// S³ absolute tolerance, times κ (see the module docs): 45ε ≈ 1e-14.
const S3_ABS: f64 = 45.0 * EPS;
/// SPD relative tolerance per unit of condition number: 100ε ≈ 2.2e-14.
const SPD_REL: f64 = 100.0 * EPS;
/// Mandel: one rounding plus one ulp of parsing, with margin.
const MANDEL_REL: f64 = 4.0 * EPS;
/// Cholesky relative tolerance per unit of cond(Σ).
const CHOL_REL: f64 = 20.0 * EPS;

static REFERENCE_JSON: &str = include_str!("reference/reference_values.json");
/// Sⁿ for n = 1, 2, 3, 5, 7, by `tests/reference/make_sphere_reference.py` (numpy, checked
/// against 50-digit mpmath); `tests/reference/check_geomstats.py` compares geomstats'
/// `Hypersphere` with the same file.
static SPHERE_N_JSON: &str = include_str!("reference/sphere_n_values.json");
/// Sⁿ absolute tolerance (every quantity), or `S3_ABS · κ` where that is larger (only the
/// near-antipodal cases, κ = 1e3: 1e-11).
const SPHERE_N_ABS: f64 = 1e-12;

#[derive(Deserialize)]
struct Reference {
    versions: BTreeMap<String, String>,
    sphere3: Vec<SphereCase>,
    spd: Vec<SpdCase>,
}

#[derive(Deserialize)]
struct SphereCase {
    name: String,
    x: [f64; 4],
    y: [f64; 4],
    v: [f64; 4],
    angle_xy: f64,
    exp: [f64; 4],
    log: [f64; 4],
    dist: f64,
    transport: [f64; 4],
}

#[derive(Deserialize)]
struct SpdCase {
    name: String,
    d: usize,
    cond_sigma: f64,
    cond_w: f64,
    sigma: Vec<f64>,
    w: Vec<f64>,
    v: Vec<f64>,
    exp: Vec<f64>,
    log: Vec<f64>,
    dist: f64,
    transport_parallel: Vec<f64>,
    transport_paper: Vec<f64>,
    mandel_sigma: Vec<f64>,
    mandel_v: Vec<f64>,
    cholesky_sigma: Vec<f64>,
    cholesky_w: Vec<f64>,
    scipy_vs_mpmath: f64,
}

#[derive(Deserialize)]
struct SphereNReference {
    versions: BTreeMap<String, String>,
    sphere_n: Vec<SphereNCase>,
}

#[derive(Deserialize)]
struct SphereNCase {
    name: String,
    n: usize,
    x: Vec<f64>,
    y: Vec<f64>,
    v: Vec<f64>,
    c: Vec<f64>,
    angle_xy: f64,
    exp: Vec<f64>,
    log: Vec<f64>,
    dist: f64,
    transport: Vec<f64>,
    coords: Vec<f64>,
    grl_map: Vec<f64>,
    numpy_vs_mpmath: f64,
}

fn max_abs(ours: &[f64], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len(), "length");
    ours.iter().zip(reference).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)
}

fn reference() -> Reference {
    serde_json::from_str(REFERENCE_JSON).expect("reference_values.json parses")
}

/// Collects every comparison, prints a summary, and fails with the full list of violations.
#[derive(Default)]
struct Report {
    /// (quantity, case, error, tolerance)
    rows: Vec<(String, String, f64, f64)>,
}

impl Report {
    fn check(&mut self, quantity: &str, case: &str, err: f64, tol: f64) {
        self.rows.push((quantity.to_string(), case.to_string(), err, tol));
    }

    fn finish(self) {
        let mut quantities: Vec<&str> = Vec::new();
        for r in &self.rows {
            if !quantities.contains(&r.0.as_str()) {
                quantities.push(&r.0);
            }
        }
        for q in quantities {
            let rows = self.rows.iter().filter(|r| r.0 == q);
            let max = rows.clone().max_by(|a, b| a.2.total_cmp(&b.2)).unwrap();
            let ratio = rows.clone().max_by(|a, b| (a.2 / a.3).total_cmp(&(b.2 / b.3))).unwrap();
            println!(
                "{q:>28}: max error {:8.2e} ({}, tolerance {:8.2e}); max error/tolerance {:8.2e} ({})",
                max.2,
                max.1,
                max.3,
                ratio.2 / ratio.3,
                ratio.1
            );
        }
        let failures: Vec<String> = self
            .rows
            .iter()
            .filter(|(_, _, err, tol)| err.is_nan() || tol.is_nan() || err > tol)
            .map(|(q, c, err, tol)| format!("{c}: {q} error {err:e} > tolerance {tol:e}"))
            .collect();
        assert!(failures.is_empty(), "{} disagreements with the reference:\n{}", failures.len(), failures.join("\n"));
        assert!(!self.rows.is_empty(), "no comparisons were made");
    }
}

fn rel_err(ours: &[f64], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len(), "length");
    let diff: f64 = ours.iter().zip(reference).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    let norm: f64 = reference.iter().map(|b| b * b).sum::<f64>().sqrt();
    diff / norm
}

fn abs_err(ours: &Vector4<f64>, reference: &[f64; 4]) -> f64 {
    (ours - Vector4::from(*reference)).norm()
}

#[test]
fn reference_has_expected_cases_and_versions() {
    let r = reference();
    for lib in ["numpy", "scipy", "mpmath"] {
        assert!(r.versions.contains_key(lib), "reference does not record the {lib} version");
    }
    // the reference itself is accurate (scipy agrees with 40-digit mpmath)
    for c in &r.spd {
        assert!(c.scipy_vs_mpmath < 1e-11, "{}: reference inaccurate ({:e})", c.name, c.scipy_vs_mpmath);
    }
    assert!(r.sphere3.len() >= 8, "too few S^3 cases");
    assert!(r.sphere3.iter().any(|c| c.angle_xy < 1e-6), "no near-identity S^3 case");
    assert!(r.sphere3.iter().any(|c| c.angle_xy > std::f64::consts::PI - 1e-2), "no near-antipodal S^3 case");
    for d in [2, 3] {
        for kappa in [1.0, 10.0, 1e2, 1e3] {
            assert!(
                r.spd.iter().any(|c| c.d == d && (c.cond_sigma / kappa - 1.0).abs() < 1e-6),
                "no SPD({d}) case with condition number {kappa}"
            );
        }
    }
}

#[test]
fn sphere3_matches_reference() {
    let s3 = Sphere3;
    let mut report = Report::default();
    for c in reference().sphere3 {
        let x = UnitQuat::try_new(c.x[0], c.x[1], c.x[2], c.x[3]).unwrap();
        let y = UnitQuat::try_new(c.y[0], c.y[1], c.y[2], c.y[3]).unwrap();
        let v = Vector4::from(c.v);
        let kappa = if c.angle_xy > std::f64::consts::FRAC_PI_2 { 1.0 / c.angle_xy.sin() } else { 1.0 };
        let tol = S3_ABS * kappa;
        let n = &c.name;

        let e = s3.exp(&x, &v).unwrap();
        report.check("S3 exp", n, abs_err(e.as_vector(), &c.exp), tol);
        report.check("S3 log", n, abs_err(&s3.log(&x, &y).unwrap(), &c.log), tol);
        report.check("S3 dist", n, (s3.dist(&x, &y) - c.dist).abs(), tol);
        report.check("S3 transport", n, abs_err(&s3.transport(&x, &y, &v).unwrap(), &c.transport), tol);
        report.check("S3 transport_paper", n, abs_err(&s3.transport_paper(&x, &y, &v).unwrap(), &c.transport), tol);
    }
    report.finish();
}

#[test]
fn spd_matches_reference() {
    let mut report = Report::default();
    for c in reference().spd {
        let d = c.d;
        let mat = |v: &[f64]| DMatrix::from_row_slice(d, d, v);
        let row_major = |m: &DMatrix<f64>| m.transpose().as_slice().to_vec();
        let sigma = SpdMatrix::try_new(mat(&c.sigma)).unwrap();
        let w = SpdMatrix::try_new(mat(&c.w)).unwrap();
        let v = mat(&c.v);
        let kappa = c.cond_sigma.max(c.cond_w);
        let tol = SPD_REL * kappa + 4.0 * c.scipy_vs_mpmath;
        let n = &c.name;
        let spd = Spd::new(d);
        let paper = Spd::with_transport(d, SpdTransport::PaperIsometry);

        report.check("SPD exp", n, rel_err(&row_major(spd.exp(&sigma, &v).unwrap().matrix()), &c.exp), tol);
        report.check("SPD log", n, rel_err(&row_major(&spd.log(&sigma, &w).unwrap()), &c.log), tol);
        report.check("SPD dist", n, (spd.dist(&sigma, &w) - c.dist).abs() / c.dist, tol);
        report.check(
            "SPD transport Parallel",
            n,
            rel_err(&row_major(&spd.transport(&sigma, &w, &v).unwrap()), &c.transport_parallel),
            tol,
        );
        report.check(
            "SPD transport PaperIsometry",
            n,
            rel_err(&row_major(&paper.transport(&sigma, &w, &v).unwrap()), &c.transport_paper),
            tol,
        );
        report.check("Mandel", n, rel_err(mandel(sigma.matrix()).as_slice(), &c.mandel_sigma), MANDEL_REL);
        report.check("Mandel", n, rel_err(mandel(&v).as_slice(), &c.mandel_v), MANDEL_REL);
        report.check(
            "Cholesky upper",
            n,
            rel_err(cholesky_upper(&sigma).as_slice(), &c.cholesky_sigma),
            CHOL_REL * c.cond_sigma,
        );
        report.check("Cholesky upper", n, rel_err(cholesky_upper(&w).as_slice(), &c.cholesky_w), CHOL_REL * c.cond_w);
    }
    report.finish();
}

/// The reference's commuting cases really commute, and for them the paper's transport agrees
/// with parallel transport (so the two reference columns are consistent with the conventions of docs/geometry.md), while
/// for the generic κ = 1e3 cases they differ — the comparison above would notice a swap.
#[test]
fn reference_transports_differ_only_for_non_commuting_cases() {
    for c in reference().spd {
        let gap = rel_err(&c.transport_paper, &c.transport_parallel);
        if c.name.ends_with("commuting") || c.cond_sigma < 1.0 + 1e-9 {
            assert!(gap < 1e-12, "{}: paper and parallel transport differ by {gap:e}", c.name);
        } else if c.cond_sigma > 999.0 {
            assert!(gap > 1e-3, "{}: paper and parallel transport coincide ({gap:e})", c.name);
        }
    }
    // And the reference's Mandel vector is in the documented order for d = 3.
    let c = reference().spd.into_iter().find(|c| c.d == 3).unwrap();
    let s = |i: usize, j: usize| c.sigma[3 * i + j];
    let r2 = std::f64::consts::SQRT_2;
    let want = DVector::from_vec(vec![s(0, 0), s(1, 1), s(2, 2), r2 * s(1, 2), r2 * s(0, 2), r2 * s(0, 1)]);
    assert!(rel_err(want.as_slice(), &c.mandel_sigma) <= MANDEL_REL);
}

fn sphere_n_reference() -> SphereNReference {
    serde_json::from_str(SPHERE_N_JSON).expect("sphere_n_values.json parses")
}

#[test]
fn sphere_n_reference_has_expected_cases() {
    let r = sphere_n_reference();
    for lib in ["numpy", "mpmath"] {
        assert!(r.versions.contains_key(lib), "reference does not record the {lib} version");
    }
    for n in [1, 2, 3, 5, 7] {
        let cases: Vec<&SphereNCase> = r.sphere_n.iter().filter(|c| c.n == n).collect();
        assert!(cases.len() >= 5, "too few S^{n} cases");
        assert!(cases.iter().any(|c| c.angle_xy < 1e-5), "S^{n}: no near-identity case");
        assert!(cases.iter().any(|c| c.angle_xy > std::f64::consts::PI - 1e-2), "S^{n}: no near-antipodal case");
        assert!(cases.iter().any(|c| c.x[0] < -0.99), "S^{n}: no case near the frame's singular point -o");
    }
    // the two independent routes of the script (float64 numpy, 50-digit mpmath) agree
    for c in &r.sphere_n {
        assert!(c.numpy_vs_mpmath < 1e-11, "{}: reference routes disagree ({:e})", c.name, c.numpy_vs_mpmath);
    }
}

/// exp, log, dist, transport, the frame's coordinates and the fused G-RL map of `Sphere` (n = 1,
/// 2, 3, 5, 7) against the reference, at 1e-12 absolute (`S3_ABS · κ` near the antipode).
#[test]
fn sphere_n_matches_reference() {
    let mut report = Report::default();
    for c in sphere_n_reference().sphere_n {
        let m = Sphere::new(c.n).unwrap();
        let x = m.point(&c.x).unwrap();
        let y = m.point(&c.y).unwrap();
        let v = DVector::from_vec(c.v.clone());
        let n = &c.name;
        // as for S³ (module docs): beyond π/2, log and transport are conditioned by 1/sin ∠(x, y)
        let kappa = if c.angle_xy > std::f64::consts::FRAC_PI_2 { 1.0 / c.angle_xy.sin() } else { 1.0 };
        let tol = SPHERE_N_ABS.max(S3_ABS * kappa);
        let abs = |ours: &UnitVector, r: &[f64]| max_abs(ours.as_slice(), r);

        report.check("S^n exp", n, abs(&m.exp(&x, &v).unwrap(), &c.exp), tol);
        report.check("S^n log", n, max_abs(m.log(&x, &y).unwrap().as_slice(), &c.log), tol);
        report.check("S^n dist", n, (m.dist(&x, &y) - c.dist).abs(), tol);
        report.check("S^n transport", n, max_abs(m.transport(&x, &y, &v).unwrap().as_slice(), &c.transport), tol);
        report.check("S^n coords", n, max_abs(m.to_coords(&x, &v).as_slice(), &c.coords), tol);
        report.check("S^n grl_map (fused)", n, abs(&m.exp_transported_coords(&x, &y, &c.c).unwrap(), &c.grl_map), tol);
        let composed = m.exp(&y, &m.transport(&x, &y, &m.from_coords(&x, &c.c).unwrap()).unwrap()).unwrap();
        report.check("S^n grl_map (composed)", n, abs(&composed, &c.grl_map), tol);
    }
    report.finish();
}

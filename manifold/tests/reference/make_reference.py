#!/usr/bin/env python3
"""Independent reference values for `tests/reference_values.rs`.

Run from anywhere:  python3 manifold/tests/reference/make_reference.py
It rewrites `reference_values.json` next to this file (committed; the Rust test needs no Python).

Everything here is written from the textbook formulas, *not* from the Rust code:

* S^3 (paper eqs. (13)-(16); quaternions scalar-first (w, x, y, z)) is evaluated with mpmath at
  50 significant digits, taking the stored float64 inputs as exact (x and y are normalised and v is
  projected onto T_x S^3 first, both in 50 digits). So `dist = arccos(x^T y)` is used literally:
  at 50 digits it is accurate even at angles 1e-7 and pi - 1e-3, where float64 arccos is not.
* SPD(d), affine-invariant metric, uses scipy.linalg.expm / logm / sqrtm (Schur-based general
  matrix functions, an independent route from the Rust symmetric eigendecompositions). Parallel
  transport uses E = sqrtm(W Sigma^-1) of the NON-symmetric product. Each SPD case is re-computed
  with mpmath (40 digits, its own expm/logm/sqrtm) and the largest relative discrepancy of the
  scipy value is recorded as `scipy_vs_mpmath`, i.e. the accuracy of the reference itself.
"""

import json
import platform
from pathlib import Path

import mpmath as mp
import numpy as np
import scipy
import scipy.linalg as sla

OUT = Path(__file__).with_name("reference_values.json")
SEED = 20240611


# ----------------------------------------------------------------------------------------------
# S^3 in 50-digit arithmetic
# ----------------------------------------------------------------------------------------------
mp.mp.dps = 50


def mvec(a):
    return mp.matrix([mp.mpf(float(t)) for t in a])


def mnorm(a):
    return mp.sqrt(sum(t * t for t in a))


def mdot(a, b):
    return sum(s * t for s, t in zip(a, b))


def tofloat(a):
    return [float(t) for t in a]


def s3_exp(x, v):
    """Exp_x(v) = x cos|v| + v/|v| sin|v|   (paper eq. (15))."""
    n = mnorm(v)
    return x * mp.cos(n) + v * (mp.sin(n) / n)


def s3_dist(x, y):
    """d(x, y) = arccos(x^T y)   (paper eq. (14))."""
    return mp.acos(mdot(x, y))


def s3_log(x, y):
    """Log_x(y) = (y - (x^T y) x) / |y - (x^T y) x| * arccos(x^T y)   (paper eq. (13))."""
    u = y - x * mdot(x, y)
    return u / mnorm(u) * s3_dist(x, y)


def s3_transport(x, y, v):
    """Paper eq. (16): (-x sin|u| ub^T + ub cos|u| ub^T + (I - ub ub^T)) v, u = Log_x(y)."""
    u = s3_log(x, y)
    n = mnorm(u)
    ub = u / n
    gamma = -x * mp.sin(n) * ub.T + ub * mp.cos(n) * ub.T + (mp.eye(4) - ub * ub.T)
    return gamma * v


def s3_case(name, x, y, v, note=""):
    """Stores float64 inputs; the reference treats them as exact (normalise / project in mp)."""
    x, y, v = (np.asarray(t, dtype=float) for t in (x, y, v))
    xm, ym = mvec(x), mvec(y)
    xm, ym = xm / mnorm(xm), ym / mnorm(ym)
    vm = mvec(v)
    vm = vm - xm * mdot(xm, vm)  # removes the ~1e-17 normal component left by float64 rounding
    theta = s3_dist(xm, ym)
    return {
        "name": name,
        "note": note,
        "x": x.tolist(),
        "y": y.tolist(),
        "v": v.tolist(),
        "angle_xy": float(theta),
        "norm_v": float(mnorm(vm)),
        "exp": tofloat(s3_exp(xm, vm)),
        "log": tofloat(s3_log(xm, ym)),
        "dist": float(theta),
        "transport": tofloat(s3_transport(xm, ym, vm)),
    }


def unit(a):
    a = np.asarray(a, dtype=float)
    return a / np.linalg.norm(a)


def tangent_at(x, direction, norm):
    """A tangent at x along the part of `direction` orthogonal to x, with the given norm."""
    d = np.asarray(direction, dtype=float)
    d = d - x * (x @ d)
    return d / np.linalg.norm(d) * norm


def along_geodesic(x, direction, angle):
    """y = x cos(angle) + ub sin(angle): the point at that distance from x (rounded to float64)."""
    ub = tangent_at(x, direction, 1.0)
    return x * np.cos(angle) + ub * np.sin(angle)


def sphere_cases(rng):
    c45 = np.sqrt(0.5)
    cases = []
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    cases.append(s3_case("identity_to_z90", ident, [c45, 0.0, 0.0, c45], [0.0, 0.3, -0.2, 0.5],
                         "x = identity, y = 90 deg about z"))
    x = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0, 0.0])  # 60 deg about x
    y = np.array([np.cos(np.pi / 3), 0.0, np.sin(np.pi / 3), 0.0])  # 120 deg about y
    cases.append(s3_case("x60_to_y120", x, y, tangent_at(x, [0.1, -0.4, 0.7, 0.2], 1.3)))
    cases.append(s3_case("obtuse", ident, [-0.6, 0.8, 0.0, 0.0], [0.0, 0.0, 1.1, -0.4],
                         "x^T y < 0: the S^3 log does not flip hemispheres"))
    x = unit(rng.standard_normal(4))
    cases.append(s3_case("near_identity", x, along_geodesic(x, rng.standard_normal(4), 1e-7),
                         tangent_at(x, rng.standard_normal(4), 1e-7),
                         "angle(x, y) = |v| = 1e-7: small-angle branches"))
    x = unit(rng.standard_normal(4))
    cases.append(s3_case("near_antipodal", x, along_geodesic(x, rng.standard_normal(4), np.pi - 1e-3),
                         tangent_at(x, rng.standard_normal(4), np.pi - 1e-3),
                         "angle(x, y) = |v| = pi - 1e-3, still inside the injectivity radius"))
    x = unit(rng.standard_normal(4))
    cases.append(s3_case("very_near_antipodal", x, along_geodesic(x, rng.standard_normal(4), np.pi - 1e-6),
                         tangent_at(x, rng.standard_normal(4), 2.0),
                         "angle(x, y) = pi - 1e-6: log and transport are conditioned by 1/sin = 1e6"))
    for k in range(4):
        x = unit(rng.standard_normal(4))
        y = unit(rng.standard_normal(4))
        v = tangent_at(x, rng.standard_normal(4), rng.uniform(0.05, 3.0))
        cases.append(s3_case(f"random_{k}", x, y, v, "seeded random"))
    return cases


# ----------------------------------------------------------------------------------------------
# SPD(d) with scipy, cross-checked with mpmath
# ----------------------------------------------------------------------------------------------
def real(a):
    """scipy returns complex arrays when rounding leaves tiny imaginary parts; they must be tiny."""
    a = np.asarray(a)
    if np.iscomplexobj(a):
        assert np.abs(a.imag).max() <= 1e-10 * np.abs(a.real).max(), "unexpected complex result"
        a = a.real
    return a


def sym(a):
    return 0.5 * (a + a.T)


def spd_reference(s, w, v):
    """All SPD quantities from scipy's general (Schur-based) matrix functions."""
    s_half = real(sla.sqrtm(s))
    s_ihalf = np.linalg.inv(s_half)
    w_half = real(sla.sqrtm(w))
    white_v = s_ihalf @ v @ s_ihalf
    white_w = s_ihalf @ w @ s_ihalf
    e = real(sla.sqrtm(np.linalg.solve(s, w).T))  # (W Sigma^-1)^{1/2}; W Sigma^-1 = (Sigma^-1 W)^T
    paper = w_half @ s_ihalf
    return {
        # Exp_S(V) = S^1/2 expm(S^-1/2 V S^-1/2) S^1/2
        "exp": sym(s_half @ sla.expm(white_v) @ s_half),
        # Log_S(W) = S^1/2 logm(S^-1/2 W S^-1/2) S^1/2
        "log": sym(s_half @ real(sla.logm(white_w)) @ s_half),
        # d(S, W) = |logm(S^-1/2 W S^-1/2)|_F
        "dist": float(np.linalg.norm(real(sla.logm(white_w)), "fro")),
        # parallel transport E V E^T, E = (W S^-1)^1/2
        "transport_parallel": sym(e @ v @ e.T),
        # the paper's eq. (19): W^1/2 S^-1/2 V S^-1/2 W^1/2
        "transport_paper": sym(paper @ v @ paper.T),
    }


def spd_reference_mp(s, w, v):
    """The same formulas at 40 digits with mpmath's own expm/logm/sqrtm (checks the reference)."""
    with mp.workdps(40):
        S, W, V = (mp.matrix(a.tolist()) for a in (s, w, v))
        sh = mp.sqrtm(S)
        sih = sh ** -1
        wh = mp.sqrtm(W)
        lw = mp.logm(sih * W * sih)
        e = mp.sqrtm(W * S ** -1)
        p = wh * sih
        out = {
            "exp": sh * mp.expm(sih * V * sih) * sh,
            "log": sh * lw * sh,
            "dist": mp.mnorm(lw, "f"),
            "transport_parallel": e * V * e.T,
            "transport_paper": p * V * p.T,
        }
        return {k: (float(x) if k == "dist" else np.array(x.tolist(), dtype=float)) for k, x in out.items()}


def mandel(a):
    """[A11, .., Add, then sqrt2 Aij (i<j) by column j descending, row i descending];
    d = 3: [A11, A22, A33, sqrt2 A23, sqrt2 A13, sqrt2 A12]; d = 2: [A11, A22, sqrt2 A12]."""
    d = a.shape[0]
    off = [np.sqrt(2.0) * a[i, j] for j in reversed(range(d)) for i in reversed(range(j))]
    return [float(a[i, i]) for i in range(d)] + [float(t) for t in off]


def cholesky_upper(a):
    """U upper triangular with A = U^T U (numpy gives lower L, A = L L^T, so U = L^T), row-major."""
    u = np.linalg.cholesky(a).T
    return [float(u[i, j]) for i in range(a.shape[0]) for j in range(i, a.shape[0])]


def rotation(rng, d):
    q, r = np.linalg.qr(rng.standard_normal((d, d)))
    return q * np.sign(np.diag(r))


def spd_from(q, lambdas):
    return sym(q @ np.diag(lambdas) @ q.T)


def spectrum(d, scale, kappa):
    """d eigenvalues from scale to scale*kappa, geometrically spaced (condition number kappa)."""
    return scale * kappa ** np.linspace(0.0, 1.0, d)


def spd_case(name, s, w, v, note=""):
    ref = spd_reference(s, w, v)
    chk = spd_reference_mp(s, w, v)
    worst = max(
        abs(ref[k] - chk[k]) / abs(chk[k]) if k == "dist" else np.linalg.norm(ref[k] - chk[k]) / np.linalg.norm(chk[k])
        for k in ref
    )
    cond = lambda a: float(np.linalg.cond(a))
    rm = lambda a: [float(t) for t in np.asarray(a).reshape(-1)]  # row-major
    return {
        "name": name,
        "note": note,
        "d": int(s.shape[0]),
        "cond_sigma": cond(s),
        "cond_w": cond(w),
        "sigma": rm(s),
        "w": rm(w),
        "v": rm(v),
        **{k: (x if k == "dist" else rm(x)) for k, x in ref.items()},
        "mandel_sigma": mandel(s),
        "mandel_v": mandel(v),
        "cholesky_sigma": cholesky_upper(s),
        "cholesky_w": cholesky_upper(w),
        "scipy_vs_mpmath": float(worst),
    }


def spd_cases(rng):
    cases = []
    for d in (2, 3):
        for kappa in (1.0, 10.0, 1e2, 1e3):
            q1, q2 = rotation(rng, d), rotation(rng, d)
            s = spd_from(q1, spectrum(d, 0.5, kappa))
            w = spd_from(q2, spectrum(d, 0.3, kappa)[::-1])
            # a symmetric tangent whose whitened version S^-1/2 V S^-1/2 has Frobenius norm ~1.5
            g = rng.standard_normal((d, d))
            white = sym(g) / np.linalg.norm(sym(g)) * 1.5
            s_half = real(sla.sqrtm(s))
            v = sym(s_half @ white @ s_half)
            cases.append(spd_case(f"spd{d}_kappa{kappa:g}", s, w, v, "Sigma, W with this condition number"))
        # Sigma and W commuting (same eigenvectors): the paper's transport is then exact
        q = rotation(rng, d)
        s = spd_from(q, spectrum(d, 0.5, 1e2))
        w = spd_from(q, spectrum(d, 2.0, 30.0)[::-1])
        v = sym(rng.standard_normal((d, d)))
        cases.append(spd_case(f"spd{d}_commuting", s, w, v, "Sigma W = W Sigma: paper transport = parallel"))
    return cases


def main():
    data = {
        "generator": "manifold/tests/reference/make_reference.py",
        "versions": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "mpmath": mp.__version__,
        },
        "seed": SEED,
        "conventions": "quaternions scalar-first (w, x, y, z); matrices row-major; "
        "cholesky = upper triangle of U (Sigma = U^T U) row by row",
        "sphere3": sphere_cases(np.random.default_rng(SEED)),
        "spd": spd_cases(np.random.default_rng(SEED + 1)),
    }
    OUT.write_text(json.dumps(data, indent=1) + "\n")
    worst = max(c["scipy_vs_mpmath"] for c in data["spd"])
    print(f"wrote {OUT} ({len(data['sphere3'])} S^3 cases, {len(data['spd'])} SPD cases); "
          f"max scipy-vs-mpmath relative discrepancy {worst:.2e}")


if __name__ == "__main__":
    main()

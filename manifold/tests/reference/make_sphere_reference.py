#!/usr/bin/env python3
"""Independent reference values of the sphere S^n for `tests/reference_values.rs`.

Run from anywhere:  python3 manifold/tests/reference/make_sphere_reference.py
It rewrites `sphere_n_values.json` next to this file (committed; the Rust test needs no Python).

The values are computed with numpy in float64 from the closed-form formulas, written here from
the textbook (Absil, Mahony & Sepulchre 2008, Example 5.4.1; the paper's eqs. (13)-(16)), not from
the Rust code, and through *different formulations* from the ones the crate uses:

* the angle from the chord, theta = 2 arcsin(|x - y| / 2) (or pi - 2 arcsin(|x + y| / 2) beyond
  pi/2), where the crate uses atan2(|y - (x^T y) x|, x^T y);
* parallel transport by the paper's eq. (16), through Log and sin/cos of the angle, where the
  crate uses the closed form v - (y^T v)/(1 + x^T y) (x + y);
* the frame E_i(x) = Gamma_{o -> x}(e_i) (o = e_0, the origin) also by eq. (16), where the crate
  uses E_i(x)_0 = -x_i, E_i(x)_j = delta_ij - x_i x_j / (1 + x_0);
* the fused G-RL map Exp_L(Gamma_{P -> L}(sum_i c_i E_i(P))) by composing the three.

Each case is computed a second time at 50 digits with mpmath from the plain textbook forms
(arccos and eq. (16)), taking the stored float64 inputs as exact. The stored values are the
50-digit ones, rounded to float64 (so the reference is exact to rounding on the stored inputs);
the largest absolute discrepancy of the float64 numpy route, `numpy_vs_mpmath`, is recorded too:
two independent implementations that agree (the Rust test requires below 1e-11; the worst is
~1e-12, at pi - 1e-3 where log and transport are conditioned by 1/sin = 1e3). The Rust test
compares at 1e-12, absolute.
"""

import json
import platform
from pathlib import Path

import mpmath as mp
import numpy as np

# The S^3 script's helpers: 50-digit vectors, and float64 test inputs (unit vectors, tangents of
# a given norm, points at a given distance). Its importing sets mpmath to 50 digits.
from make_reference import along_geodesic, mdot, mnorm, mvec, tangent_at, unit

OUT = Path(__file__).with_name("sphere_n_values.json")
SEED = 20261224


# ----------------------------------------------------------------------------------------------
# float64, chord-based angle, eq. (16) transport
# ----------------------------------------------------------------------------------------------
def angle(x, y):
    """The geodesic distance from the chord: accurate at 0 and at pi."""
    if x @ y >= 0.0:
        return 2.0 * np.arcsin(min(1.0, np.linalg.norm(x - y) / 2.0))
    return np.pi - 2.0 * np.arcsin(min(1.0, np.linalg.norm(x + y) / 2.0))


def exp(x, v):
    n = np.linalg.norm(v)
    if n == 0.0:
        return x.copy()
    return x * np.cos(n) + v / n * np.sin(n)


def log(x, y):
    u = y - (x @ y) * x
    return u / np.linalg.norm(u) * angle(x, y)


def transport(x, y, v):
    """Paper eq. (16): (-x sin|u| ub^T + ub cos|u| ub^T + (I - ub ub^T)) v with u = Log_x(y)."""
    u = log(x, y)
    n = np.linalg.norm(u)
    if n == 0.0:
        return v.copy()
    ub = u / n
    p = ub @ v
    return v - ub * p + (-x * np.sin(n) + ub * np.cos(n)) * p


def frame(x):
    """Columns E_i(x) = Gamma_{o -> x}(e_i), i = 1..n."""
    d = x.shape[0]
    o = np.zeros(d)
    o[0] = 1.0
    if np.allclose(x, o, rtol=0.0, atol=0.0):
        return np.eye(d)[:, 1:]
    return np.stack([transport(o, x, np.eye(d)[i]) for i in range(1, d)], axis=1)


# ----------------------------------------------------------------------------------------------
# 50 digits, plain textbook forms (arccos, eq. (16))
# ----------------------------------------------------------------------------------------------
def m_exp(x, v):
    n = mnorm(v)
    return x * mp.cos(n) + v * (mp.sin(n) / n) if n != 0 else x


def m_log(x, y):
    u = y - x * mdot(x, y)
    return u / mnorm(u) * mp.acos(mdot(x, y))


def m_transport(x, y, v):
    u = m_log(x, y)
    n = mnorm(u)
    ub = u / n
    d = x.rows
    gamma = -x * mp.sin(n) * ub.T + ub * mp.cos(n) * ub.T + (mp.eye(d) - ub * ub.T)
    return gamma * v


def m_frame(x):
    d = x.rows
    o = mp.matrix([1] + [0] * (d - 1))
    cols = []
    for i in range(1, d):
        e = mp.matrix([1 if j == i else 0 for j in range(d)])
        cols.append(e if mnorm(x - o) == 0 else m_transport(o, x, e))
    return cols


def m_case(x, y, v, c):
    """The same quantities at 50 digits; inputs taken as exact (x, y normalised, v projected)."""
    xm, ym = mvec(x), mvec(y)
    xm, ym = xm / mnorm(xm), ym / mnorm(ym)
    vm = mvec(v)
    vm = vm - xm * mdot(xm, vm)
    fx = m_frame(xm)
    tc = sum((fx[i] * mp.mpf(float(c[i])) for i in range(len(c))), mp.matrix([0] * xm.rows))
    return {
        "exp": m_exp(xm, vm),
        "log": m_log(xm, ym),
        "dist": mp.acos(mdot(xm, ym)),
        "transport": m_transport(xm, ym, vm),
        "coords": mp.matrix([mdot(fx[i], vm) for i in range(len(fx))]),
        "grl_map": m_exp(ym, m_transport(xm, ym, tc)),
    }


def case(name, x, y, v, c, note=""):
    x, y, v, c = (np.asarray(t, dtype=float) for t in (x, y, v, c))
    f = frame(x)
    ref = {
        "exp": exp(x, v),
        "log": log(x, y),
        "dist": angle(x, y),
        "transport": transport(x, y, v),
        "coords": f.T @ v,
        "grl_map": exp(y, transport(x, y, f @ c)),
    }
    chk = m_case(x, y, v, c)
    worst = 0.0
    for k, val in ref.items():
        hi = chk[k]
        if k == "dist":
            worst = max(worst, abs(float(hi) - val))
        else:
            worst = max(worst, max(abs(float(hi[i]) - val[i]) for i in range(len(val))))
    return {
        "name": name,
        "note": note,
        "n": int(x.shape[0] - 1),
        "x": x.tolist(),
        "y": y.tolist(),
        "v": v.tolist(),
        "c": c.tolist(),
        "angle_xy": float(ref["dist"]),
        **{k: (float(val) if k == "dist" else [float(t) for t in val]) for k, val in chk.items()},
        "numpy_vs_mpmath": float(worst),
    }


def cases(rng):
    out = []
    # S^2: directions, with known values (north pole to a point on the equator)
    out.append(case("s2_north_to_equator", [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.3, -0.2],
                    "x = e_2, y = e_0: quarter circle"))
    out.append(case("s2_from_origin", [1.0, 0.0, 0.0], unit([0.2, 0.9, -0.4]), [0.0, -0.7, 0.25], [0.5, 1.1],
                    "x = o: the frame is the standard basis"))
    for n in (1, 2, 3, 5, 7):
        for k in range(3):
            x = unit(rng.standard_normal(n + 1))
            y = unit(rng.standard_normal(n + 1))
            v = tangent_at(x, rng.standard_normal(n + 1), rng.uniform(0.05, 3.0))
            c = rng.standard_normal(n) * rng.uniform(0.1, 1.0)
            out.append(case(f"s{n}_random_{k}", x, y, v, c, "seeded random"))
        x = unit(rng.standard_normal(n + 1))
        out.append(case(f"s{n}_near", x, along_geodesic(x, rng.standard_normal(n + 1), 1e-6),
                        tangent_at(x, rng.standard_normal(n + 1), 1e-6), rng.standard_normal(n) * 1e-6,
                        "angle(x, y) = |v| = |c| = 1e-6: small-angle branches"))
        x = unit(rng.standard_normal(n + 1))
        out.append(case(f"s{n}_near_antipodal", x, along_geodesic(x, rng.standard_normal(n + 1), np.pi - 1e-3),
                        tangent_at(x, rng.standard_normal(n + 1), np.pi - 1e-3), rng.standard_normal(n),
                        "angle(x, y) = |v| = pi - 1e-3: log and transport conditioned by 1/sin = 1e3"))
        # a point x near the antipode -o of the origin, where the frame turns fast
        o = np.zeros(n + 1)
        o[0] = 1.0
        x = along_geodesic(-o, rng.standard_normal(n + 1), 1e-2)
        y = unit(rng.standard_normal(n + 1))
        out.append(case(f"s{n}_frame_near_minus_o", x, y, tangent_at(x, rng.standard_normal(n + 1), 0.8),
                        rng.standard_normal(n), "x at 1e-2 from -o: the frame's beta = 1/(1 + x_0) ~ 2e4"))
    return out


def main():
    data = {
        "generator": "manifold/tests/reference/make_sphere_reference.py",
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "mpmath": mp.__version__},
        "seed": SEED,
        "conventions": "points unit vectors of R^(n+1); origin o = e_0; coordinates in the frame "
        "E_i(x) = transport(o, x, e_i), i = 1..n; grl_map = Exp_y(transport(x, y, sum_i c_i E_i(x)))",
        "sphere_n": cases(np.random.default_rng(SEED)),
    }
    OUT.write_text(json.dumps(data, indent=1) + "\n")
    worst = max(c["numpy_vs_mpmath"] for c in data["sphere_n"])
    print(f"wrote {OUT} ({len(data['sphere_n'])} cases); max numpy-vs-mpmath discrepancy {worst:.2e}")


if __name__ == "__main__":
    main()

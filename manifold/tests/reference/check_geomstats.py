#!/usr/bin/env python3
"""geomstats' `Hypersphere` against the S^n reference values (`sphere_n_values.json`).

    python3 manifold/tests/reference/check_geomstats.py      # or: pytest manifold/tests/reference

The Rust test `reference_values.rs` checks the crate against the same JSON at 1e-12, so this
closes the chain crate == reference == geomstats for exp, log, dist and parallel transport (the
frame and the fused map are this crate's conventions; geomstats has no counterpart). It is skipped
when geomstats is not installed (it is not a dependency of the project): `pip install geomstats`.

geomstats 2.8 still imports `numpy.trapz`, which numpy 2.4 removed; the alias to
`numpy.trapezoid` below is the only workaround needed (geomstats does not use it for the sphere).
"""

import json
import sys
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).with_name("sphere_n_values.json")
EPS = float(np.finfo(float).eps)


def tolerance(theta):
    """1e-12 absolute (as the Rust comparison), widened where geomstats' own formulas lose
    accuracy: it takes the angle as arccos(x^T y), whose float64 error is eps / sin(theta), and
    divides by sin of that angle in log and transport, which makes it eps theta / sin^2(theta)
    there. max(1, theta / sin^2 theta) is 1e6 at theta = 1e-6 and 3e6 at pi - 1e-3 (observed:
    1.8e-10 and 1.3e-9), and below 60 on the other cases."""
    return 1e-12 + 4.0 * EPS * max(1.0, theta / np.sin(theta) ** 2)


def geomstats_hypersphere():
    """`Hypersphere`, or None when geomstats is not installed."""
    if not hasattr(np, "trapz"):
        np.trapz = np.trapezoid
    try:
        from geomstats.geometry.hypersphere import Hypersphere
    except ImportError:
        return None
    return Hypersphere


def compare(hypersphere):
    """[(quantity, case, error, tolerance)] for every reference case."""
    rows = []
    for c in json.loads(REFERENCE.read_text())["sphere_n"]:
        metric = hypersphere(dim=c["n"]).metric
        x, y, v = (np.array(c[k]) for k in ("x", "y", "v"))
        # geomstats takes the inputs as given; the reference projected v onto T_x S^n and
        # normalised x, y in 50 digits, so project here too (a ~1e-17 change).
        x, y = x / np.linalg.norm(x), y / np.linalg.norm(y)
        v = v - x * (x @ v)
        got = {
            "exp": metric.exp(v, x),
            "log": metric.log(y, x),
            "dist": metric.dist(x, y),
            "transport": metric.parallel_transport(v, x, end_point=y),
        }
        for k, val in got.items():
            err = float(np.max(np.abs(np.asarray(val, dtype=float) - np.asarray(c[k]))))
            rows.append((k, c["name"], err, tolerance(c["angle_xy"])))
    return rows


def report(rows):
    for k in ("exp", "log", "dist", "transport"):
        mine = [r for r in rows if r[0] == k]
        worst = max(mine, key=lambda r: r[2])
        ratio = max(mine, key=lambda r: r[2] / r[3])
        print(f"{k:>10}: max |geomstats - reference| = {worst[2]:.2e} ({worst[1]}); "
              f"max error / tolerance {ratio[2] / ratio[3]:.2f} ({ratio[1]})")
    return [r for r in rows if not r[2] <= r[3]]


def test_geomstats_matches_reference():
    import pytest

    hypersphere = geomstats_hypersphere()
    if hypersphere is None:
        pytest.skip("geomstats is not installed")
    bad = report(compare(hypersphere))
    assert not bad, f"disagreements above the tolerance: {bad}"


def main():
    hypersphere = geomstats_hypersphere()
    if hypersphere is None:
        print("SKIPPED: geomstats is not installed (pip install geomstats)")
        return 0
    import geomstats

    print(f"geomstats {geomstats.__version__}, numpy {np.__version__}")
    bad = report(compare(hypersphere))
    for k, name, err, tol in bad:
        print(f"FAIL {name}: {k} error {err:.2e} > {tol:.2e}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

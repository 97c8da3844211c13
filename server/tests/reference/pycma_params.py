#!/usr/bin/env python3
"""Dump pycma's default CMA-ES strategy parameters for a few dimensions.

Run by hand (``pip install cma``), from this directory:

    python3 pycma_params.py > pycma_params.json

The output is checked in and read by ``server/tests/learners.rs``, so the Rust
test never needs Python. Only the positive recombination weights are dumped:
the Rust CMA-ES does not use active CMA (negative weights).

``trajectory`` additionally records a short pycma run with ``CMA_active=False``
(the Rust algorithm) on a rotated ellipsoid: per generation the sampled
solutions, their f-values, and mean, sigma, C, pc, ps after ``tell``. The Rust
test replays the solutions and compares the updated state.
"""
import json
import sys
import warnings

warnings.simplefilter("ignore")  # pycma warns about the missing matplotlib

import cma  # noqa: E402
import numpy as np  # noqa: E402
from cma.utilities.math import Mh  # noqa: E402

DIMENSIONS = [3, 6, 10]


def params(n):
    es = cma.CMAEvolutionStrategy(n * [0], 0.5, {"verbose": -9})
    sp = es.sp
    # cs and damps live in the step-size adaptation object; make sure they are
    # computed (pycma may initialise it lazily).
    if not getattr(es.adapt_sigma, "is_initialized", True):
        es.adapt_sigma.initialize(es)
    sigma = es.adapt_sigma
    mu = int(sp.weights.mu)
    return {
        "n": n,
        "lambda": int(sp.popsize),
        "mu": mu,
        "weights": [float(w) for w in sp.weights[:mu]],
        "mueff": float(sp.weights.mueff),
        "cmean": float(sp.cmean),
        "cc": float(sp.cc),
        "c1": float(sp.c1),
        "cmu": float(sp.cmu),
        "cs": float(sigma.cs),
        "damps": float(sigma.damps),
        "chiN": float(Mh.chiN(n)),
        "lam_mirr": int(sp.lam_mirr),
    }


TRAJ_N = 4
TRAJ_GENERATIONS = 40


def rotated_ellipsoid(x):
    """f(x) = sum_i 10**(3 i/(n-1)) (R x)_i**2 with a fixed orthogonal R (a rotation)."""
    n = len(x)
    # deterministic orthogonal matrix: QR of a fixed matrix
    a = np.array([[np.sin(1.0 + 3 * i + 7 * j) for j in range(n)] for i in range(n)])
    q, _ = np.linalg.qr(a)
    y = q.dot(np.asarray(x) - 0.5)
    return float(sum(10 ** (3.0 * i / (n - 1)) * y[i] ** 2 for i in range(n)))


def trajectory():
    x0 = [1.0, -0.5, 0.25, 2.0]
    sigma0 = 0.7
    es = cma.CMAEvolutionStrategy(
        x0, sigma0, {"verbose": -9, "seed": 12345, "CMA_active": False}
    )
    gens = []
    for _ in range(TRAJ_GENERATIONS):
        X = es.ask()
        F = [rotated_ellipsoid(x) for x in X]
        es.tell(X, F)
        gens.append(
            {
                "solutions": [[float(v) for v in x] for x in X],
                "f": [float(v) for v in F],
                "mean": [float(v) for v in es.mean],
                "sigma": float(es.sigma),
                "C": [[float(v) for v in row] for row in es.sm.C],
                "pc": [float(v) for v in es.pc],
                "ps": [float(v) for v in es.adapt_sigma.ps],
            }
        )
    return {
        "n": TRAJ_N,
        "x0": x0,
        "sigma0": sigma0,
        "options": {"seed": 12345, "CMA_active": False},
        "function": "rotated_ellipsoid (see pycma_params.py)",
        "generations": gens,
    }


def main():
    out = {
        "pycma_version": cma.__version__,
        "python_version": sys.version.split()[0],
        "note": "cma.CMAEvolutionStrategy(n*[0], 0.5, {'verbose': -9}); "
        "positive weights only (es.sp.weights[:mu]); cs, damps from es.adapt_sigma",
        "params": [params(n) for n in DIMENSIONS],
        "trajectory": trajectory(),
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()

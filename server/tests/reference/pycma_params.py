#!/usr/bin/env python3
"""Dump pycma's default CMA-ES strategy parameters for a few dimensions.

Run by hand (``pip install cma``), from this directory:

    python3 pycma_params.py > pycma_params.json

The output is checked in and read by ``server/tests/learners.rs``, so the Rust
test never needs Python. Only the positive recombination weights are dumped:
the Rust CMA-ES does not use active CMA (negative weights).
"""
import json
import sys
import warnings

warnings.simplefilter("ignore")  # pycma warns about the missing matplotlib

import cma  # noqa: E402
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


def main():
    out = {
        "pycma_version": cma.__version__,
        "python_version": sys.version.split()[0],
        "note": "cma.CMAEvolutionStrategy(n*[0], 0.5, {'verbose': -9}); "
        "positive weights only (es.sp.weights[:mu]); cs, damps from es.adapt_sigma",
        "params": [params(n) for n in DIMENSIONS],
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()

"""The cost of the Python boundary of the native mapping (:mod:`grl_client.native`) against its
floor, Rust's own ``grl_actions::ActionMap::map``, measured in the same run in the same build
(``ActionMap.bench_map_ns``: the same calls in a Rust loop), and against geomstats when it is
installed (it is not a dependency of the package).

Each row is a G-RL component with a ``previous_action`` local base, so L moves every call and
every map transports from P to the new L and takes exp there (S³, SPD(3)): episodes of 64 steps
from L₀ = P, the learner values 64 fixed rows of ±0.05 made beforehand. Per call:

* ``map_into(x, bases, out)`` — the in-place API, one env per call (no Python object created);
* ``map(x, bases)`` — the allocating API (one new array per component per call);
* ``map_batch_into`` / ``map_batch`` for batches of 1, 8 and 64 envs (µs per call and per env;
  64 rows map with the GIL released);
* geomstats (``Hypersphere(3)`` / ``SPDMatrices(3)`` with the affine-invariant metric):
  ``parallel_transport`` from P to L, then ``exp`` at L, the tangent at P formed in numpy.

    python examples/boundary_cost.py [--calls 200000] [--rounds 3] [--geomstats-calls 300]

Times are wall-clock medians of ``--rounds`` rounds (``time.perf_counter`` around a loop of
``--calls`` calls; the loop's own cost is included, as in a real caller). Ratios are of the
medians; the goals (per-call ``map_into`` ≤ 2× the Rust map, geomstats ≥ 100× ``map_into``) are
printed beside them, never asserted.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from grl_client import native, spec

ROWS = 64


def _per_call_us(loop, calls: int) -> float:
    start = time.process_time()
    loop()
    return (time.process_time() - start) / calls * 1e6


def _rows(k: int, n: int, seed: int) -> list[np.ndarray]:
    """One episode: ROWS learner arrays of shape (k,) (n = 0) or (n, k), made beforehand so the
    loop creates no array; each step nearly undone by the next."""
    rng = np.random.default_rng(seed)
    half = [rng.uniform(-0.05, 0.05, (n, k) if n else k) for _ in range(ROWS // 2)]
    return [r for h in half for r in (h, -h)]


def _loop(am, f, episode, episodes: int, n: int, out=None):
    """``episodes`` episodes of ``f(x, bases[, out])`` for every ``x`` of ``episode``, each on
    fresh bases (L₀) for ``n`` envs."""
    start = am.start_episode
    if out is None:

        def loop():
            for _ in range(episodes):
                bases = start(n)
                for x in episode:
                    f(x, bases)
    else:

        def loop():
            for _ in range(episodes):
                bases = start(n)
                for x in episode:
                    f(x, bases, out)

    return loop


def _geomstats():
    """geomstats' sphere and SPD classes, or None when it is not installed."""
    if not hasattr(np, "trapz"):  # geomstats 2.8 imports numpy.trapz, gone in numpy 2.4
        np.trapz = np.trapezoid
    try:
        from geomstats.geometry.hypersphere import Hypersphere
        from geomstats.geometry.spd_matrices import SPDAffineMetric, SPDMatrices
    except ImportError:
        return None
    return Hypersphere, SPDMatrices, SPDAffineMetric


def _geomstats_loop(kind: str, calls: int, gs):
    """A loop of ``calls`` G-RL maps with geomstats: tangent at P from the coordinates, transport
    P → L, exp at L, L ← the action."""
    Hypersphere, SPDMatrices, SPDAffineMetric = gs
    rng = np.random.default_rng(9)
    if kind == "s3":
        metric = Hypersphere(dim=3).metric
        p = np.array([1.0, 0.0, 0.0, 0.0])
        basis = np.array([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # P ⊗ (i, j, k) at P = 1
        xs = [s * rng.uniform(-0.05, 0.05, 3) for _ in range(ROWS // 2) for s in (1, -1)]

        def tangent(c):
            return c @ basis
    else:
        space = SPDMatrices(3, equip=False)
        space.equip_with_metric(SPDAffineMetric)
        metric = space.metric
        p = np.eye(3)
        xs = [s * rng.uniform(-0.05, 0.05, 6) for _ in range(ROWS // 2) for s in (1, -1)]
        iu = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]

        def tangent(c):  # Mandel inverse at P = I: off-diagonal coordinates / √2
            v = np.zeros((3, 3))
            for (i, j), ci in zip(iu, c):
                v[i, j] = v[j, i] = ci if i == j else ci / np.sqrt(2.0)
            return v

    def loop():
        lb = p
        for i in range(calls):
            if i % ROWS == 0:  # episodes of ROWS steps from L₀ = P, as the native loops
                lb = p
            w = metric.parallel_transport(tangent(xs[i % ROWS]), p, end_point=lb)
            lb = metric.exp(w, lb)

    return loop


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=200_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--geomstats-calls", type=int, default=300)
    args = ap.parse_args(argv)
    gs = _geomstats()
    print(
        f"`python examples/boundary_cost.py --calls {args.calls} --rounds {args.rounds} "
        f"--geomstats-calls {args.geomstats_calls}` — median of {args.rounds} rounds, µs per call"
    )
    print()
    print("| manifold | what | µs / call | µs / env | × Rust map |")
    print("|---|---|---:|---:|---:|")
    summary = []
    for kind, m, k in (("s3", spec.Sphere3(), 3), ("spd3", spec.Spd(3), 6)):
        am = native.action_map([spec.Component(m, "grl", local="previous_action")])
        episodes = max((args.calls if kind == "s3" else args.calls // 10) // ROWS, 1)
        calls = episodes * ROWS
        one = _rows(k, 0, 1)
        times: dict[str, list[float]] = {}
        cases = {}

        def add(name, n, loop, per):
            cases[name] = (n, loop, per)

        add("map_into (1 env)", 1, _loop(am, am.map_into, one, episodes, 1, np.empty(am.action_len)), calls)
        add("map (1 env, allocating)", 1, _loop(am, am.map, one, episodes, 1), calls)
        for n in (1, 8, 64):
            eb = max(episodes // n, 1)
            xb = _rows(k, n, 2 + n)
            add(f"map_batch_into ({n} envs)", n, _loop(am, am.map_batch_into, xb, eb, n, np.empty((n, am.action_len))), eb * ROWS)
            add(f"map_batch ({n} envs, allocating)", n, _loop(am, am.map_batch, xb, eb, n), eb * ROWS)
        rust = []
        for _ in range(args.rounds):
            t = time.process_time()
            am.bench_map_ns(np.stack(one), calls)
            rust.append((time.process_time() - t) / calls * 1e6)
            for name, (n, loop, per) in cases.items():
                times.setdefault(name, []).append(_per_call_us(loop, per))
        r = statistics.median(rust)
        print(f"| {kind} | Rust `ActionMap::map` (floor, same build) | {r:.3f} | {r:.3f} | 1.00× |")
        for name, (n, _, _) in cases.items():
            t = statistics.median(times[name])
            print(f"| {kind} | {name} | {t:.3f} | {t / n:.3f} | {t / n / r:.2f}× |")
        t_into = statistics.median(times["map_into (1 env)"])
        g = None
        if gs is not None:
            gl = _geomstats_loop(kind, args.geomstats_calls, gs)
            g = statistics.median(_per_call_us(gl, args.geomstats_calls) for _ in range(args.rounds))
            print(f"| {kind} | geomstats (transport + exp) | {g:.1f} | {g:.1f} | {g / r:.0f}× |")
        summary.append((kind, t_into / r, None if g is None else g / t_into))
    print()
    for kind, ratio, g_ratio in summary:
        gtext = "geomstats not installed" if g_ratio is None else f"geomstats / map_into {g_ratio:.0f}× (goal ≥ 100×)"
        print(f"{kind}: map_into / Rust map {ratio:.2f}× (goal ≤ 2×); {gtext}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

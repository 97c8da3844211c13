"""CPU time of one action mapping in this process, per env step: the numpy GPP normalisation
(the in-process baseline of ``overhead.py``), the numpy G-RL formula, and the server's G-RL
map through the extension (:mod:`grl_client.native`) for one env and batched over 8 — the part
of the SB3 step that the mapping itself costs, without the rest of the loop (whose noise on a
shared machine is far larger than this difference).

    python examples/mapping_cost.py [--calls 20000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from grl_client import native, spec
from grl_client.rl import numpy_backend as npb


def per_call_us(f, calls: int) -> float:
    start = time.process_time()
    for _ in range(calls):
        f()
    return (time.process_time() - start) / calls * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    p = np.array([1.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    x4 = rng.uniform(-1, 1, 4)
    x3 = x4[:3]
    one = native.Mapper([spec.Component(spec.Sphere3(), "grl")])
    eight = native.Mapper([spec.Component(spec.Sphere3(), "grl")], 8)
    x8 = rng.uniform(-1, 1, (8, 3))
    cases = {
        "gpp, numpy (1 env)": (lambda: npb.gpp(p, x4), 1),
        "grl, numpy (1 env)": (lambda: npb.to_hemisphere(npb.sphere_exp_coords(p, x3), p), 1),
        "grl, native (1 env)": (lambda: one.map(x3), 1),
        "grl, native (8 envs, one map_batch)": (lambda: eight.map_batch(x8), 8),
    }
    times: dict = {k: [] for k in cases}
    for _ in range(args.rounds):
        for name, (f, n) in cases.items():
            times[name].append(per_call_us(f, args.calls) / n)
    print(f"`python examples/mapping_cost.py --calls {args.calls} --rounds {args.rounds}` — S³, median of {args.rounds} rounds")
    print()
    print("| mapping | CPU µs / env step |")
    print("|---|---:|")
    for name in cases:
        print(f"| {name} | {statistics.median(times[name]):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

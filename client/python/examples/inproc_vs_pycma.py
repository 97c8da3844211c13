"""The in-process experiment against its floor, in the same run: `grl run` (the embedded
server driven through its typed in-process API, and with `--rpc-steps` one `Act` per step)
against a plain pycma + numpy loop doing the same work (`pycma_wahba_floor.py`).

    python client/python/examples/inproc_vs_pycma.py --grl target/debug/grl --rounds 5

The work: `wahba-quat`, 16 targets (task seed 0), GPP, CMA-ES with pycma's defaults (λ = 16,
σ₀ = 0.3), seeds 1–5, 2000 rollouts each. A first short `grl run --targets-out` writes the
task's targets, so the pycma loop solves the same instance. Then for `--rounds` rounds, in
turn: the pycma loop (in this process, pycma imported once; the wall time of its training
loops, and their CPU time), `grl run` and `grl run --rpc-steps` (wall and CPU time of the whole
process: server start, training, greedy evaluation and the CSV files — the stricter measure for
`grl`). Prints every round, the medians and the ratios floor / grl of both (on a machine shared
with other jobs the CPU times are the steadier), and each side's greedy returns, which must be
of the same magnitude for the comparison to be fair. Needs pycma and numpy (not dependencies of
the project: a venv of your own).
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pycma_wahba_floor as floor  # noqa: E402  (sets the BLAS threads before numpy loads)

import json  # noqa: E402

import numpy as np  # noqa: E402


def children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def grl_run(grl: str, out: str, args: argparse.Namespace, extra: list[str]) -> tuple[float, float, list[float]]:
    """One `grl run`: (wall seconds, CPU seconds, greedy return per seed)."""
    cmd = [
        grl, "run", "--task", "wahba-quat", "--size", str(args.size), "--method", "gpp",
        "--learner", "cmaes", "--seeds", args.seeds, "--rollouts", str(args.rollouts), "--out", out,
    ] + extra
    started, cpu = time.perf_counter(), children_cpu()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    elapsed, cpu = time.perf_counter() - started, children_cpu() - cpu
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    greedy = [float(x) for x in re.findall(r"greedy return ([0-9.]+) /", done.stdout)]
    return elapsed, cpu, greedy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grl", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "debug", "grl"),
                    help="the grl binary (default: $CARGO_TARGET_DIR/debug/grl, the test profile's)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size", type=int, default=16)
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--rollouts", type=int, default=2000)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        targets_file = os.path.join(tmp, "targets.json")
        subprocess.run(
            [args.grl, "run", "--task", "wahba-quat", "--size", str(args.size), "--method", "gpp", "--seeds", "1",
             "--rollouts", "16", "--out", tmp, "--targets-out", targets_file],
            capture_output=True, check=True,
        )
        with open(targets_file, encoding="utf-8") as f:
            targets = np.asarray(json.load(f), dtype=float)
        wall: dict[str, list[float]] = {"pycma": [], "typed": [], "rpc": []}
        cpu: dict[str, list[float]] = {"pycma": [], "typed": [], "rpc": []}
        greedy: dict[str, list[float]] = {}
        for r in range(args.rounds):
            started, cpu0 = time.perf_counter(), time.process_time()
            greedy["pycma"] = [floor.train(targets, s, args.rollouts, 0.3)[0] for s in seeds]
            wall["pycma"].append(time.perf_counter() - started)
            cpu["pycma"].append(time.process_time() - cpu0)
            for name, extra in (("typed", []), ("rpc", ["--rpc-steps"])):
                w, c, greedy[name] = grl_run(args.grl, tmp, args, extra)
                wall[name].append(w)
                cpu[name].append(c)
            print(f"round {r + 1} (wall / CPU s): pycma {wall['pycma'][-1]:.3f} / {cpu['pycma'][-1]:.3f}, "
                  f"grl (typed) {wall['typed'][-1]:.3f} / {cpu['typed'][-1]:.3f}, "
                  f"grl --rpc-steps {wall['rpc'][-1]:.3f} / {cpu['rpc'][-1]:.3f}")
    for what, t in (("wall", wall), ("CPU", cpu)):
        med = {k: statistics.median(v) for k, v in t.items()}
        print(f"{what} medians of {args.rounds}: pycma {med['pycma']:.3f} s, grl (typed) {med['typed']:.3f} s, "
              f"grl --rpc-steps {med['rpc']:.3f} s; ratio pycma / grl: typed {med['pycma'] / med['typed']:.2f}x "
              f"(goal >= 5x), --rpc-steps {med['pycma'] / med['rpc']:.2f}x")
    for k in ("pycma", "typed", "rpc"):
        g = greedy[k]
        print(f"greedy returns {k}: mean {statistics.mean(g):.4f} of {args.size} ({', '.join(f'{x:.4f}' for x in g)})")


if __name__ == "__main__":
    main()

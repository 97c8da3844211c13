"""The floor of the in-process experiment: a plain pycma + numpy loop doing the work of

    grl run --task wahba-quat --size 16 --method gpp --learner cmaes --seeds 1,2,3,4,5 --rollouts 2000

with no server: per seed, CMA-ES (pycma's defaults, λ = 4 + ⌊3 ln n⌋ = 16 for n = 16 · 4 = 64,
σ₀ = 0.3, mean 0) asks a generation, every candidate is rolled out in numpy, and the returns
are told; then the mean policy is evaluated once.

The task is `wahba-quat` of `grl-experiments` (experiments/src/tasks): N target orientations
Q_k, a one-hot policy (θ feature-major: the values of target k are θ[4k : 4k + 4]), the GPP
action `q_k = (P + x_k) / ‖P + x_k‖` with P the identity `(1, 0, 0, 0)`, and the return

    R(θ) = Σ_k exp(−d(Q_k, q_k)),   d(a, b) = atan2(‖b − a⟨a, b⟩‖, |⟨a, b⟩|)

(the antipodal-aware angle `arccos |⟨a, b⟩|`, `UnitQuat::antipodal_dist`), so the best return
is N. pycma minimises, so it is told −R.

The targets come from `--targets FILE` (JSON: a list of `[w, x, y, z]`, e.g. written by
`grl run --targets-out FILE`, so both loops solve the same instance); without it N
Haar-uniform rotations are drawn with numpy (the same distribution, another instance).

Prints one line per seed and a last line `loop_seconds <t>`: the wall time of the training
loops (imports and target loading excluded). `inproc_vs_pycma.py` (next to this file) runs
this beside `grl run` in the same run and prints the ratio.

    python client/python/examples/pycma_wahba_floor.py --targets targets.json --seeds 1,2,3,4,5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# One BLAS thread (set before numpy loads), as the Rust run uses one core for its learner: on
# this project's 2 shared cores numpy's threaded BLAS made the same loop 24x slower (30.7 s
# against 1.30 s), which would flatter every ratio against this floor.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

try:
    import cma  # noqa: E402
except ImportError:  # pragma: no cover - the floor needs pycma
    sys.exit("pycma is not installed: pip install cma numpy (in a venv of your own)")


def returns(thetas: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """R(θ) of every row of `thetas` (λ × 4N) for `targets` (N × 4)."""
    n = targets.shape[0]
    q = thetas.reshape(thetas.shape[0], n, 4).copy()
    q[:, :, 0] += 1.0  # P + x with P = (1, 0, 0, 0)
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    c = np.einsum("lkj,kj->lk", q, targets)
    s = np.linalg.norm(targets[None, :, :] - q * c[:, :, None], axis=2)
    d = np.arctan2(s, np.abs(c))
    return np.exp(-d).sum(axis=1)


def haar_targets(n: int, seed: int) -> np.ndarray:
    """N uniformly random rotations on the identity's hemisphere (w ≥ 0)."""
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q


def train(targets: np.ndarray, seed: int, rollouts: int, sigma0: float) -> tuple[float, float, int]:
    """One run: (greedy return, best rollout return, generations)."""
    dim = 4 * targets.shape[0]
    es = cma.CMAEvolutionStrategy(np.zeros(dim), sigma0, {"seed": seed, "verbose": -9})
    done, best = 0, -np.inf
    while done < rollouts:
        xs = es.ask()
        r = returns(np.asarray(xs), targets)
        best = max(best, float(r.max()))
        es.tell(xs, (-r).tolist())
        done += len(xs)
    greedy = float(returns(np.asarray(es.mean)[None, :], targets)[0])
    return greedy, best, es.countiter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", help="JSON list of [w, x, y, z] targets (else Haar-uniform draws)")
    ap.add_argument("--size", type=int, default=16, help="targets when drawn (without --targets)")
    ap.add_argument("--target-seed", type=int, default=0)
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--rollouts", type=int, default=2000)
    ap.add_argument("--sigma0", type=float, default=0.3)
    args = ap.parse_args()
    if args.targets:
        with open(args.targets, encoding="utf-8") as f:
            targets = np.asarray(json.load(f), dtype=float)
        if targets.ndim != 2 or targets.shape[1] != 4:
            sys.exit(f"{args.targets}: expected a list of [w, x, y, z], got shape {targets.shape}")
    else:
        targets = haar_targets(args.size, args.target_seed)
    seeds = [int(s) for s in args.seeds.split(",")]
    n = targets.shape[0]
    started = time.perf_counter()
    lines = []
    for seed in seeds:
        greedy, best, generations = train(targets, seed, args.rollouts, args.sigma0)
        lines.append(f"seed {seed}: greedy return {greedy:.4f} / {n}, best rollout {best:.4f}, {generations} generations")
    elapsed = time.perf_counter() - started
    print(f"pycma {cma.__version__} wahba-quat gpp size {n}:")
    for line in lines:
        print(f"  {line}")
    print(f"loop_seconds {elapsed:.4f}")


if __name__ == "__main__":
    main()

"""Figures and the results table of ``sb3_wahba.py``, in the paper's style: per env one PNG
with SAC (left) and PPO (right), the mean over seeds as a solid line and ± one standard
deviation shaded; ``results.md`` with the final and best evaluation reward (mean ± std over
seeds) per (env, algorithm, method).

    python examples/plot_results.py ../../docs/results/sb3
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

COLORS = {"grl": "tab:blue", "gpp": "tab:red", "cholesky": "tab:red", "bpp": "tab:green", "mandel": "tab:orange"}
LABELS = {"grl": "G-RL", "gpp": "GPP", "cholesky": "Cholesky", "bpp": "BPP", "mandel": "Mandel"}
TITLES = {"quat": "Wahba (unit quaternions)", "spd": "Wahba (SPD stiffness)"}


def load(folder: Path) -> dict:
    """{(env, algo, method): {seed: [(step, mean_reward), ...]}}"""
    data: dict = defaultdict(lambda: defaultdict(list))
    for path in sorted(folder.glob("wahba_*_*_*.csv")):
        with open(path) as f:
            for row in csv.DictReader(f):
                data[(row["env"], row["algo"], row["method"])][int(row["seed"])].append((int(row["step"]), float(row["mean_reward"])))
    return data


def curves(per_seed: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Steps, mean and std over seeds on the steps every seed evaluated."""
    common = sorted(set.intersection(*[{s for s, _ in v} for v in per_seed.values()]))
    table = np.array([[dict(v)[s] for s in common] for v in per_seed.values()])
    return np.array(common), table.mean(0), table.std(0), table.shape[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = load(args.folder)
    if not data:
        print(f"no wahba_*.csv in {args.folder}", file=sys.stderr)
        return 1
    lines = ["| env | algorithm | method | seeds | steps | start | final (mean ± std) | best (mean ± std) |", "|---|---|---|---:|---:|---:|---:|---:|"]
    for env in ("quat", "spd"):
        keys = [k for k in data if k[0] == env]
        if not keys:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for ax, algo in zip(axes, ("sac", "ppo")):
            for (e, a, method) in sorted(k for k in keys if k[1] == algo):
                steps, mean, std, n = curves(data[(e, a, method)])
                ax.plot(steps, mean, color=COLORS.get(method), label=LABELS.get(method, method), lw=1.8)
                ax.fill_between(steps, mean - std, mean + std, color=COLORS.get(method), alpha=0.2, lw=0)
                finals = np.array([v[-1][1] for v in data[(e, a, method)].values()])
                best = np.array([max(r for _, r in v) for v in data[(e, a, method)].values()])
                lines.append(
                    f"| Wahba-{env} | {algo.upper()} | {LABELS.get(method, method)} | {n} | {steps[-1]} | {mean[0]:.3f} | "
                    f"{finals.mean():.3f} ± {finals.std():.3f} | {best.mean():.3f} ± {best.std():.3f} |"
                )
            ax.set_title(f"{algo.upper()} — {TITLES[env]}")
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            ax.legend(loc="lower right")
        axes[0].set_ylabel("evaluation reward  (−distance)")
        fig.tight_layout()
        out = args.folder / f"wahba_{env}.png"
        fig.savefig(out, dpi=130)
        plt.close(fig)
        print(f"wrote {out}")
    table = args.folder / "results.md"
    table.write_text("\n".join(lines) + "\n")
    print(f"wrote {table}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

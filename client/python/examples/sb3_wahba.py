"""SAC and PPO (Stable-Baselines3) on the Wahba problems through the G-RL server: the paper's
Sec. V-A comparisons (Figs. "wahba100_sp" and "wahba100_spd").

* Wahba-quat with ``grl`` (tangent coordinates at the identity, mapped by the server), ``gpp``
  (4 values normalised by the server) and ``bpp`` (the Bingham policy of
  ``grl_client.bingham``; its quaternions recorded through a gpp session);
* Wahba-SPD with ``grl`` and ``cholesky``.

Every run is one SB3 model training on a :class:`grl_client.rl.GrlActionWrapper` (so
the server maps, records and dashboards every action), evaluated every ``--eval-every`` steps
with the deterministic policy on ``--eval-episodes`` fixed episodes (the same for every method
and seed). Results: one CSV per (env, algo, method) with columns
``env,algo,method,seed,step,mean_reward,std_reward,wall_s``; then ``plot_results.py`` draws
the figures (mean ± std over seeds) and the results table.

Example (the run in docs/results/sb3)::

    python examples/sb3_wahba.py --out ../../docs/results/sb3 --seeds 0 1 2 3 4 \\
        --sac-steps 3000 --ppo-steps 8192 --jobs 2

The server is started from ``$GRL_SERVER_BIN`` (or the cargo target dir) unless ``--server
grpc://HOST:PORT`` or ``zenoh://tcp/HOST:PORT`` names a running one.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

# local_server (starting a grl-server) is a development tool beside the package, in ../tools.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

QUAT_CENTER = [0.5, 0.5, 0.5, 0.5]  # a 120° rotation about (1, 1, 1)/√3


def spd_center() -> np.ndarray:
    """A fixed SPD(3) centre with eigenvalues (2, 1, 0.5) in a rotated frame."""
    rng = np.random.default_rng(2024)
    a = rng.standard_normal((3, 3))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    return (q * np.array([2.0, 1.0, 0.5])) @ q.T


GRID = {
    "quat": ["grl", "gpp", "bpp"],
    "spd": ["grl", "cholesky"],
}


def make_env(kind: str, n_vectors: int, spread: float | None):
    from grl_client import envs

    if kind == "quat":
        return envs.WahbaQuatEnv(n_vectors=n_vectors, spread=spread, center=QUAT_CENTER)
    return envs.WahbaSpdEnv(n_vectors=n_vectors, spread=spread if spread is not None else 1.0, center=spd_center())


def make_model(algo: str, method: str, env, seed: int):
    from stable_baselines3 import PPO, SAC

    from grl_client import bingham

    net = dict(net_arch=[64, 64])
    if algo == "sac":
        policy = bingham.BinghamSACPolicy if method == "bpp" else "MlpPolicy"
        extra = dict(target_entropy=-3.0) if method == "bpp" else {}
        return SAC(policy, env, seed=seed, learning_starts=100, batch_size=64, learning_rate=1e-3, policy_kwargs=net, device="cpu", **extra)
    policy = bingham.BinghamActorCriticPolicy if method == "bpp" else "MlpPolicy"
    return PPO(policy, env, seed=seed, n_steps=256, batch_size=64, n_epochs=10, learning_rate=1e-3, policy_kwargs=net, device="cpu")


def evaluate(model, env, episodes: int) -> tuple[float, float]:
    rewards = []
    for k in range(episodes):
        obs, _ = env.reset(seed=10_000 + k)
        action, _ = model.predict(obs, deterministic=True)
        rewards.append(env.step(action)[1])
    return float(np.mean(rewards)), float(np.std(rewards))


def run_one(job: dict) -> list[dict]:
    """Trains one (env, algo, method, seed) and returns its evaluation rows."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from grl_client import connect, rl

    torch.set_num_threads(1)
    client = connect(job["server"], **job["security"])
    param = job["method"]
    env = rl.GrlActionWrapper(make_env(job["env"], job["n_vectors"], job["spread"]), client, param, seed=job["seed"], session_name=f"wahba-{job['env']} {job['algo']} {param} seed {job['seed']}")
    ev = rl.GrlActionWrapper(make_env(job["env"], job["n_vectors"], job["spread"]), client, param, session_name=f"eval wahba-{job['env']} {job['algo']} {param} seed {job['seed']}")
    env.reset(seed=job["seed"])
    model = make_model(job["algo"], param, env, job["seed"])
    rows: list[dict] = []
    t0 = time.perf_counter()

    def record(step: int) -> None:
        m, s = evaluate(model, ev, job["eval_episodes"])
        rows.append(dict(env=job["env"], algo=job["algo"], method=param, seed=job["seed"], step=step, mean_reward=m, std_reward=s, wall_s=round(time.perf_counter() - t0, 2)))

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % job["eval_every"] == 0:
                record(self.num_timesteps)
            return True

    record(0)
    model.learn(job["steps"], callback=Eval())
    if rows[-1]["step"] != model.num_timesteps:
        record(model.num_timesteps)
    env.close()
    ev.close()
    client.close()
    print(f"{job['env']:4s} {job['algo']} {param:8s} seed {job['seed']}: {rows[0]['mean_reward']:.3f} -> {rows[-1]['mean_reward']:.3f} ({rows[-1]['wall_s']:.0f} s)", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results-sb3"))
    ap.add_argument("--server", help="grpc://HOST:PORT or zenoh://tcp/HOST:PORT (default: start a local grl-server)")
    ap.add_argument("--tls-ca", help="the remote server's CA (PEM): connect with TLS (docs/security.md)")
    ap.add_argument("--token-file", help="a file whose first line is the token (else $GRL_TOKEN)")
    ap.add_argument("--envs", nargs="+", default=["quat", "spd"], choices=["quat", "spd"])
    ap.add_argument("--algos", nargs="+", default=["sac", "ppo"], choices=["sac", "ppo"])
    ap.add_argument("--methods", nargs="+", help="subset of grl gpp bpp cholesky")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--sac-steps", type=int, default=3000)
    ap.add_argument("--ppo-steps", type=int, default=8192)
    ap.add_argument("--eval-every", type=int, default=512)
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--n-vectors", type=int, default=3, help="observed vectors per episode (the paper: 100)")
    ap.add_argument("--spread", type=float, default=0.5, help="targets within this geodesic radius of a fixed centre; negative = uniform (quat) / 1.0 (spd)")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args(argv)
    spread = None if args.spread < 0 else args.spread
    from grl_client.auth import resolve_token

    security = {"tls_ca": args.tls_ca, "token": resolve_token(None, args.token_file)}

    from local_server import LocalServer

    server = None
    url = args.server
    if url is None:
        server = LocalServer()
        url = server.grpc_url
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for env_kind, algo in itertools.product(args.envs, args.algos):
        for method in GRID[env_kind]:
            if args.methods and method not in args.methods:
                continue
            for seed in args.seeds:
                steps = args.sac_steps if algo == "sac" else args.ppo_steps
                jobs.append(dict(env=env_kind, algo=algo, method=method, seed=seed, steps=steps, eval_every=args.eval_every, eval_episodes=args.eval_episodes, n_vectors=args.n_vectors, spread=spread, server=url, security=security))
    t0 = time.perf_counter()
    try:
        if args.jobs > 1:
            with mp.get_context("spawn").Pool(args.jobs) as pool:
                results = pool.map(run_one, jobs, chunksize=1)
        else:
            results = [run_one(j) for j in jobs]
    finally:
        if server is not None:
            server.stop()
    by_file: dict[tuple, list] = {}
    for rows in results:
        for r in rows:
            by_file.setdefault((r["env"], r["algo"], r["method"]), []).append(r)
    for (env_kind, algo, method), rows in by_file.items():
        path = args.out / f"wahba_{env_kind}_{algo}_{method}.csv"
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {path}")
    total = time.perf_counter() - t0
    with open(args.out / "run.txt", "w") as f:
        f.write(f"command: python examples/sb3_wahba.py {' '.join(argv if argv is not None else sys.argv[1:])}\n")
        f.write(f"wall time: {total:.0f} s, jobs: {args.jobs}, cpu: {os.cpu_count()} cores\n")
    print(f"total wall time {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""CPU time per env step that G-RL adds to an SB3 loop when it maps in this process and records
every step on the server asynchronously (``record="async"``), against the in-process GPP
baseline of ``overhead.py`` — measured on the wrappers alone, without SB3's policy and
gradient work, whose run-to-run noise on a shared machine (10–20 %) is far larger than the
difference.

Each configuration steps a Wahba-quat env (3 vectors: a cheap env, so that its own work — the
same in every configuration — adds little noise) ``--steps`` times with fixed random
learner actions through its wrapper and counts this process's CPU time (every thread: the step
path, the recorder's sender thread building and sending the batches, gRPC's own threads) until
every step is delivered to the server (``flush``); the configurations are interleaved for
``--rounds`` rounds, medians kept. The difference to ``gpp-local`` is what G-RL adds per env
step — the median over rounds of each round's difference (both measured in the same round, so
that the machine's drift between rounds cancels), with its interquartile range; with
``--sb3 FILE`` (an ``overhead.py`` table) it is also given as a fraction of that
table's ``gpp-local`` SB3 step — the paper's overhead figure (3 % SAC, 6 % PPO). The server (a
separate process, recording to MCAP) is not counted: in the paper the mapping runs in the
learner's process and nothing is recorded.

    python examples/recording_cost.py --sb3 ../../docs/results/sb3/overhead.md
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# local_server (starting a grl-server) is a development tool beside the package, in ../tools.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def make(config: str, n_envs: int, client):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from grl_client import envs, rl

    kind, _, mode = config.partition("-")  # gpp-local, grl-native, grl-async
    # Three vectors: the env's own work (the same in every configuration) small, so that its
    # noise does not hide the wrappers' difference.
    raw = lambda: envs.WahbaQuatEnv(n_vectors=3)  # noqa: E731
    if n_envs == 1:
        if mode == "local":
            return rl.LocalMapWrapper(raw(), kind, backend="numpy")
        return rl.LocalMapWrapper(raw(), kind, backend="native", **({"client": client, "record": "async"} if mode == "async" else {}))
    if mode == "local":
        return DummyVecEnv([lambda: rl.LocalMapWrapper(raw(), kind, backend="numpy")] * n_envs)
    return rl.LocalVecMapWrapper(DummyVecEnv([raw] * n_envs), kind, **({"client": client, "record": "async"} if mode == "async" else {}))


def cpu_us_per_env_step(config: str, n_envs: int, steps: int, client, seed: int) -> float:
    env = make(config, n_envs, client)
    rng = np.random.default_rng(seed)
    dim = env.action_space.shape[0]
    if n_envs == 1:
        actions = rng.uniform(-1, 1, (steps, dim))
        env.reset(seed=seed)
        start = time.process_time()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
    else:
        actions = rng.uniform(-1, 1, (steps // n_envs, n_envs, dim))
        env.reset()
        start = time.process_time()
        for a in actions:
            env.step(a)
    flush = getattr(env, "flush", None)
    if callable(flush) and getattr(env, "recorder", None) is not None:
        assert flush(timeout=120), "not delivered within 2 minutes"
    spent = time.process_time() - start
    env.close()  # raises if anything was not delivered
    return spent / (len(actions) * (1 if n_envs == 1 else n_envs)) * 1e6


def sb3_steps(path: Path) -> dict:
    """``(algorithm, envs) -> gpp-local wall ms per env step`` from an overhead.py table."""
    out = {}
    for line in path.read_text().splitlines():
        m = re.match(r"\| (SAC|PPO) \| (\d+) \| gpp-local \| ([0-9.]+) \|", line)
        if m:
            out[(m.group(1), int(m.group(2)))] = float(m.group(3))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=16000, help="env steps per configuration and round")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--n-envs", type=int, default=8)
    ap.add_argument("--sb3", type=Path, help="an overhead.py table whose gpp-local SB3 steps the added cost is compared with")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    from grl_client import GrpcClient
    from local_server import LocalServer, find_binary

    configs = [(n, c) for n in (1, args.n_envs) for c in ("gpp-local", "grl-native", "grl-async")]
    times: dict = {c: [] for c in configs}
    with tempfile.TemporaryDirectory(prefix="grl-recording-cost-") as tmp:
        with LocalServer(record_dir=Path(tmp)) as server:
            client = GrpcClient(server.grpc_addr)
            try:
                for r in range(args.rounds):
                    for n, cfg in configs:
                        us = cpu_us_per_env_step(cfg, n, args.steps, client, seed=r)
                        times[(n, cfg)].append(us)
                        print(f"round {r} n_envs={n} {cfg}: {us:.1f} µs CPU / env step", flush=True)
            finally:
                client.close()
        recorded = sum(f.stat().st_size for f in Path(tmp).glob("*.mcap"))
    base_sb3 = sb3_steps(args.sb3) if args.sb3 else {}
    lines = [
        f"`python examples/recording_cost.py {' '.join(argv if argv is not None else sys.argv[1:])}` — Wahba-quat "
        f"(3 vectors), {args.steps} env steps per configuration and round, median of {args.rounds} interleaved rounds (added: the median of the rounds' paired differences); "
        f"this process's CPU time (all threads) until every step is delivered; server `{find_binary()}` recording "
        f"to MCAP ({recorded / 2**20:.1f} MiB in all).",
        "",
    ]
    algos = [a for a in ("SAC", "PPO") if (a, 1) in base_sb3 and (a, args.n_envs) in base_sb3]
    header = ["envs", "configuration", "CPU µs / env step", "added vs. gpp-local (IQR)"]
    header += [f"of a {a} step ({base_sb3[(a, 1)]:.3f} / {base_sb3[(a, args.n_envs)]:.3f} ms)" for a in algos]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|---:|---|---:|---:|" + "---:|" * len(algos))
    for n, cfg in configs:
        med = statistics.median(times[(n, cfg)])
        paired = [t - b for t, b in zip(times[(n, cfg)], times[(n, "gpp-local")])]
        added = statistics.median(paired)
        q1, _, q3 = statistics.quantiles(paired, n=4) if len(paired) > 1 else (added, added, added)
        cells = [f"{100 * added / (base_sb3[(a, n)] * 1e3):+.2f} %" for a in algos]
        lines.append("| " + " | ".join([str(n), cfg, f"{med:.1f}", f"{added:+.1f} µs ({q1:+.0f} … {q3:+.0f})", *cells]) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Time per environment step of SB3 SAC and PPO on Wahba-quat (100 vectors) with the G-RL
mapping done by the server (gRPC and Zenoh; one env with ``Act`` per step, or a vectorised env
with one ``ActBatch`` per vector step) and by the server's Rust code inside the process
(``grl-native``: :mod:`grl_client.native`, one batched call per vector step) against plain GPP
normalisation inside the process (numpy), and the Bingham policy (BPP) against plain SB3 — all
in the same run. ``grl-local`` is the numpy G-RL formula in the process. ``grl-async`` maps
in the process like ``grl-native``, with the session's configuration fetched from the server,
and streams every step's record to the server in the background (``record="async"``, over
gRPC): the mode in which the server records and dashboards the run without any step waiting
for the network.

Each configuration trains a fresh model for ``--warmup`` steps, then times ``--steps`` more
(SB3's whole loop: policy, env, wrapper, replay/rollout buffer and gradient updates); the
configurations are interleaved for ``--rounds`` rounds and the median time per step is kept,
so slow drift of the shared machine hits all of them alike. Ratios are against the baseline of
the same algorithm and env count (``gpp-local``).

    python examples/overhead.py --out ../../docs/results/sb3/overhead.md
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

# local_server (starting a grl-server) is a development tool beside the package, in ../tools.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def build(algo: str, config: str, client_for, n_envs: int, seed: int = 0):
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    from grl_client import bingham, envs, rl

    kind, _, transport = config.partition("-")  # gpp-local, grl-local, grl-native, grl-async, grl-grpc, grl-zenoh, bpp-local
    raw = lambda: envs.WahbaQuatEnv(n_vectors=100)  # noqa: E731
    if n_envs == 1:
        if transport in ("local", "native"):
            env = rl.LocalMapWrapper(raw(), kind, backend="numpy" if transport == "local" else "native")
        elif transport == "async":
            env = rl.LocalMapWrapper(raw(), kind, backend="native", client=client_for("grpc"), record="async", seed=seed)
        else:
            env = rl.GrlActionWrapper(raw(), client_for(transport), kind)
    else:
        if transport == "local":
            env = DummyVecEnv([lambda: rl.LocalMapWrapper(raw(), kind, backend="numpy")] * n_envs)
        elif transport == "native":
            env = rl.LocalVecMapWrapper(DummyVecEnv([raw] * n_envs), kind)
        elif transport == "async":
            env = rl.LocalVecMapWrapper(DummyVecEnv([raw] * n_envs), kind, client=client_for("grpc"), record="async", seed=seed)
        else:
            env = rl.GrlVecEnvWrapper(DummyVecEnv([raw] * n_envs), client_for(transport), kind)
    net = dict(net_arch=[64, 64])
    if algo == "sac":
        policy = bingham.BinghamSACPolicy if kind == "bpp" else "MlpPolicy"
        extra = dict(target_entropy=-3.0) if kind == "bpp" else {}
        return SAC(policy, env, seed=seed, learning_starts=100, batch_size=64, learning_rate=1e-3, policy_kwargs=net, device="cpu", **extra)
    policy = bingham.BinghamActorCriticPolicy if kind == "bpp" else "MlpPolicy"
    return PPO(policy, env, seed=seed, n_steps=max(256 // n_envs, 32), batch_size=64, n_epochs=10, learning_rate=1e-3, policy_kwargs=net, device="cpu")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps-sac", type=int, default=1000)
    ap.add_argument("--steps-ppo", type=int, default=2048)
    ap.add_argument("--warmup", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--n-envs", type=int, default=8, help="sub-envs of the vectorised runs")
    ap.add_argument("--server", help="grpc://..,zenoh://.. of a running server (default: start one)")
    ap.add_argument("--only", help="comma-separated configurations to run (gpp-local, the baseline, always runs)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--record-dir", type=Path, help="where the server records (default: a temporary directory, deleted)")
    args = ap.parse_args(argv)

    import torch

    from grl_client import GrpcClient, ZenohClient
    from local_server import LocalServer, find_binary

    import tempfile

    torch.set_num_threads(1)
    # The server records to MCAP as in a real run (what the round trip and the async mode are
    # paid for); into a temporary directory unless --record-dir.
    record_tmp = None if args.record_dir else tempfile.TemporaryDirectory(prefix="grl-overhead-")
    record_dir = args.record_dir or Path(record_tmp.name)
    server = LocalServer(record_dir=record_dir)
    clients = {"grpc": GrpcClient(server.grpc_addr), "zenoh": ZenohClient([server.zenoh_endpoint])}
    configs = [
        (1, "gpp-local"),
        (1, "grl-local"),
        (1, "grl-native"),
        (1, "grl-async"),
        (1, "grl-grpc"),
        (1, "grl-zenoh"),
        (1, "bpp-local"),
        (args.n_envs, "gpp-local"),
        (args.n_envs, "grl-native"),
        (args.n_envs, "grl-async"),
        (args.n_envs, "grl-grpc"),
        (args.n_envs, "grl-zenoh"),
    ]
    if args.only:
        keep = set(args.only.split(","))
        configs = [c for c in configs if c[1] in keep or c[1] == "gpp-local"]
    times: dict = {}
    cpu: dict = {}  # this process's CPU time (all its threads; not the server's)
    try:
        for r in range(args.rounds):
            for algo in ("sac", "ppo"):
                steps = args.steps_sac if algo == "sac" else args.steps_ppo
                for n, cfg in configs:
                    model = build(algo, cfg, clients.__getitem__, n, seed=r)
                    model.learn(args.warmup)
                    t, c = time.perf_counter(), time.process_time()
                    model.learn(steps, reset_num_timesteps=False)
                    done = model.num_timesteps - args.warmup
                    dt = (time.perf_counter() - t) / done
                    dc = (time.process_time() - c) / done
                    model.get_env().close()
                    times.setdefault((algo, n, cfg), []).append(dt)
                    cpu.setdefault((algo, n, cfg), []).append(dc)
                    print(f"round {r} {algo} n_envs={n} {cfg}: {dt * 1e3:.3f} ms/step, CPU {dc * 1e3:.3f} ms/step", flush=True)
    finally:
        for c in clients.values():
            c.close()
        server.stop()
        recorded = sum(f.stat().st_size for f in record_dir.glob("*.mcap"))
        print(f"server recorded {recorded / 2**20:.1f} MiB of MCAP", flush=True)
        if record_tmp is not None:
            record_tmp.cleanup()

    binary = find_binary()
    lines = [
        f"`python examples/overhead.py {' '.join(argv if argv is not None else sys.argv[1:])}` — Wahba-quat (100 vectors), "
        f"SB3 MLP [64, 64], SAC batch 64 (one gradient step per vector step), PPO n_steps·n_envs = 256, 10 epochs; "
        f"median of {args.rounds} interleaved rounds of {args.steps_sac} (SAC) / {args.steps_ppo} (PPO) steps; server `{binary}`, "
        f"recording every call to MCAP.",
        "",
        "Wall: elapsed time per env step; CPU: this process's CPU time per env step (the learner's side only: "
        "the server's work and the wait for it are not in it, so it is meaningful for the in-process configurations "
        "and a lower bound for the others; it is what a machine shared with other work still measures).",
        "",
        "| algorithm | envs | configuration | wall ms / env step | vs. gpp-local | CPU ms / env step | vs. gpp-local |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for algo in ("sac", "ppo"):
        for n, cfg in configs:
            med = statistics.median(times[(algo, n, cfg)])
            base = statistics.median(times[(algo, n, "gpp-local")])
            cmed = statistics.median(cpu[(algo, n, cfg)])
            cbase = statistics.median(cpu[(algo, n, "gpp-local")])
            lines.append(
                f"| {algo.upper()} | {n} | {cfg} | {med * 1e3:.3f} | {100 * (med / base - 1):+.1f} % "
                f"| {cmed * 1e3:.3f} | {100 * (cmed / cbase - 1):+.1f} % |"
            )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

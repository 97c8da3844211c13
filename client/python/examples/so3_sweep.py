"""The SO(3) action-representation sweep on ``Rotation-v0`` (:class:`grl_client.envs.RotationEnv`):
any (representation × algorithm × reward × seed) cell, through the real server or the server's
mapping in process, one CSV per cell, resumable.

The task and the study are those of M. Schuck, S. Samy, A. P. Schoellig, "A Primer on SO(3)
Action Representations in Deep Reinforcement Learning", ICLR 2026 (arXiv 2510.11103; code:
github.com/amacati/so3_primer). What each representation is, what was taken from their
configuration files and what could not be mapped onto Stable-Baselines3 is in
docs/results/so3-primer/README.md.

Representations (``--reps``; :data:`REPRESENTATIONS`):

* ``grl-state`` — G-RL, L = the current state: ``Exp_{R_t}(Γ_{P→R_t} v)``, the server's S³
  ``grl`` parameterization with a ``state`` local base (the wrapper sends ``info["state"] = [q_t]``
  with each ``Act``);
* ``grl-fixed`` — G-RL, L = P = identity: ``Exp_P(v)`` (their "global tangent at the identity");
* ``body`` — the body-frame left translation ``s·Exp(τ)`` (their "delta tangent in the local
  frame"): the server's ``grl`` parameterization with the ``state`` local base and
  ``local_map="left_translation"``, ``a = L ⊗ Exp(c)`` with L the current rotation;
* ``gpp`` — quaternion normalisation ``normalise(P + x)`` (the server's ``gpp``);
* ``bpp`` — the Bingham policy (:mod:`grl_client.bingham`, SAC and PPO only);
* ``matrix`` / ``r6`` / ``euler`` — client-side global baselines: 9 values projected onto SO(3) by
  SVD (their eq. (2)), 6 values by Gram–Schmidt (Zhou et al. 2019), Euler angles ``xyz`` scaled to
  (π, π/2, π) as their environment does.

The G-RL, GPP and BPP entries are mapped by the server (``--backend server``: one ``ActBatch``
per vector step over gRPC, or Zenoh with ``--server zenoh://…``) or by the server's own Rust code in
this process (``--backend native``, bit-identical). Algorithms: SB3's PPO, SAC and TD3 with the
primer's tuned hyper-parameters (:data:`HYPER`), HER for SAC/TD3 on sparse rewards as they use it.

Every cell writes ``<out>/cells/<rep>__<algo>__<reward>__s<seed>.csv`` (columns
``representation,algorithm,reward,seed,step,eval_return_mean,eval_return_std,eval_success``)
atomically when it finishes, and appends its cost (wall and CPU seconds, also the server's) to
``<out>/timing.csv``. A sweep started again with the same ``--out`` skips the finished cells and
reruns an interrupted one from its start (a cell is deterministic given its seed), so an
interrupted sweep ends with the same CSVs as an uninterrupted one. ``<out>/sweep.json`` keeps the
budget; a resume with another budget is refused.

Example (a pilot: PPO dense and TD3 sparse, 2 seeds, 10 % of the steps)::

    nice -n 19 python examples/so3_sweep.py --out runs/so3 --algos ppo td3 --rewards dense sparse \\
        --pairs ppo:dense td3:sparse --seeds 0 1 --steps-scale 0.1 --backend native
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

#: α_max and the episode length of Rotation-v0.
N_ENVS = 32  # their [env] n_envs
HORIZON = 50
CSV_COLUMNS = ["representation", "algorithm", "reward", "seed", "step", "eval_return_mean", "eval_return_std", "eval_success"]
EVAL_SEED = 1_000_000  # the evaluation episodes: the same for every cell


# --- client-side projections onto SO(3) (the global matrix and Euler baselines) ----------------


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` (w ≥ 0) of rotation matrices ``(n, 3, 3)``: Shepperd's
    method (the largest of ``1 + tr R``, ``1 + 2R_ii − tr R`` picks the stable branch)."""
    r = np.asarray(r, float).reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    cand = np.stack([1 + tr, 1 + 2 * r[:, 0, 0] - tr, 1 + 2 * r[:, 1, 1] - tr, 1 + 2 * r[:, 2, 2] - tr], 1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(r), 4))
    for i, (m, j) in enumerate(zip(r, k)):
        s = 2.0 * np.sqrt(max(cand[i, j], 0.0))
        if j == 0:
            q[i] = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif j == 1:
            q[i] = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif j == 2:
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
        else:
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def svd_projection(m: np.ndarray) -> np.ndarray:
    """The rotation closest to ``M`` in the Frobenius norm: ``R = U diag(1, 1, det(UVᵀ)) Vᵀ`` with
    ``M = U Σ Vᵀ`` (Schönemann 1966; the primer's eq. (2)); ``(n, 9)`` or ``(n, 3, 3)`` in."""
    u, _, vt = np.linalg.svd(np.asarray(m, float).reshape(-1, 3, 3))
    d = np.linalg.det(u @ vt)
    u = u.copy()
    u[:, :, 2] *= d[:, None]
    return u @ vt


def gram_schmidt(x: np.ndarray) -> np.ndarray:
    """The 6D representation of Zhou et al. (CVPR 2019): columns ``b₁ = a₁/‖a₁‖``,
    ``b₂ = normalise(a₂ − (b₁·a₂) b₁)``, ``b₃ = b₁ × b₂`` from ``x = [a₁, a₂]`` ``(n, 6)``. A zero
    or parallel pair (measure zero under a policy's noise) falls back to the nearest axis
    completing the frame."""
    x = np.asarray(x, float).reshape(-1, 6)
    a1, a2 = x[:, :3], x[:, 3:]
    n1 = np.linalg.norm(a1, axis=1, keepdims=True)
    b1 = np.where(n1 > 1e-12, a1 / np.where(n1 > 1e-12, n1, 1.0), np.array([1.0, 0.0, 0.0]))
    v = a2 - np.sum(b1 * a2, axis=1, keepdims=True) * b1
    n2 = np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(n2 <= 1e-12):  # a2 ∥ b1: any unit vector orthogonal to b1
        e = np.eye(3)[np.argmin(np.abs(b1), axis=1)]
        alt = e - np.sum(b1 * e, axis=1, keepdims=True) * b1
        v = np.where(n2 > 1e-12, v, alt)
        n2 = np.linalg.norm(v, axis=1, keepdims=True)
    b2 = v / n2
    return np.stack([b1, b2, np.cross(b1, b2)], axis=2)


#: The Euler ranges their environment scales actions in [−1, 1]³ to (extrinsic ``xyz``).
EULER_SCALE = np.array([np.pi, np.pi / 2, np.pi])


def euler_to_quat(a: np.ndarray) -> np.ndarray:
    """``R = R_z(ψ) R_y(θ) R_x(φ)`` (extrinsic x, y, z: scipy's ``from_euler("xyz", …)``) of
    ``(φ, θ, ψ) = a ⊙ (π, π/2, π)``, as quaternions ``q_z ⊗ q_y ⊗ q_x``."""
    from grl_client.envs import quat_mul

    ang = np.asarray(a, float).reshape(-1, 3) * EULER_SCALE
    h = ang / 2
    z = np.zeros(len(ang))
    qx = np.stack([np.cos(h[:, 0]), np.sin(h[:, 0]), z, z], 1)
    qy = np.stack([np.cos(h[:, 1]), z, np.sin(h[:, 1]), z], 1)
    qz = np.stack([np.cos(h[:, 2]), z, z, np.sin(h[:, 2])], 1)
    return quat_mul(qz, quat_mul(qy, qx))


PROJECTIONS = {
    "matrix": (9, lambda a: matrix_to_quat(svd_projection(a))),
    "r6": (6, lambda a: matrix_to_quat(gram_schmidt(a))),
    "euler": (3, euler_to_quat),
}


def client_rotation_wrapper(venv, kind: str):
    """A VecEnv whose actions (Box(−1, 1, k)) are projected onto SO(3) in this process."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnvWrapper

    dim, project = PROJECTIONS[kind]

    class ClientRotation(VecEnvWrapper):
        def __init__(self) -> None:
            super().__init__(venv, action_space=gym.spaces.Box(-1.0, 1.0, (dim,), dtype=np.float32))

        def reset(self):
            return self.venv.reset()

        def step_async(self, actions) -> None:
            a = np.clip(np.asarray(actions, float).reshape(self.num_envs, dim), -1.0, 1.0)
            self.venv.step_async(project(a))

        def step_wait(self):
            return self.venv.step_wait()

    return ClientRotation()


# --- the representations ----------------------------------------------------------------------


@dataclass(frozen=True)
class Representation:
    """One switch position: how the learner's values become the commanded rotation."""

    name: str
    label: str
    #: ``grl`` / ``gpp`` / ``bpp`` (the server's mapping) or a key of :data:`PROJECTIONS`.
    kind: str
    #: The local base of the ``grl`` entries.
    local: str = "fixed"
    #: How they apply the coordinates at L (``transport``, ``left_translation``).
    local_map: str = "transport"
    #: Their action type whose tuned hyper-parameters apply (``[overrides.<type>-matrix…]``).
    primer_type: str = "tangent"


REPRESENTATIONS = {
    r.name: r
    for r in [
        Representation("grl-state", "G-RL, L = current state (transported local tangent)", "grl", "state"),
        Representation("grl-fixed", "G-RL, L = P (one tangent space at the identity)", "grl", "fixed"),
        Representation("body", "body-frame left translation s·Exp(τ)", "grl", "state", local_map="left_translation"),
        Representation("gpp", "quaternion normalisation (GPP)", "gpp", primer_type="quat"),
        Representation("bpp", "Bingham policy (BPP)", "bpp", primer_type="quat"),
        Representation("matrix", "global rotation matrix, SVD projection", "matrix", primer_type="matrix"),
        Representation("r6", "global 6D, Gram–Schmidt", "r6", primer_type="r6"),
        Representation("euler", "global Euler angles (xyz)", "euler", primer_type="euler"),
    ]
}


class CellSkipped(Exception):
    """A cell that cannot run here (the message says why); the sweep goes on."""


def skip_reason(rep: Representation, algo: str, reward: str) -> str | None:
    from grl_client import spec

    if rep.local_map not in getattr(spec, "LOCAL_MAPS", ("transport",)):
        return f"this grl_client has no local map '{rep.local_map}' (grl_client.spec.LOCAL_MAPS)"
    if rep.kind == "bpp" and algo == "td3":
        return "BPP is a stochastic (Bingham) policy; TD3's policy is deterministic"
    if rep.kind == "bpp" and reward == "sparse" and algo == "sac":
        return "BPP's SAC policy takes flat observations, HER (sparse SAC) needs the goal dict"
    return None


# --- hyper-parameters -------------------------------------------------------------------------

#: The primer's tuned hyper-parameters (amacati/so3_primer, commit 309f519:
#: experiments/{ppo,sac,td3}/config/*.toml — the base section, then
#: ``[overrides.<action>-matrix]`` for PPO and ``[overrides.<action>-matrix-<reward>]`` for SAC
#: and TD3; "matrix" is their observation type, ours too). PPO has dense overrides only (their
#: PPO trains on dense rewards only); a sparse PPO cell here uses the same values.
HYPER = {
    "ppo": {
        "base": dict(n_steps=50, n_minibatches=10, total=400_000, actor_lr=1e-3, critic_lr=1e-3, n_epochs=10, eval_period=6400, clip_coef=0.2, ent_coef=0.01, vf_coef=0.5, max_grad_norm=1.0, gamma=0.99, gae_lambda=0.95),
        "tangent": dict(actor_lr=9.16e-4, clip_coef=0.130, critic_lr=2.18e-3, ent_coef=0.013, gae_lambda=0.800, gamma=0.916, max_grad_norm=0.602, n_epochs=20, n_minibatches=8, n_steps=100, vf_coef=0.740),
        "euler": dict(actor_lr=6.80e-4, clip_coef=0.238, critic_lr=1.30e-4, ent_coef=5.84e-5, gae_lambda=0.813, gamma=0.906, max_grad_norm=0.540, n_epochs=20, n_minibatches=16, n_steps=100),
        "matrix": dict(actor_lr=1.07e-3, clip_coef=0.238, critic_lr=8.85e-4, ent_coef=0.027, gae_lambda=0.826, gamma=0.903, max_grad_norm=0.602, n_epochs=20, n_minibatches=16, n_steps=100, vf_coef=0.458),
        "quat": dict(actor_lr=8.19e-4, clip_coef=0.220, critic_lr=9.94e-4, ent_coef=9.84e-4, gae_lambda=0.848, gamma=0.903, max_grad_norm=0.798, n_epochs=15, n_minibatches=8, n_steps=50, vf_coef=0.410),
        "r6": dict(actor_lr=1.657e-4, clip_coef=0.257, critic_lr=1.147e-3, ent_coef=1.952e-2, gae_lambda=0.874, gamma=0.920, max_grad_norm=1.904, n_epochs=5, n_minibatches=32, n_steps=50, vf_coef=0.381),
    },
    "sac": {
        "base": dict(total=128_000, actor_lr=1e-3, critic_lr=1e-3, buffer_size=128_000, eps=1e-8, train_period=100, train_steps=5, target_period=40, tau=0.005, gamma=0.99, batch_size=4096, alpha=0.2, alpha_lr=3e-4, learning_starts=0, eval_period=3200),
        "tangent-sparse": dict(actor_lr=1.30e-4, alpha=2.40e-1, alpha_lr=4.51e-2, batch_size=2048, critic_lr=1.34e-3, eps=4.01e-8, gamma=9.6e-1, target_period=40, tau=3.89e-3, train_steps=20),
        "tangent-dense": dict(actor_lr=2.24e-3, alpha=4.50e-2, alpha_lr=2.86e-2, batch_size=8192, critic_lr=9.42e-4, eps=6.34e-7, gamma=9.75e-1, target_period=40, tau=8.76e-3, train_steps=20),
        "euler-sparse": dict(actor_lr=4.54e-3, alpha=0.926, alpha_lr=3.60e-2, batch_size=4096, critic_lr=1.62e-3, eps=1.67e-6, gamma=0.897, target_period=80, tau=7.73e-3, train_steps=20),
        "euler-dense": dict(actor_lr=2.33e-3, alpha=0.495, alpha_lr=5.76e-2, batch_size=2048, critic_lr=8.97e-3, eps=3.22e-7, gamma=0.926, target_period=10, tau=1.71e-3, train_steps=20),
        "quat-sparse": dict(actor_lr=5.74e-3, alpha=5.64e-1, alpha_lr=1.20e-2, batch_size=2048, critic_lr=4.94e-4, eps=2.64e-5, gamma=8.07e-1, target_period=20, tau=3.44e-3, train_steps=20),
        "quat-dense": dict(actor_lr=6.52e-3, alpha=6.06e-1, alpha_lr=3.30e-2, batch_size=2048, critic_lr=2.91e-3, eps=5.88e-8, gamma=8.16e-1, target_period=10, tau=1.19e-3, train_steps=20),
        "matrix-sparse": dict(actor_lr=2.32e-3, alpha=0.883, alpha_lr=1.76e-2, batch_size=8192, critic_lr=4.43e-4, eps=1.44e-7, gamma=0.885, target_period=20, tau=4.51e-3, train_steps=20),
        "matrix-dense": dict(actor_lr=9.22e-3, alpha=0.995, alpha_lr=3.20e-2, batch_size=4096, critic_lr=6.33e-3, eps=2.69e-6, gamma=0.901, target_period=80, tau=2.03e-3, train_steps=20),
        "r6-sparse": dict(actor_lr=3.302e-3, alpha=0.762, alpha_lr=7.047e-2, batch_size=4096, critic_lr=6.458e-3, eps=4.983e-5, gamma=0.828, target_period=10, tau=5.246e-3, train_steps=20),
        "r6-dense": dict(actor_lr=1.019e-4, alpha=0.341, alpha_lr=7.413e-2, batch_size=1024, critic_lr=8.121e-4, eps=2.508e-7, gamma=0.809, target_period=80, tau=3.532e-3, train_steps=20),
    },
    "td3": {
        "base": dict(total=128_000, actor_lr=1e-3, critic_lr=1e-3, buffer_size=128_000, train_period=200, train_steps=5, actor_period=1, tau=0.05, gamma=0.98, batch_size=4096, explore_prob=0.3, target_noise=0.1, eval_period=3200),
        "euler-dense": dict(actor_lr=7.69e-3, actor_period=4, batch_size=2048, critic_lr=9.15e-3, gamma=0.877, tau=7.89e-2, train_steps=20),
        "euler-sparse": dict(actor_lr=4.76e-4, actor_period=2, batch_size=8192, critic_lr=8.54e-3, gamma=0.946, tau=5.98e-2, train_steps=20),
        "tangent-dense": dict(actor_lr=8.32e-3, actor_period=1, batch_size=2048, critic_lr=5.92e-3, gamma=8.23e-1, tau=2.11e-2, train_steps=20),
        "tangent-sparse": dict(actor_lr=5.41e-3, actor_period=4, batch_size=8192, critic_lr=1.16e-3, gamma=9.02e-1, tau=4.59e-2, train_steps=20),
        "quat-dense": dict(actor_lr=2.42e-3, actor_period=8, batch_size=4096, critic_lr=5.63e-3, gamma=0.978, tau=1.35e-2, train_steps=20),
        "quat-sparse": dict(actor_lr=1.83e-4, actor_period=4, batch_size=4096, critic_lr=6.00e-3, gamma=0.860, tau=5.20e-2, train_steps=20),
        "matrix-dense": dict(actor_lr=2.25e-4, actor_period=1, batch_size=2048, critic_lr=7.11e-3, gamma=0.848, tau=0.0282, train_steps=20),
        "matrix-sparse": dict(actor_lr=1.01e-4, actor_period=1, batch_size=2048, critic_lr=5.87e-3, gamma=0.957, tau=0.035, train_steps=20),
        "r6-dense": dict(actor_lr=6.452e-4, actor_period=1, batch_size=2048, critic_lr=6.473e-3, gamma=0.835, tau=0.0646, train_steps=20),
        "r6-sparse": dict(actor_lr=1.317e-4, actor_period=1, batch_size=8192, critic_lr=3.819e-3, gamma=0.935, tau=0.0622, train_steps=20),
    },
}


def hyper(algo: str, rep: Representation, reward: str) -> dict:
    """The base values with the overrides of ``rep``'s action type (and reward for SAC/TD3)."""
    table = HYPER[algo]
    key = rep.primer_type if algo == "ppo" else f"{rep.primer_type}-{reward}"
    return {**table["base"], **table.get(key, {})}


# --- one cell ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    rep: str
    algo: str
    reward: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.rep}__{self.algo}__{self.reward}__s{self.seed}"


def make_venv(rep: Representation, algo: str, reward: str, n_envs: int, mapping: dict, name: str):
    """``n_envs`` Rotation-v0 envs behind ``rep``'s mapping (``mapping``: backend and client)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from grl_client import envs, rl

    goal = algo in ("sac", "td3") and reward == "sparse"  # HER's goal dict
    venv = DummyVecEnv([lambda: envs.RotationEnv(reward=reward, max_steps=HORIZON, goal_conditioned=goal) for _ in range(n_envs)])
    if rep.kind in PROJECTIONS:
        return client_rotation_wrapper(venv, rep.kind)
    if mapping["backend"] == "native":
        return rl.LocalVecMapWrapper(venv, rep.kind, local=rep.local, local_map=rep.local_map)
    return rl.GrlVecEnvWrapper(venv, mapping["client"], rep.kind, local=rep.local, local_map=rep.local_map, session_name=name)


class _SplitLr:
    """SB3 sets one learning rate on every optimizer; the primer tunes the actor's, the
    critic's and SAC's temperature's separately, so each optimizer gets its own here."""

    split_lr: dict

    def _update_learning_rate(self, optimizers) -> None:
        lrs = {id(self.actor.optimizer): self.split_lr["actor"], id(self.critic.optimizer): self.split_lr["critic"]}
        ent = getattr(self, "ent_coef_optimizer", None)
        if ent is not None:
            lrs[id(ent)] = self.split_lr["alpha"]
        for opt in optimizers if isinstance(optimizers, list) else [optimizers]:
            for g in opt.param_groups:
                g["lr"] = lrs.get(id(opt), g["lr"])


def make_model(rep: Representation, algo: str, reward: str, venv, seed: int, hp: dict):
    import torch
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.her import HerReplayBuffer

    from grl_client import bingham

    her = algo in ("sac", "td3") and reward == "sparse"
    if algo == "ppo":
        n_steps = int(hp["n_steps"])
        batch = N_ENVS * n_steps // int(hp["n_minibatches"])
        kw = dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh)
        if rep.kind != "bpp":
            kw["log_std_init"] = -2.0  # their ppo.py: "default of 0.0 is too high for rotation tasks"
        policy = bingham.BinghamActorCriticPolicy if rep.kind == "bpp" else "MlpPolicy"
        return PPO(
            policy, venv, seed=seed, device="cpu", n_steps=n_steps, batch_size=batch, n_epochs=int(hp["n_epochs"]),
            learning_rate=hp["actor_lr"], clip_range=hp["clip_coef"], ent_coef=hp["ent_coef"], vf_coef=hp.get("vf_coef", 0.5),
            max_grad_norm=hp["max_grad_norm"], gamma=hp["gamma"], gae_lambda=hp["gae_lambda"], normalize_advantage=True, policy_kwargs=kw,
        )
    common = dict(
        seed=seed, device="cpu", buffer_size=int(hp["buffer_size"]), batch_size=int(hp["batch_size"]), tau=hp["tau"], gamma=hp["gamma"],
        train_freq=(max(1, round(hp["train_period"] / N_ENVS)), "step"), gradient_steps=int(hp["train_steps"]),
        # HER samples whole episodes: the first update waits for one episode per env.
        learning_starts=N_ENVS * HORIZON if her else int(hp.get("learning_starts", 0)),
        learning_rate=hp["actor_lr"],
    )
    if her:
        common.update(replay_buffer_class=HerReplayBuffer, replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"))
    policy = "MultiInputPolicy" if her else "MlpPolicy"
    net = dict(net_arch=[256, 256, 256])
    split = dict(actor=hp["actor_lr"], critic=hp["critic_lr"], alpha=hp.get("alpha_lr", 0.0))
    if algo == "sac":
        cls = type("SplitLrSAC", (_SplitLr, SAC), {"split_lr": split})
        if rep.kind == "bpp":
            policy = bingham.BinghamSACPolicy
        net.update(optimizer_class=torch.optim.AdamW, optimizer_kwargs=dict(eps=hp["eps"]))
        return cls(policy, venv, ent_coef=f"auto_{hp['alpha']}", target_update_interval=int(hp["target_period"]), policy_kwargs=net, **common)

    class ExploringTD3(_SplitLr, TD3):
        """Their TD3 exploration (``td3.toml``: ChoiceTF): with probability ``explore_prob`` an
        env's action is replaced by a uniform draw in [−1, 1] (scaled space), else kept."""

        def _sample_action(self, learning_starts, action_noise=None, n_envs=1):
            action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
            replace = self._explore_rng.uniform(size=n_envs) < hp["explore_prob"]
            if replace.any():
                buffer_action = buffer_action.copy()
                buffer_action[replace] = self._explore_rng.uniform(-1.0, 1.0, (int(replace.sum()), buffer_action.shape[1]))
                action = self.policy.unscale_action(buffer_action)
            return action, buffer_action

    ExploringTD3.split_lr = split
    model = ExploringTD3(policy, venv, policy_delay=int(hp["actor_period"]), target_policy_noise=hp["target_noise"], policy_kwargs=net, **common)
    model._explore_rng = np.random.default_rng(seed + 7919)
    return model


def evaluate(model, venv, episodes: int) -> tuple[float, float, float]:
    """Mean and sd of the deterministic policy's return and its final success rate over
    ``episodes`` fixed episodes (seeded with :data:`EVAL_SEED`; the same for every cell)."""
    returns, success = [], []
    rounds = -(-episodes // venv.num_envs)
    for r in range(rounds):
        venv.seed(EVAL_SEED + r * venv.num_envs)
        obs = venv.reset()
        total = np.zeros(venv.num_envs)
        for _ in range(HORIZON):
            action, _ = model.predict(obs, deterministic=True)
            obs, rew, done, infos = venv.step(action)
            total += rew
        returns.extend(total)
        success.extend(bool(i.get("success")) for i in infos)
    returns, success = np.array(returns[:episodes]), np.array(success[:episodes])
    return float(returns.mean()), float(returns.std()), float(success.mean())


def run_cell(cell: Cell, budget: dict, mapping: dict, out: Path, abort_after_first_eval: bool = False) -> dict:
    """Trains one cell, writes its CSV atomically, returns its cost."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed

    rep = REPRESENTATIONS[cell.rep]
    reason = skip_reason(rep, cell.algo, cell.reward)
    if reason:
        raise CellSkipped(reason)
    torch.set_num_threads(1)
    set_random_seed(cell.seed)
    hp = hyper(cell.algo, rep, cell.reward)
    total = max(int(hp["total"] * budget["steps_scale"]), N_ENVS * HORIZON)
    period = max(int(hp["eval_period"] * budget["steps_scale"]), N_ENVS * HORIZON)  # at most one per vector episode
    venv = make_venv(rep, cell.algo, cell.reward, N_ENVS, mapping, f"so3 {cell.key}")
    eval_venv = make_venv(rep, cell.algo, cell.reward, N_ENVS, mapping, f"so3 eval {cell.key}")
    model = make_model(rep, cell.algo, cell.reward, venv, cell.seed, hp)
    tmp = out / "cells" / f"{cell.key}.csv.tmp"
    rows: list[list] = []
    eval_cpu = [0.0]

    def record(step: int) -> None:
        c0 = time.process_time()
        m, s, ok = evaluate(model, eval_venv, budget["eval_episodes"])
        eval_cpu[0] += time.process_time() - c0
        rows.append([cell.rep, cell.algo, cell.reward, cell.seed, step, repr(m), repr(s), repr(ok)])
        with open(tmp, "w", newline="") as f:  # partial progress; renamed only when the cell is done
            csv.writer(f).writerows([CSV_COLUMNS, *rows])
        if abort_after_first_eval:
            os._exit(3)  # the test's simulated crash: a partial .tmp left behind

    class Every(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next = period

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                self.next += period
                record(self.num_timesteps)
            return True

    wall0, cpu0, srv0 = time.perf_counter(), time.process_time(), server_cpu(mapping)
    record(0)
    model.learn(total_timesteps=total, callback=Every(), progress_bar=False)
    if not rows or rows[-1][4] != model.num_timesteps:
        record(model.num_timesteps)
    cost = dict(
        cell=cell.key, steps=model.num_timesteps, wall_s=round(time.perf_counter() - wall0, 3), cpu_s=round(time.process_time() - cpu0, 3),
        eval_cpu_s=round(eval_cpu[0], 3), evals=len(rows), gradient_steps=int(getattr(model, "_n_updates", 0)),
    )
    srv1 = server_cpu(mapping)
    cost["server_cpu_s"] = None if srv0 is None or srv1 is None else round(srv1 - srv0, 3)
    for v in (venv, eval_venv):
        v.close()
    os.replace(tmp, out / "cells" / f"{cell.key}.csv")
    return cost


def server_cpu(mapping: dict) -> float | None:
    """User + system CPU seconds of the server process this script started (None otherwise)."""
    pid = mapping.get("server_pid")
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --- the sweep --------------------------------------------------------------------------------


def cells_of(args) -> list[Cell]:
    pairs = [tuple(p.split(":")) for p in args.pairs] if args.pairs else [(a, r) for a in args.algos for r in args.rewards]
    for a, r in pairs:
        if a not in HYPER or r not in ("dense", "sparse"):
            raise SystemExit(f"unknown algorithm/reward pair {a}:{r}")
    for rep in args.reps:
        if rep not in REPRESENTATIONS:
            raise SystemExit(f"unknown representation {rep!r}; expected one of {', '.join(REPRESENTATIONS)}")
    return [Cell(rep, a, r, s) for a, r in pairs for rep in args.reps for s in args.seeds]


def summary(out: Path) -> str:
    """A markdown table of a sweep's finished cells: per (algorithm, reward, representation) the
    final evaluation return and success, mean ± sd over seeds, and the mean cost per cell."""
    curves: dict = {}
    for path in sorted((out / "cells").glob("*.csv")):
        with open(path) as f:
            rows = list(csv.DictReader(f))
        if rows:
            last = rows[-1]
            key = (last["algorithm"], last["reward"], last["representation"])
            curves.setdefault(key, []).append((float(last["eval_return_mean"]), float(last["eval_success"]), int(last["step"])))
    cost: dict = {}
    if (out / "timing.csv").exists():
        with open(out / "timing.csv") as f:
            for r in csv.DictReader(f):
                rep, algo, reward, _ = r["cell"].split("__")
                cost.setdefault((algo, reward, rep), []).append((float(r["cpu_s"]), float(r["wall_s"])))
    lines = ["| algorithm | reward | representation | seeds | steps | final return (mean ± sd) | success | CPU s / cell | wall s / cell |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for key in sorted(curves):
        v = np.array(curves[key])
        c = np.array(cost.get(key, [(np.nan, np.nan)]))
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {len(v)} | {int(v[:, 2].max())} | {v[:, 0].mean():.2f} ± {v[:, 0].std(ddof=1) if len(v) > 1 else 0:.2f} "
            f"| {v[:, 1].mean():.2f} | {np.nanmean(c[:, 0]):.1f} | {np.nanmean(c[:, 1]):.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--reps", nargs="+", default=list(REPRESENTATIONS))
    p.add_argument("--algos", nargs="+", default=["ppo", "sac", "td3"], choices=list(HYPER))
    p.add_argument("--rewards", nargs="+", default=["dense", "sparse"], choices=["dense", "sparse"])
    p.add_argument("--pairs", nargs="*", help="algo:reward pairs instead of algos × rewards (e.g. ppo:dense td3:sparse)")
    p.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    p.add_argument("--steps-scale", type=float, default=1.0, help="fraction of their step budgets and evaluation periods")
    p.add_argument("--eval-episodes", type=int, default=64, help="their n_eval_steps / 50 (SAC/TD3: 3200 steps)")
    p.add_argument("--backend", choices=["server", "native"], default="server")
    p.add_argument("--server", help="grpc://HOST:PORT or zenoh://tcp/HOST:PORT of a running server (else one is started)")
    p.add_argument("--summary", action="store_true", help="print the table of the finished cells in --out and exit")
    args = p.parse_args(argv)
    if args.summary:
        print(summary(args.out))
        return 0
    if not (0 < args.steps_scale <= 10) or not (0 < args.eval_episodes <= 10_000):
        raise SystemExit("--steps-scale must be in (0, 10] and --eval-episodes in [1, 10000]")
    cells = cells_of(args)
    out = args.out
    (out / "cells").mkdir(parents=True, exist_ok=True)
    budget = dict(steps_scale=args.steps_scale, eval_episodes=args.eval_episodes, n_envs=N_ENVS, horizon=HORIZON)
    manifest = out / "sweep.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old != budget:
            raise SystemExit(f"{out} holds a sweep with another budget ({old}); use another --out")
    else:
        manifest.write_text(json.dumps(budget, indent=1) + "\n")
    todo = [c for c in cells if not (out / "cells" / f"{c.key}.csv").exists()]
    print(f"so3 sweep: {len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run", flush=True)
    abort_after = int(os.environ.get("GRL_SO3_SWEEP_ABORT_AFTER", "-1"))  # tests: a crash mid-cell
    mapping: dict = {"backend": args.backend}
    server = None
    needs_server = args.backend == "server" and any(REPRESENTATIONS[c.rep].kind not in PROJECTIONS for c in todo)
    if needs_server:
        from grl_client import connect

        if args.server:
            mapping["client"] = connect(args.server)
        else:
            from local_server import LocalServer

            server = LocalServer()
            mapping["client"] = connect(server.grpc_url)
            mapping["server_pid"] = server.proc.pid
    timing = out / "timing.csv"
    try:
        for done, cell in enumerate(todo):
            try:
                cost = run_cell(cell, budget, mapping, out, abort_after_first_eval=done == abort_after)
            except CellSkipped as e:
                print(f"  skip {cell.key}: {e}", flush=True)
                continue
            new = not timing.exists()
            with open(timing, "a", newline="") as f:
                w = csv.DictWriter(f, ["cell", "steps", "wall_s", "cpu_s", "eval_cpu_s", "evals", "gradient_steps", "server_cpu_s", "backend", "machine"])
                if new:
                    w.writeheader()
                w.writerow({**cost, "backend": args.backend, "machine": f"{platform.machine()} {os.cpu_count()} cpus"})
            print(f"  {cell.key}: {cost['steps']} steps, {cost['wall_s']} s wall, {cost['cpu_s']} s CPU", flush=True)
    finally:
        if server is not None:
            server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

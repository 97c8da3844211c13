"""Rotation-v0 (``grl_client.envs.RotationEnv``): its dynamics and rewards against closed forms
and scipy's ``Rotation``; the SO(3) sweep's representations (the client-side projections against
scipy, G-RL with L = the current state through the server equal to the native mapping and to
its closed form) and its resume (an interrupted sweep ends with the same CSVs)."""

from __future__ import annotations

import filecmp
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from grl_client import envs, geometry, rl, spec

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import so3_sweep  # noqa: E402

ALPHA = np.pi / 10


def rot(q) -> Rotation:
    return Rotation.from_quat(np.asarray(q, float), scalar_first=True)


def axis_angle_quat(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def scipy_angle(p, q) -> float:
    return float((rot(p).inv() * rot(q)).magnitude())


@pytest.fixture
def env():
    e = envs.RotationEnv()
    e.reset(seed=7)
    return e


def test_a_command_within_alpha_max_is_reached_in_one_step(env):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = envs.random_quaternion(rng)
        angle = rng.uniform(0.0, ALPHA)
        a = envs.quat_mul(q, axis_angle_quat(rng.standard_normal(3), angle))
        env.set_state(q)
        sign = rng.choice([-1.0, 1.0])  # q and −q command the same rotation
        env.step(sign * a)
        assert scipy_angle(env.rotation, a) < 1e-12
    env.set_state(q)
    a = envs.quat_mul(q, axis_angle_quat([0, 0, 1], ALPHA))  # exactly α_max: reached
    env.step(a)
    assert scipy_angle(env.rotation, a) < 1e-12


def test_beyond_alpha_max_the_step_is_alpha_max_along_the_geodesic(env):
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = envs.random_quaternion(rng)
        a = envs.random_quaternion(rng)
        theta = scipy_angle(q, a)
        if theta <= ALPHA + 1e-3:
            continue
        env.set_state(q)
        env.step(-a if rng.uniform() < 0.5 else a)
        nxt = env.rotation
        # exactly α_max from the start and θ − α_max short of the command: on the shortest geodesic
        assert scipy_angle(q, nxt) == pytest.approx(ALPHA, abs=1e-12)
        assert scipy_angle(nxt, a) == pytest.approx(theta - ALPHA, abs=1e-12)
        # the closed form R_t Exp(α/θ · Log(R_tᵀ R_a)), in scipy
        rel = rot(q).inv() * rot(a)
        expected = rot(q) * Rotation.from_rotvec(rel.as_rotvec() * ALPHA / theta)
        assert (expected.inv() * rot(nxt)).magnitude() < 1e-12


def test_the_antipodal_command_steps_alpha_max_and_state_stays_on_the_hemisphere(env):
    q = axis_angle_quat([1, 2, 3], 0.7)
    a = envs.quat_mul(q, axis_angle_quat([0, 1, 0], np.pi))  # θ = π: both ways are shortest
    env.set_state(q)
    env.step(a)
    assert scipy_angle(q, env.rotation) == pytest.approx(ALPHA, abs=1e-12)
    assert scipy_angle(env.rotation, a) == pytest.approx(np.pi - ALPHA, abs=1e-12)
    assert env.rotation[0] >= 0


def test_dense_and_sparse_rewards():
    dense, sparse = envs.RotationEnv("dense"), envs.RotationEnv("sparse")
    goal = axis_angle_quat([0.3, -1, 0.2], 1.1)
    for e in (dense, sparse):
        e.reset(seed=3)
    for d, expect_sparse in [(0.0, 0.0), (0.05, 0.0), (0.0999, 0.0), (0.1001, -1.0), (0.25, -1.0), (2.0, -1.0)]:
        start = envs.quat_mul(goal, axis_angle_quat([1, 1, 0], d))
        for e in (dense, sparse):
            e.set_state(start, goal)
        _, rd, _, _, info = dense.step(start)  # commanding the state keeps it
        _, rs, _, _, _ = sparse.step(start)
        assert info["distance"] == pytest.approx(d, abs=1e-12)
        assert rd == pytest.approx(-d / np.pi, abs=1e-12)  # the angle in units of π
        assert rs == expect_sparse
    unscaled = envs.RotationEnv("dense", dense_scale=1.0)
    unscaled.reset(seed=0)
    unscaled.set_state(axis_angle_quat([0, 0, 1], 0.4), envs.IDENTITY_QUAT if hasattr(envs, "IDENTITY_QUAT") else [1, 0, 0, 0])
    _, r, _, _, _ = unscaled.step(axis_angle_quat([0, 0, 1], 0.4))
    assert r == pytest.approx(-0.4, abs=1e-12)


def test_greedy_episode_return_matches_the_closed_form():
    """Commanding the goal every step: d_t = max(θ₀ − t·α_max, 0), so the dense return is
    −Σ_{t=1}^{50} max(θ₀ − tα, 0)/π and the sparse one −#{t : θ₀ − tα > 0.1}."""
    for reward in ("dense", "sparse"):
        e = envs.RotationEnv(reward)
        for seed in range(20):
            _, info = e.reset(seed=seed)
            theta0 = info["distance"]
            total, steps, truncated = 0.0, 0, False
            while not truncated:
                _, r, terminated, truncated, info = e.step(e.goal)
                assert not terminated
                total += r
                steps += 1
            assert steps == 50
            d = np.maximum(theta0 - ALPHA * np.arange(1, 51), 0.0)
            expected = -d.sum() / np.pi if reward == "dense" else -float(np.sum(d > 0.1))
            assert total == pytest.approx(expected, abs=1e-9)
            assert info["success"]


def test_observation_is_the_two_rotation_matrices_and_her_reward_agrees():
    e = envs.RotationEnv("sparse", goal_conditioned=True)
    obs, info = e.reset(seed=11)
    assert obs["observation"] == pytest.approx(rot(e.rotation).as_matrix().reshape(-1), abs=1e-6)
    assert obs["desired_goal"] == pytest.approx(rot(e.goal).as_matrix().reshape(-1), abs=1e-6)
    assert e.observation_space.contains(obs)
    flat = envs.RotationEnv()
    fo, _ = flat.reset(seed=11)
    assert fo.shape == (18,) and np.array_equal(fo, np.concatenate([obs["observation"], obs["desired_goal"]]))
    dense = envs.RotationEnv("dense", goal_conditioned=True)
    dense.reset(seed=5)
    rng = np.random.default_rng(2)
    ach, des, rs, rd = [], [], [], []
    for _ in range(30):
        a = envs.random_quaternion(rng)
        o, r, *_ = e.step(a)
        od, r2, *_ = dense.step(a)
        ach.append(od["achieved_goal"]), des.append(od["desired_goal"]), rd.append(r2)
        rs.append((o["achieved_goal"], o["desired_goal"], r))
    got = e.compute_reward(np.stack([x[0] for x in rs]), np.stack([x[1] for x in rs]), None)
    assert np.array_equal(got, np.array([x[2] for x in rs], np.float32))
    assert dense.compute_reward(np.stack(ach), np.stack(des), None) == pytest.approx(np.array(rd), abs=2e-6)  # float32 matrices


def test_reset_draws_uniform_rotations_and_is_seeded():
    e = envs.RotationEnv()
    qs, gs = [], []
    for s in range(3000):
        e.reset(seed=s)
        qs.append(e.rotation), gs.append(e.goal)
    for x in (np.array(qs), np.array(gs)):
        second = np.einsum("ni,nj->ij", x, x) / len(x)  # Haar: E[qqᵀ] = I/4
        assert np.abs(second - np.eye(4) / 4).max() < 0.03
    a, b = envs.RotationEnv(), envs.RotationEnv()
    assert np.array_equal(a.reset(seed=42)[0], b.reset(seed=42)[0])
    assert gym.make("grl/Rotation-v0", reward="sparse").unwrapped.reward_type == "sparse"


def test_bad_actions_and_arguments_raise(env):
    for bad in ([1.0, 0, 0], [2.0, 0, 0, 0], [np.nan, 0, 0, 1], [0, 0, 0, 0]):
        with pytest.raises(ValueError, match="unit quaternion"):
            env.step(bad)
    with pytest.raises(ValueError, match="reward"):
        envs.RotationEnv("shaped")
    with pytest.raises(ValueError, match="max_steps"):
        envs.RotationEnv(max_steps=0)
    with pytest.raises(ValueError, match="alpha_max"):
        envs.RotationEnv(alpha_max=4.0)
    with pytest.raises(ValueError, match="unit quaternion"):
        env.set_state([1.0, 1.0, 0.0, 0.0])


# --- the representations ---------------------------------------------------------------------


def test_client_projections_match_scipy():
    rng = np.random.default_rng(3)
    m = rng.uniform(-1, 1, (200, 9))
    r = so3_sweep.svd_projection(m)
    for mi, ri in zip(m.reshape(-1, 3, 3), r):
        assert np.linalg.det(ri) == pytest.approx(1.0, abs=1e-12)
        if np.linalg.det(mi) > 0:  # then the closest rotation is the polar factor
            assert ri == pytest.approx(scipy.linalg.polar(mi)[0], abs=1e-10)
    q = so3_sweep.matrix_to_quat(r)
    assert rot(q[0]).as_matrix() == pytest.approx(r[0], abs=1e-12)
    assert np.abs(Rotation.from_matrix(r).as_quat(scalar_first=True, canonical=True) - q).max() < 1e-10 or np.all(
        [scipy_angle(a, b) < 1e-10 for a, b in zip(Rotation.from_matrix(r).as_quat(scalar_first=True), q)]
    )
    x = rng.uniform(-1, 1, (200, 6))
    g = so3_sweep.gram_schmidt(x)
    assert np.einsum("nji,njk->nik", g, g) == pytest.approx(np.broadcast_to(np.eye(3), g.shape), abs=1e-12)
    assert np.linalg.det(g) == pytest.approx(np.ones(200), abs=1e-12)
    assert np.all(np.einsum("ni,ni->n", g[:, :, 0], x[:, :3]) > 0)  # b₁ along a₁
    degenerate = so3_sweep.gram_schmidt(np.array([[0, 0, 0, 1, 0, 0], [1, 0, 0, 2, 0, 0]], float))
    assert np.linalg.det(degenerate) == pytest.approx([1.0, 1.0], abs=1e-12)
    e = rng.uniform(-1, 1, (200, 3))
    qe = so3_sweep.euler_to_quat(e)
    ref = Rotation.from_euler("xyz", e * np.array([np.pi, np.pi / 2, np.pi]))
    assert all(scipy_angle(a, b) < 1e-12 for a, b in zip(qe, ref.as_quat(scalar_first=True)))


def test_every_representation_has_hyper_parameters_and_a_reason_when_skipped():
    for rep in so3_sweep.REPRESENTATIONS.values():
        for algo in ("ppo", "sac", "td3"):
            for reward in ("dense", "sparse"):
                hp = so3_sweep.hyper(algo, rep, reward)
                assert hp["total"] > 0 and hp["actor_lr"] > 0
    body = so3_sweep.REPRESENTATIONS["body"]
    reason = so3_sweep.skip_reason(body, "ppo", "dense")
    assert reason is None and body.local_map in spec.LOCAL_MAPS
    assert "BPP" in so3_sweep.skip_reason(so3_sweep.REPRESENTATIONS["bpp"], "td3", "dense")
    assert so3_sweep.skip_reason(so3_sweep.REPRESENTATIONS["grl-state"], "td3", "sparse") is None
    assert so3_sweep.hyper("td3", so3_sweep.REPRESENTATIONS["grl-state"], "sparse")["actor_lr"] == 5.41e-3  # tangent-matrix-sparse


def test_grl_state_base_through_the_server_equals_native_and_its_closed_form(grpc_client):
    """G-RL with L = the current state: the server (``Act`` with ``state = [q_t]``) and the
    native mapping give the same actions bit for bit; a zero action keeps the state
    (Exp_L(0) = L) and with q_t = P the action is Exp_P(c), G-RL with L = P."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    def venv():
        return DummyVecEnv([lambda: envs.RotationEnv(max_steps=4) for _ in range(3)])

    server = rl.GrlVecEnvWrapper(venv(), grpc_client, "grl", local="state")
    local = rl.LocalVecMapWrapper(venv(), "grl", local="state")
    held = grpc_client.get_session(server.session_id)
    assert held.spec.action_space[0].parameterization.grl.local.HasField("state")
    for w in (server, local):
        w.seed(5)
    assert np.array_equal(server.reset(), local.reset())
    rng = np.random.default_rng(4)
    for t in range(10):  # crosses two auto-resets
        before = [e.rotation for e in local.venv.envs]
        x = rng.uniform(-1.5, 1.5, (3, 3)).astype(np.float32)
        if t == 6:
            x[:] = 0.0
        os_, _, ds, is_ = server.step(x)
        ol, _, dl, il = local.step(x)
        assert np.array_equal(os_, ol) and np.array_equal(ds, dl)
        qa = np.stack([i["manifold_action"] for i in is_])
        assert np.array_equal(qa, np.stack([i["manifold_action"] for i in il]))
        if t == 6:
            for q, b in zip(qa, before):
                assert abs(abs(q @ b) - 1.0) < 1e-12
    server.close()
    local.close()
    one = rl.LocalMapWrapper(envs.RotationEnv(), "grl", local="state")
    fixed = rl.LocalMapWrapper(envs.RotationEnv(), "grl")
    one.reset(seed=0)
    one.unwrapped.set_state([1.0, 0.0, 0.0, 0.0])
    one._state = [np.array([1.0, 0.0, 0.0, 0.0])]
    c = np.array([0.2, -0.4, 0.1])
    assert one.map(c)[0] == pytest.approx(fixed.map(c)[0], abs=1e-15)
    assert fixed.map(c)[0] == pytest.approx(geometry.exp_coords(spec.Sphere3(), [1, 0, 0, 0], c), abs=1e-15)
    with pytest.raises(ValueError, match="info\\['state'\\]"):
        rl.LocalMapWrapper(envs.WahbaQuatEnv(n_vectors=3), "grl", local="state").reset(seed=0)


# --- the sweep's resume ----------------------------------------------------------------------


def _sweep(out: Path, server, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    args = [
        sys.executable, str(EXAMPLES / "so3_sweep.py"), "--out", str(out), "--reps", "grl-state", "matrix", "body",
        "--pairs", "ppo:dense", "td3:sparse", "--seeds", "0", "--steps-scale", "0.004", "--eval-episodes", "32",
        "--backend", "server", "--server", server.grpc_url,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(extra_env or {})}
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=900)


def test_an_interrupted_sweep_finishes_with_the_same_csvs(server, tmp_path):
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    r = _sweep(whole, server)
    assert r.returncode == 0, r.stderr
    assert "skip" not in r.stdout, r.stdout  # the body-frame row runs too (local_map="left_translation")
    names = sorted(p.name for p in (whole / "cells").glob("*.csv"))
    assert names == sorted(f"{rep}__{a}__s0.csv" for rep in ("grl-state", "matrix", "body") for a in ("ppo__dense", "td3__sparse"))
    # a crash in the middle of the second cell run (after its first evaluation)
    r = _sweep(broken, server, {"GRL_SO3_SWEEP_ABORT_AFTER": "1"})
    assert r.returncode == 3
    done = sorted(p.name for p in (broken / "cells").glob("*.csv"))
    assert len(done) == 1 and list((broken / "cells").glob("*.csv.tmp"))
    r = _sweep(broken, server)
    assert r.returncode == 0, r.stderr
    assert "6 cells, 1 done, 5 to run" in r.stdout
    for name in names:
        assert filecmp.cmp(whole / "cells" / name, broken / "cells" / name, shallow=False), name
        rows = (whole / "cells" / name).read_text().splitlines()
        assert rows[0].startswith("representation,algorithm,reward,seed,step") and len(rows) >= 3
    assert not list((broken / "cells").glob("*.tmp"))
    table = so3_sweep.summary(broken)  # one row per (algorithm, reward, representation)
    assert table.count("\n") == 7 and "| td3 | sparse | matrix | 1 |" in table and "| ppo | dense | body | 1 |" in table and "| ppo | dense | grl-state | 1 |" in table
    r = subprocess.run([sys.executable, str(EXAMPLES / "so3_sweep.py"), "--out", str(broken), "--steps-scale", "0.5", "--seeds", "0"], capture_output=True, text=True)
    assert r.returncode != 0 and "another budget" in r.stderr

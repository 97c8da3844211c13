"""The Wahba envs: targets, observations and rewards checked against independent solutions."""

import numpy as np
import pytest

from grl_client import envs

import reference_geometry as geo


def davenport_q(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Davenport's q-method: the attitude quaternion maximising tr(A(q) Bᵀ), B = Σ z_k y_kᵀ, is
    the top eigenvector of K = [[tr B, σᵀ], [σ, B + Bᵀ − tr B I]], σ = (B23 − B32, B31 − B13,
    B12 − B21); A is the passive (frame) rotation, so the active Hamilton rotation is its
    conjugate."""
    b = z.T @ y
    s = np.array([b[1, 2] - b[2, 1], b[2, 0] - b[0, 2], b[0, 1] - b[1, 0]])
    k = np.zeros((4, 4))
    k[0, 0] = np.trace(b)
    k[0, 1:] = k[1:, 0] = s
    k[1:, 1:] = b + b.T - np.trace(b) * np.eye(3)
    w, v = np.linalg.eigh(k)
    return geo.qconj(v[:, -1])


def test_quat_targets_are_uniform_and_observations_rotated():
    env = envs.WahbaQuatEnv(n_vectors=100, noise_std=0.0)
    qs = []
    for seed in range(400):
        obs, info = env.reset(seed=seed)
        q = info["reference"]
        np.testing.assert_allclose(np.linalg.norm(q), 1.0)
        y, z = obs[:300].reshape(100, 3), obs[300:].reshape(100, 3)
        np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, rtol=1e-6)
        np.testing.assert_allclose(z, y @ geo.quat_to_matrix(q).T, atol=1e-6)
        qs.append(q)
    qs = np.array(qs)
    # Haar measure: E[q qᵀ] = I/4 (up to the hemisphere choice, which leaves q qᵀ unchanged).
    np.testing.assert_allclose(qs.T @ qs / len(qs), np.eye(4) / 4, atol=0.04)


def test_quat_reward_is_minus_the_distance_and_q_method_nearly_solves_it():
    env = envs.WahbaQuatEnv(n_vectors=100, noise_std=0.01)
    rs = []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        q = info["reference"]
        assert env.step(q)[1] == pytest.approx(0.0, abs=1e-7)
        assert env.step(-q)[1] == pytest.approx(0.0, abs=1e-7)  # antipodal-aware
        # a rotation by 0.2 rad about an axis: distance 0.1
        off = geo.qmul(q, np.array([np.cos(0.1), np.sin(0.1), 0, 0]))
        assert env.step(off)[1] == pytest.approx(-0.1, abs=1e-9)
        y, z = obs[:300].reshape(100, 3).astype(float), obs[300:].reshape(100, 3).astype(float)
        rs.append(env.step(davenport_q(y, z))[1])
    assert max(rs) <= 0 and min(rs) > -0.01  # noise 0.01 on 100 vectors: ~1e-3 rad


def test_spread_concentrates_the_targets():
    center = np.array([0.5, 0.5, 0.5, 0.5])
    env = envs.WahbaQuatEnv(spread=0.3, center=center)
    for seed in range(50):
        _, info = env.reset(seed=seed)
        assert geo.quat_distance(center, info["reference"]) <= 0.3 + 1e-9


def test_quat_env_refuses_non_unit_actions():
    env = envs.WahbaQuatEnv()
    env.reset(seed=0)
    for bad in [np.array([1.0, 1.0, 0, 0]), np.array([np.nan, 0, 0, 1.0]), np.zeros(3)]:
        with pytest.raises(ValueError):
            env.step(bad)


def test_spd_env_and_least_squares():
    env = envs.WahbaSpdEnv(n_vectors=100, noise_std=0.01)
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        w = info["reference"]
        assert geo.is_spd(w)
        ev = np.log(np.linalg.eigvalsh(w))
        assert np.all(np.abs(ev) <= 1.0 + 1e-9)
        x, f = obs[:300].reshape(100, 3).astype(float), obs[300:].reshape(100, 3).astype(float)
        assert env.step(w)[1] == pytest.approx(0.0, abs=1e-9)
        # least squares f = W x (then symmetrised) recovers W to the noise level
        sol = np.linalg.lstsq(x, f, rcond=None)[0].T
        sol = 0.5 * (sol + sol.T)
        assert -0.05 < env.step(sol)[1] <= 0
        # d_AI(W, 2W) = sqrt(3) log 2
        assert env.step(2 * w)[1] == pytest.approx(-np.sqrt(3) * np.log(2), rel=1e-9)


def test_spd_center():
    center = np.diag([2.0, 1.0, 0.5])
    env = envs.WahbaSpdEnv(spread=0.2, center=center)
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert geo.spd_distance(center, info["reference"]) <= np.sqrt(3) * 0.2 + 1e-9
    with pytest.raises(ValueError):
        envs.WahbaSpdEnv(center=-np.eye(3))


def test_spd_env_refuses_non_spd_actions():
    env = envs.WahbaSpdEnv()
    env.reset(seed=0)
    for bad in [-np.eye(3), np.array([[1.0, 2.0, 0], [0, 1, 0], [0, 0, 1]]), np.eye(2)]:
        with pytest.raises(ValueError):
            env.step(bad)

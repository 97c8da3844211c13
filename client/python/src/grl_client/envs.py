"""The Wahba problems of the paper's SAC/PPO experiments (Sec. V-A), as one-step Gymnasium envs
whose action is a manifold point.

* :class:`WahbaQuatEnv` — as in the Bingham-policy work the paper compares with (James &
  Abbeel 2022): each episode draws a uniformly random rotation ``Q`` (or, with ``spread`` set,
  ``Q = Q₀ ⊗ exp(c)`` with ``c`` uniform in the ball of radius ``spread`` — targets near a fixed
  ``Q₀``, an easier variant that a short training run can learn) and ``n`` random unit
  vectors ``y_k``; the observation is the ``y_k`` and their rotated, noisy images
  ``z_k = R(Q) y_k + ε_k`` (``ε ~ N(0, σ² I)``), flattened to ``6n`` values; the action is a
  unit quaternion ``Q̂`` (scalar-first); the reward is ``−d(Q, Q̂)`` with the antipodal-aware
  geodesic distance ``atan2(‖Q̂ − (QᵀQ̂)Q‖, |QᵀQ̂|)`` ∈ [0, π/2]; the episode ends after one step.
* :class:`WahbaSpdEnv` — the SPD variant (a spring): a random stiffness
  ``W = W₀^{1/2} R diag(e^{λ}) Rᵀ W₀^{1/2}`` (``λ_i ~ U(−spread, spread)``, ``R`` uniform,
  ``W₀ = I`` and ``spread = 1`` by default), ``n`` displacements ``x_k ~ N(0, I)`` and the forces
  ``f_k = W x_k + ε_k``; the observation is the ``x_k`` and ``f_k``; the action an SPD(3) matrix
  ``Ŵ``; the reward ``−d_AI(W, Ŵ) = −‖logm(W^{-1/2} Ŵ W^{-1/2})‖_F``.

Both declare ``action_manifolds`` for the wrappers of :mod:`grl_client.rl` and give their target as
``info["reference"]`` at reset and through ``reference()``, so the server's dashboard shows it
beside the action. The optimal reward is 0; the observation determines the target up to noise
(the least-squares solution, e.g. Davenport's q-method / a linear fit, is near-optimal). The
distances and the targets' exp are the server's own (:mod:`grl_client.geometry`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from . import geometry as geo
from .spec import Spd, Sphere3


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (Haar measure on S³; Shoemake's method via a normalised
    Gaussian), on the w ≥ 0 hemisphere."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def random_unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


class WahbaQuatEnv(gym.Env):
    """The quaternion Wahba problem (see the module docs)."""

    metadata = {"render_modes": []}
    action_manifolds = [Sphere3()]
    horizon = 1

    def __init__(self, n_vectors: int = 100, noise_std: float = 0.01, spread: float | None = None, center=None) -> None:
        super().__init__()
        if n_vectors < 2:
            raise ValueError("the Wahba problem needs at least 2 vectors")
        self.n_vectors = int(n_vectors)
        self.noise_std = float(noise_std)
        self.spread = None if spread is None else float(spread)
        self.center = geo.IDENTITY_QUAT.copy() if center is None else np.asarray(center, float) / np.linalg.norm(center)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6 * self.n_vectors,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float64)
        self._target = geo.IDENTITY_QUAT.copy()
        self._y = np.zeros((self.n_vectors, 3))
        self._z = np.zeros((self.n_vectors, 3))

    def reference(self) -> np.ndarray:
        """The current target rotation Q."""
        return self._target.copy()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._y.reshape(-1), self._z.reshape(-1)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        if self.spread is None:
            self._target = random_quaternion(rng)
        else:
            c = random_unit_vectors(rng, 1)[0] * self.spread * rng.uniform() ** (1.0 / 3.0)
            q = geo.exp_coords(Sphere3(), self.center, c)
            self._target = q if q[0] >= 0 else -q
        self._y = random_unit_vectors(rng, self.n_vectors)
        self._z = self._y @ Rotation.from_quat(self._target, scalar_first=True).as_matrix().T + self.noise_std * rng.standard_normal((self.n_vectors, 3))
        return self._obs(), {"reference": self._target.copy()}

    def step(self, action):
        q = np.asarray(action, dtype=float).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(f"WahbaQuatEnv: the action must be a unit quaternion (w, x, y, z), got {action!r}")
        dist = geo.quat_distance(self._target, q)
        return self._obs(), -dist, True, False, {"distance": dist, "reference": self._target.copy()}


def random_spd(rng: np.random.Generator, d: int = 3, log_eig_range: float = 1.0, center=None) -> np.ndarray:
    """``R diag(e^{λ}) Rᵀ`` with ``λ_i ~ U(−r, r)`` and ``R`` uniform on SO(d) (QR of a Gaussian
    with the sign fix)."""
    a = rng.standard_normal((d, d))
    qm, r = np.linalg.qr(a)
    qm = qm * np.sign(np.diag(r))
    lam = rng.uniform(-log_eig_range, log_eig_range, d)
    w = (qm * np.exp(lam)) @ qm.T
    if center is not None:
        cw, cv = np.linalg.eigh(np.asarray(center, float))
        r = (cv * np.sqrt(cw)) @ cv.T  # W₀^{1/2}
        w = r @ w @ r
    return 0.5 * (w + w.T)


class WahbaSpdEnv(gym.Env):
    """The SPD Wahba problem (stiffness acting on displacements; see the module docs)."""

    metadata = {"render_modes": []}
    action_manifolds = [Spd(3)]
    horizon = 1

    def __init__(self, n_vectors: int = 100, noise_std: float = 0.01, spread: float = 1.0, center=None) -> None:
        super().__init__()
        self.n_vectors = int(n_vectors)
        self.noise_std = float(noise_std)
        self.spread = float(spread)
        self.center = None if center is None else np.asarray(center, float)
        if self.center is not None and not geo.is_spd(self.center):
            raise ValueError("WahbaSpdEnv: center must be a 3x3 SPD matrix")
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6 * self.n_vectors,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (3, 3), dtype=np.float64)
        self._target = np.eye(3)
        self._x = np.zeros((self.n_vectors, 3))
        self._f = np.zeros((self.n_vectors, 3))

    def reference(self) -> np.ndarray:
        return self._target.copy()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._x.reshape(-1), self._f.reshape(-1)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        self._target = random_spd(rng, 3, self.spread, self.center)
        self._x = rng.standard_normal((self.n_vectors, 3))
        self._f = self._x @ self._target.T + self.noise_std * rng.standard_normal((self.n_vectors, 3))
        return self._obs(), {"reference": self._target.copy()}

    def step(self, action):
        w = np.asarray(action, dtype=float)
        if w.shape != (3, 3) or not geo.is_spd(w):
            raise ValueError(f"WahbaSpdEnv: the action must be a 3x3 SPD matrix, got {action!r}")
        dist = geo.spd_distance(self._target, w)
        return self._obs(), -dist, True, False, {"distance": dist, "reference": self._target.copy()}


gym.register("grl/WahbaQuat-v0", entry_point=WahbaQuatEnv)
gym.register("grl/WahbaSpd-v0", entry_point=WahbaSpdEnv)

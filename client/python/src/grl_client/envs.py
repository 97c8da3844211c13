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


# --- Rotation-v0: the pure-rotation task of the SO(3) action-representation primer ----------------

#: The largest rotation per step, α_max = π/10 (the primer's Sec. 3.1).
ALPHA_MAX = np.pi / 10
#: The sparse reward's success radius d(R_t, R_g) ≤ 0.1 rad (the primer's Sec. 3.1).
SUCCESS_TOL = 0.1


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The Hamilton product ``p ⊗ q`` of scalar-first quaternions (row by row for batches)."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """``q̄ = (w, −x, −y, −z)``, the inverse of a unit quaternion."""
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def rotation_angle(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The geodesic distance on SO(3) of the rotations of unit quaternions ``p`` and ``q``:
    ``d = 2 atan2(‖vec(p̄ ⊗ q)‖, |w(p̄ ⊗ q)|)`` ∈ [0, π], equal to the primer's
    ``arccos((tr(R_pᵀ R_q) − 1)/2)`` but accurate near 0 and π, and the same for ``q`` and ``−q``."""
    d = quat_mul(quat_conj(p), q)
    return 2.0 * np.arctan2(np.linalg.norm(d[..., 1:], axis=-1), np.abs(d[..., 0]))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation matrix ``R(q)`` of a unit quaternion (``(…, 3, 3)``), ``R v = q ⊗ v ⊗ q̄``."""
    w, x, y, z = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``d(A, B) = arccos((tr(AᵀB) − 1)/2)`` for flattened or ``3 × 3`` rotation matrices (row by
    row), the argument clipped to [−1, 1] (the primer's eq. after (3)); for HER's relabelled goals."""
    a = np.asarray(a, float).reshape(-1, 3, 3)
    b = np.asarray(b, float).reshape(-1, 3, 3)
    c = (np.einsum("nij,nij->n", a, b) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def geodesic_step(current: np.ndarray, commanded: np.ndarray, alpha_max: float = ALPHA_MAX) -> np.ndarray:
    """The primer's transition (its eq. (3)): the commanded rotation ``R_a`` when
    ``d(R_t, R_a) ≤ α_max``, else ``R_t Exp(α_max/d · Log(R_tᵀ R_a))`` — the point at α_max along
    the shortest geodesic from ``R_t`` to ``R_a``. In quaternions, with ``δ = q̄_t ⊗ q_a`` on the
    ``w ≥ 0`` hemisphere (the shorter way round), ``θ = 2 atan2(‖vec δ‖, w δ)`` and axis
    ``u = vec δ / ‖vec δ‖``: ``q_{t+1} = q_t ⊗ (cos(α_max/2), sin(α_max/2) u)``. At θ = π (``w δ = 0``)
    both ways are shortest and the axis of ``δ`` as given is taken. Results are on ``w ≥ 0``."""
    q, a = np.asarray(current, float), np.asarray(commanded, float)
    d = quat_mul(quat_conj(q), a)
    d = np.where((d[..., :1] < 0), -d, d)
    s = np.linalg.norm(d[..., 1:], axis=-1, keepdims=True)
    theta = 2.0 * np.arctan2(s, d[..., :1])
    half = 0.5 * alpha_max
    u = d[..., 1:] / np.where(s > 0, s, 1.0)
    step = np.concatenate([np.full_like(s, np.cos(half)), np.sin(half) * u], axis=-1)
    out = np.where(theta <= alpha_max, a, quat_mul(q, step))
    return np.where(out[..., :1] < 0, -out, out)


class RotationEnv(gym.Env):
    """The pure-rotation task ``Rotation-v0`` of M. Schuck, S. Samy, A. P. Schoellig, "A Primer on
    SO(3) Action Representations in Deep Reinforcement Learning", ICLR 2026 (arXiv 2510.11103,
    Sec. 3.1), written here from the paper's description.

    * State ``s_t = (R_t, R_g)``: the current rotation and the episode's goal. Both are drawn
      Haar-uniformly and independently at reset (the paper does not state the distributions; see
      docs/results/so3-primer).
    * Action: the commanded rotation ``R_a`` as a unit quaternion ``(w, x, y, z)`` (any sign; the
      wrappers of :mod:`grl_client.rl` map the learner's values to it, ``action_manifolds``).
    * Dynamics (deterministic, :func:`geodesic_step`): ``R_{t+1} = R_a`` if ``d(R_t, R_a) ≤ α_max``,
      else ``α_max`` along the shortest geodesic towards ``R_a``; ``α_max = π/10``.
    * Reward on the new state: ``dense``: ``−d(R_{t+1}, R_g) · dense_scale``; ``sparse``: 0 when
      ``d(R_{t+1}, R_g) ≤ tol`` (0.1 rad), else −1. ``dense_scale = 1/π`` by default: the angle in
      units of π, as the primer's code measures angles (its step length 0.1 is π/10); with
      ``dense_scale = 1`` the best possible mean return under these distributions (≈ −7.4) would
      lie below the −2.9 the paper reports, with ``1/π`` it is ≈ −2.35.
    * ``max_steps = 50`` steps, then ``truncated``; never ``terminated``.
    * Observation: the flattened rotation matrices (the primer's "matrix" observation):
      ``[vec R_t, vec R_g]`` (18 values); with ``goal_conditioned=True`` the dict of a goal
      env — ``observation`` = ``achieved_goal`` = ``vec R_t``, ``desired_goal`` = ``vec R_g`` —
      and :meth:`compute_reward` for hindsight relabelling (SB3's ``HerReplayBuffer``).

    ``info``: ``distance`` (rad), ``success``, ``reference`` (the goal quaternion, shown beside
    the action by the server's recording) and ``state`` (``[q_t]``, the current rotation after
    the step, as the local base of a G-RL ``state`` parameterization reads it)."""

    metadata = {"render_modes": []}
    action_manifolds = [Sphere3()]

    def __init__(
        self,
        reward: str = "dense",
        max_steps: int = 50,
        alpha_max: float = ALPHA_MAX,
        tol: float = SUCCESS_TOL,
        dense_scale: float = 1.0 / np.pi,
        goal_conditioned: bool = False,
    ) -> None:
        super().__init__()
        if reward not in ("dense", "sparse"):
            raise ValueError(f"RotationEnv: reward must be 'dense' or 'sparse', not {reward!r}")
        if not (isinstance(max_steps, (int, np.integer)) and 0 < max_steps <= 100_000):
            raise ValueError(f"RotationEnv: max_steps must be an integer in [1, 100000], not {max_steps!r}")
        if not (np.isfinite(alpha_max) and 0 < alpha_max <= np.pi):
            raise ValueError(f"RotationEnv: alpha_max must be in (0, π], not {alpha_max!r}")
        if not (np.isfinite(tol) and tol >= 0) or not (np.isfinite(dense_scale) and dense_scale > 0):
            raise ValueError("RotationEnv: tol must be ≥ 0 and dense_scale > 0")
        self.reward_type = reward
        self.horizon = int(max_steps)
        self.alpha_max = float(alpha_max)
        self.tol = float(tol)
        self.dense_scale = float(dense_scale)
        self.goal_conditioned = bool(goal_conditioned)
        box = gym.spaces.Box(-1.0, 1.0, (9,), dtype=np.float32)
        if self.goal_conditioned:
            self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        else:
            self.observation_space = gym.spaces.Box(-1.0, 1.0, (18,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float64)
        self._q = geo.IDENTITY_QUAT.copy()
        self._goal = geo.IDENTITY_QUAT.copy()
        self._t = 0

    @property
    def rotation(self) -> np.ndarray:
        """The current rotation ``q_t`` (w ≥ 0)."""
        return self._q.copy()

    @property
    def goal(self) -> np.ndarray:
        """The goal rotation ``q_g`` (w ≥ 0)."""
        return self._goal.copy()

    def reference(self) -> np.ndarray:
        return self._goal.copy()

    def set_state(self, rotation, goal=None) -> None:
        """Puts the env at ``rotation`` (and ``goal``), step count unchanged; for tests and
        scripted starts. ``ValueError`` for a non-unit quaternion."""
        for name, q in (("rotation", rotation), ("goal", goal)):
            if q is None:
                continue
            q = np.asarray(q, float).reshape(-1)
            if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
                raise ValueError(f"RotationEnv.set_state: {name} must be a unit quaternion (w, x, y, z), got {q!r}")
            q = q / np.linalg.norm(q)
            q = q if q[0] >= 0 else -q
            if name == "rotation":
                self._q = q
            else:
                self._goal = q

    def _obs(self):
        r = quat_to_matrix(self._q).reshape(-1).astype(np.float32)
        g = quat_to_matrix(self._goal).reshape(-1).astype(np.float32)
        if self.goal_conditioned:
            return {"observation": r.copy(), "achieved_goal": r, "desired_goal": g}
        return np.concatenate([r, g])

    def _reward(self, dist):
        if self.reward_type == "dense":
            return -np.asarray(dist, float) * self.dense_scale
        return np.where(np.asarray(dist) <= self.tol, 0.0, -1.0)

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The reward of flattened rotation matrices (row by row), as the step gives it: for
        SB3's ``HerReplayBuffer``, which relabels goals with achieved ones."""
        return self._reward(matrix_angle(achieved_goal, desired_goal)).astype(np.float32)

    def _info(self, dist: float) -> dict:
        return {"distance": dist, "success": bool(dist <= self.tol), "reference": self._goal.copy(), "state": [self._q.copy()]}

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self._q = random_quaternion(self.np_random)
        self._goal = random_quaternion(self.np_random)
        self._t = 0
        return self._obs(), self._info(float(rotation_angle(self._q, self._goal)))

    def step(self, action):
        q = np.asarray(action, dtype=float).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(f"RotationEnv: the action must be a unit quaternion (w, x, y, z), got {action!r}")
        self._q = geodesic_step(self._q, q / np.linalg.norm(q), self.alpha_max)
        self._t += 1
        dist = float(rotation_angle(self._q, self._goal))
        reward = float(self._reward(dist))
        return self._obs(), reward, False, self._t >= self.horizon, self._info(dist)


gym.register("grl/Rotation-v0", entry_point=RotationEnv)

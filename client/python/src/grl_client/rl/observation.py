"""Observations with manifold parts, flattened into tangent coordinates for the learner.

An env whose observation is a tuple with one part per manifold declares them in
``observation_manifolds``; the parts are mapped to coordinates at fixed bases
(``observation_bases``, the origins by default) with the server's geometry
(:mod:`grl_client.geometry`): S³ → ``log_P`` on P's hemisphere, SPD → whitened Mandel log,
Rⁿ as is. :class:`~grl_client.rl.remote.GrlActionWrapper` does it for its env;
:class:`ManifoldObservationWrapper` does it for a sub-env of a ``VecEnv``.
"""

from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np

from .. import geometry as geo
from ..spec import Euclidean, Sphere3, origin


class ObservationMapper:
    """Flattens an observation tuple of manifold parts into tangent coordinates at fixed bases
    (and back): S³ → 3 (``log_P`` on P's hemisphere), SPD(d) → d(d+1)/2 (whitened Mandel log),
    Rⁿ → n."""

    def __init__(self, manifolds: Sequence, bases: Sequence | None = None) -> None:
        self.manifolds = list(manifolds)
        self.bases = [origin(m) if b is None else np.asarray(b, float) for m, b in zip(self.manifolds, bases or [None] * len(self.manifolds))]
        self.dims = [m.intrinsic_dim for m in self.manifolds]
        self.space = gym.spaces.Box(-np.inf, np.inf, (sum(self.dims),), dtype=np.float32)

    def map(self, obs) -> np.ndarray:
        """The coordinates of an observation tuple (float32, one block per part)."""
        if len(obs) != len(self.manifolds):
            raise ValueError(f"an observation with {len(obs)} parts for {len(self.manifolds)} manifolds")
        out = []
        for m, b, part in zip(self.manifolds, self.bases, obs):
            if isinstance(m, Sphere3):
                out.append(geo.sphere_log_coords(b, part))
            elif isinstance(m, Euclidean):
                out.append(np.asarray(part, float).reshape(-1))
            else:
                out.append(geo.log_coords(m, b, part))
        return np.concatenate(out).astype(np.float32)

    def unmap(self, coords: np.ndarray) -> tuple:
        """The observation tuple of coordinates (the inverse of :meth:`map`, S³ up to sign)."""
        parts, k = [], 0
        coords = np.asarray(coords, float)
        for m, b, d in zip(self.manifolds, self.bases, self.dims):
            c = coords[k : k + d]
            k += d
            parts.append(c.copy() if isinstance(m, Euclidean) else geo.exp_coords(m, b, c))
        return tuple(parts)


class ManifoldObservationWrapper(gym.ObservationWrapper):
    """Maps an env's observation tuple (parts on ``env.unwrapped.observation_manifolds``) to
    tangent coordinates with :class:`ObservationMapper` (for sub-envs of a VecEnv)."""

    def __init__(self, env: gym.Env, bases=None) -> None:
        super().__init__(env)
        self.mapper = ObservationMapper(env.unwrapped.observation_manifolds, bases)
        self.observation_space = self.mapper.space

    def observation(self, observation):
        return self.mapper.map(observation)

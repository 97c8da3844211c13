"""The server's geometry on the client side — observation mapping, the Wahba envs' targets and
rewards — computed by the server's own Rust code (:mod:`grl_client.native`, crate
``grl-manifold``), so the client and the server cannot disagree on a convention.

Conventions (docs/geometry.md; the paper's eqs. (13)-(16)):

* Quaternions are scalar-first ``(w, x, y, z)``, Hamilton product. Coordinates at ``P`` use the
  orthonormal basis ``P⊗i, P⊗j, P⊗k``, so ``exp_P(c) = P ⊗ (cos‖c‖, sin‖c‖ ĉ)``.
* SPD(d), affine-invariant metric: coordinates at ``P`` are the Mandel vector of the whitened
  tangent ``P^{-1/2} V P^{-1/2}`` (``[S11, S22, S33, √2S23, √2S13, √2S12]`` for d = 3).
* Distances: antipodal-aware on S³ (q and −q are the same rotation), affine-invariant on SPD.

Every function takes one point (and coordinates ``(k,)``) or a batch ``(n, …)`` of them, as the
extension's :func:`grl_client.native.manifold` bindings do; bad points (a non-unit quaternion,
a matrix that is not SPD, a wrong shape) are ``ValueError`` s with the server's message. The
numpy formulas of the baselines (GPP, Cholesky, the in-process numpy mapping) are in
:mod:`grl_client.rl.numpy_backend`.
"""

from __future__ import annotations

import numpy as np

from . import native
from .spec import Manifold, Spd, Sphere3

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def exp_coords(m: Manifold, base, c) -> np.ndarray:
    """``Exp_base`` on ``m`` of the tangent vectors with coordinates ``c`` at ``base``."""
    return native.manifold(m).exp_coords(np.asarray(base, float), np.asarray(c, float))


def log_coords(m: Manifold, base, y) -> np.ndarray:
    """Coordinates at ``base`` of ``Log_base(y)`` on ``m``."""
    return native.manifold(m).log_coords(np.asarray(base, float), np.asarray(y, float))


def to_hemisphere(q, base) -> np.ndarray:
    """``q`` or ``−q`` (the same rotation), whichever has ``baseᵀq ≥ 0`` (row by row)."""
    q = np.asarray(q, float)
    if q.ndim == 1:
        return q if np.dot(q, base) >= 0 else -q
    return np.where((q @ np.asarray(base, float) >= 0)[:, None], q, -q)


def _unit(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def sphere_log_coords(base, q) -> np.ndarray:
    """Coordinates of ``log_P(q)`` with ``q`` normalised and flipped onto P's hemisphere first
    (``−q`` when ``Pᵀq < 0``: the same rotation, and never the antipode)."""
    return log_coords(Sphere3(), base, to_hemisphere(_unit(q), base))


def quat_distance(p, q):
    """The antipodal-aware geodesic distance of rotations, ``atan2(‖q − (pᵀq)p‖, |pᵀq|)`` for
    unit ``p``, ``q`` (half the rotation angle between them, in [0, π/2]; inputs normalised)."""
    p = _unit(p)
    return native.manifold(Sphere3()).dist(p, to_hemisphere(_unit(q), p))


def spd_distance(a, b):
    """The affine-invariant distance ``‖logm(A^{-1/2} B A^{-1/2})‖_F``."""
    a = np.asarray(a, float)
    return native.manifold(Spd(a.shape[0])).dist(a, np.asarray(b, float))


def is_spd(a, tol: float = 1e-9) -> bool:
    """Whether ``a`` is a finite, symmetric (to ``tol``, relative) positive-definite matrix."""
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        return False
    if np.max(np.abs(a - a.T)) > tol * max(1.0, np.max(np.abs(a))):
        return False
    return bool(np.linalg.eigvalsh(0.5 * (a + a.T))[0] > 0)

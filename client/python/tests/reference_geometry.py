"""Independent numpy formulas of the geometry conventions (docs/geometry.md) that the tests check
the server, the extension and :mod:`grl_client.geometry` (which computes through the
extension) against: the closed forms of :mod:`grl_client.rl.numpy_backend` (the package's numpy
mapping, independent of the Rust code) and, here, the logs, distances and quaternion algebra
the package no longer computes in numpy.

* S³: the antipodal-aware distance ``atan2(‖q − (pᵀq)p‖, |pᵀq|)``, the conjugate and the
  rotation matrix of a unit quaternion.
* SPD: ``log_P(X) = mandel(logm(P^{-1/2} X P^{-1/2}))``, ``d_AI(A, B) = ‖logm(A^{-1/2} B A^{-1/2})‖_F``.
"""

from __future__ import annotations

import numpy as np

from grl_client.geometry import IDENTITY_QUAT, is_spd, to_hemisphere
from grl_client.rl.numpy_backend import (
    cholesky_margin,
    cholesky_param,
    gpp,
    mandel_inv,
    mandel_pairs,
    qmul,
    sphere_exp_coords,
    spd_exp_coords,
    sym_fun,
)

__all__ = [
    "IDENTITY_QUAT",
    "cholesky_margin",
    "cholesky_param",
    "gpp",
    "is_spd",
    "mandel",
    "mandel_inv",
    "qconj",
    "qmul",
    "quat_distance",
    "quat_to_matrix",
    "sphere_exp_coords",
    "spd_distance",
    "spd_exp_coords",
    "spd_log_coords",
    "sym_fun",
    "to_hemisphere",
]


def qconj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_distance(p: np.ndarray, q: np.ndarray) -> float:
    """``atan2(‖q − (pᵀq)p‖, |pᵀq|)``."""
    p = np.asarray(p, float) / np.linalg.norm(p)
    q = np.asarray(q, float) / np.linalg.norm(q)
    c = float(np.dot(p, q))
    return float(np.arctan2(np.linalg.norm(q - c * p), abs(c)))


def mandel(s: np.ndarray) -> np.ndarray:
    """Mandel vector of a symmetric matrix (length d(d+1)/2)."""
    s = np.asarray(s, float)
    return np.concatenate([np.diag(s), [np.sqrt(2.0) * s[i, j] for i, j in mandel_pairs(s.shape[0])]])


def spd_log_coords(base: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``mandel(logm(P^{-1/2} X P^{-1/2}))``."""
    ri = sym_fun(base, lambda w: 1.0 / np.sqrt(w))
    return mandel(sym_fun(ri @ np.asarray(x, float) @ ri, np.log))


def spd_distance(a: np.ndarray, b: np.ndarray) -> float:
    """``‖logm(A^{-1/2} B A^{-1/2})‖_F``."""
    ri = sym_fun(a, lambda w: 1.0 / np.sqrt(w))
    m = ri @ np.asarray(b, float) @ ri
    return float(np.sqrt(np.sum(np.log(np.linalg.eigvalsh(0.5 * (m + m.T))) ** 2)))

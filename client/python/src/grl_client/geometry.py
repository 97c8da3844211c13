"""The server's geometry conventions in numpy, for the client side: observation mapping
(manifold parts of an observation to tangent coordinates), the Wahba envs' distances, and
the local baselines the overhead measurement compares against.

Conventions (README "Geometry conventions"; the paper's eqs. (13)-(16)):

* Quaternions are scalar-first ``(w, x, y, z)``, Hamilton product. Coordinates at ``P`` use the
  orthonormal basis ``P⊗i, P⊗j, P⊗k``, so ``exp_P(c) = P ⊗ (cos‖c‖, sin‖c‖ ĉ)`` and
  ``log_P(q) = θ û`` with ``P⁻¹ ⊗ q = (w, u)``, ``θ = atan2(‖u‖, w)``.
* SPD(d), affine-invariant metric: coordinates at ``P`` are the Mandel vector of the whitened
  tangent ``P^{-1/2} V P^{-1/2}``, i.e. ``log_P(X) = mandel(logm(P^{-1/2} X P^{-1/2}))`` and
  ``exp_P(c) = P^{1/2} expm(mandel⁻¹(c)) P^{1/2}``; every matrix function goes through a
  symmetric eigendecomposition. Mandel order: the ``d`` diagonal entries, then ``√2 S_ij`` by
  column descending, then row descending (``[S11, S22, S33, √2S23, √2S13, √2S12]`` for d = 3).
* Distances: ``d(p, q) = atan2(‖q − (pᵀq)p‖, |pᵀq|)`` on S³ (antipodal-aware: q and −q are the
  same rotation), ``d_AI(A, B) = ‖logm(A^{-1/2} B A^{-1/2})‖_F`` on SPD.
"""

from __future__ import annotations

import numpy as np

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# S^3


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of scalar-first quaternions (broadcasts over leading axes)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def qconj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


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


def sphere_exp_coords(base: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``exp_P(c) = P ⊗ (cos‖c‖, sin‖c‖ ĉ)`` for coordinates ``c`` (3,) at ``P``."""
    c = np.asarray(c, float)
    n = np.linalg.norm(c)
    if n < 1e-12:
        local = np.concatenate([[1.0 - 0.5 * n * n], c])
    else:
        local = np.concatenate([[np.cos(n)], np.sin(n) * c / n])
    out = qmul(base, local)
    return out / np.linalg.norm(out)


def sphere_log_coords(base: np.ndarray, q: np.ndarray, hemisphere: bool = True) -> np.ndarray:
    """Coordinates ``c`` (3,) of ``log_P(q)``; with ``hemisphere`` q is first flipped onto P's
    hemisphere (``−q`` when ``Pᵀq < 0``: the same rotation, and never the antipode)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q)
    if hemisphere and np.dot(base, q) < 0:
        q = -q
    local = qmul(qconj(base), q)
    u = local[1:]
    s = np.linalg.norm(u)
    if s < 1e-15:
        return u.copy()
    theta = np.arctan2(s, local[0])
    return theta * u / s


def quat_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Antipodal-aware geodesic distance ``atan2(‖q − (pᵀq)p‖, |pᵀq|)`` (half the rotation
    angle between them, in [0, π/2])."""
    p = np.asarray(p, float) / np.linalg.norm(p)
    q = np.asarray(q, float) / np.linalg.norm(q)
    c = float(np.dot(p, q))
    s = float(np.linalg.norm(q - c * p))
    return float(np.arctan2(s, abs(c)))


def to_hemisphere(q: np.ndarray, base: np.ndarray) -> np.ndarray:
    """``q`` or ``−q`` (the same rotation), whichever has ``baseᵀq ≥ 0``."""
    return q if np.dot(q, base) >= 0 else -q


def gpp(base: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The GPP baseline ``normalise(P + x)`` (``P`` when ``P + x`` is exactly 0), on P's
    hemisphere like the server's."""
    base = np.asarray(base, float)
    v = base + np.asarray(x, float)
    n = np.linalg.norm(v)
    return base.copy() if n == 0.0 else to_hemisphere(v / n, base)


# ---------------------------------------------------------------------------------------------
# SPD(d)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + a.T)


def sym_fun(a: np.ndarray, f) -> np.ndarray:
    """``f`` applied to a symmetric matrix through its eigendecomposition."""
    w, v = np.linalg.eigh(_sym(np.asarray(a, float)))
    return _sym((v * f(w)) @ v.T)


def mandel_pairs(d: int) -> list[tuple[int, int]]:
    """Off-diagonal (row, col) pairs in Mandel order: column descending, then row descending."""
    return [(i, j) for j in range(d - 1, 0, -1) for i in range(j - 1, -1, -1)]


def mandel(s: np.ndarray) -> np.ndarray:
    """Mandel vector of a symmetric matrix (length d(d+1)/2)."""
    s = np.asarray(s, float)
    d = s.shape[0]
    return np.concatenate([np.diag(s), [np.sqrt(2.0) * s[i, j] for i, j in mandel_pairs(d)]])


def mandel_inv(c: np.ndarray, d: int) -> np.ndarray:
    c = np.asarray(c, float)
    if c.shape != (d * (d + 1) // 2,):
        raise ValueError(f"a Mandel vector of SPD({d}) has {d * (d + 1) // 2} values, got shape {c.shape}")
    s = np.diag(c[:d])
    for k, (i, j) in enumerate(mandel_pairs(d)):
        s[i, j] = s[j, i] = c[d + k] / np.sqrt(2.0)
    return s


#: Unit roundoff of float64, ``u = 2⁻⁵³``.
_UNIT_ROUNDOFF = np.finfo(float).eps / 2


def cholesky_margin(d: int) -> float:
    """Twice Demmel's bound ``d·γ_{d+1}/(1 − γ_{d+1})``, ``γ_k = k·u/(1 − k·u)`` (Higham, *Accuracy
    and Stability of Numerical Algorithms*, 2nd ed., Thm 10.7), as ``grl_manifold::cholesky_margin``."""
    g = (d + 1) * _UNIT_ROUNDOFF / (1 - (d + 1) * _UNIT_ROUNDOFF)
    return 2 * d * g / (1 - g)


def certify_spd(a: np.ndarray) -> np.ndarray:
    """``a`` (positive definite in exact arithmetic, e.g. a Gram matrix) if it is positive
    definite as float64 numbers with the server's margin, else ``ValueError`` — the same rule as
    ``grl_manifold::certify_spd``: finite, a normal positive diagonal, and
    ``λ_min(D^{-1/2} A D^{-1/2}) > cholesky_margin(d)``, ``D = diag(A)``. Never clamps."""
    a = np.asarray(a, float)
    diag = np.diag(a)
    if not np.all(np.isfinite(a)) or np.any(diag < np.finfo(float).tiny):
        raise ValueError("SPD exp: result overflows (or underflows) floating point")
    s = 1.0 / np.sqrt(diag)
    h = a * np.outer(s, s)
    np.fill_diagonal(h, 1.0)
    lmin = float(np.linalg.eigvalsh(h)[0])
    margin = cholesky_margin(a.shape[0])
    if not lmin > margin:
        raise ValueError(
            "SPD exp: the result is too ill-conditioned to be a positive-definite f64 matrix "
            f"(smallest eigenvalue of its unit-diagonal scaling {lmin:e}, needed > {margin:e})"
        )
    return a


def spd_exp_coords(base: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``exp_P(c) = P^{1/2} expm(mandel⁻¹(c)) P^{1/2}``, computed as the server does: the Gram
    matrix ``B Bᵀ`` with ``B = P^{1/2} U e^{Λ/2}`` (``mandel⁻¹(c) = U Λ Uᵀ``), certified positive
    definite (:func:`certify_spd`; ``ValueError`` when it cannot be)."""
    base = np.asarray(base, float)
    r = sym_fun(base, np.sqrt)
    w, u = np.linalg.eigh(mandel_inv(c, base.shape[0]))
    # Overflow and underflow are what certify_spd reports; numpy need not warn about them.
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        b = (r @ u) * np.exp(0.5 * w)
        a = _sym(b @ b.T)
    return certify_spd(a)


def spd_log_coords(base: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``mandel(logm(P^{-1/2} X P^{-1/2}))``."""
    ri = sym_fun(base, lambda w: 1.0 / np.sqrt(w))
    return mandel(sym_fun(ri @ np.asarray(x, float) @ ri, np.log))


def spd_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Affine-invariant distance ``‖logm(A^{-1/2} B A^{-1/2})‖_F``."""
    ri = sym_fun(a, lambda w: 1.0 / np.sqrt(w))
    w = np.linalg.eigvalsh(_sym(ri @ np.asarray(b, float) @ ri))
    return float(np.sqrt(np.sum(np.log(w) ** 2)))


def is_spd(a: np.ndarray, tol: float = 1e-9) -> bool:
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        return False
    if np.max(np.abs(a - a.T)) > tol * max(1.0, np.max(np.abs(a))):
        return False
    return bool(np.linalg.eigvalsh(_sym(a))[0] > 0)


def upper_triangle(u: np.ndarray) -> np.ndarray:
    """The upper triangle of a matrix, row by row (the Cholesky parameterization's order)."""
    d = u.shape[0]
    return np.concatenate([u[i, i:] for i in range(d)])


def from_upper_triangle(v: np.ndarray, d: int) -> np.ndarray:
    u = np.zeros((d, d))
    k = 0
    for i in range(d):
        u[i, i:] = v[k : k + d - i]
        k += d - i
    return u


def cholesky_param(base: np.ndarray, x: np.ndarray, floor: float = 1e-6) -> np.ndarray:
    """The Cholesky baseline ``(U_P + X)ᵀ(U_P + X) + floor·I`` with ``P = U_Pᵀ U_P``."""
    base = np.asarray(base, float)
    d = base.shape[0]
    u = np.linalg.cholesky(base).T + from_upper_triangle(np.asarray(x, float), d)
    return _sym(u.T @ u) + floor * np.eye(d)

"""The mapping in numpy: :class:`~grl_client.rl.local.LocalMapWrapper`'s ``backend="numpy"``,
the in-process baseline of the overhead measurement (``examples/overhead.py``: GPP's plain
normalisation inside the env, ``gpp-local``, and the same G-RL map in numpy, ``grl-local``).
These are the only numpy copies of the mapping; everything else goes through the server's Rust
code (:mod:`grl_client.native`, :mod:`grl_client.geometry`), and the tests check the two
against each other and against the server.

* ``gpp``: ``normalise(P + x)`` on P's hemisphere (``P`` when ``P + x`` is exactly 0); ``bpp``:
  the same for ``x = a/‖a‖ − P``.
* ``grl`` with a fixed base: on S³ ``exp_P(c) = P ⊗ (cos‖c‖, sin‖c‖ ĉ)`` on P's hemisphere;
  on SPD ``exp_P(c) = P^{1/2} expm(mandel⁻¹(c)) P^{1/2}`` computed as the server does (the Gram
  matrix ``B Bᵀ``), certified positive definite with the server's margin.
* ``cholesky``: ``(U_P + X)ᵀ(U_P + X) + floor·I`` with ``P = U_Pᵀ U_P``.
* ``passthrough``: ``x``. (No ``mandel``, no moving local bases: use the native backend.)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..geometry import to_hemisphere
from ..spec import Component, Sphere3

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


def mandel_inv(c: np.ndarray, d: int) -> np.ndarray:
    """The symmetric matrix of a Mandel vector (the diagonal, then ``√2 S_ij`` in
    :func:`mandel_pairs` order)."""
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


def from_upper_triangle(v: np.ndarray, d: int) -> np.ndarray:
    """The upper-triangular matrix of its entries row by row (the Cholesky parameterization's
    order)."""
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


# ---------------------------------------------------------------------------------------------
# The backend


def check(comps: Sequence[Component]) -> None:
    """``ValueError`` for a component this backend does not map."""
    for c in comps:
        if c.parameterization == "mandel":
            raise ValueError("LocalMapWrapper's numpy backend does not implement 'mandel'")


def map_action(comps: Sequence[Component], values: np.ndarray) -> list[np.ndarray]:
    """The manifold action (one value per component) of one env's learner ``values`` (``bpp``
    already turned into gpp values)."""
    out, k = [], 0
    for c in comps:
        d = c.learner_dim
        x, k = values[k : k + d], k + d
        p = c.base_value()
        if c.parameterization == "gpp":
            out.append(gpp(p, x))
        elif c.parameterization == "grl":
            out.append(to_hemisphere(sphere_exp_coords(p, x), p) if isinstance(c.manifold, Sphere3) else spd_exp_coords(p, x))
        elif c.parameterization == "cholesky":
            out.append(cholesky_param(p, x, c.floor or 1e-6))
        else:
            out.append(x.copy())
    return out

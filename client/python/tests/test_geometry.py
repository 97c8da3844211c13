"""The numpy SPD exp (:mod:`grl_client.rl.numpy_backend`, the ``LocalMapWrapper`` numpy
backend's G-RL map) near the limit of
float64: computed as the server does (the Gram matrix ``B Bᵀ``) and certified positive definite
with the server's margin, so it refuses what the server refuses instead of returning an
indefinite matrix; checked against the direct formula ``P^{1/2} expm(W) P^{1/2}`` and numpy's
Cholesky."""

from __future__ import annotations

import numpy as np
import pytest

from grl_client import envs

import reference_geometry as geo


def _rotation(rng, d):
    q, r = np.linalg.qr(rng.standard_normal((d, d)))
    return q * np.sign(np.diag(r))


def _spread_coords(rng, d, spread):
    """Mandel coordinates of ``Q diag(λ) Qᵀ``, λ evenly over [−spread, spread]."""
    q = _rotation(rng, d)
    return geo.mandel((q * np.linspace(-spread, spread, d)) @ q.T)


def test_moderate_tangents_equal_the_direct_formula():
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = envs.random_spd(rng, 3)
        c = rng.uniform(-2, 2, 6)
        r = geo.sym_fun(p, np.sqrt)
        direct = r @ geo.sym_fun(geo.mandel_inv(c, 3), np.exp) @ r
        np.testing.assert_allclose(geo.spd_exp_coords(p, c), direct, rtol=1e-12, atol=1e-13 * np.abs(direct).max())


def test_ill_conditioned_results_are_positive_definite_or_refused():
    rng = np.random.default_rng(4)
    ok, refused = 0, 0
    for d in (2, 3, 6):
        for spread in (5.0, 10.0, 15.0, 20.0, 25.0, 30.0):
            for _ in range(10):
                p = envs.random_spd(rng, d)
                try:
                    a = geo.spd_exp_coords(p, _spread_coords(rng, d, spread))
                except ValueError as e:
                    assert "ill-conditioned" in str(e)
                    refused += 1
                    continue
                np.linalg.cholesky(a)  # raises LinAlgError if not positive definite
                ok += spread >= 15
    assert ok > 10 and refused > 10, (ok, refused)


def test_scale_is_not_conditioning_and_overflow_is_refused():
    a = geo.spd_exp_coords(np.eye(3), np.array([600.0, -600.0, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(np.diag(a), np.exp([600.0, -600.0, 0.0]), rtol=1e-13)
    with pytest.raises(ValueError, match="overflows"):
        geo.spd_exp_coords(np.eye(2), np.array([800.0, 0.0, 0.0]))
    # Twice Demmel's bound d·γ_{d+1}/(1 − γ_{d+1}) ≈ 24u for d = 3, as the server's.
    assert geo.cholesky_margin(3) == pytest.approx(24 * np.finfo(float).eps / 2, rel=1e-12)

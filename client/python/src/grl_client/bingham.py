"""The Bingham distribution on S³ and its use as a Stable-Baselines3 policy distribution (the
BPP baseline of the paper, after James & Abbeel, "Bingham Policy Parameterization for 3D
Rotations in Reinforcement Learning", 2022).

Density (with respect to the surface measure of S³, total area 2π²)::

    p(x | M, Z) = exp(xᵀ M Z Mᵀ x) / c(Z),   M ∈ O(4),  Z = diag(z₁, z₂, z₃, z₄),  z ≤ 0,

antipodally symmetric (p(x) = p(−x), as q and −q are the same rotation); ``M e₁`` is the mode
when z₁ = 0 ≥ z₂ ≥ z₃ ≥ z₄.

**Normalising constant.** With x uniform on S³, ``t = x₁² + x₂²`` is U(0, 1) and the angles of
(x₁, x₂) and (x₃, x₄) are independent and uniform, so averaging over both angles
(``(1/2π)∫ exp(a cos²α + b sin²α) dα = e^{(a+b)/2} I₀((a−b)/2)``) gives the exact 1-D integral::

    c(Z) = 2π² ∫₀¹ exp(t z₁ + (1−t) z₃) · I₀ₑ(t (z₁−z₂)/2) · I₀ₑ((1−t)(z₃−z₄)/2) dt

for z₁ ≥ z₂ ≥ z₃ ≥ z₄ (the exponentially scaled Bessel function ``I₀ₑ(x) = e^{−|x|} I₀(x)``
absorbs the growth). After shifting by z₁ the integrand is ``e^{−s(z₁−z₃)}`` times smooth
factors in ``s = 1 − t``; it is integrated with composite Gauss–Legendre on geometrically graded
panels in s (accurate to ~1e-12 relative for concentrations up to 1e4) in log space, so it is
differentiable in torch. Tests check it against Monte Carlo over S³ and a 3-D quadrature.

**Moments and entropy.** ``E[(m_kᵀx)²] = ∂ log c / ∂z_k`` (they sum to 1) and the entropy is
``H = log c(Z) − Σ_k z_k ∂ log c/∂z_k``; the derivatives are taken in closed form on the same
quadrature nodes (with ``I₁ₑ``), so the entropy's gradient is one backward pass, and a
:class:`Bingham` evaluates the quadrature once for ``log_prob`` and ``entropy``.

**Sampling** is exact: rejection from an angular central Gaussian envelope (Kent, Ganeiber &
Mardia 2013, "A new method to simulate the Bingham and related distributions"). With
``A = −(Z − z₁I) ≥ 0`` (eigenvalues λ_k) and b the root in [1, 4] of ``Σ_k 1/(b + 2λ_k) = 1``,
propose ``x = y/‖y‖``, ``y ~ N(0, Ω⁻¹)``, ``Ω = I + 2A/b``, and accept with probability
``exp(−xᵀAx) (xᵀΩx)² / M(b)``, ``M(b) = e^{−(4−b)/2} (4/b)²``.

**Gradients.** PPO needs only ``log_prob`` and ``entropy`` (exact, differentiable). SAC needs
reparameterised actions: an accepted proposal is ``x = h(ε, Z) = D ε / ‖D ε‖`` with
``D = Ω^{-1/2}``; ``rsample`` returns ``M h(ε, Z)`` with gradients through M and Z (b held
fixed) — the pathwise part of the rejection-sampling reparameterisation gradient of Naesseth et
al. (2017), without its score-function correction term.

**Policy head.** 11 values per state: two quaternions p, r (offsets from the identity, so a
zero head gives M = I) define ``M = [p ⊗ e_k ⊗ r̄]_k`` ∈ SO(4) (every rotation of R⁴ is such a
left-right product), and three values a give ordered concentrations
``z₁ = 0, z_{k+1} = z_k − softplus(a_k) − min_step``, clipped at −max_concentration.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

LOG_SURFACE_S3 = math.log(2.0 * math.pi**2)
N_PARAMS = 11


def _panel_nodes(dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes s and weights of composite Gauss–Legendre (16 nodes a panel) on the panels
    [0, 1e-6], [1e-6, 1e-5], ..., [0.1, 1] of s = 1 − t."""
    x, w = np.polynomial.legendre.leggauss(16)
    edges = [0.0] + [10.0**k for k in range(-6, 1)]
    nodes, weights = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        nodes.append(0.5 * (b - a) * x + 0.5 * (b + a))
        weights.append(0.5 * (b - a) * w)
    return torch.tensor(np.concatenate(nodes), dtype=dtype), torch.tensor(np.concatenate(weights), dtype=dtype)


_NODES: dict[torch.dtype, tuple[torch.Tensor, torch.Tensor]] = {}


def _nodes(dtype, device):
    if dtype not in _NODES:
        _NODES[dtype] = _panel_nodes(dtype)
    s, w = _NODES[dtype]
    return s.to(device), w.to(device)


class _Quadrature:
    """The quadrature of ``log c(Z)`` for a batch of concentrations, kept so that the second
    moments reuse its terms: sorted ``z`` (and the permutation), the nodes and the normalised
    log-weights ``ℓ_j = log w_j + log f_j − logsumexp`` of the integrand."""

    def __init__(self, z: torch.Tensor) -> None:
        zs, self.order = torch.sort(z, dim=-1, descending=True)
        z1, z2, z3, z4 = zs.unbind(-1)
        self.s, w = _nodes(z.dtype, z.device)
        self.t = 1.0 - self.s
        self.d12 = (z1 - z2).unsqueeze(-1)
        self.d34 = (z3 - z4).unsqueeze(-1)
        # log integrand after factoring e^{z1}: -s (z1 - z3) + log i0e(t (z1 - z2)/2) + log i0e(s (z3 - z4)/2)
        self.a12 = self.t * self.d12 / 2
        self.a34 = self.s * self.d34 / 2
        self.i12, self.i34 = torch.special.i0e(self.a12), torch.special.i0e(self.a34)
        log_terms = -self.s * (z1 - z3).unsqueeze(-1) + torch.log(self.i12) + torch.log(self.i34) + torch.log(w)
        lse = torch.logsumexp(log_terms, dim=-1, keepdim=True)
        self.log_c = LOG_SURFACE_S3 + z1 + lse.squeeze(-1)
        self._log_weights = log_terms - lse

    def moments(self) -> torch.Tensor:
        """``E[x_k²] = ∂ log c/∂z_k`` in the order of ``z``, differentiated analytically: with
        the quadrature weights ``π_j`` (softmax of the log terms) and
        ``g(x) = d log I₀ₑ(x)/dx = I₁ₑ(x)/I₀ₑ(x) − 1`` (x ≥ 0),
        ``A = −Σπ s``, ``B = Σπ (t/2) g(t d₁₂/2)``, ``C = Σπ (s/2) g(s d₃₄/2)`` give
        ``(1 + A + B, −B, −A + C, −C)`` for the sorted ``z`` (they sum to 1). One pass, so
        the entropy needs no double backward."""
        pi = torch.exp(self._log_weights)
        g12 = torch.special.i1e(self.a12) / self.i12 - 1.0
        g34 = torch.special.i1e(self.a34) / self.i34 - 1.0
        a = -(pi * self.s).sum(-1)
        b = (pi * (self.t / 2) * g12).sum(-1)
        c = (pi * (self.s / 2) * g34).sum(-1)
        sorted_m = torch.stack([1.0 + a + b, -b, -a + c, -c], dim=-1)
        return torch.empty_like(sorted_m).scatter(-1, self.order, sorted_m)


def log_normalizer(z: torch.Tensor) -> torch.Tensor:
    """``log c(Z)`` for concentrations ``z`` (..., 4) in any order (any real values; the
    density is ``exp(Σ z_k x_k²)/c``), differentiable."""
    return _Quadrature(z).log_c


def second_moments(z: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """``E[x_k²] = ∂ log c/∂z_k`` in the canonical frame (sums to 1); differentiable in ``z``
    (``create_graph`` is accepted for compatibility: the moments are computed in closed form
    from the quadrature, see :meth:`_Quadrature.moments`)."""
    del create_graph
    return _Quadrature(z).moments()


def entropy(z: torch.Tensor) -> torch.Tensor:
    """Differential entropy ``log c − Σ z_k ∂ log c/∂z_k`` (w.r.t. the surface measure)."""
    q = _Quadrature(z)
    return q.log_c - (z * q.moments()).sum(-1)


# p ⊗ v = L(p) v and v ⊗ r = R(r) v with L(p)[i, j] = sign · p[index] (one gather and one
# product instead of sixteen stacked entries).
_LEFT_INDEX = [[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]]
_LEFT_SIGN = [[1, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]]
_RIGHT_SIGN = [[1, -1, -1, -1], [1, 1, 1, -1], [1, -1, 1, 1], [1, 1, -1, 1]]
_SIGN_CACHE: dict = {}


def _signed_gather(q: torch.Tensor, sign_table) -> torch.Tensor:
    key = (id(sign_table), q.dtype, q.device)
    if key not in _SIGN_CACHE:
        _SIGN_CACHE[key] = (
            torch.tensor(_LEFT_INDEX, device=q.device).reshape(-1),
            torch.tensor(sign_table, dtype=q.dtype, device=q.device),
        )
    index, sign = _SIGN_CACHE[key]
    return q[..., index].reshape(*q.shape[:-1], 4, 4) * sign


def quat_left(p: torch.Tensor) -> torch.Tensor:
    """Matrix of ``v ↦ p ⊗ v`` (scalar-first Hamilton product), (..., 4, 4)."""
    return _signed_gather(p, _LEFT_SIGN)


def quat_right(r: torch.Tensor) -> torch.Tensor:
    """Matrix of ``v ↦ v ⊗ r``, (..., 4, 4)."""
    return _signed_gather(r, _RIGHT_SIGN)


def params_to_mz(params: torch.Tensor, min_step: float = 1e-3, max_concentration: float = 1e4) -> tuple[torch.Tensor, torch.Tensor]:
    """Policy-head values (..., 11) → (M (..., 4, 4) orthonormal, z (..., 4) with
    0 = z₁ ≥ z₂ ≥ z₃ ≥ z₄ ≥ −max_concentration)."""
    if params.shape[-1] != N_PARAMS:
        raise ValueError(f"a Bingham head has {N_PARAMS} values per state, got {params.shape[-1]}")
    key = ("e1", params.dtype, params.device)
    if key not in _SIGN_CACHE:
        _SIGN_CACHE[key] = (
            torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=params.dtype, device=params.device),
            torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=params.dtype, device=params.device),
        )
    e1, conj = _SIGN_CACHE[key]
    p = F.normalize(params[..., 0:4] + e1, dim=-1)
    r = F.normalize(params[..., 4:8] + e1, dim=-1)
    r_conj = r * conj
    m = quat_left(p) @ quat_right(r_conj)
    steps = F.softplus(params[..., 8:11]) + min_step
    z_rest = -torch.cumsum(steps, dim=-1).clamp(max=max_concentration)
    z = torch.cat([torch.zeros_like(z_rest[..., :1]), z_rest], dim=-1)
    return m, z


def _solve_b(lam: np.ndarray, tol: float = 1e-14, max_iters: int = 50) -> np.ndarray:
    """The root b ∈ [1, 4] of ``f(b) = Σ_k 1/(b + 2λ_k) − 1 = 0`` (λ ≥ 0 with min 0), for a
    batch (n, 4) in numpy. f is convex and decreasing with f(1) ≥ 0, so Newton's method from
    b = 1 increases monotonically to the root (quadratically near it); it stops when no step
    exceeds ``tol`` (about 8 iterations). A single row (a policy acting in one env) is solved
    with Python floats, which cost far less per operation than numpy calls on tiny arrays."""
    if lam.shape[0] == 1:
        row = [float(v) for v in lam[0]]
        x = 1.0
        for _ in range(max_iters):
            r = [1.0 / (x + 2.0 * v) for v in row]
            step = (sum(r) - 1.0) / sum(v * v for v in r)
            x = min(x + step, 4.0)
            if not abs(step) > tol:
                break
        return np.array([x])
    b = np.ones(lam.shape[:-1])
    for _ in range(max_iters):
        r = 1.0 / (b[..., None] + 2.0 * lam)
        step = (r.sum(-1) - 1.0) / (r * r).sum(-1)
        b = np.minimum(b + step, 4.0)
        if not np.any(np.abs(step) > tol):
            break
    return b


def sample_canonical_eps(z: torch.Tensor, generator: torch.Generator | None = None, proposals: int = 8, max_rounds: int = 1000) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact samples of the canonical Bingham ``exp(Σ z_k x_k²)`` by ACG rejection (Kent et
    al. 2013). Returns the accepted Gaussian draws ε (..., 4) (no gradient) and b (...), so that
    ``x = Dε/‖Dε‖`` with ``D = (1 + 2λ/b)^{-1/2}``, ``λ = max(z) − z``.

    The draws come from torch's generator (``generator`` or the global one, so SB3's seeding
    applies); the envelope and the acceptance test run in numpy, vectorised over the batch and
    the ``proposals`` per row (tiny arrays, where numpy's per-call cost is far below torch's)."""
    zd = z.detach()
    shape = zd.shape[:-1]
    zn = zd.reshape(-1, 4).to("cpu", torch.float64).numpy()
    lam = zn.max(-1, keepdims=True) - zn
    n = lam.shape[0]
    b = _solve_b(lam)
    omega = 1.0 + 2.0 * lam / b[:, None]
    d = 1.0 / np.sqrt(omega)
    log_m = -(4.0 - b) / 2.0 + 2.0 * np.log(4.0 / b)
    eps = np.zeros((n, 4))
    todo = np.arange(n)
    with torch.no_grad():
        for _ in range(max_rounds):
            if todo.size == 0:
                break
            k = todo.size
            e = torch.randn(k, proposals, 4, dtype=zd.dtype, device=zd.device, generator=generator).to("cpu", torch.float64).numpy()
            u = torch.rand(k, proposals, dtype=zd.dtype, device=zd.device, generator=generator).to("cpu", torch.float64).numpy()
            y = e * d[todo, None, :]
            x2 = y * y
            x2 /= x2.sum(-1, keepdims=True)  # x = y/‖y‖, squared
            xax = (x2 * lam[todo, None, :]).sum(-1)
            xox = (x2 * omega[todo, None, :]).sum(-1)
            ok = np.log(u) < -xax + 2.0 * np.log(xox) - log_m[todo, None]
            any_ok = ok.any(-1)
            first = ok.argmax(-1)
            rows = np.nonzero(any_ok)[0]
            eps[todo[rows]] = e[rows, first[rows]]
            todo = todo[~any_ok]
        else:  # pragma: no cover - acceptance is >= ~0.5 per proposal
            raise RuntimeError("Bingham rejection sampling did not finish")
    eps_t = torch.from_numpy(eps).to(device=zd.device, dtype=zd.dtype)
    b_t = torch.from_numpy(b).to(device=zd.device, dtype=zd.dtype)
    return eps_t.reshape(*shape, 4), b_t.reshape(shape)


def canonical_from_eps(z: torch.Tensor, eps: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``x = Dε/‖Dε‖``, differentiable in z (b fixed)."""
    lam = z.max(-1, keepdim=True).values - z
    y = eps * (1.0 + 2.0 * lam / b.unsqueeze(-1)).rsqrt()
    return y / y.norm(dim=-1, keepdim=True)


class Bingham:
    """A batch of Bingham distributions on S³ with orientation ``m`` (..., 4, 4) (columns m_k)
    and concentrations ``z`` (..., 4)."""

    def __init__(self, m: torch.Tensor, z: torch.Tensor) -> None:
        self.m = m
        self.z = z
        self._quadrature: _Quadrature | None = None

    def _q(self) -> _Quadrature:
        if self._quadrature is None:
            self._quadrature = _Quadrature(self.z)
        return self._quadrature

    @property
    def log_c(self) -> torch.Tensor:
        return self._q().log_c

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """``Σ_k z_k (m_kᵀx)² − log c(Z)`` (x is normalised first)."""
        x = x / x.norm(dim=-1, keepdim=True)
        proj = (self.m * x.unsqueeze(-1)).sum(-2)  # m_kᵀ x for each column k
        return (self.z * proj * proj).sum(-1) - self.log_c

    def entropy(self) -> torch.Tensor:
        """``log c − Σ z_k E[x_k²]``, from the quadrature ``log_prob`` already evaluated."""
        q = self._q()
        return q.log_c - (self.z * q.moments()).sum(-1)

    def mode(self) -> torch.Tensor:
        """The column of M with the largest concentration (``m₁`` for ordered z)."""
        idx = self.z.argmax(-1)
        return torch.gather(self.m, -1, idx[..., None, None].expand(*self.m.shape[:-1], 1)).squeeze(-1)

    def rsample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps, b = sample_canonical_eps(self.z, generator)
        x = canonical_from_eps(self.z, eps, b)
        return (self.m @ x.unsqueeze(-1)).squeeze(-1)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        with torch.no_grad():
            return self.rsample(generator)


# ---------------------------------------------------------------------------------------------
# Stable-Baselines3


from stable_baselines3.common.distributions import Distribution  # noqa: E402
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402
from stable_baselines3.sac.policies import Actor, SACPolicy  # noqa: E402


class BinghamDistribution(Distribution):
    """The Bingham distribution behind SB3's ``Distribution`` interface; actions are unit
    quaternions (4 values), the head has :data:`N_PARAMS` outputs (see the module docs)."""

    def __init__(self, max_concentration: float = 1e4) -> None:
        super().__init__()
        self.max_concentration = max_concentration
        self.distribution: Bingham | None = None

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:
        return nn.Linear(latent_dim, N_PARAMS)

    def proba_distribution(self, params: torch.Tensor) -> "BinghamDistribution":
        m, z = params_to_mz(params, max_concentration=self.max_concentration)
        self.distribution = Bingham(m, z)
        return self

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        return self.distribution.log_prob(actions.to(self.distribution.z.dtype))

    def entropy(self) -> torch.Tensor:
        return self.distribution.entropy()

    def sample(self) -> torch.Tensor:
        return self.distribution.rsample()

    def mode(self) -> torch.Tensor:
        return self.distribution.mode()

    def actions_from_params(self, params: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


def _check_quat_space(action_space) -> None:
    shape = getattr(action_space, "shape", None)
    if shape != (4,):
        raise ValueError(f"a Bingham policy acts on quaternions: the action space must be Box(-1, 1, (4,)), got {action_space}")


class BinghamActorCriticPolicy(ActorCriticPolicy):
    """PPO/A2C policy whose action distribution is :class:`BinghamDistribution`."""

    def __init__(self, observation_space, action_space, lr_schedule, *args: Any, max_concentration: float = 1e4, **kwargs: Any) -> None:
        _check_quat_space(action_space)
        self._max_concentration = max_concentration
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)  # builds a Gaussian head first; replaced here
        self.action_dist = BinghamDistribution(self._max_concentration)
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)
        if self.ortho_init:
            self.action_net.apply(lambda m: self.init_weights(m, gain=0.01))
        del self.log_std
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor) -> Distribution:
        return self.action_dist.proba_distribution(self.action_net(latent_pi))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["max_concentration"] = self._max_concentration
        return data


class BinghamActor(Actor):
    """SAC actor with a Bingham head; ``action_log_prob`` uses reparameterised samples (see the
    module docs)."""

    def __init__(self, *args: Any, max_concentration: float = 1e4, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.use_sde:
            raise ValueError("gSDE is not supported by the Bingham actor")
        _check_quat_space(self.action_space)
        self.max_concentration = max_concentration
        last = self.net_arch[-1] if len(self.net_arch) > 0 else self.features_dim
        self.action_dist = BinghamDistribution(max_concentration)
        self.mu = self.action_dist.proba_distribution_net(last)
        self.log_std = None

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["max_concentration"] = self.max_concentration
        return data

    def _head(self, obs) -> torch.Tensor:
        features = self.extract_features(obs, self.features_extractor)
        return self.mu(self.latent_pi(features))

    def forward(self, obs, deterministic: bool = False) -> torch.Tensor:
        return self.action_dist.actions_from_params(self._head(obs), deterministic=deterministic)

    def action_log_prob(self, obs) -> tuple[torch.Tensor, torch.Tensor]:
        return self.action_dist.log_prob_from_params(self._head(obs))


class BinghamSACPolicy(SACPolicy):
    """SAC policy with :class:`BinghamActor` (use ``target_entropy=-3`` for the 3-dimensional
    S³)."""

    def __init__(self, observation_space, action_space, lr_schedule, *args: Any, max_concentration: float = 1e4, **kwargs: Any) -> None:
        _check_quat_space(action_space)
        self._max_concentration = max_concentration
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def make_actor(self, features_extractor=None) -> BinghamActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return BinghamActor(**actor_kwargs, max_concentration=self._max_concentration).to(self.device)

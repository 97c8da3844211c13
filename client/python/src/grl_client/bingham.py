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
``H = log c(Z) − Σ_k z_k ∂ log c/∂z_k``.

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


def log_normalizer(z: torch.Tensor) -> torch.Tensor:
    """``log c(Z)`` for concentrations ``z`` (..., 4) in any order (any real values; the
    density is ``exp(Σ z_k x_k²)/c``), differentiable."""
    zs, _ = torch.sort(z, dim=-1, descending=True)
    z1, z2, z3, z4 = zs.unbind(-1)
    s, w = _nodes(z.dtype, z.device)
    t = 1.0 - s
    # log integrand after factoring e^{z1}: -s (z1 - z3) + log i0e(t (z1 - z2)/2) + log i0e(s (z3 - z4)/2)
    d13 = (z1 - z3).unsqueeze(-1)
    d12 = (z1 - z2).unsqueeze(-1)
    d34 = (z3 - z4).unsqueeze(-1)
    log_f = -s * d13 + torch.log(torch.special.i0e(t * d12 / 2)) + torch.log(torch.special.i0e(s * d34 / 2))
    return LOG_SURFACE_S3 + z1 + torch.logsumexp(log_f + torch.log(w), dim=-1)


def second_moments(z: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """``E[x_k²] = ∂ log c/∂z_k`` in the canonical frame (sums to 1)."""
    with torch.enable_grad():
        zz = z if z.requires_grad else z.detach().requires_grad_(True)
        lc = log_normalizer(zz)
        (g,) = torch.autograd.grad(lc.sum(), zz, create_graph=create_graph or z.requires_grad)
    return g


def entropy(z: torch.Tensor) -> torch.Tensor:
    """Differential entropy ``log c − Σ z_k ∂ log c/∂z_k`` (w.r.t. the surface measure)."""
    return log_normalizer(z) - (z * second_moments(z, create_graph=z.requires_grad)).sum(-1)


def quat_left(p: torch.Tensor) -> torch.Tensor:
    """Matrix of ``v ↦ p ⊗ v`` (scalar-first Hamilton product), (..., 4, 4)."""
    w, x, y, z = p.unbind(-1)
    return torch.stack(
        [
            torch.stack([w, -x, -y, -z], -1),
            torch.stack([x, w, -z, y], -1),
            torch.stack([y, z, w, -x], -1),
            torch.stack([z, -y, x, w], -1),
        ],
        -2,
    )


def quat_right(r: torch.Tensor) -> torch.Tensor:
    """Matrix of ``v ↦ v ⊗ r``, (..., 4, 4)."""
    w, x, y, z = r.unbind(-1)
    return torch.stack(
        [
            torch.stack([w, -x, -y, -z], -1),
            torch.stack([x, w, z, -y], -1),
            torch.stack([y, -z, w, x], -1),
            torch.stack([z, y, -x, w], -1),
        ],
        -2,
    )


def params_to_mz(params: torch.Tensor, min_step: float = 1e-3, max_concentration: float = 1e4) -> tuple[torch.Tensor, torch.Tensor]:
    """Policy-head values (..., 11) → (M (..., 4, 4) orthonormal, z (..., 4) with
    0 = z₁ ≥ z₂ ≥ z₃ ≥ z₄ ≥ −max_concentration)."""
    if params.shape[-1] != N_PARAMS:
        raise ValueError(f"a Bingham head has {N_PARAMS} values per state, got {params.shape[-1]}")
    e1 = torch.zeros(4, dtype=params.dtype, device=params.device)
    e1[0] = 1.0
    p = F.normalize(params[..., 0:4] + e1, dim=-1)
    r = F.normalize(params[..., 4:8] + e1, dim=-1)
    r_conj = r * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=params.dtype, device=params.device)
    m = quat_left(p) @ quat_right(r_conj)
    steps = F.softplus(params[..., 8:11]) + min_step
    z_rest = -torch.cumsum(steps, dim=-1).clamp(max=max_concentration)
    z = torch.cat([torch.zeros_like(z_rest[..., :1]), z_rest], dim=-1)
    return m, z


def _solve_b(lam: torch.Tensor, iters: int = 12) -> torch.Tensor:
    """The root b ∈ [1, 4] of ``f(b) = Σ_k 1/(b + 2λ_k) − 1 = 0`` (λ ≥ 0 with min 0). f is
    convex and decreasing with f(1) ≥ 0, so Newton's method from b = 1 increases monotonically
    to the root (quadratically near it)."""
    b = torch.ones(lam.shape[:-1], dtype=lam.dtype, device=lam.device)
    for _ in range(iters):
        r = 1.0 / (b.unsqueeze(-1) + 2.0 * lam)
        b = (b + ((r.sum(-1) - 1.0) / (r * r).sum(-1))).clamp(max=4.0)
    return b


def sample_canonical_eps(z: torch.Tensor, generator: torch.Generator | None = None, proposals: int = 8, max_rounds: int = 1000) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact samples of the canonical Bingham ``exp(Σ z_k x_k²)`` by ACG rejection (Kent et
    al. 2013). Returns the accepted Gaussian draws ε (..., 4) (no gradient) and b (...), so that
    ``x = Dε/‖Dε‖`` with ``D = (1 + 2λ/b)^{-1/2}``, ``λ = max(z) − z``."""
    with torch.no_grad():
        zd = z.detach()
        shape = zd.shape[:-1]
        lam = (zd.max(-1, keepdim=True).values - zd).reshape(-1, 4)
        n = lam.shape[0]
        b = _solve_b(lam)
        omega = 1.0 + 2.0 * lam / b.unsqueeze(-1)
        d = omega.rsqrt()
        log_m = -(4.0 - b) / 2.0 + 2.0 * torch.log(4.0 / b)
        eps = torch.zeros(n, 4, dtype=zd.dtype, device=zd.device)
        todo = torch.arange(n, device=zd.device)
        for _ in range(max_rounds):
            if todo.numel() == 0:
                break
            k = todo.numel()
            e = torch.randn(k, proposals, 4, dtype=zd.dtype, device=zd.device, generator=generator)
            y = e * d[todo].unsqueeze(1)
            x = y / y.norm(dim=-1, keepdim=True)
            xax = (x * x * lam[todo].unsqueeze(1)).sum(-1)
            xox = (x * x * omega[todo].unsqueeze(1)).sum(-1)
            log_ratio = -xax + 2.0 * torch.log(xox) - log_m[todo].unsqueeze(1)
            u = torch.rand(k, proposals, dtype=zd.dtype, device=zd.device, generator=generator)
            ok = torch.log(u) < log_ratio
            any_ok = ok.any(-1)
            first = torch.argmax(ok.to(torch.int8), dim=-1)
            rows = torch.nonzero(any_ok).squeeze(-1)
            eps[todo[rows]] = e[rows, first[rows]]
            todo = todo[~any_ok]
        else:  # pragma: no cover - acceptance is >= ~0.5 per proposal
            raise RuntimeError("Bingham rejection sampling did not finish")
    return eps.reshape(*shape, 4), b.reshape(shape)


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
        self._log_c: torch.Tensor | None = None

    @property
    def log_c(self) -> torch.Tensor:
        if self._log_c is None:
            self._log_c = log_normalizer(self.z)
        return self._log_c

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """``Σ_k z_k (m_kᵀx)² − log c(Z)`` (x is normalised first)."""
        x = x / x.norm(dim=-1, keepdim=True)
        proj = (self.m * x.unsqueeze(-1)).sum(-2)  # m_kᵀ x for each column k
        return (self.z * proj * proj).sum(-1) - self.log_c

    def entropy(self) -> torch.Tensor:
        return entropy(self.z)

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

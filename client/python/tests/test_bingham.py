"""The Bingham distribution (BPP): normalising constant against Monte Carlo and a 3-D
quadrature, exact sampling against density moments, antipodal symmetry, entropy, gradients,
and the SB3 policies for SAC and PPO."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate

from grl_client import bingham as B

Z_CASES = [
    [0.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, -2.0, -3.0],
    [0.0, -5.0, -20.0, -50.0],
    [-3.0, 0.0, -1.0, -100.0],  # unordered
    [0.0, -0.5, -0.5, -80.0],  # ties
]


def uniform_s3(n: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((n, 4))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("z", Z_CASES)
def test_density_integrates_to_one_monte_carlo(z):
    """∫ p dS = 2π² E_uniform[p(x)] = 1 within 4 Monte-Carlo standard errors."""
    x = uniform_s3(400_000, seed=1)
    m = torch.linalg.qr(torch.tensor(np.random.default_rng(2).standard_normal((4, 4))))[0]
    dist = B.Bingham(m, torch.tensor(z, dtype=torch.float64))
    p = torch.exp(dist.log_prob(torch.tensor(x))).numpy()
    vals = 2 * math.pi**2 * p
    se = vals.std() / math.sqrt(len(vals))
    assert abs(vals.mean() - 1.0) < 4 * se + 1e-12, (vals.mean(), se)


def test_normaliser_against_a_3d_quadrature():
    """Hopf-like coordinates x = (cos a cos b, cos a sin b, sin a cos c, sin a sin c),
    dS = sin a cos a da db dc, integrated with scipy's tplquad (independent of the 1-D form)."""
    for z in ([0.0, -1.0, -2.0, -3.0], [0.0, -4.0, -9.0, -15.0]):
        z1, z2, z3, z4 = z

        def f(c, b, a):
            ca, sa = math.cos(a), math.sin(a)
            e = z1 * (ca * math.cos(b)) ** 2 + z2 * (ca * math.sin(b)) ** 2 + z3 * (sa * math.cos(c)) ** 2 + z4 * (sa * math.sin(c)) ** 2
            return math.exp(e) * sa * ca

        val, err = integrate.tplquad(f, 0, math.pi / 2, 0, 2 * math.pi, 0, 2 * math.pi, epsabs=1e-11, epsrel=1e-10)
        got = math.exp(B.log_normalizer(torch.tensor(z, dtype=torch.float64)).item())
        assert got == pytest.approx(val, rel=1e-8)


def test_normaliser_invariants():
    z = torch.tensor([[0.0, -3.0, -7.0, -40.0]], dtype=torch.float64)
    # c(Z + a I) = e^a c(Z); permutation invariance; uniform case = area 2π²
    assert B.log_normalizer(z + 2.5).item() == pytest.approx(B.log_normalizer(z).item() + 2.5, abs=1e-12)
    assert B.log_normalizer(z[:, [2, 0, 3, 1]]).item() == pytest.approx(B.log_normalizer(z).item(), abs=1e-12)
    assert B.log_normalizer(torch.zeros(4, dtype=torch.float64)).item() == pytest.approx(math.log(2 * math.pi**2), abs=1e-14)
    # very concentrated: Laplace approximation c ≈ 2 · π^{3/2} / sqrt(|z2 z3 z4|) (two antipodal lumps)
    zc = torch.tensor([0.0, -2000.0, -3000.0, -5000.0], dtype=torch.float64)
    laplace = math.log(2 * math.pi**1.5 / math.sqrt(2000 * 3000 * 5000))
    assert B.log_normalizer(zc).item() == pytest.approx(laplace, abs=2e-3)
    # second moments sum to 1
    np.testing.assert_allclose(B.second_moments(z).sum(-1).numpy(), 1.0, atol=1e-12)


@pytest.mark.parametrize("z", [[0.0, -1.0, -2.0, -3.0], [0.0, -5.0, -20.0, -50.0], [0.0, -200.0, -300.0, -1000.0]])
def test_samples_match_the_density_moments(z):
    """E[x xᵀ] of exact samples vs. the density's own (importance-weighted uniform integral for
    mild z, ∂ log c/∂z for concentrated z); 4th moment E[(m₁ᵀx)⁴] vs. the uniform integral."""
    n = 200_000
    g = torch.Generator().manual_seed(3)
    m = torch.linalg.qr(torch.tensor(np.random.default_rng(4).standard_normal((4, 4))))[0]
    zt = torch.tensor(z, dtype=torch.float64)
    dist = B.Bingham(m.expand(n, 4, 4), zt.expand(n, 4))
    s = dist.sample(g)
    np.testing.assert_allclose(s.norm(dim=-1).numpy(), 1.0, atol=1e-12)
    canon = (s @ m).numpy()  # m_kᵀ x
    emp2 = (canon**2).mean(0)
    want2 = B.second_moments(zt).numpy()
    se2 = (canon**2).std(0) / math.sqrt(n)
    assert np.all(np.abs(emp2 - want2) < 5 * se2 + 1e-6), (emp2, want2)
    if min(z) > -60:
        x = uniform_s3(1_000_000, seed=5)
        w = np.exp((x**2) @ np.array(z))
        want4 = (w * x[:, 0] ** 4).sum() / w.sum()
        emp4 = (canon[:, 0] ** 4).mean()
        assert emp4 == pytest.approx(want4, abs=5 * (canon[:, 0] ** 4).std() / math.sqrt(n) + 2e-3)


def test_log_prob_is_antipodally_symmetric_and_rotates_with_m():
    params = torch.randn(64, B.N_PARAMS, dtype=torch.float64)
    m, z = B.params_to_mz(params)
    np.testing.assert_allclose((m.transpose(-1, -2) @ m).numpy(), np.broadcast_to(np.eye(4), (64, 4, 4)), atol=1e-12)
    assert torch.all(z[:, 0] == 0) and torch.all(z[:, :-1] >= z[:, 1:])
    d = B.Bingham(m, z)
    x = torch.tensor(uniform_s3(64, 9))
    torch.testing.assert_close(d.log_prob(x), d.log_prob(-x), atol=1e-12, rtol=0)
    # the mode is the first column, and the density is highest there
    mode = d.mode()
    torch.testing.assert_close(mode, m[..., 0])
    assert torch.all(d.log_prob(mode) >= d.log_prob(x))


def test_closed_form_moments_equal_the_autograd_derivative():
    """The second moments (closed form on the quadrature nodes) against autograd's
    ∂ log c/∂z of the same quadrature for distinct z (ordered, unordered, concentrated); at
    ties, where autograd takes a one-sided derivative of the sorted form (I₀ₑ'(0) with
    sign(0) = 0) but c(Z) is smooth, against symmetry: tied concentrations have equal moments,
    and z = c·(1, 1, 1, 1) is uniform (1/4 each)."""
    distinct = [[0.0, -1.0, -2.0, -3.0], [0.0, -5.0, -20.0, -50.0], [-3.0, 0.0, -1.0, -100.0], [0.0, -300.0, -2000.0, -9000.0]]
    z = torch.tensor(distinct, dtype=torch.float64, requires_grad=True)
    (want,) = torch.autograd.grad(B.log_normalizer(z).sum(), z)
    got = B.second_moments(z.detach())
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    ties = B.second_moments(torch.tensor([[0.0, 0.0, 0.0, 0.0], [-7.0, -7.0, -7.0, -7.0], [0.0, -0.5, -0.5, -80.0]], dtype=torch.float64))
    np.testing.assert_allclose(ties[:2].numpy(), 0.25, atol=1e-12)
    assert ties[2, 1].item() == pytest.approx(ties[2, 2].item(), abs=1e-9)  # the quadrature's accuracy
    np.testing.assert_allclose(ties.sum(-1).numpy(), 1.0, atol=1e-12)
    # and against finite differences of log c (smooth across the tie)
    h = 1e-5
    for k in range(4):
        e = torch.zeros(4, dtype=torch.float64)
        e[k] = h
        zt = torch.tensor([0.0, -0.5, -0.5, -80.0], dtype=torch.float64)
        fd = (B.log_normalizer(zt + e) - B.log_normalizer(zt - e)).item() / (2 * h)
        assert ties[2, k].item() == pytest.approx(fd, abs=1e-8)


def test_envelope_parameter_is_the_root():
    """b solves Σ 1/(b + 2λ_k) = 1 in [1, 4], the same for one row (Python floats) as in a batch."""
    rng = np.random.default_rng(0)
    lam = np.concatenate([np.zeros((200, 1)), np.sort(rng.exponential(rng.choice([0.01, 1.0, 100.0], (200, 1)), (200, 3)), 1)], 1)
    b = B._solve_b(lam)
    assert np.all((b >= 1.0) & (b <= 4.0))
    np.testing.assert_allclose((1.0 / (b[:, None] + 2.0 * lam)).sum(-1), 1.0, atol=1e-13)
    np.testing.assert_allclose(np.concatenate([B._solve_b(lam[i : i + 1]) for i in range(len(lam))]), b, atol=1e-14)
    assert B._solve_b(np.zeros((1, 4)))[0] == pytest.approx(4.0)


def test_entropy_against_monte_carlo():
    z = torch.tensor([0.0, -4.0, -10.0, -30.0], dtype=torch.float64)
    n = 200_000
    dist = B.Bingham(torch.eye(4, dtype=torch.float64).expand(n, 4, 4), z.expand(n, 4))
    s = dist.sample(torch.Generator().manual_seed(8))
    lp = dist.log_prob(s)
    mc = -lp.mean().item()
    assert B.entropy(z).item() == pytest.approx(mc, abs=4 * lp.std().item() / math.sqrt(n))
    assert B.entropy(torch.zeros(4, dtype=torch.float64)).item() == pytest.approx(math.log(2 * math.pi**2))


def test_gradients_match_finite_differences():
    params = torch.randn(3, B.N_PARAMS, dtype=torch.float64, requires_grad=True)
    x = torch.tensor(uniform_s3(3, 11))
    assert torch.autograd.gradcheck(lambda p: B.Bingham(*B.params_to_mz(p)).log_prob(x), (params,))
    assert torch.autograd.gradcheck(lambda p: B.Bingham(*B.params_to_mz(p)).entropy(), (params,))
    z = torch.tensor([[0.0, -2.0, -6.0, -12.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(B.log_normalizer, (z,))


def test_rsample_is_differentiable_and_keeps_the_distribution():
    params = torch.randn(256, B.N_PARAMS, requires_grad=True)
    m, z = B.params_to_mz(params)
    a = B.Bingham(m, z).rsample()
    (a @ torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert params.grad is not None and torch.all(torch.isfinite(params.grad))
    assert params.grad[:, :8].abs().sum() > 0 and params.grad[:, 8:].abs().sum() > 0  # through M and Z


def _quat_env():
    from grl_client import envs, rl

    return rl.LocalMapWrapper(envs.WahbaQuatEnv(n_vectors=3), "bpp")


def test_ppo_policy_gradients_flow():
    from stable_baselines3 import PPO

    model = PPO(B.BinghamActorCriticPolicy, _quat_env(), n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    pol = model.policy
    assert isinstance(pol.action_dist, B.BinghamDistribution)
    assert not hasattr(pol, "log_std")
    obs = torch.randn(16, 18)
    actions, values, log_prob = pol(obs)
    np.testing.assert_allclose(actions.norm(dim=-1).detach().numpy(), 1.0, atol=1e-5)
    v, lp, ent = pol.evaluate_actions(obs, actions)
    torch.testing.assert_close(lp, log_prob)
    (-(lp.mean()) - 0.01 * ent.mean() + v.mean()).backward()
    head = pol.action_net.weight.grad
    assert head is not None and head.abs().sum() > 0 and torch.all(torch.isfinite(head))
    assert all(p.grad is not None for p in pol.mlp_extractor.policy_net.parameters())
    # the optimizer holds the Bingham head
    opt_params = {id(p) for grp in pol.optimizer.param_groups for p in grp["params"]}
    assert id(pol.action_net.weight) in opt_params
    model.learn(128)  # runs end to end


def test_sac_policy_gradients_flow():
    from stable_baselines3 import SAC

    model = SAC(B.BinghamSACPolicy, _quat_env(), learning_starts=32, batch_size=32, seed=0, target_entropy=-3.0, device="cpu")
    actor = model.actor
    assert isinstance(actor, B.BinghamActor)
    obs = torch.randn(16, 18)
    a, lp = actor.action_log_prob(obs)
    np.testing.assert_allclose(a.norm(dim=-1).detach().numpy(), 1.0, atol=1e-5)
    q = model.critic(obs, a)[0]
    (0.1 * lp - q).mean().backward()
    g = actor.mu.weight.grad
    assert g is not None and torch.all(torch.isfinite(g))
    assert g[:8].abs().sum() > 0 and g[8:].abs().sum() > 0  # orientation and concentration rows
    det = actor(obs, deterministic=True)
    m, _ = B.params_to_mz(actor._head(obs))
    torch.testing.assert_close(det, m[..., 0])
    model.learn(96)

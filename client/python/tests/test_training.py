"""A short SB3 training run per algorithm through the real server (gRPC): SAC and PPO with the
``grl`` wrapper on Wahba-quat improve the mean reward of the deterministic policy over its
start. One seed, a few thousand steps; the targets lie within 0.3 rad of a fixed rotation
(``spread``) and there are 3 observed vectors, a variant small enough to learn in that budget
(the full problem is run by ``examples/sb3_wahba.py``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grl_client import envs, rl

CENTER = [0.5, 0.5, 0.5, 0.5]  # a 120° rotation about (1, 1, 1)


def make_env(client):
    return rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3, spread=0.3, center=CENTER), client, "grl")


def mean_reward(model, env, episodes=100, seed=1234) -> float:
    rewards = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        action, _ = model.predict(obs, deterministic=True)
        obs_next, r, term, trunc, _ = env.step(action)
        rewards.append(r)
        obs, _ = env.reset()
    return float(np.mean(rewards))


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_grl_training_improves_wahba_quat(grpc_client, algo):
    from stable_baselines3 import PPO, SAC

    torch.manual_seed(0)
    env, ev = make_env(grpc_client), make_env(grpc_client)
    if algo == "sac":
        model = SAC("MlpPolicy", env, seed=0, learning_starts=100, batch_size=64, learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]), device="cpu")
        steps = 2000
    else:
        model = PPO("MlpPolicy", env, seed=0, n_steps=256, batch_size=64, n_epochs=10, learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]), device="cpu")
        steps = 4096
    before = mean_reward(model, ev)
    model.learn(steps)
    after = mean_reward(model, ev)
    env.close()
    ev.close()
    assert after > before + 0.1, (before, after)
    assert grpc_client.get_session(env.session_id).status.evaluations == steps  # every episode reported

"""The server-mapped wrapper family: every action goes through the server's G-RL mapping, one
round trip per (vector) step.

:class:`GrlActionWrapper` (one env) exposes a ``Box`` of the session's learner dimension (3 for
S³ with ``grl``, 6 for SPD(3), 4 for S³ with ``gpp``, plus the Rⁿ parts), sends each action to
an ``external`` session as ``tangent_action`` and passes the returned manifold action to the
env (also as ``info["manifold_action"]``). :class:`GrlVecEnvWrapper` does the same for an SB3
``VecEnv`` with one ``ActBatch`` per vector step. Finished episodes' returns reach the server
(per-step rewards and the return) so that it records and dashboards SB3 training, as
:mod:`grl_client.rl.returns` describes (``report``, ``on_lost``).

Observations with manifold parts (``observation_manifolds``) are mapped to tangent coordinates
(:mod:`grl_client.rl.observation`).
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from ..client import Client, act_request
from ..spec import from_point
from .common import (
    WrapperConfig,
    env_action,
    env_label,
    env_manifolds,
    env_reference,
    learner_values,
    reference_points,
    reset_reference,
    state_points,
    state_values,
)
from .observation import ObservationMapper
from .returns import Returns


class _Reporting:
    """What the server-mapped wrappers say of their returns (``self._returns``)."""

    _returns: Returns

    @property
    def lost(self) -> dict:
        """What ``on_lost="skip"`` skipped so far: ``returns_unknown``, ``returns_lost``,
        ``episodes_restarted``."""
        return dict(self._returns.lost)

    def flush(self) -> None:
        """Waits until every finished episode is reported; re-raises a failed report."""
        self._returns.flush()

    def _close_returns(self, close_wrapped) -> None:
        """Flushes the returns and stops their thread, then closes the wrapped env(s)."""
        try:
            self._returns.close()
        finally:
            close_wrapped()


class GrlActionWrapper(_Reporting, gym.Wrapper):
    """One env behind the server's mapping (see the module docs).

    ``client``: a connected :class:`~grl_client.client.Client`; the other arguments are the
    fields of :class:`~grl_client.rl.common.WrapperConfig` (``parameterization``, ``bases``,
    ``action_bound``, ``session_name``, ``seed``, ``report``, ``report_max_delay``,
    ``session_id``, ``observation_bases``, ``on_lost``), kept in :attr:`config`.
    :attr:`lost` counts what ``on_lost="skip"`` skipped."""

    def __init__(
        self,
        env: gym.Env,
        client: Client,
        parameterization: str | Sequence[str] = "grl",
        bases=None,
        action_bound: float | None = None,
        session_name: str = "",
        seed: int = 0,
        report: str = "batched",
        report_max_delay: float = 1.0,
        session_id: str | None = None,
        observation_bases=None,
        on_lost: str = "raise",
        local: str | Sequence[str] = "fixed",
        local_map: str | Sequence[str] = "transport",
    ) -> None:
        super().__init__(env)
        self.config = WrapperConfig(
            parameterization=parameterization, bases=bases, action_bound=action_bound, session_id=session_id,
            session_name=session_name, seed=seed, report=report, report_max_delay=report_max_delay,
            on_lost=on_lost, observation_bases=observation_bases, local=local, local_map=local_map,
        )
        cfg = self.config
        self.components, self.bpp = cfg.components(env_manifolds(env))
        self.client = client
        self.session_id = cfg.session(client, self.components, f"sb3 {env_label(env)}", getattr(env.unwrapped, "horizon", 0) or 0)
        self._returns = Returns(client, cfg.report, cfg.report_max_delay, cfg.on_lost)
        self.action_space = cfg.action_space(self.components, self.bpp)
        obs_manifolds = getattr(env.unwrapped, "observation_manifolds", None)
        self.obs_mapper = ObservationMapper(obs_manifolds, cfg.observation_bases) if obs_manifolds else None
        if self.obs_mapper is not None:
            self.observation_space = self.obs_mapper.space
        self._episode_id = ""
        self._step = 0
        self._rewards: list[float] = []
        self._reference = None
        self._state = None
        self.last_response = None

    def _obs(self, obs):
        return self.obs_mapper.map(obs) if self.obs_mapper is not None else obs

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._episode_id, self._step, self._rewards = "", 0, []
        self._reference = env_reference(self.env, info)
        self._state = state_values(self.components, info)
        return self._obs(obs), info

    def learner_values(self, action) -> np.ndarray:
        """The values sent as ``tangent_action`` for a policy action."""
        return learner_values(self.components, self.bpp, action)

    def step(self, action):
        req = act_request(
            self.session_id,
            self._episode_id,
            self._step,
            tangent_action=self.learner_values(action),
            state=state_points(self.components, self._state),
            reference=reference_points(self.components, self._reference),
        )
        resp = self._returns.act(req)
        self.last_response = resp
        if self._episode_id and resp.episode_id != self._episode_id:  # the server lost the episode
            self._step, self._rewards = 0, []
        self._episode_id = resp.episode_id
        values = env_action([from_point(p) for p in resp.action])
        obs, reward, terminated, truncated, info = self.env.step(values)
        info = dict(info)
        info["manifold_action"] = values
        self._rewards.append(float(reward))
        self._step += 1
        if terminated or truncated:
            self._returns.finished(self.session_id, self._episode_id, self._rewards)
            self._episode_id, self._rewards = "", []
        else:
            self._reference = env_reference(self.env, info)
            self._state = state_values(self.components, info)
        return self._obs(obs), reward, terminated, truncated, info

    def close(self) -> None:
        self._close_returns(super().close)


class GrlVecEnvWrapper(_Reporting, VecEnvWrapper):
    """An SB3 ``VecEnv`` behind the server's mapping: one ``ActBatch`` round trip per vector
    step (one item per sub-env, all in one external session, carrying the returns of the
    episodes the previous step finished), then the sub-envs step with the manifold actions.
    Same arguments as :class:`GrlActionWrapper`; references come from the sub-envs'
    ``info["reference"]`` (reset infos after an auto-reset). For observations with
    manifold parts, wrap each sub-env in
    :class:`~grl_client.rl.observation.ManifoldObservationWrapper` first."""

    def __init__(
        self,
        venv: VecEnv,
        client: Client,
        parameterization: str | Sequence[str] = "grl",
        bases=None,
        action_bound: float | None = None,
        session_name: str = "",
        seed: int = 0,
        report: str = "batched",
        report_max_delay: float = 1.0,
        session_id: str | None = None,
        on_lost: str = "raise",
        local: str | Sequence[str] = "fixed",
        local_map: str | Sequence[str] = "transport",
    ) -> None:
        self.config = WrapperConfig(
            parameterization=parameterization, bases=bases, action_bound=action_bound, session_id=session_id,
            session_name=session_name, seed=seed, report=report, report_max_delay=report_max_delay, on_lost=on_lost,
            local=local, local_map=local_map,
        )
        cfg = self.config
        comps, bpp = cfg.components(venv.get_attr("action_manifolds", [0])[0])
        super().__init__(venv, action_space=cfg.action_space(comps, bpp))
        self.components, self.bpp = comps, bpp
        self.client = client
        self.session_id = cfg.session(client, comps, f"sb3 vec x{venv.num_envs}")
        self._returns = Returns(client, cfg.report, cfg.report_max_delay, cfg.on_lost)
        n = venv.num_envs
        self._episode_ids = [""] * n
        self._steps = [0] * n
        self._rewards: list[list[float]] = [[] for _ in range(n)]
        self._refs: list[Any] = [None] * n
        self._states: list[Any] = [None] * n
        self._last_manifold_actions: list = []

    def _reset_state(self, i: int):
        infos = getattr(self.venv, "reset_infos", None)
        return state_values(self.components, infos[i] if infos and i < len(infos) else None, f"sub-env {i}")

    def reset(self):
        obs = self.venv.reset()
        n = self.num_envs
        self._episode_ids, self._steps, self._rewards = [""] * n, [0] * n, [[] for _ in range(n)]
        self._refs = [reset_reference(self.venv, i) for i in range(n)]
        self._states = [self._reset_state(i) for i in range(n)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        acts = np.asarray(actions, float).reshape(self.num_envs, -1)
        reqs = [
            act_request(
                self.session_id, self._episode_ids[i], self._steps[i],
                tangent_action=learner_values(self.components, self.bpp, acts[i]),
                state=state_points(self.components, self._states[i]),
                reference=reference_points(self.components, self._refs[i]),
            )
            for i in range(self.num_envs)
        ]
        manifold_actions = []
        for i, resp in enumerate(self._returns.steps(reqs)):
            if self._episode_ids[i] and resp.episode_id != self._episode_ids[i]:  # the server lost it
                self._steps[i], self._rewards[i] = 0, []
            self._episode_ids[i] = resp.episode_id
            manifold_actions.append(env_action([from_point(p) for p in resp.action]))
        self._last_manifold_actions = manifold_actions
        if all(isinstance(a, np.ndarray) for a in manifold_actions):
            self.venv.step_async(np.stack(manifold_actions))
        else:
            self.venv.step_async(manifold_actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for i in range(self.num_envs):
            infos[i]["manifold_action"] = self._last_manifold_actions[i]
            self._rewards[i].append(float(rewards[i]))
            self._steps[i] += 1
            if dones[i]:
                self._returns.finished(self.session_id, self._episode_ids[i], self._rewards[i])
                self._episode_ids[i], self._steps[i], self._rewards[i] = "", 0, []
                self._refs[i] = reset_reference(self.venv, i)
                self._states[i] = self._reset_state(i)
            else:
                self._refs[i] = infos[i].get("reference")
                self._states[i] = state_values(self.components, infos[i], f"sub-env {i}")
        return obs, rewards, dones, infos

    def close(self) -> None:
        self._close_returns(self.venv.close)

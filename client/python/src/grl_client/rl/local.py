"""The in-process wrapper family: the same mapping as the server's, computed in this process
without a round trip.

:class:`LocalMapWrapper` maps one env's actions, :class:`LocalVecMapWrapper` a whole SB3
``VecEnv``'s with one batched call of the server's Rust code (:mod:`grl_client.native`).
Without a server (``record=None``, the default) they are the "mapping inside the env" of the
overhead measurement; with ``record="async"`` they map with a server session's configuration
and stream every step to the server in the background (:mod:`grl_client.recorder`), which
records it as if it had been an ``Act``:

* the wrapper works on an ``external`` session (``session_id``, or one it creates from
  ``parameterization`` and ``bases`` as :class:`~grl_client.rl.remote.GrlActionWrapper` does)
  and maps with the configuration the server holds for it (``GetSession``: bases,
  parameterization, local bases — the server stays authoritative); a session whose action space
  differs from the wrapper's is refused with ``ValueError``;
* each step (learner values, manifold action, reference) is mapped and encoded as a
  ``StepRecord`` in one native call, and with each finished episode (rewards, return) handed to
  an :class:`~grl_client.recorder.AsyncRecorder` (``recorder_options`` are its keywords); the
  step never waits for the network, only for room in the recorder's bounded buffer;
* once the server says the session is gone, the next ``step`` raises
  :class:`~grl_client.recorder.SessionClosed`; ``close()`` flushes, keeps the
  :class:`~grl_client.recorder.DeliveryReport` in ``delivery_report`` and raises
  :class:`~grl_client.recorder.UndeliveredError` when anything could not be delivered
  (``close(raise_on_loss=False)`` logs it instead). Episodes are named ``<sender_id>-<n>``.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from .. import native
from ..client import Client
from ..recorder import AsyncRecorder, UndeliveredError
from . import numpy_backend
from .common import (
    WrapperConfig,
    env_action,
    env_label,
    env_manifolds,
    env_reference,
    learner_values,
    needs_state,
    reference_values,
    reset_reference,
    state_values,
)


class _Recording:
    """``record="async"``: the external session, the native mapper built from the configuration
    the server holds for it, and the recorder that streams its steps; ``flush`` / ``close`` of
    the wrappers that record (``self.recorder``, ``self.delivery_report``)."""

    recorder: AsyncRecorder | None
    delivery_report: Any

    def _start_recording(self, client: Client | None, cfg: WrapperConfig, manifolds: Sequence, what: str, horizon: int, n_envs: int):
        """``(session_id, mapper)`` for ``record="async"`` (the session of
        :meth:`WrapperConfig.session`), and :attr:`recorder` set."""
        if client is None:
            raise ValueError("record='async' needs a client")
        if not native.AVAILABLE:
            raise ValueError("record='async' maps with the session's configuration through the native backend, which is not built")
        session_id = cfg.session(client, self.components, what, horizon)
        held = client.get_session(session_id)
        if list(held.spec.action_space) != [c.to_proto() for c in self.components]:
            raise ValueError(f"session '{session_id}' has another action space than this wrapper's {cfg.parameterization} over {manifolds}")
        if not held.spec.learner.HasField("external"):
            raise ValueError(f"session '{session_id}' has a server-side learner; record='async' needs an external session")
        self.recorder = AsyncRecorder(client, session_id, [c.manifold for c in self.components], **cfg.recorder_options)
        return session_id, native.Mapper(list(held.spec.action_space), n_envs)

    def flush(self, timeout: float | None = None) -> bool:
        """Waits until every step so far is delivered or given up on (``False`` on timeout)."""
        return True if self.recorder is None else self.recorder.flush(timeout)

    def _close_recording(self, close_wrapped, raise_on_loss: bool) -> None:
        """Flushes and keeps the delivery report, closes the wrapped env, and raises
        :class:`~grl_client.recorder.UndeliveredError` when anything was not delivered."""
        try:
            if self.recorder is not None and self.delivery_report is None:
                self.delivery_report = self.recorder.close(raise_on_loss=False)
        finally:
            close_wrapped()
        if raise_on_loss and self.delivery_report is not None and not self.delivery_report.complete:
            raise UndeliveredError(self.delivery_report)


class LocalMapWrapper(_Recording, gym.Wrapper):
    """One env behind the mapping computed in this process (see the module docs).

    ``backend="native"``: the server's own Rust code (:mod:`grl_client.native`), bit-identical
    to the server's ``Act`` for every parameterization. ``"numpy"``: the formulas of
    :mod:`grl_client.rl.numpy_backend` (no ``mandel``), equal to the native mapping to rounding
    (tested). ``"auto"`` (default): native when the extension is built. ``record="async"``
    (needs ``client`` and the native backend): recorded on the server. The other arguments are
    the fields of :class:`~grl_client.rl.common.WrapperConfig`, kept in :attr:`config`."""

    def __init__(
        self,
        env: gym.Env,
        parameterization: str | Sequence[str] = "gpp",
        bases=None,
        action_bound: float | None = None,
        backend: str = "auto",
        *,
        client: Client | None = None,
        record: str | None = None,
        session_id: str | None = None,
        session_name: str = "",
        seed: int = 0,
        recorder_options: dict | None = None,
        local: str | Sequence[str] = "fixed",
        local_map: str | Sequence[str] = "transport",
    ) -> None:
        super().__init__(env)
        self.config = WrapperConfig(
            parameterization=parameterization, bases=bases, action_bound=action_bound, session_id=session_id,
            session_name=session_name, seed=seed, backend=backend, record=record, recorder_options=recorder_options,
            local=local, local_map=local_map,
        )
        cfg = self.config
        manifolds = env_manifolds(env)
        self.components, self.bpp = cfg.components(manifolds)
        self.backend = ("native" if native.AVAILABLE else "numpy") if cfg.backend == "auto" else cfg.backend
        self.recorder = None
        self.session_id = session_id
        self.delivery_report = None
        if cfg.record == "async":
            if self.backend != "native":
                raise ValueError("record='async' maps with the session's configuration through the native backend")
            horizon = getattr(env.unwrapped, "horizon", 0) or 0
            self.session_id, self._mapper = self._start_recording(client, cfg, manifolds, f"local {env_label(env)}", horizon, 1)
        elif self.backend == "native":
            self._mapper = native.Mapper(self.components)
        else:
            if needs_state(self.components):
                raise ValueError("a 'state' local base is mapped by the native backend only")
            numpy_backend.check(self.components)
            self._mapper = None
        self.action_space = cfg.action_space(self.components, self.bpp)
        self._episodes = 0
        self._episode_id = ""
        self._step = 0
        self._rewards: list[float] = []
        self._reference = None
        self._state = None

    def reset(self, **kwargs):
        if self._mapper is not None:
            self._mapper.reset()
        obs, info = self.env.reset(**kwargs)
        self._state = state_values(self.components, info)
        if self.recorder is not None:
            self._episodes += 1
            self._episode_id = f"{self.recorder.sender_id}-{self._episodes}"
            self._step, self._rewards = 0, []
            self._reference = env_reference(self.env, info)
        return obs, info

    def learner_values(self, action) -> np.ndarray:
        """The values the mapping takes for a policy action (those recorded as ``tangent_action``)."""
        return learner_values(self.components, self.bpp, action)

    def map(self, action) -> list[np.ndarray]:
        """The manifold action (one value per component) of a policy action."""
        x = self.learner_values(action)
        if self._mapper is None:
            return numpy_backend.map_action(self.components, x)
        return self._mapper.map(x, state=self._state)

    def step(self, action):
        rec = self.recorder
        if rec is None:
            values = self.map(action)
        else:  # mapped and encoded in one native call
            rec.check()
            if not self._episode_id:
                raise RuntimeError("call reset() before step()")
            x = self.learner_values(action)
            values, record = self._mapper.map_record(x, self._episode_id, self._step, reference_values(self.components, self._reference), state=self._state)
            rec.step_encoded(record)
        obs, reward, terminated, truncated, info = self.env.step(env_action(values))
        info = dict(info)
        info["manifold_action"] = env_action(values)
        if not (terminated or truncated):
            self._state = state_values(self.components, info)
        if rec is not None:
            self._rewards.append(float(reward))
            self._step += 1
            if terminated or truncated:
                rec.episode_end(self._episode_id, self._rewards)
                self._episode_id, self._rewards = "", []
            else:
                self._reference = env_reference(self.env, info)
        return obs, reward, terminated, truncated, info

    def close(self, raise_on_loss: bool = True) -> None:
        self._close_recording(super().close, raise_on_loss)


class LocalVecMapWrapper(_Recording, VecEnvWrapper):
    """An SB3 ``VecEnv`` behind the mapping computed in this process by the server's Rust code:
    one batched call maps every sub-env's action (bit-identical to the server's ``ActBatch``),
    no round trip. Local bases (``previous_action``) restart when a sub-env's episode ends.
    Same arguments as :class:`LocalMapWrapper` but ``backend``; with ``record="async"`` one
    external session and one recorder serve all sub-envs, references coming from the sub-envs'
    ``info["reference"]`` (reset infos after an auto-reset)."""

    def __init__(
        self,
        venv: VecEnv,
        parameterization: str | Sequence[str] = "grl",
        bases=None,
        action_bound: float | None = None,
        *,
        client: Client | None = None,
        record: str | None = None,
        session_id: str | None = None,
        session_name: str = "",
        seed: int = 0,
        recorder_options: dict | None = None,
        local: str | Sequence[str] = "fixed",
        local_map: str | Sequence[str] = "transport",
    ) -> None:
        self.config = WrapperConfig(
            parameterization=parameterization, bases=bases, action_bound=action_bound, session_id=session_id,
            session_name=session_name, seed=seed, backend="native", record=record, recorder_options=recorder_options,
            local=local, local_map=local_map,
        )
        cfg = self.config
        manifolds = venv.get_attr("action_manifolds", [0])[0]
        comps, bpp = cfg.components(manifolds)
        super().__init__(venv, action_space=cfg.action_space(comps, bpp))
        self.components, self.bpp = comps, bpp
        self.recorder = None
        self.session_id = session_id
        self.delivery_report = None
        n = venv.num_envs
        if cfg.record == "async":
            self.session_id, self.mapper = self._start_recording(client, cfg, manifolds, f"local vec x{n}", 0, n)
        else:
            self.mapper = native.Mapper(comps, n)
        self._last_manifold_actions: list = []
        self._episodes = 0
        self._episode_ids = [""] * n
        self._steps = [0] * n
        self._rewards: list[list[float]] = [[] for _ in range(n)]
        self._refs: list[Any] = [None] * n
        self._states: list[Any] = [None] * n
        self._needs_state = needs_state(comps)

    def _reset_state(self, i: int):
        infos = getattr(self.venv, "reset_infos", None)
        return state_values(self.components, infos[i] if infos and i < len(infos) else None, f"sub-env {i}")

    def _new_episode(self, i: int) -> None:
        self._episodes += 1
        self._episode_ids[i] = f"{self.recorder.sender_id}-{self._episodes}"
        self._steps[i], self._rewards[i] = 0, []
        self._refs[i] = reset_reference(self.venv, i)

    def reset(self):
        self.mapper.reset()
        obs = self.venv.reset()
        self._states = [self._reset_state(i) for i in range(self.num_envs)]
        if self.recorder is not None:
            for i in range(self.num_envs):
                self._new_episode(i)
        return obs

    def map(self, actions) -> list[np.ndarray]:
        """Per component, the ``(num_envs, *shape)`` manifold actions of the learner's actions."""
        return self.mapper.map_batch(self._values(actions), state=self._state_arg())

    def _state_arg(self):
        return self._states if self._needs_state else None

    def _values(self, actions) -> np.ndarray:
        acts = np.asarray(actions, np.float64).reshape(self.num_envs, -1)
        if self.bpp:  # row by row, exactly as GrlVecEnvWrapper sends them
            acts = np.stack([learner_values(self.components, True, a) for a in acts])
        return acts

    def step_async(self, actions: np.ndarray) -> None:
        rec = self.recorder
        values = self._values(actions)
        if rec is None:
            parts = self.mapper.map_batch(values, state=self._state_arg())
        else:  # mapped and encoded in one native call
            rec.check()
            if not all(self._episode_ids):
                raise RuntimeError("call reset() before step()")
            refs = [reference_values(self.components, r) for r in self._refs]
            parts, records = self.mapper.map_batch_record(values, self._episode_ids, self._steps, refs, state=self._state_arg())
            rec.steps_encoded(records)
        self._last_manifold_actions = [env_action([p[i] for p in parts]) for i in range(self.num_envs)]
        if len(parts) == 1:
            self.venv.step_async(parts[0])
        else:
            self.venv.step_async(self._last_manifold_actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        rec = self.recorder
        for i in range(self.num_envs):
            infos[i]["manifold_action"] = self._last_manifold_actions[i]
            if rec is not None:
                self._rewards[i].append(float(rewards[i]))
                self._steps[i] += 1
            if dones[i]:
                self.mapper.reset(i)
                self._states[i] = self._reset_state(i)
                if rec is not None:
                    rec.episode_end(self._episode_ids[i], self._rewards[i])
                    self._new_episode(i)
            else:
                self._states[i] = state_values(self.components, infos[i], f"sub-env {i}")
                if rec is not None:
                    self._refs[i] = infos[i].get("reference")
        return obs, rewards, dones, infos

    def close(self, raise_on_loss: bool = True) -> None:
        self._close_recording(self.venv.close, raise_on_loss)

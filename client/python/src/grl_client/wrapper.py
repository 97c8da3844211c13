"""Gymnasium and SB3 VecEnv wrappers that put the server's G-RL mapping between any SB3
algorithm and an env whose action is a manifold point.

The wrapped env declares what its actions are with an attribute ``action_manifolds`` (a list
of :mod:`grl_client.spec` manifolds, e.g. ``[Sphere3()]`` or ``[Spd(3)]``, one per action part;
a single part is passed to ``env.step`` as one array, several as a tuple). Optionally:

* ``observation_manifolds``: the observation is a tuple with one part per listed manifold; the
  wrapper flattens it into tangent coordinates at ``observation_bases`` (the origins by default;
  S³: ``log_P`` on P's hemisphere, SPD: whitened Mandel log, Rⁿ: as is) — see
  :class:`ObservationMapper`.
* a reference (the task's target), shown beside the action by the server's dashboard and
  recordings: ``info["reference"]`` from ``reset``/``step`` (one value per action part, or a
  single value for one part), or a method ``env.reference()``.

:class:`GrlActionWrapper` (one env) exposes a ``Box`` of the session's learner dimension (3 for
S³ with ``grl``, 6 for SPD(3), 4 for S³ with ``gpp``, plus the Rⁿ parts), sends each action to
an ``external`` session as ``tangent_action`` with ``Act`` and passes the returned manifold
action to the env. :class:`GrlVecEnvWrapper` does the same for an SB3 ``VecEnv`` with one
``ActBatch`` round trip per vector step. Finished episodes are reported with ``ReportReturn``
(per-step rewards and the return), so the server records and dashboards SB3 training; by default
off the step's path — as gRPC futures over gRPC, from a background thread over Zenoh
(``flush()`` waits for them and re-raises a failure; ``close()`` flushes).

The parameterization ``"bpp"`` is for policies that output quaternions themselves (the Bingham
policy, :mod:`grl_client.bingham`): the action space is ``Box(-1, 1, (4,))``, the action is
normalised to ``q`` and sent to a ``gpp`` session as ``x = q − P``, so the server's
``normalise(P + x)`` returns ``q`` exactly and records it.

:class:`LocalMapWrapper` is the same mapping inside the process (the server's Rust code, or numpy),
without a round trip: without a server (the "plain normalisation inside the env" baseline of the
overhead measurement), or with ``record="async"``, mapping with a server session's configuration
and streaming every step to the server in the background (:mod:`grl_client.recorder`), which
records it as if it had been an ``Act``.

Across a server restart or failover (with a :class:`~grl_client.retry.Retrying` client) some
returns are lost or of unknown outcome and some episodes are gone from the server. By default
(``on_lost="raise"``) the next step raises the error, so a run never trains on silently with a
return missing from the server's record. ``on_lost="skip"`` logs each one, counts it in the
wrapper's :attr:`lost` and trains on; a step of an episode the server no longer knows starts a
new server-side episode (the env's own episode goes on: SB3's training is unaffected, the
server's record of that episode starts at the step after the loss).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from . import errors
from . import geometry as geo
from .client import Client, act_request, return_request, unwrap_result
from .spec import Component, Spd, Sphere3, default_parameterization, external_session, from_point, origin, to_point

#: Default half-width of the action Box per parameterization: π/2 in S³ coordinates reaches
#: every rotation (exp rotates by 2‖c‖); gpp offsets of ±1 around the identity reach every
#: rotation's hemisphere; 2 covers SPD targets with log-eigenvalues within ±1 (Wahba-SPD).
DEFAULT_BOUND = {"grl_sphere": np.pi / 2, "gpp": 1.0, "grl_spd": 2.0, "cholesky": 2.0, "mandel": 2.0, "passthrough": 1.0, "bpp": 1.0}


def _bound(c: Component, bpp: bool) -> float:
    if bpp:
        return DEFAULT_BOUND["bpp"]
    if c.parameterization == "grl":
        return DEFAULT_BOUND["grl_sphere" if isinstance(c.manifold, Sphere3) else "grl_spd"]
    return DEFAULT_BOUND[c.parameterization]


def make_components(manifolds: Sequence, parameterization: str | Sequence[str], bases=None) -> tuple[list[Component], bool]:
    """Components for ``manifolds`` with ``parameterization`` (one name for every manifold part,
    or one per part). Returns ``(components, bpp)``."""
    names = [parameterization] * len(manifolds) if isinstance(parameterization, str) else list(parameterization)
    if len(names) != len(manifolds):
        raise ValueError(f"{len(names)} parameterizations for {len(manifolds)} action parts")
    bases = [None] * len(manifolds) if bases is None else list(bases)
    bpp = any(n == "bpp" for n in names)
    if bpp and not (len(manifolds) == 1 and isinstance(manifolds[0], Sphere3)):
        raise ValueError("'bpp' needs a single S^3 action part")
    comps = []
    for m, n, b in zip(manifolds, names, bases):
        n = "gpp" if n == "bpp" else default_parameterization(m, n)
        comps.append(Component(m, n, base=b))
    return comps, bpp


def _action_space(comps: Sequence[Component], bpp: bool, bound: float | Sequence[float] | None) -> gym.spaces.Box:
    dims = [c.learner_dim for c in comps]
    if bound is None:
        highs = np.concatenate([np.full(d, _bound(c, bpp)) for c, d in zip(comps, dims)])
    else:
        highs = np.broadcast_to(np.asarray(bound, float), (sum(dims),)).copy()
    return gym.spaces.Box(-highs.astype(np.float32), highs.astype(np.float32), dtype=np.float32)


def _bpp_values(action: np.ndarray, comp: Component) -> np.ndarray:
    """A quaternion-valued policy output → gpp values ``x = q − P`` with ``q = a/‖a‖``."""
    a = np.asarray(action, float)
    n = np.linalg.norm(a)
    q = comp.base_value() if n == 0.0 else a / n
    return q - comp.base_value()


def _env_action(manifold_values: list[np.ndarray]):
    return manifold_values[0] if len(manifold_values) == 1 else tuple(manifold_values)


def _reference_points(comps: Sequence[Component], ref) -> list:
    """``ManifoldPoint``s of a reference: for one action part its value (or a 1-tuple), for
    several a tuple/list with one value per part; ``None`` for no reference."""
    if ref is None:
        return []
    if len(comps) == 1:
        values = list(ref) if isinstance(ref, (list, tuple)) and len(ref) == 1 else [ref]
    else:
        values = list(ref)
        if len(values) != len(comps):
            raise ValueError(f"a reference has {len(values)} parts for {len(comps)} action parts")
    return [to_point(c.manifold, v) for c, v in zip(comps, values)]


class ObservationMapper:
    """Flattens an observation tuple of manifold parts into tangent coordinates at fixed bases
    (and back): S³ → 3 (``log_P`` on P's hemisphere), SPD(d) → d(d+1)/2 (whitened Mandel log),
    Rⁿ → n."""

    def __init__(self, manifolds: Sequence, bases: Sequence | None = None) -> None:
        self.manifolds = list(manifolds)
        self.bases = [origin(m) if b is None else np.asarray(b, float) for m, b in zip(self.manifolds, bases or [None] * len(self.manifolds))]
        self.dims = [m.intrinsic_dim for m in self.manifolds]
        self.space = gym.spaces.Box(-np.inf, np.inf, (sum(self.dims),), dtype=np.float32)

    def map(self, obs) -> np.ndarray:
        if len(obs) != len(self.manifolds):
            raise ValueError(f"an observation with {len(obs)} parts for {len(self.manifolds)} manifolds")
        out = []
        for m, b, part in zip(self.manifolds, self.bases, obs):
            if isinstance(m, Sphere3):
                out.append(geo.sphere_log_coords(b, part))
            elif isinstance(m, Spd):
                out.append(geo.spd_log_coords(b, part))
            else:
                out.append(np.asarray(part, float).reshape(-1))
        return np.concatenate(out).astype(np.float32)

    def unmap(self, coords: np.ndarray) -> tuple:
        parts, k = [], 0
        coords = np.asarray(coords, float)
        for m, b, d in zip(self.manifolds, self.bases, self.dims):
            c = coords[k : k + d]
            k += d
            if isinstance(m, Sphere3):
                parts.append(geo.sphere_exp_coords(b, c))
            elif isinstance(m, Spd):
                parts.append(geo.spd_exp_coords(b, c))
            else:
                parts.append(c.copy())
        return tuple(parts)


class ManifoldObservationWrapper(gym.ObservationWrapper):
    """Maps an env's observation tuple (parts on ``env.unwrapped.observation_manifolds``) to
    tangent coordinates with :class:`ObservationMapper` (for sub-envs of a VecEnv)."""

    def __init__(self, env: gym.Env, bases=None) -> None:
        super().__init__(env)
        self.mapper = ObservationMapper(env.unwrapped.observation_manifolds, bases)
        self.observation_space = self.mapper.space

    def observation(self, observation):
        return self.mapper.map(observation)


class _Reporter:
    """Sends ``ReportReturn`` calls: synchronously, or without blocking the step — as gRPC
    futures when the client has ``report_return_future`` (gRPC's threads carry them), else from
    one background thread (in order). ``check()`` re-raises the first failure."""

    def __init__(self, client: Client, asynchronous: bool, skip=None) -> None:
        self.client = client
        self.asynchronous = asynchronous
        self.skip = skip or (lambda e: False)  # True: the failure is counted as lost, not raised
        self.error: BaseException | None = None
        self._futures: list = []
        self._use_futures = asynchronous and hasattr(client, "report_return_future")
        self._thread = None
        if asynchronous and not self._use_futures:
            self._q: queue.Queue = queue.Queue()
            self._thread = threading.Thread(target=self._run, name="grl-report-return", daemon=True)
            self._thread.start()

    def _send(self, item) -> None:
        session_id, episode_id, rewards = item
        self.client.report_return(session_id, episode_id, rewards=rewards)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                if self.error is None:
                    self._send(item)
            except BaseException as e:  # re-raised by check()
                if not self.skip(e):
                    self.error = e
            finally:
                self._q.task_done()

    def _reap(self, wait: bool) -> None:
        keep = []
        for f in self._futures:
            if wait or f.done():
                try:
                    f.result()
                except BaseException as e:
                    if not self.skip(e):
                        self.error = self.error or e
            else:
                keep.append(f)
        self._futures = keep

    def submit(self, session_id: str, episode_id: str, rewards: list[float]) -> None:
        self.check()
        if self._use_futures:
            self._futures.append(self.client.report_return_future(session_id, episode_id, list(rewards)))
        elif self.asynchronous:
            self._q.put((session_id, episode_id, list(rewards)))
        else:
            try:
                self._send((session_id, episode_id, rewards))
            except BaseException as e:
                if not self.skip(e):
                    raise

    def check(self) -> None:
        if self._futures:
            self._reap(wait=False)
        if self.error is not None:
            e, self.error = self.error, None
            raise e

    def flush(self) -> None:
        if self._use_futures:
            self._reap(wait=True)
        elif self.asynchronous:
            self._q.join()
        self.check()

    def close(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout=30)


#: How the wrappers send finished episodes' returns (their ``report`` argument).
REPORT_MODES = ("batched", "async", "sync")

#: What the wrappers do with a return or an episode the server lost (their ``on_lost``
#: argument; see the module docs).
ON_LOST = ("raise", "skip")

_log = logging.getLogger(__name__)


def _as_new_episode(request):
    """``request`` (an ``ActRequest``) as the first step of a new episode."""
    fresh = type(request)()
    fresh.CopyFrom(request)
    fresh.episode_id, fresh.step = "", 0
    return fresh


class _Returns:
    """Finished episodes' returns on their way to the server, and the steps that carry them.

    ``"batched"`` (default): a return waits for the wrapper's next step and rides in the same
    ``ActBatch`` (``ActBatchRequest.returns``, reported before the step acts), so each step is
    one round trip even when every episode is one step long. A return never waits longer than
    ``max_delay`` seconds (default 1 s, far below the server's episode lease): when no step
    comes — an evaluation env between evaluations, PPO's update phase — a background thread
    sends it alone. :meth:`flush` sends what is left. ``"async"``: each return is its own
    ``ReportReturn``, sent without waiting (gRPC futures or a background thread). ``"sync"``:
    each ``ReportReturn`` is waited for. A failed report is raised by the next step or flush.

    ``on_lost="skip"``: a return whose answer was lost (a transport error: it may or may not
    have been counted) or whose episode the server no longer knows (``NOT_FOUND``), and a step
    of such an episode, are counted in :attr:`lost` and logged instead of raised; the step is
    sent again as the first step of a new episode (:meth:`steps`)."""

    def __init__(self, client: Client, mode: str, max_delay: float = 1.0, on_lost: str = "raise") -> None:
        if mode not in REPORT_MODES:
            raise ValueError(f"report must be one of {', '.join(REPORT_MODES)}, not {mode!r}")
        if on_lost not in ON_LOST:
            raise ValueError(f"on_lost must be one of {', '.join(ON_LOST)}, not {on_lost!r}")
        if not max_delay > 0:
            raise ValueError(f"max_delay must be > 0 seconds, not {max_delay!r}")
        self.client, self.mode, self.max_delay, self.on_lost = client, mode, float(max_delay), on_lost
        #: What was skipped with ``on_lost="skip"``: returns whose outcome is unknown, returns
        #: of episodes the server lost, and episodes started again on the server.
        self.lost = {"returns_unknown": 0, "returns_lost": 0, "episodes_restarted": 0}
        self._lost_lock = threading.Lock()
        self._pending: list = []
        self._oldest: float | None = None  # time.monotonic() of the oldest pending return
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reporter = None if mode == "batched" else _Reporter(client, mode == "async", self._skip_report)
        self._ager = None
        if mode == "batched":
            self._ager = threading.Thread(target=self._age_out, name="grl-batched-returns", daemon=True)
            self._ager.start()

    def _age_out(self) -> None:
        while not self._stop.wait(self.max_delay / 4):
            with self._lock:
                if self._oldest is not None and time.monotonic() - self._oldest >= self.max_delay:
                    try:
                        self._send_locked([])
                    except BaseException as e:  # raised by the next step or flush
                        self._error = self._error or e

    def _count_lost(self, kind: str, error: BaseException, n: int = 1) -> None:
        with self._lost_lock:
            self.lost[kind] += n
        _log.warning("%s: %d skipped (on_lost='skip'): %s", kind.replace("_", " "), n, error)

    def _skip_report(self, error: BaseException) -> bool:
        """With ``on_lost="skip"``, counts a failed report that a restart or failover explains
        (unknown outcome, or its episode gone) and returns True; else False (raise it)."""
        if self.on_lost != "skip":
            return False
        if isinstance(error, errors.TransportError):
            self._count_lost("returns_unknown", error)
        elif isinstance(error, errors.NotFound):
            self._count_lost("returns_lost", error)
        else:
            return False
        return True

    def _send_locked(self, requests: list) -> list:
        returns, self._pending, self._oldest = self._pending, [], None
        try:
            return_results, results = self.client.report_and_act(returns, requests)
        except errors.TransportError as e:
            # The returns' outcome is unknown; the steps are sent again alone (a step repeated
            # is answered the same).
            if not returns or self.on_lost != "skip":
                raise
            self._count_lost("returns_unknown", e, len(returns))
            return self.client.report_and_act([], requests)[1] if requests else []
        for r in return_results:
            try:
                unwrap_result(r, "act_batch (returns)")
            except errors.NotFound as e:
                if not self._skip_report(e):
                    raise
        return results

    def steps(self, requests: list) -> list:
        """The responses to ``requests`` (one round trip, with the pending returns when batched).
        With ``on_lost="skip"`` a step of an episode the server no longer knows is sent again as
        the first step of a new episode; its response's ``step`` is then 0 (the caller restarts
        its count there)."""
        results = self.act_batch(requests)
        lost = [
            i
            for i, r in enumerate(results)
            if r.WhichOneof("result") == "error" and self._lost_episode(requests[i], errors.from_proto(r.error, "act"))
        ]
        if lost:
            for i, r in zip(lost, self.act_batch([_as_new_episode(requests[i]) for i in lost])):
                results[i] = r
        return [unwrap_result(r, "act_batch") for r in results]

    def _lost_episode(self, request, error: BaseException) -> bool:
        """With ``on_lost="skip"``, counts a step refused because the server no longer knows its
        episode (``error`` a ``NotFound``) and returns True: the step is to be sent again as the
        first of a new episode. Else False (raise it)."""
        if self.on_lost != "skip" or not request.episode_id or not isinstance(error, errors.NotFound):
            return False
        self._count_lost("episodes_restarted", error)
        return True

    def _raise_error_locked(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def finished(self, session_id: str, episode_id: str, rewards: list[float]) -> None:
        if self._reporter is not None:
            self._reporter.submit(session_id, episode_id, rewards)
            return
        with self._lock:
            self._pending.append(return_request(session_id, episode_id, rewards=rewards))
            if self._oldest is None:
                self._oldest = time.monotonic()

    def act_batch(self, requests: list) -> list:
        """The steps' ``ActResult``s, in one round trip (with the pending returns when batched)."""
        if self._reporter is None:
            with self._lock:
                self._raise_error_locked()
                return self._send_locked(requests)
        self._reporter.check()
        return self.client.act_batch(requests)

    def act(self, request):
        """One step's response (an ``ActBatch`` of one when batched, else ``Act``; a lost episode
        started again as in :meth:`steps`)."""
        if self._reporter is None:
            return self.steps([request])[0]
        self._reporter.check()
        try:
            return self.client.act(request)
        except errors.NotFound as e:
            if not self._lost_episode(request, e):
                raise
            return self.client.act(_as_new_episode(request))

    def flush(self) -> None:
        """Every finished episode's return has reached the server; re-raises a failed one."""
        if self._reporter is not None:
            self._reporter.flush()
            return
        with self._lock:
            self._raise_error_locked()
            if self._pending:
                self._send_locked([])

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self._stop.set()
            if self._ager is not None and self._ager is not threading.current_thread():
                self._ager.join(timeout=5)
            if self._reporter is not None:
                self._reporter.close()


def _session_for(client: Client, comps, name: str, seed: int, horizon: int):
    return client.create_session(external_session(comps, name=name, seed=seed, horizon=horizon))


class GrlActionWrapper(gym.Wrapper):
    """One env behind the server's mapping (see the module docs).

    ``client``: a connected :class:`~grl_client.client.Client`. ``parameterization``: ``grl``,
    ``gpp``, ``cholesky``, ``mandel`` (one name, or one per action part; Rⁿ parts are
    passthrough) or ``bpp``. ``bases``: the parameterization base per part (origins by default).
    ``action_bound``: half-width of the exposed Box (see :data:`DEFAULT_BOUND`).
    ``session_id``: reuse an existing external session instead of creating one.
    ``report``: how returns reach the server — ``"batched"`` (default: with the next step, one
    round trip per step, or alone after ``report_max_delay`` seconds without a step), ``"async"``
    or ``"sync"`` (own ``ReportReturn`` calls); see :class:`_Returns`. ``on_lost``: ``"raise"``
    (default) or ``"skip"`` — returns and episodes a server restart or failover lost (see the
    module docs); :attr:`lost` counts what was skipped.
    """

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
    ) -> None:
        super().__init__(env)
        self._returns = _Returns(client, report, report_max_delay, on_lost)
        manifolds = getattr(env.unwrapped, "action_manifolds", None)
        if not manifolds:
            raise ValueError("the env must declare `action_manifolds` (e.g. [Sphere3()])")
        self.components, self.bpp = make_components(manifolds, parameterization, bases)
        self.client = client
        if session_id is None:
            name = session_name or f"sb3 {env.spec.id if env.spec else type(env.unwrapped).__name__} {parameterization}"
            info = _session_for(client, self.components, name, seed, getattr(env.unwrapped, "horizon", 0) or 0)
            session_id = info.session_id
        self.session_id = session_id
        self.action_space = _action_space(self.components, self.bpp, action_bound)
        obs_manifolds = getattr(env.unwrapped, "observation_manifolds", None)
        self.obs_mapper = ObservationMapper(obs_manifolds, observation_bases) if obs_manifolds else None
        if self.obs_mapper is not None:
            self.observation_space = self.obs_mapper.space
        self._episode_id = ""
        self._step = 0
        self._rewards: list[float] = []
        self._reference = None
        self.last_response = None

    def _obs(self, obs):
        return self.obs_mapper.map(obs) if self.obs_mapper is not None else obs

    def _update_reference(self, info: dict) -> None:
        ref_fn = getattr(self.env.unwrapped, "reference", None)
        if callable(ref_fn):
            self._reference = ref_fn()
        else:
            self._reference = info.get("reference")

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._episode_id, self._step, self._rewards = "", 0, []
        self._update_reference(info)
        return self._obs(obs), info

    def learner_values(self, action) -> np.ndarray:
        """The values sent as ``tangent_action`` for a policy action."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if self.bpp:
            return _bpp_values(a, self.components[0])
        return a

    def step(self, action):
        req = act_request(
            self.session_id,
            self._episode_id,
            self._step,
            tangent_action=self.learner_values(action),
            reference=_reference_points(self.components, self._reference),
        )
        resp = self._returns.act(req)
        self.last_response = resp
        if self._episode_id and resp.episode_id != self._episode_id:  # the server lost the episode
            self._step, self._rewards = 0, []
        self._episode_id = resp.episode_id
        values = [from_point(p) for p in resp.action]
        obs, reward, terminated, truncated, info = self.env.step(_env_action(values))
        info = dict(info)
        info["manifold_action"] = _env_action(values)
        self._rewards.append(float(reward))
        self._step += 1
        if terminated or truncated:
            self._returns.finished(self.session_id, self._episode_id, self._rewards)
            self._episode_id, self._rewards = "", []
        else:
            self._update_reference(info)
        return self._obs(obs), reward, terminated, truncated, info

    @property
    def lost(self) -> dict:
        """What ``on_lost="skip"`` skipped so far: ``returns_unknown``, ``returns_lost``,
        ``episodes_restarted``."""
        return dict(self._returns.lost)

    def flush(self) -> None:
        """Waits until every finished episode is reported; re-raises a failed report."""
        self._returns.flush()

    def close(self) -> None:
        try:
            self._returns.close()
        finally:
            super().close()


#: Backends of :class:`LocalMapWrapper`.
LOCAL_BACKENDS = ("auto", "native", "numpy")

#: What :class:`LocalMapWrapper` records on the server (its ``record`` argument).
RECORD_MODES = (None, "async")


def _reference_values(comps: Sequence[Component], ref) -> list | None:
    """A reference as one value per action part (see :func:`_reference_points`)."""
    if ref is None:
        return None
    if len(comps) == 1:
        return list(ref) if isinstance(ref, (list, tuple)) and len(ref) == 1 else [ref]
    values = list(ref)
    if len(values) != len(comps):
        raise ValueError(f"a reference has {len(values)} parts for {len(comps)} action parts")
    return values


def _async_recording(client, components, parameterization, manifolds, session_id, name, seed, horizon, recorder_options, n_envs):
    """``record="async"``: the external session (``session_id``, else a new one named ``name``),
    a native mapper built from the configuration the server holds for it (for ``n_envs``
    sub-envs), and the :class:`~grl_client.recorder.AsyncRecorder` that streams its steps."""
    from . import native
    from .recorder import AsyncRecorder

    if client is None:
        raise ValueError("record='async' needs a client")
    if not native.AVAILABLE:
        raise ValueError("record='async' maps with the session's configuration through the native backend, which is not built")
    if session_id is None:
        session_id = _session_for(client, components, name, seed, horizon).session_id
    held = client.get_session(session_id)
    mine = [c.to_proto() for c in components]
    if list(held.spec.action_space) != mine:
        raise ValueError(f"session '{session_id}' has another action space than this wrapper's {parameterization} over {manifolds}")
    if not held.spec.learner.HasField("external"):
        raise ValueError(f"session '{session_id}' has a server-side learner; record='async' needs an external session")
    mapper = native.Mapper(list(held.spec.action_space), n_envs)
    recorder = AsyncRecorder(client, session_id, [c.manifold for c in components], **(recorder_options or {}))
    return session_id, mapper, recorder


class _AsyncRecordingMixin:
    """``flush`` and ``close`` of the wrappers with ``record="async"`` (``self.recorder``,
    ``self.delivery_report``)."""

    recorder: Any
    delivery_report: Any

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
            from .recorder import UndeliveredError

            raise UndeliveredError(self.delivery_report)


class LocalMapWrapper(_AsyncRecordingMixin, gym.Wrapper):
    """The same mapping as :class:`GrlActionWrapper` computed in this process: no round trip.

    ``backend="native"``: the server's own Rust code (:mod:`grl_client.native`), bit-identical
    to the server's ``Act`` for every parameterization. ``"numpy"``: the formulas of
    :mod:`grl_client.geometry` (``gpp``: ``normalise(P + x)``; ``grl`` with a fixed base:
    ``exp_P(c)``, both on P's hemisphere; ``cholesky``: ``(U_P + X)ᵀ(U_P + X) + floor·I``;
    ``bpp``: ``a/‖a‖``; no ``mandel``), equal to the native mapping to rounding (tested).
    ``"auto"`` (default): native when the extension is built.

    ``record=None`` (default): nothing reaches a server. ``record="async"`` (needs ``client``
    and the native backend): the wrapper works on an ``external`` session of the server
    (``session_id``, or one it creates from ``parameterization`` and ``bases`` like
    :class:`GrlActionWrapper`), maps with the configuration the server holds for it
    (``GetSession``: bases, parameterization, local bases — the server stays authoritative;
    a session whose action space differs from the wrapper's is refused), and streams every step
    (learner values, manifold action, reference) and every finished episode (rewards, return)
    to the server with an :class:`~grl_client.recorder.AsyncRecorder` (``recorder_options``
    are its keywords), which records them as if they had been ``Act`` s. The step never waits
    for the network, only for room in the recorder's bounded buffer (back-pressure). Once the
    server says the session is gone (closed, or a restart without it), the next ``step`` raises
    :class:`~grl_client.recorder.SessionClosed`. ``close()`` flushes and keeps the
    :class:`~grl_client.recorder.DeliveryReport` in :attr:`delivery_report`; it raises
    :class:`~grl_client.recorder.UndeliveredError` when anything could not be delivered
    (``close(raise_on_loss=False)`` logs it instead). Episodes are named
    ``<sender_id>-<n>``."""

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
    ) -> None:
        super().__init__(env)
        if backend not in LOCAL_BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(LOCAL_BACKENDS)}, not {backend!r}")
        if record not in RECORD_MODES:
            raise ValueError(f"record must be one of {RECORD_MODES}, not {record!r}")
        from . import native

        self.components, self.bpp = make_components(env.unwrapped.action_manifolds, parameterization, bases)
        if backend == "auto":
            backend = "native" if native.AVAILABLE else "numpy"
        self.backend = backend
        self.recorder = None
        self.session_id = session_id
        self.delivery_report = None
        if record == "async":
            if backend != "native":
                raise ValueError("record='async' maps with the session's configuration through the native backend")
            name = session_name or f"local {env.spec.id if env.spec else type(env.unwrapped).__name__} {parameterization}"
            self.session_id, self._mapper, self.recorder = _async_recording(
                client, self.components, parameterization, env.unwrapped.action_manifolds, session_id, name, seed,
                getattr(env.unwrapped, "horizon", 0) or 0, recorder_options, 1,
            )
        else:
            self._mapper = native.Mapper(self.components) if backend == "native" else None
        if backend == "numpy":
            for c in self.components:
                if c.parameterization == "mandel":
                    raise ValueError("LocalMapWrapper's numpy backend does not implement 'mandel'")
        self.action_space = _action_space(self.components, self.bpp, action_bound)
        self._episodes = 0
        self._episode_id = ""
        self._step = 0
        self._rewards: list[float] = []
        self._reference = None

    def _update_reference(self, info: dict) -> None:
        ref_fn = getattr(self.env.unwrapped, "reference", None)
        self._reference = ref_fn() if callable(ref_fn) else info.get("reference")

    def reset(self, **kwargs):
        if self._mapper is not None:
            self._mapper.reset()
        obs, info = self.env.reset(**kwargs)
        if self.recorder is not None:
            self._episodes += 1
            self._episode_id = f"{self.recorder.sender_id}-{self._episodes}"
            self._step, self._rewards = 0, []
            self._update_reference(info)
        return obs, info

    def learner_values(self, action) -> np.ndarray:
        """The values the mapping takes for a policy action (those recorded as ``tangent_action``)."""
        a = np.asarray(action, float).reshape(-1)
        return _bpp_values(a, self.components[0]) if self.bpp else a

    def map(self, action) -> list[np.ndarray]:
        a = np.asarray(action, float).reshape(-1)
        if self._mapper is not None:
            return self._mapper.map(self.learner_values(a))
        out, k = [], 0
        for c in self.components:
            d = c.learner_dim
            x, k = a[k : k + d], k + d
            p = c.base_value()
            if self.bpp:
                out.append(geo.gpp(p, _bpp_values(x, c)))
            elif c.parameterization == "gpp":
                out.append(geo.gpp(p, x))
            elif c.parameterization == "grl":
                if isinstance(c.manifold, Sphere3):
                    out.append(geo.to_hemisphere(geo.sphere_exp_coords(p, x), p))
                else:
                    out.append(geo.spd_exp_coords(p, x))
            elif c.parameterization == "cholesky":
                out.append(geo.cholesky_param(p, x, c.floor or 1e-6))
            else:
                out.append(x.copy())
        return out

    def step(self, action):
        rec = self.recorder
        if rec is not None:
            rec.check()
            if not self._episode_id:
                raise RuntimeError("call reset() before step()")
        if rec is None:
            values = self.map(action)
        else:  # mapped and encoded in one native call
            x = self.learner_values(action)
            values, record = self._mapper.map_record(x, self._episode_id, self._step, _reference_values(self.components, self._reference))
            rec.step_encoded(record)
        obs, reward, terminated, truncated, info = self.env.step(_env_action(values))
        info = dict(info)
        info["manifold_action"] = _env_action(values)
        if rec is not None:
            self._rewards.append(float(reward))
            self._step += 1
            if terminated or truncated:
                rec.episode_end(self._episode_id, self._rewards)
                self._episode_id, self._rewards = "", []
            else:
                self._update_reference(info)
        return obs, reward, terminated, truncated, info

    def close(self, raise_on_loss: bool = True) -> None:
        self._close_recording(super().close, raise_on_loss)


try:  # the VecEnv wrapper needs stable-baselines3
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
except ImportError:  # pragma: no cover
    VecEnvWrapper = object  # type: ignore[assignment,misc]


class GrlVecEnvWrapper(VecEnvWrapper):  # type: ignore[misc,valid-type]
    """An SB3 ``VecEnv`` behind the server's mapping: one ``ActBatch`` round trip per vector
    step (one item per sub-env, all in one external session, carrying the returns of the
    episodes the previous step finished), then the sub-envs step with the manifold actions.
    Same arguments as :class:`GrlActionWrapper`; references come from the sub-envs'
    ``info["reference"]`` (reset infos after an auto-reset). For observations with
    manifold parts, wrap each sub-env in :class:`ManifoldObservationWrapper` first."""

    def __init__(
        self,
        venv: "VecEnv",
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
    ) -> None:
        returns = _Returns(client, report, report_max_delay, on_lost)
        manifolds = venv.get_attr("action_manifolds", [0])[0]
        comps, bpp = make_components(manifolds, parameterization, bases)
        super().__init__(venv, action_space=_action_space(comps, bpp, action_bound))
        self.components, self.bpp = comps, bpp
        self.client = client
        if session_id is None:
            info = _session_for(client, comps, session_name or f"sb3 vec x{venv.num_envs} {parameterization}", seed, 0)
            session_id = info.session_id
        self.session_id = session_id
        self._returns = returns
        n = venv.num_envs
        self._episode_ids = [""] * n
        self._steps = [0] * n
        self._rewards: list[list[float]] = [[] for _ in range(n)]
        self._refs: list[Any] = [None] * n
        self._actions = None

    def _ref_from_reset(self, i: int) -> None:
        infos = getattr(self.venv, "reset_infos", None)
        self._refs[i] = infos[i].get("reference") if infos and i < len(infos) and infos[i] else None

    def reset(self):
        obs = self.venv.reset()
        n = self.num_envs
        self._episode_ids, self._steps, self._rewards = [""] * n, [0] * n, [[] for _ in range(n)]
        for i in range(n):
            self._ref_from_reset(i)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        acts = np.asarray(actions, float).reshape(self.num_envs, -1)
        reqs = []
        for i in range(self.num_envs):
            values = _bpp_values(acts[i], self.components[0]) if self.bpp else acts[i]
            reqs.append(act_request(self.session_id, self._episode_ids[i], self._steps[i], tangent_action=values, reference=_reference_points(self.components, self._refs[i])))
        manifold_actions = []
        for i, resp in enumerate(self._returns.steps(reqs)):
            if self._episode_ids[i] and resp.episode_id != self._episode_ids[i]:  # the server lost it
                self._steps[i], self._rewards[i] = 0, []
            self._episode_ids[i] = resp.episode_id
            manifold_actions.append(_env_action([from_point(p) for p in resp.action]))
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
                self._ref_from_reset(i)
            else:
                self._refs[i] = infos[i].get("reference")
        return obs, rewards, dones, infos

    @property
    def lost(self) -> dict:
        """What ``on_lost="skip"`` skipped so far (see :attr:`GrlActionWrapper.lost`)."""
        return dict(self._returns.lost)

    def flush(self) -> None:
        """Waits until every finished episode is reported; re-raises a failed report."""
        self._returns.flush()

    def close(self) -> None:
        try:
            self._returns.close()
        finally:
            self.venv.close()


class LocalVecMapWrapper(_AsyncRecordingMixin, VecEnvWrapper):  # type: ignore[misc,valid-type]
    """An SB3 ``VecEnv`` behind the server's mapping computed in this process by the server's
    Rust code (:mod:`grl_client.native`): one batched call maps every sub-env's action
    (bit-identical to the server's ``ActBatch``), no round trip. Local bases
    (``previous_action``) restart when a sub-env's episode ends. Same ``parameterization``,
    ``bases`` and ``action_bound`` as :class:`GrlVecEnvWrapper`.

    ``record=None`` (default): nothing reaches a server. ``record="async"`` (with ``client``):
    as :class:`LocalMapWrapper`'s — one external session for all sub-envs (``session_id``, or a
    new one), mapped with the configuration the server holds for it, every sub-env's steps and
    finished episodes streamed by one :class:`~grl_client.recorder.AsyncRecorder`
    (``recorder_options``); references from the sub-envs' ``info["reference"]`` (reset infos
    after an auto-reset). ``close()`` flushes and keeps :attr:`delivery_report`."""

    def __init__(
        self,
        venv: "VecEnv",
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
    ) -> None:
        from . import native

        if record not in RECORD_MODES:
            raise ValueError(f"record must be one of {RECORD_MODES}, not {record!r}")
        manifolds = venv.get_attr("action_manifolds", [0])[0]
        comps, bpp = make_components(manifolds, parameterization, bases)
        super().__init__(venv, action_space=_action_space(comps, bpp, action_bound))
        self.components, self.bpp = comps, bpp
        self.recorder = None
        self.session_id = session_id
        self.delivery_report = None
        n = venv.num_envs
        if record == "async":
            name = session_name or f"local vec x{n} {parameterization}"
            self.session_id, self.mapper, self.recorder = _async_recording(
                client, comps, parameterization, manifolds, session_id, name, seed, 0, recorder_options, n
            )
        else:
            self.mapper = native.Mapper(comps, n)
        self._last_manifold_actions: list = []
        self._episodes = 0
        self._episode_ids = [""] * n
        self._steps = [0] * n
        self._rewards: list[list[float]] = [[] for _ in range(n)]
        self._refs: list[Any] = [None] * n

    def _new_episode(self, i: int) -> None:
        self._episodes += 1
        self._episode_ids[i] = f"{self.recorder.sender_id}-{self._episodes}"
        self._steps[i], self._rewards[i] = 0, []
        infos = getattr(self.venv, "reset_infos", None)
        self._refs[i] = infos[i].get("reference") if infos and i < len(infos) and infos[i] else None

    def reset(self):
        self.mapper.reset()
        obs = self.venv.reset()
        if self.recorder is not None:
            for i in range(self.num_envs):
                self._new_episode(i)
        return obs

    def map(self, actions) -> list[np.ndarray]:
        """Per component, the ``(num_envs, *shape)`` manifold actions of the learner's actions."""
        return self.mapper.map_batch(self._values(actions))

    def _values(self, actions) -> np.ndarray:
        acts = np.asarray(actions, np.float64).reshape(self.num_envs, -1)
        if self.bpp:  # row by row, exactly as GrlVecEnvWrapper sends them
            acts = np.stack([_bpp_values(a, self.components[0]) for a in acts])
        return acts

    def step_async(self, actions: np.ndarray) -> None:
        rec = self.recorder
        values = self._values(actions)
        if rec is None:
            parts = self.mapper.map_batch(values)
        else:  # mapped and encoded in one native call
            rec.check()
            if not all(self._episode_ids):
                raise RuntimeError("call reset() before step()")
            refs = [_reference_values(self.components, r) for r in self._refs]
            parts, records = self.mapper.map_batch_record(values, self._episode_ids, self._steps, refs)
            rec.steps_encoded(records)
        self._last_manifold_actions = [_env_action([p[i] for p in parts]) for i in range(self.num_envs)]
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
                if rec is not None:
                    rec.episode_end(self._episode_ids[i], self._rewards[i])
                    self._new_episode(i)
            elif rec is not None:
                self._refs[i] = infos[i].get("reference")
        return obs, rewards, dones, infos

    def close(self, raise_on_loss: bool = True) -> None:
        self._close_recording(self.venv.close, raise_on_loss)

"""What every wrapper family shares: the frozen :class:`WrapperConfig`, the components and the
action ``Box`` it makes for an env's ``action_manifolds``, the ``bpp`` values and references.

The wrapped env declares what its actions are with an attribute ``action_manifolds`` (a list
of :mod:`grl_client.spec` manifolds, e.g. ``[Sphere3()]`` or ``[Spd(3)]``, one per action part;
a single part is passed to ``env.step`` as one array, several as a tuple). A reference (the
task's target, shown beside the action by the server's dashboard and recordings) comes from
``info["reference"]`` of ``reset`` / ``step`` (one value per action part, or a single value for
one part), or from a method ``env.reference()``.

The parameterization ``"bpp"`` is for policies that output quaternions themselves (the Bingham
policy, :mod:`grl_client.bingham`): the action space is ``Box(-1, 1, (4,))``, the action is
normalised to ``q`` and mapped as ``gpp`` with ``x = q − P``, so ``normalise(P + x)`` is ``q``
exactly.

A ``grl`` part with ``local="state"`` reads its local base L from the env's state: the wrappers
send ``info["state"]`` of the env's last ``reset`` / ``step`` (one value per state part, e.g.
``[q_t]`` for the current rotation) as each ``Act``'s ``state`` (or the native mapping's
``state=``), so L is the state the action is taken in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np

from ..spec import Component, Sphere3, default_parameterization, external_session, to_point

#: Default half-width of the action Box per parameterization: π/2 in S³ coordinates reaches
#: every rotation (exp rotates by 2‖c‖); gpp offsets of ±1 around the identity reach every
#: rotation's hemisphere; 2 covers SPD targets with log-eigenvalues within ±1 (Wahba-SPD).
DEFAULT_BOUND = {"grl_sphere": np.pi / 2, "gpp": 1.0, "grl_spd": 2.0, "cholesky": 2.0, "mandel": 2.0, "passthrough": 1.0, "bpp": 1.0}

#: How the server-mapped wrappers send finished episodes' returns (``report``).
REPORT_MODES = ("batched", "async", "sync")

#: What the server-mapped wrappers do with a return or an episode the server lost (``on_lost``).
ON_LOST = ("raise", "skip")

#: Where :class:`~grl_client.rl.local.LocalMapWrapper` computes the mapping (``backend``).
LOCAL_BACKENDS = ("auto", "native", "numpy")

#: What the in-process wrappers record on the server (``record``).
RECORD_MODES = (None, "async")


@dataclass(frozen=True, eq=False)
class WrapperConfig:
    """How a wrapper maps an env's actions and talks to the server: one frozen object, built and
    checked once from the wrapper's keyword arguments (``wrapper.config``), read by every wrapper
    family. Each family uses the fields that concern it; the others keep their defaults.

    ``parameterization``: ``grl``, ``gpp``, ``cholesky``, ``mandel`` (one name, or one per action
    part; Rⁿ parts are passthrough) or ``bpp``. ``bases``: the parameterization base per part
    (origins when None). ``local``: the ``grl`` parts' local base (``fixed``, ``previous_action``,
    ``state`` — reading state part 0, … in part order —; one name or one per part). ``action_bound``: half-width of the exposed Box (one value or one per
    learner value; :data:`DEFAULT_BOUND` when None). ``session_id``: an existing external session
    to use instead of creating one named ``session_name`` with ``seed``.

    Server-mapped wrappers: ``report`` (:data:`REPORT_MODES`), ``report_max_delay`` (seconds a
    batched return waits for a step), ``on_lost`` (:data:`ON_LOST`), ``observation_bases``.
    In-process wrappers: ``backend`` (:data:`LOCAL_BACKENDS`), ``record`` (:data:`RECORD_MODES`),
    ``recorder_options`` (keywords of :class:`~grl_client.recorder.AsyncRecorder`)."""

    parameterization: str | tuple[str, ...] = "grl"
    bases: tuple | None = None
    local: str | tuple[str, ...] = "fixed"
    local_map: str | tuple[str, ...] = "transport"
    action_bound: float | tuple[float, ...] | None = None
    session_id: str | None = None
    session_name: str = ""
    seed: int = 0
    report: str = "batched"
    report_max_delay: float = 1.0
    on_lost: str = "raise"
    observation_bases: tuple | None = None
    backend: str = "auto"
    record: str | None = None
    recorder_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.report not in REPORT_MODES:
            raise ValueError(f"report must be one of {', '.join(REPORT_MODES)}, not {self.report!r}")
        if self.on_lost not in ON_LOST:
            raise ValueError(f"on_lost must be one of {', '.join(ON_LOST)}, not {self.on_lost!r}")
        if not self.report_max_delay > 0:
            raise ValueError(f"max_delay must be > 0 seconds, not {self.report_max_delay!r}")
        if self.backend not in LOCAL_BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(LOCAL_BACKENDS)}, not {self.backend!r}")
        if self.record not in RECORD_MODES:
            raise ValueError(f"record must be one of {RECORD_MODES}, not {self.record!r}")
        for name in ("parameterization", "bases", "local", "local_map", "action_bound", "observation_bases"):  # sequences kept as tuples
            value = getattr(self, name)
            if isinstance(value, list) or (isinstance(value, np.ndarray) and value.ndim > 0):
                object.__setattr__(self, name, tuple(value))
        object.__setattr__(self, "recorder_options", dict(self.recorder_options or {}))

    def components(self, manifolds: Sequence) -> tuple[list[Component], bool]:
        """The components for an env's ``action_manifolds`` and whether the policy is ``bpp``."""
        return make_components(manifolds, self.parameterization, self.bases, self.local, self.local_map)

    def action_space(self, comps: Sequence[Component], bpp: bool) -> gym.spaces.Box:
        """The ``Box`` the learner acts in: the learner dimension of ``comps``, half-widths
        ``action_bound`` (or :data:`DEFAULT_BOUND`)."""
        dims = [c.learner_dim for c in comps]
        if self.action_bound is None:
            highs = np.concatenate([np.full(d, _bound(c, bpp)) for c, d in zip(comps, dims)])
        else:
            highs = np.broadcast_to(np.asarray(self.action_bound, float), (sum(dims),)).copy()
        return gym.spaces.Box(-highs.astype(np.float32), highs.astype(np.float32), dtype=np.float32)

    def session(self, client, comps: Sequence[Component], what: str, horizon: int = 0) -> str:
        """``session_id``, else the id of a new ``external`` session for ``comps`` on the server,
        named ``session_name`` or ``"<what> <parameterization>"``, with ``seed`` and ``horizon``."""
        if self.session_id is not None:
            return self.session_id
        p = self.parameterization if isinstance(self.parameterization, str) else list(self.parameterization)
        spec = external_session(comps, name=self.session_name or f"{what} {p}", seed=self.seed, horizon=horizon)
        return client.create_session(spec).session_id


def _bound(c: Component, bpp: bool) -> float:
    if bpp:
        return DEFAULT_BOUND["bpp"]
    if c.parameterization == "grl":
        return DEFAULT_BOUND["grl_sphere" if isinstance(c.manifold, Sphere3) else "grl_spd"]
    return DEFAULT_BOUND[c.parameterization]


def make_components(
    manifolds: Sequence,
    parameterization: str | Sequence[str],
    bases=None,
    local: str | Sequence[str] = "fixed",
    local_map: str | Sequence[str] = "transport",
) -> tuple[list[Component], bool]:
    """Components for ``manifolds`` with ``parameterization`` (one name for every manifold part,
    or one per part), the ``grl`` parts' ``local`` base (one name or one per part; the
    ``state`` parts read state parts 0, 1, … in order) and their ``local_map`` (``transport``,
    or ``left_translation`` / ``right_translation`` on S³). Returns ``(components, bpp)``."""
    names = [parameterization] * len(manifolds) if isinstance(parameterization, str) else list(parameterization)
    if len(names) != len(manifolds):
        raise ValueError(f"{len(names)} parameterizations for {len(manifolds)} action parts")
    locals_ = [local] * len(manifolds) if isinstance(local, str) else list(local)
    if len(locals_) != len(manifolds):
        raise ValueError(f"{len(locals_)} local bases for {len(manifolds)} action parts")
    maps = [local_map] * len(manifolds) if isinstance(local_map, str) else list(local_map)
    if len(maps) != len(manifolds):
        raise ValueError(f"{len(maps)} local maps for {len(manifolds)} action parts")
    bases = [None] * len(manifolds) if bases is None else list(bases)
    bpp = any(n == "bpp" for n in names)
    if bpp and not (len(manifolds) == 1 and isinstance(manifolds[0], Sphere3)):
        raise ValueError("'bpp' needs a single S^3 action part")
    comps = []
    n_state = 0
    for m, n, b, lk, lm in zip(manifolds, names, bases, locals_, maps):
        n = "gpp" if n == "bpp" else default_parameterization(m, n)
        if n != "grl":
            comps.append(Component(m, n, base=b))
        elif lk == "state":
            comps.append(Component(m, n, base=b, local="state", state_index=n_state, local_map=lm))
            n_state += 1
        else:
            comps.append(Component(m, n, base=b, local=lk, local_map=lm))
    return comps, bpp


def needs_state(comps: Sequence[Component]) -> bool:
    """Whether a ``grl`` part reads its local base from the state (``local="state"``)."""
    return any(c.parameterization == "grl" and c.local == "state" for c in comps)


def state_values(comps: Sequence[Component], info: dict | None, what: str = "the env") -> list | None:
    """The state parts the ``state`` local bases read, from an env's ``info["state"]`` (one value
    per part); ``None`` when no part reads the state. ``ValueError`` when the env gives none."""
    if not needs_state(comps):
        return None
    state = (info or {}).get("state")
    n = 1 + max(c.state_index for c in comps if c.parameterization == "grl" and c.local == "state")
    if state is None or len(state) < n:
        raise ValueError(f"a 'state' local base needs {what}'s info['state'] with {n} part(s), got {state!r}")
    return [np.asarray(v, float) for v in state]


def state_points(comps: Sequence[Component], values: list | None) -> list:
    """State parts as ``ManifoldPoint`` s for an ``Act`` (each on the manifold of the part that
    reads it); empty when no part reads the state."""
    if values is None:
        return []
    by_index = {c.state_index: c.manifold for c in comps if c.parameterization == "grl" and c.local == "state"}
    return [to_point(by_index[i], v) for i, v in enumerate(values) if i in by_index]


def env_manifolds(env: gym.Env) -> list:
    """An env's ``action_manifolds``; ``ValueError`` when it declares none."""
    manifolds = getattr(env.unwrapped, "action_manifolds", None)
    if not manifolds:
        raise ValueError("the env must declare `action_manifolds` (e.g. [Sphere3()])")
    return list(manifolds)


def env_label(env: gym.Env) -> str:
    """The env's id, else its class name (for session names)."""
    return env.spec.id if env.spec else type(env.unwrapped).__name__


def learner_values(comps: Sequence[Component], bpp: bool, action) -> np.ndarray:
    """The values a mapping takes for a policy action (one env): the action itself, or for
    ``bpp`` the gpp values ``x = q − P`` with ``q = a/‖a‖`` (``P`` for a zero action)."""
    a = np.asarray(action, float).reshape(-1)
    if not bpp:
        return a
    p = comps[0].base_value()
    n = np.linalg.norm(a)
    return (p if n == 0.0 else a / n) - p


def env_action(manifold_values: Sequence[np.ndarray]):
    """What ``env.step`` takes: the one part's value, or a tuple of the parts' values."""
    return manifold_values[0] if len(manifold_values) == 1 else tuple(manifold_values)


def reference_values(comps: Sequence[Component], ref) -> list | None:
    """A reference as one value per action part: for one part its value (or a 1-tuple), for
    several a tuple/list with one value per part; ``None`` for no reference."""
    if ref is None:
        return None
    if len(comps) == 1:
        return list(ref) if isinstance(ref, (list, tuple)) and len(ref) == 1 else [ref]
    values = list(ref)
    if len(values) != len(comps):
        raise ValueError(f"a reference has {len(values)} parts for {len(comps)} action parts")
    return values


def reference_points(comps: Sequence[Component], ref) -> list:
    """A reference as ``ManifoldPoint`` s (empty for no reference; see :func:`reference_values`)."""
    return [to_point(c.manifold, v) for c, v in zip(comps, reference_values(comps, ref) or [])]


def env_reference(env: gym.Env, info: dict):
    """A single env's current reference: ``env.reference()`` when it has one, else
    ``info["reference"]``."""
    ref_fn = getattr(env.unwrapped, "reference", None)
    return ref_fn() if callable(ref_fn) else info.get("reference")


def reset_reference(venv, i: int):
    """Sub-env ``i``'s reference from its last reset info (``VecEnv.reset_infos``), else None."""
    infos = getattr(venv, "reset_infos", None)
    return infos[i].get("reference") if infos and i < len(infos) and infos[i] else None

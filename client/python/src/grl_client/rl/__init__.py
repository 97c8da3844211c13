"""Gymnasium / Stable-Baselines3 wrappers that put the server's G-RL mapping between any SB3
algorithm and an env whose action is a manifold point (needs the ``[rl]`` extra), shaped like
SB3's own package: what the wrapper families share in :mod:`~grl_client.rl.common`, one family
per module.

* :mod:`grl_client.rl.common` — :class:`WrapperConfig` (the one frozen configuration every
  wrapper keeps as ``wrapper.config``), :func:`make_components`, :data:`DEFAULT_BOUND`, the
  ``bpp`` values and references.
* :mod:`grl_client.rl.remote` — mapped by the server: :class:`GrlActionWrapper` (one env, one
  round trip per step), :class:`GrlVecEnvWrapper` (a ``VecEnv``, one ``ActBatch`` per vector
  step).
* :mod:`grl_client.rl.local` — mapped in this process: :class:`LocalMapWrapper`,
  :class:`LocalVecMapWrapper` (``record="async"``: recorded on the server in the background).
* :mod:`grl_client.rl.returns` — :class:`~grl_client.rl.returns.Returns`, how finished
  episodes' returns reach the server (``report="batched" | "async" | "sync"``, ``on_lost``).
* :mod:`grl_client.rl.observation` — :class:`ObservationMapper`,
  :class:`ManifoldObservationWrapper`: manifold parts of observations as tangent coordinates.
* :mod:`grl_client.rl.numpy_backend` — the mapping in numpy (``LocalMapWrapper(backend="numpy")``,
  the overhead measurement's in-process baseline).
"""

from .common import DEFAULT_BOUND, LOCAL_BACKENDS, ON_LOST, RECORD_MODES, REPORT_MODES, WrapperConfig, make_components
from .local import LocalMapWrapper, LocalVecMapWrapper
from .observation import ManifoldObservationWrapper, ObservationMapper
from .remote import GrlActionWrapper, GrlVecEnvWrapper

__all__ = [
    "DEFAULT_BOUND",
    "LOCAL_BACKENDS",
    "ON_LOST",
    "RECORD_MODES",
    "REPORT_MODES",
    "GrlActionWrapper",
    "GrlVecEnvWrapper",
    "LocalMapWrapper",
    "LocalVecMapWrapper",
    "ManifoldObservationWrapper",
    "ObservationMapper",
    "WrapperConfig",
    "make_components",
]

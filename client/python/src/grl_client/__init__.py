"""Python client of the G-RL training server.

* :mod:`grl_client.client` — :class:`GrpcClient` and :class:`ZenohClient` with the server's
  operations (``create_session``, ``act``, ``act_batch``, ``report_return``, ...).
* :mod:`grl_client.auth` — the token MACs of authenticated Zenoh calls (docs/security.md).
* :mod:`grl_client.errors` — typed exceptions carrying the server's status code and message.
* :mod:`grl_client.spec` — session specs and ``ManifoldPoint`` conversions.
* :mod:`grl_client.native` — the server's action maps and geometry in this process (the Rust
  extension ``grl_client._native``), and the package's one encoder of step records.
* :mod:`grl_client.geometry` — the server's geometry conventions (exp, log, distances), through
  the extension.
* :mod:`grl_client.rl` — Gymnasium / SB3 wrappers putting the server's G-RL mapping between an
  SB3 algorithm and an env whose action is a manifold point, one family per module (needs
  ``[rl]``; ``from grl_client import rl``).
* :mod:`grl_client.retry` — :class:`~grl_client.retry.Retrying`: any client with its retriable
  calls retried (jittered exponential backoff, bounded), to ride out restarts and failovers.
* :mod:`grl_client.recorder` — :class:`~grl_client.recorder.AsyncRecorder`: client-mapped steps
  streamed to the server in the background (``LocalMapWrapper(record="async")``).
* :mod:`grl_client.envs` — the quaternion and SPD Wahba problems (needs ``[rl]``).
* :mod:`grl_client.bingham` — the Bingham distribution and SB3 policies (BPP; needs ``[rl]``).
"""

from . import errors, geometry, spec
from ._gen import grl_pb2 as pb
from .client import Client, GrpcClient, ZenohClient, act_request, connect, return_request, unwrap_result
from .errors import (
    DecodeError,
    FailedPrecondition,
    GrlError,
    Internal,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
    StatusError,
    TransportError,
    Unauthenticated,
    Unavailable,
)
from .retry import Retrying, RetryPolicy
from .spec import Component, Euclidean, Sphere3, Spd

__version__ = "0.1.0"

__all__ = [
    "Client",
    "Retrying",
    "RetryPolicy",
    "Component",
    "DecodeError",
    "Euclidean",
    "FailedPrecondition",
    "GrlError",
    "GrpcClient",
    "Internal",
    "InvalidArgument",
    "NotFound",
    "PermissionDenied",
    "ResourceExhausted",
    "Spd",
    "Sphere3",
    "StatusError",
    "TransportError",
    "Unauthenticated",
    "Unavailable",
    "ZenohClient",
    "act_request",
    "connect",
    "errors",
    "geometry",
    "pb",
    "spec",
    "return_request",
    "unwrap_result",
]

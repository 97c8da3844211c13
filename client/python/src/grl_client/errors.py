"""Typed exceptions. Every server error carries the server's gRPC status code and its message
unchanged (the message names the offending field, e.g. ``act: tangent_action has 2 values,
expected 3``), over gRPC and over Zenoh alike.

``GrlError`` is the root; ``StatusError`` is a server's answer (one subclass per code the
server uses, see ``proto/grl/v1/grl.proto`` ``Error``); ``TransportError`` means no answer
(unreachable, timed out); ``DecodeError`` an answer that is not a G-RL message.
"""

from __future__ import annotations

from ._gen import grl_pb2 as _pb

# gRPC's status codes, from the proto's ``StatusCode`` enum (the one list; the Rust crates'
# ``grl_proto::StatusCode`` is the same enum). The server answers with eight of them, each with its
# exception class below; the others come only from a gRPC stack itself.
OK = _pb.STATUS_CODE_OK
CANCELLED = _pb.STATUS_CODE_CANCELLED
UNKNOWN = _pb.STATUS_CODE_UNKNOWN
INVALID_ARGUMENT = _pb.STATUS_CODE_INVALID_ARGUMENT
DEADLINE_EXCEEDED = _pb.STATUS_CODE_DEADLINE_EXCEEDED
NOT_FOUND = _pb.STATUS_CODE_NOT_FOUND
ALREADY_EXISTS = _pb.STATUS_CODE_ALREADY_EXISTS
PERMISSION_DENIED = _pb.STATUS_CODE_PERMISSION_DENIED
RESOURCE_EXHAUSTED = _pb.STATUS_CODE_RESOURCE_EXHAUSTED
FAILED_PRECONDITION = _pb.STATUS_CODE_FAILED_PRECONDITION
ABORTED = _pb.STATUS_CODE_ABORTED
OUT_OF_RANGE = _pb.STATUS_CODE_OUT_OF_RANGE
UNIMPLEMENTED = _pb.STATUS_CODE_UNIMPLEMENTED
INTERNAL = _pb.STATUS_CODE_INTERNAL
UNAVAILABLE = _pb.STATUS_CODE_UNAVAILABLE
DATA_LOSS = _pb.STATUS_CODE_DATA_LOSS
UNAUTHENTICATED = _pb.STATUS_CODE_UNAUTHENTICATED


class GrlError(Exception):
    """Any failure of a call to the G-RL server."""


class TransportError(GrlError):
    """The call got no answer: the server is unreachable, the connection broke, or the timeout
    passed."""


class DecodeError(GrlError):
    """An answer arrived but is not a valid G-RL message."""


class StatusError(GrlError):
    """The server refused the call with a status ``code``, a ``message`` for people (unchanged;
    it may be reworded between versions) and, where the server gives one, a ``detail`` for
    programs: the message set in ``grl.v1.Error.detail`` (``FailedCandidate``, ``InvalidField``,
    ``ActionNotFormed``, ``RetryAfter``), or ``None``. Match on the detail, never on the message's text."""

    #: The gRPC status code this class stands for (``None`` on the base class).
    CODE: int | None = None

    def __init__(self, code: int, message: str, op: str = "", detail=None) -> None:
        self.code = int(code)
        self.message = message
        self.op = op
        self.detail = detail
        super().__init__(f"{_CODE_NAMES.get(self.code, str(self.code))}: {message}")

    @property
    def retry_after(self) -> float | None:
        """When the server expects the refused call to succeed, in seconds (``UNAVAILABLE`` of
        an ``act`` start while every candidate is in flight: the ``RetryAfter`` detail), else
        ``None``."""
        if isinstance(self.detail, _pb.RetryAfter):
            return self.detail.millis / 1000.0
        return None

    @property
    def failed_candidate(self):
        """The ``FailedCandidate`` (generation, candidate, reason) of an ``act`` whose candidate
        failed, else ``None``."""
        return self.detail if isinstance(self.detail, _pb.FailedCandidate) else None

    def __reduce__(self):
        # Picklable (e.g. raised in a multiprocessing worker): rebuilt from its parts, the detail
        # as its message type's name and bytes (protobuf classes are not picklable by reference).
        detail = None if self.detail is None else (type(self.detail).__name__, self.detail.SerializeToString())
        return (_rebuild, (type(self), self.code, self.message, self.op, detail))


class InvalidArgument(StatusError):
    """Bad input: wrong dimension, NaN/inf, a non-unit quaternion, a non-SPD matrix, bad bytes."""

    CODE = INVALID_ARGUMENT


class NotFound(StatusError):
    """Unknown session or episode."""

    CODE = NOT_FOUND


class ResourceExhausted(StatusError):
    """A message over the size limit, or too many sessions."""

    CODE = RESOURCE_EXHAUSTED


class FailedPrecondition(StatusError):
    """A step out of order."""

    CODE = FAILED_PRECONDITION


class Internal(StatusError):
    """A server bug."""

    CODE = INTERNAL


class Unavailable(StatusError):
    """Try again later (e.g. every candidate of the generation is in flight)."""

    CODE = UNAVAILABLE


class PermissionDenied(StatusError):
    """The token is valid but its role may not call this RPC (e.g. a worker closing a session)."""

    CODE = PERMISSION_DENIED


class Unauthenticated(StatusError):
    """Authentication is on and the call had no token or an unknown one."""

    CODE = UNAUTHENTICATED


_CODE_NAMES = {v.number: v.name.removeprefix("STATUS_CODE_") for v in _pb.DESCRIPTOR.enum_types_by_name["StatusCode"].values}

_BY_CODE = {
    cls.CODE: cls
    for cls in (
        InvalidArgument,
        NotFound,
        PermissionDenied,
        ResourceExhausted,
        FailedPrecondition,
        Internal,
        Unavailable,
        Unauthenticated,
    )
}


def _rebuild(cls, code: int, message: str, op: str, detail):
    if detail is not None:
        name, data = detail
        detail = getattr(_pb, name).FromString(data)
    return cls(code, message, op, detail)


def status_error(code: int, message: str, op: str = "", detail=None) -> StatusError:
    """The typed exception for a server status ``code`` (``StatusError`` for other codes)."""
    cls = _BY_CODE.get(int(code), StatusError)
    return cls(code, message, op, detail)


def from_proto(error, op: str = "") -> StatusError:
    """The typed exception for a ``grl.v1.Error`` (its code, message and detail)."""
    which = error.WhichOneof("detail")
    return status_error(error.code, error.message, op, getattr(error, which) if which else None)


def from_details(code: int, message: str, details: bytes | None, op: str = "") -> StatusError:
    """The typed exception for a gRPC status whose ``grpc-status-details-bin`` holds an encoded
    ``grl.v1.Error`` (the server sends it when the error has a detail)."""
    if details:
        try:
            return from_proto(_pb.Error.FromString(details), op)
        except Exception:  # noqa: BLE001 - not ours: the status without a detail
            pass
    return status_error(code, message, op)

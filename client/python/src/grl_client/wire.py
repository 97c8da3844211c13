"""Protobuf wire encoding of the few messages the asynchronous recorder sends on every step
(``StepRecord``, ``ReportReturnRequest``, ``RecordStepsRequest``), written by hand.

Building these messages field by field with the protobuf runtime costs about 30 µs per step
in Python (one message object per point, per field); writing the bytes directly costs a few.
The encoding is the standard one (https://protobuf.dev/programming-guides/encoding/): a key
``(field << 3) | wire_type`` as a varint, then a varint (type 0), eight little-endian bytes
(type 1: ``double``) or a length-prefixed payload (type 2: strings, sub-messages, packed
repeated doubles). Field numbers are those of ``proto/grl/v1/grl.proto``; the tests parse
what this module writes with the generated classes and compare it with the same message built
by the runtime. Zero scalars are left out, as proto3 does; explicit-presence fields
(``episode_return``) are written when set.
"""

from __future__ import annotations

import struct
import sys
from typing import Sequence

import numpy as np

from .spec import Euclidean, Manifold, Spd, Sphere3

_DOUBLE = struct.Struct("<d")
# A whole ManifoldPoint holding a Quaternion: key of field 1 (quaternion), length 36, then w,
# x, y, z (fields 1-4, type 1: keys 0x09, 0x11, 0x19, 0x21), each a key and eight bytes.
_QUAT_POINT = struct.Struct("<BBBdBdBdBd")
_LITTLE_ENDIAN = sys.byteorder == "little"


def varint(n: int) -> bytes:
    """A non-negative integer as a protobuf varint."""
    if n < 0x80:
        return bytes((n,))
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _len_field(key: int, payload: bytes) -> bytes:
    return bytes((key,)) + varint(len(payload)) + payload


def _packed_doubles(key: int, values: np.ndarray) -> bytes:
    """A packed ``repeated double`` (left out when empty); ``values`` is a float64 array."""
    if values.size == 0:
        return b""
    raw = values.tobytes() if _LITTLE_ENDIAN else values.astype("<f8").tobytes()
    return _len_field(key, raw)


def point(m: Manifold, value) -> bytes:
    """The encoded ``ManifoldPoint`` of ``m`` at ``value`` ((4,), (d, d) or (n,))."""
    if isinstance(m, Sphere3):
        q = np.asarray(value, dtype=np.float64)
        if q.shape != (4,):
            raise ValueError(f"a quaternion has shape (4,), got {q.shape}")
        w, x, y, z = q.tolist()
        return _QUAT_POINT.pack(0x0A, 36, 0x09, w, 0x11, x, 0x19, y, 0x21, z)
    if isinstance(m, Spd):
        a = np.asarray(value, dtype=np.float64)
        if a.shape != (m.dim, m.dim):
            raise ValueError(f"an SPD({m.dim}) point has shape ({m.dim}, {m.dim}), got {a.shape}")
        inner = (b"\x08" + varint(m.dim) if m.dim else b"") + _packed_doubles(0x12, a.reshape(-1))
        return _len_field(0x12, inner)  # ManifoldPoint.spd = 2
    if isinstance(m, Euclidean):
        v = np.asarray(value, dtype=np.float64)
        if v.shape != (m.dim,):
            raise ValueError(f"an R^{m.dim} point has shape ({m.dim},), got {v.shape}")
        return _len_field(0x1A, _packed_doubles(0x0A, v))  # ManifoldPoint.euclidean = 3
    raise TypeError(f"not a manifold: {m!r}")


def step_record(
    manifolds: Sequence[Manifold],
    episode_id: str,
    step: int,
    tangent_action,
    action: Sequence,
    reference: Sequence | None,
    time_unix_ns: int,
) -> bytes:
    """A ``StepRecord`` (fields 1 episode_id, 2 step, 4 tangent_action, 5 action, 6 reference,
    7 time_unix_ns)."""
    if len(action) != len(manifolds) or (reference is not None and len(reference) != len(manifolds)):
        raise ValueError(f"one action (and reference) part per component: {len(manifolds)}")
    parts = [_len_field(0x0A, episode_id.encode())]
    if step:
        parts.append(b"\x10" + varint(step))
    parts.append(_packed_doubles(0x22, np.asarray(tangent_action, dtype=np.float64).reshape(-1)))
    parts.extend(_len_field(0x2A, point(m, a)) for m, a in zip(manifolds, action))
    if reference is not None:
        parts.extend(_len_field(0x32, point(m, r)) for m, r in zip(manifolds, reference))
    if time_unix_ns:
        parts.append(b"\x38" + varint(time_unix_ns))
    return b"".join(parts)


def report_return(episode_id: str, rewards: Sequence[float], episode_return: float | None = None) -> bytes:
    """A ``ReportReturnRequest`` without a session id (fields 2 episode_id, 3 episode_return,
    4 rewards)."""
    out = _len_field(0x12, episode_id.encode())
    if episode_return is not None:
        out += b"\x19" + _DOUBLE.pack(float(episode_return))
    return out + _packed_doubles(0x22, np.asarray(rewards, dtype=np.float64).reshape(-1))


def record_steps_request(session_id: str, sender_id: str, sequence: int, steps: Sequence[bytes], returns: Sequence[bytes]) -> bytes:
    """A ``RecordStepsRequest`` from encoded ``StepRecord`` s and ``ReportReturnRequest`` s."""
    head = _len_field(0x0A, session_id.encode()) + _len_field(0x12, sender_id.encode()) + b"\x18" + varint(sequence)
    body = [b"\x22" + varint(len(s)) + s for s in steps] + [b"\x2a" + varint(len(r)) + r for r in returns]
    return head + b"".join(body)

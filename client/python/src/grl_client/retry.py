"""Retrying calls that may be retried, with jittered exponential backoff: :class:`Retrying`
wraps any :class:`~grl_client.client.Client` and is one itself, so a worker (a Gymnasium
wrapper, an SB3 run) rides out a server restart, a lost link or a failover to a standby server
without being restarted. The same rules as the Rust client's ``grl_client::retry``.

What is retried follows each RPC's ``idempotency_level`` in the proto (the RPC table of
docs/protocol.md, generated from it, lists it per RPC): ``NO_SIDE_EFFECTS`` and ``IDEMPOTENT``
calls after a transport error or ``UNAVAILABLE`` (doing them twice is harmless: a repeated step
answers the same response again, a lost start's candidate is handed out again by the episode
lease, a retried ``record_steps`` batch is recognised by its sender and sequence),
``IDEMPOTENCY_UNKNOWN`` ones (``create_session``, ``close_session``) only after ``UNAVAILABLE``
(after a transport error the server may have done it), and so is an ``act_batch`` carrying
returns (a return counted twice is refused, but the answer would hide that the first one
counted). A ``report_return`` counted but whose answer was lost is ``NOT_FOUND`` on the retry: it
is raised as the original transport error (most likely counted — not known for sure).

Every other error (invalid arguments, ``NOT_FOUND``, ``RESOURCE_EXHAUSTED``, authentication, a
malformed answer) is raised at once. Tries are bounded (:attr:`RetryPolicy.max_attempts`); the
wait after failed try k is uniform in ½…1½ × min(initial · 2^(k−1), max), so many workers that
lost the same server do not come back in lockstep — except after a refusal that says when to
come back (``UNAVAILABLE`` with a ``RetryAfter`` detail: an ``act`` start while every candidate
is in flight, :attr:`~grl_client.errors.StatusError.retry_after`): then the wait is uniform in
1…1½ × min(retry-after, max), never earlier than the server said. (A start with
``ActRequest.wait_ms`` is not refused while the server can wait for it.)
"""

from __future__ import annotations

import logging
import random
import threading
import time
from dataclasses import dataclass

from . import errors
from .client import RPCS, Client

_log = logging.getLogger(__name__)

def _retry_after_transport_error(level) -> bool:
    # protobuf's MethodOptions.IdempotencyLevel: NO_SIDE_EFFECTS = 1, IDEMPOTENT = 2.
    return level in (1, 2)


#: Retried after a transport error or UNAVAILABLE: the proto's ``idempotency_level`` is
#: ``IDEMPOTENT`` or ``NO_SIDE_EFFECTS`` (``act_batch`` only without returns, see above).
IDEMPOTENT = frozenset(op for op, (_, _, level) in RPCS.items() if _retry_after_transport_error(level) and op != "act_batch")
#: Retried after UNAVAILABLE only (``IDEMPOTENCY_UNKNOWN``).
REFUSED_ONLY = frozenset(op for op, (_, _, level) in RPCS.items() if not _retry_after_transport_error(level))


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry: ``max_attempts`` tries in all (1 = no retry), mean waits
    from ``initial_backoff`` doubling to ``max_backoff`` seconds (defaults as the Rust client's:
    8 tries, 50 ms to 2 s, about 6 s in all)."""

    max_attempts: int = 8
    initial_backoff: float = 0.05
    max_backoff: float = 2.0

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, not {self.max_attempts}")
        if not (0 <= self.initial_backoff <= self.max_backoff):
            raise ValueError("backoffs must satisfy 0 <= initial_backoff <= max_backoff")

    def mean_backoff(self, attempt: int) -> float:
        """The mean wait after failed try ``attempt`` (1-based)."""
        return min(self.initial_backoff * 2 ** min(attempt - 1, 60), self.max_backoff)


class Retrying(Client):
    """``inner`` with its retriable calls retried (see the module docs). ``sleep`` and ``rng``
    are for tests. :attr:`retries` counts the retries made."""

    def __init__(self, inner: Client, policy: RetryPolicy | None = None, *, sleep=time.sleep, rng: random.Random | None = None) -> None:
        super().__init__()
        self.inner = inner
        self.policy = policy or RetryPolicy()
        self.retries = 0
        self._sleep = sleep
        self._rng = rng or random.Random()
        self._rng_lock = threading.Lock()

    def close(self) -> None:
        self.inner.close()

    def backoff(self, attempt: int, error: errors.GrlError | None = None) -> float:
        """The wait after failed try ``attempt``: uniform in ½…1½ of its mean; after a refusal
        with the server's retry-after ``t`` (``error``), uniform in 1…1½ × min(t, max_backoff)."""
        with self._rng_lock:
            u = self._rng.random()
        hint = getattr(error, "retry_after", None)
        if hint is not None:
            return min(hint, self.policy.max_backoff) * (1.0 + 0.5 * u)
        return self.policy.mean_backoff(attempt) * (0.5 + u)

    def _retriable(self, op: str, request, e: errors.GrlError) -> bool:
        if isinstance(e, errors.Unavailable):
            return True
        if isinstance(e, errors.TransportError):
            if op == "act_batch":
                return len(request.returns) == 0
            return op in IDEMPOTENT
        return False

    def _call(self, op: str, session_id: str, request, response_type):
        self._count(op)
        lost_answer: errors.TransportError | None = None
        attempt = 1
        while True:
            try:
                return self.inner._call(op, session_id, request, response_type)
            except errors.NotFound:
                if op == "report_return" and lost_answer is not None:
                    raise errors.TransportError(
                        f"report_return: the answer was lost ({lost_answer}) and the retry found the episode closed: "
                        "the report was most likely counted (not known for sure)"
                    ) from None
                raise
            except errors.GrlError as e:
                if attempt >= self.policy.max_attempts or not self._retriable(op, request, e):
                    raise
                if isinstance(e, errors.TransportError):
                    lost_answer = e
                wait = self.backoff(attempt, e)
                _log.info("grl %s failed (%s); try %d of %d in %.0f ms", op, e, attempt + 1, self.policy.max_attempts, wait * 1e3)
                self.retries += 1
                self._sleep(wait)
                attempt += 1

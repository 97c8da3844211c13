"""Recording client-mapped steps on the server without waiting for it: :class:`AsyncRecorder`.

A wrapper that maps actions in this process (:class:`~grl_client.rl.local.LocalMapWrapper` with
``record="async"``) hands each step to an :class:`AsyncRecorder`; one background thread sends
them to the server in batches with ``RecordSteps`` (``grl.v1``; the server records and
dashboards them exactly as ``Act`` s, marked ``ClientMapped``; docs/recording.md), so the step
path never waits for the network:

* **Batches**: a batch leaves when it holds ``batch_steps`` items or its oldest item has waited
  ``max_delay`` seconds; one batch is in flight at a time, so the items reach the server in the
  order they were taken.
* **Bounded buffering, back-pressure**: at most ``max_pending`` items wait (queued or in the
  batch in flight). A step that finds the buffer full *blocks* until there is room — the
  recorder never drops a step to keep up; :attr:`DeliveryReport.blocked_seconds` says how long
  the step path waited in all.
* **Retries, idempotent**: a batch carries this recorder's ``sender_id`` and its own sequence
  number; it is sent again, with the same number, after a transport failure (the server is
  down or restarting), ``UNAVAILABLE`` (e.g. the server's recording queue is full: the server's
  back-pressure) or ``RESOURCE_EXHAUSTED``, with jittered exponential backoff, for up to
  ``retry_for`` seconds. The server recognises a batch it already recorded (a lost answer) and
  answers ``duplicate``, so retrying never records a step twice on one server run.
* **Nothing is lost silently**: a batch that cannot be delivered — its retries ran out, the
  server refused it (a bug: ``INVALID_ARGUMENT``), or the session is gone (``NOT_FOUND``: it
  was closed, or the server restarted without it) — is counted as undelivered with the reason.
  After ``NOT_FOUND`` every later item is undelivered too and :meth:`check` (called by the
  wrapper on every step) raises :class:`SessionClosed`. :meth:`close` flushes and returns a
  :class:`DeliveryReport`; when anything was not delivered it raises :class:`UndeliveredError`
  carrying the report (``raise_on_loss=False``: logs an error and returns it).

Across a server restart that resumes the session from its checkpoint (``--resume``) the
recorder reconnects (the client's channel does) and delivers what waited. A batch the old
server recorded but whose answer was lost at the restart is recorded again by the new one (its
idempotence table is not checkpointed); readers deduplicate on ``ClientMapped`` ``(sender_id,
sequence, index)``. A server killed with SIGKILL loses what its recorder had not yet flushed
(at most ``[recording] flush_interval_ms`` of messages, as for ``Act`` s) although the recorder
counted it as delivered.
"""

from __future__ import annotations

import collections
import logging
import random
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Sequence

from . import errors, native
from ._gen import grl_pb2 as pb

_log = logging.getLogger(__name__)


class SessionClosed(errors.GrlError):
    """The session the recorder records into is gone (closed, or the server restarted without
    it): the steps taken since are not recorded."""


class UndeliveredError(errors.GrlError):
    """Some steps or returns could not be delivered; :attr:`report` says how many and why."""

    def __init__(self, report: "DeliveryReport") -> None:
        super().__init__(report.summary())
        self.report = report


@dataclass
class DeliveryReport:
    """What an :class:`AsyncRecorder` did (counts since it started)."""

    #: Steps / returns handed to the recorder.
    steps_taken: int = 0
    returns_taken: int = 0
    #: Acknowledged by the server (recorded, or recognised as already recorded).
    steps_delivered: int = 0
    returns_delivered: int = 0
    #: Given up on (see :attr:`reasons`).
    steps_undelivered: int = 0
    returns_undelivered: int = 0
    #: ``RecordSteps`` calls answered (batches delivered), of them ``duplicate``.
    batches: int = 0
    duplicates: int = 0
    #: Failed attempts that were retried: ``UNAVAILABLE`` / ``RESOURCE_EXHAUSTED`` answers
    #: (the server's back-pressure) and transport failures (no server).
    refusals: int = 0
    transport_failures: int = 0
    #: Times a step found the buffer full and waited, and how long in all (seconds).
    blocked_puts: int = 0
    blocked_seconds: float = 0.0
    #: Why items were not delivered (one line per batch given up on).
    reasons: list = field(default_factory=list)
    #: The session is gone (``NOT_FOUND``).
    session_closed: bool = False

    @property
    def pending(self) -> int:
        """Items neither delivered nor given up on yet."""
        return (self.steps_taken + self.returns_taken) - (
            self.steps_delivered + self.returns_delivered + self.steps_undelivered + self.returns_undelivered
        )

    @property
    def complete(self) -> bool:
        """Everything taken was delivered."""
        return self.steps_undelivered == 0 and self.returns_undelivered == 0 and self.pending == 0

    def summary(self) -> str:
        text = (
            f"{self.steps_delivered} of {self.steps_taken} steps and {self.returns_delivered} of "
            f"{self.returns_taken} returns delivered; {self.steps_undelivered} steps and "
            f"{self.returns_undelivered} returns undelivered"
        )
        if self.pending:
            text += f", {self.pending} items still pending"
        if self.reasons:
            text += ": " + "; ".join(self.reasons[:5]) + (f" (and {len(self.reasons) - 5} more)" if len(self.reasons) > 5 else "")
        return text


#: Answers after which a batch is sent again (the server did nothing with it).
_RETRIED = (errors.Unavailable, errors.ResourceExhausted, errors.TransportError)


class AsyncRecorder:
    """Streams client-mapped steps of one session to the server (see the module docs).

    ``manifolds``: the session's action manifolds (:mod:`grl_client.spec`), to encode the
    actions and references of :meth:`step`. ``batch_steps``: most items per ``RecordSteps`` (at most the
    server's ``limits.max_record_items``, 4096 by default). ``max_delay``: seconds an item
    waits for its batch to fill. ``max_pending``: the buffer's bound, in items. ``retry_for``:
    seconds a batch is retried before it is given up (reported undelivered). ``backoff``:
    the first and the longest wait between retries, in seconds."""

    def __init__(
        self,
        client,
        session_id: str,
        manifolds: Sequence,
        *,
        batch_steps: int = 1024,
        max_delay: float = 0.05,
        max_pending: int = 8192,
        retry_for: float = 60.0,
        backoff: tuple[float, float] = (0.01, 1.0),
        sender_id: str | None = None,
    ) -> None:
        if batch_steps < 1 or max_pending < 1:
            raise ValueError("batch_steps and max_pending must be at least 1")
        if not max_delay > 0 or not retry_for >= 0:
            raise ValueError("max_delay must be > 0 and retry_for >= 0 seconds")
        self.client = client
        self.session_id = session_id
        self.manifolds = list(manifolds)
        self.batch_steps = int(batch_steps)
        self.max_delay = float(max_delay)
        self.max_pending = int(max_pending)
        self.retry_for = float(retry_for)
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.sender_id = sender_id or uuid.uuid4().hex
        self.report = DeliveryReport()
        self.last_status: pb.LearnerStatus | None = None
        self._items: collections.deque = collections.deque()
        self._in_flight = 0  # items taken by the sender thread and not settled
        self._sequence = 0
        self._cond = threading.Condition()
        self._closing = False
        self._rng = random.Random()
        self._thread = threading.Thread(target=self._run, name="grl-async-recorder", daemon=True)
        self._thread.start()

    # -- the step path ------------------------------------------------------------------------
    def _put(self, item) -> None:
        with self._cond:
            if self._closing:
                raise RuntimeError("the recorder is closed")
            if len(self._items) + self._in_flight >= self.max_pending:
                start = time.perf_counter()
                self.report.blocked_puts += 1
                while len(self._items) + self._in_flight >= self.max_pending and not self.report.session_closed:
                    self._cond.wait()
                self.report.blocked_seconds += time.perf_counter() - start
            if item[0] == "step":
                self.report.steps_taken += 1
            else:
                self.report.returns_taken += 1
            if self.report.session_closed:
                self._give_up_locked([item], "")
                return
            self._items.append((time.monotonic(), item))
            # Wake the sender only when it has something new to do: a first item starts its
            # max_delay clock, a full batch is due now. (Waking it for every item made it take
            # the GIL from the step path twice per step for nothing.)
            if len(self._items) == 1 or len(self._items) == self.batch_steps:
                self._cond.notify_all()

    def step(self, episode_id: str, step: int, tangent_action, action: Sequence, reference: Sequence | None = None) -> None:
        """Queues one step: the learner values ``tangent_action``, the manifold ``action`` (one
        numpy value per component) and optionally the ``reference`` (one value per component).
        The step is encoded at once (:func:`grl_client.native.step_record`; a value of the wrong
        shape is a ``ValueError`` here). Blocks while the buffer is full (back-pressure); never
        waits for the network otherwise."""
        self._put(("step", native.step_record(self.manifolds, episode_id, step, tangent_action, action, reference)))

    def step_encoded(self, record: bytes) -> None:
        """Queues one step already encoded as a ``StepRecord`` (e.g. by
        :meth:`grl_client.native.Mapper.map_record`, in the call that mapped it); as :meth:`step`
        otherwise."""
        self._put(("step", record))

    def steps_encoded(self, records: Sequence[bytes]) -> None:
        """Queues several encoded steps (a vector step's, from
        :meth:`grl_client.native.Mapper.map_batch_record`), in order."""
        for record in records:
            self._put(("step", record))

    def episode_end(self, episode_id: str, rewards: Sequence[float], episode_return: float | None = None) -> None:
        """Queues an episode's end: its per-step rewards (and its return; their sum when None)."""
        end = pb.ReportReturnRequest(episode_id=episode_id, rewards=[float(r) for r in rewards])
        if episode_return is not None:
            end.episode_return = float(episode_return)
        self._put(("return", end))

    def check(self) -> None:
        """Raises :class:`SessionClosed` once the server has said the session is gone."""
        if self.report.session_closed:
            raise SessionClosed(
                f"session '{self.session_id}' is gone (closed, or the server restarted without it): "
                f"steps are no longer recorded ({self.report.summary()})"
            )

    def flush(self, timeout: float | None = None) -> bool:
        """Waits until every item taken so far is delivered or given up on; ``False`` on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._cond.notify_all()
            while self._items or self._in_flight:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float | None = None, raise_on_loss: bool = True) -> DeliveryReport:
        """Flushes (up to ``timeout`` seconds; what is still pending then is given up on), stops
        the thread and returns the :class:`DeliveryReport`; raises :class:`UndeliveredError`
        when anything was not delivered (``raise_on_loss=False``: logs it instead)."""
        self.flush(timeout)
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout=max(self.retry_for, 1.0) + 30.0)
        with self._cond:
            if self._items:
                self._give_up_locked([i for _, i in self._items], "still pending when the recorder was closed")
                self._items.clear()
        report = self.report
        if not report.complete:
            if raise_on_loss:
                raise UndeliveredError(report)
            _log.error("grl async recording of session %s incomplete: %s", self.session_id, report.summary())
        return report

    # -- the sender thread --------------------------------------------------------------------
    def _give_up_locked(self, items, reason: str) -> None:
        steps = sum(1 for i in items if i[0] == "step")
        returns = len(items) - steps
        self.report.steps_undelivered += steps
        self.report.returns_undelivered += returns
        if reason and items:
            self.report.reasons.append(f"{steps} steps and {returns} returns: {reason}")
            _log.error("grl async recording: %d steps and %d returns of session %s not delivered: %s", steps, returns, self.session_id, reason)

    def _take_batch(self):
        """The next batch (waits for a full one, ``max_delay``, a flush or close); ``None`` when
        closing with nothing left."""
        with self._cond:
            while True:
                if self._items:
                    oldest = self._items[0][0]
                    due = oldest + self.max_delay
                    if len(self._items) >= self.batch_steps or self._closing or time.monotonic() >= due:
                        break
                    self._cond.wait(due - time.monotonic())
                elif self._closing:
                    return None
                else:
                    self._cond.wait()
            n = min(self.batch_steps, len(self._items))
            items = [self._items.popleft()[1] for _ in range(n)]
            self._in_flight = n
            return items

    def _request(self, items) -> pb.RecordStepsRequest:
        """The next ``RecordStepsRequest``: the items' encoded steps (parsed into it) and their
        episode ends, in order."""
        self._sequence += 1
        req = pb.RecordStepsRequest(session_id=self.session_id, sender_id=self.sender_id, sequence=self._sequence)
        for kind, payload in items:
            if kind == "step":
                req.steps.add().MergeFromString(payload)
            else:
                req.returns.append(payload)
        return req

    def _send(self, req: pb.RecordStepsRequest) -> tuple[bool, str]:
        """Sends one batch with retries; ``(delivered, reason)``."""
        first_failure = None
        attempt = 0
        while True:
            try:
                resp = self.client.record_steps(req)
            except _RETRIED as e:
                now = time.monotonic()
                first_failure = first_failure or now
                with self._cond:
                    if isinstance(e, errors.TransportError):
                        self.report.transport_failures += 1
                    else:
                        self.report.refusals += 1
                if now - first_failure >= self.retry_for:
                    return False, f"batch {req.sequence} not accepted within {self.retry_for:g} s: {e}"
                attempt += 1
                wait = min(self.backoff[1], self.backoff[0] * 2 ** min(attempt - 1, 30)) * (0.5 + self._rng.random())
                time.sleep(min(wait, max(self.retry_for - (now - first_failure), 0.0)))
                continue
            except errors.NotFound as e:
                with self._cond:
                    self.report.session_closed = True
                return False, f"the session is gone: {e}"
            except errors.GrlError as e:
                return False, f"batch {req.sequence} refused: {e}"
            with self._cond:
                self.report.batches += 1
                self.report.duplicates += int(resp.duplicate)
                if resp.HasField("status"):
                    self.last_status = resp.status
            return True, ""

    def _run(self) -> None:
        while True:
            items = self._take_batch()
            if items is None:
                return
            try:
                req = self._request(items)
                delivered, reason = self._send(req)
            except BaseException as e:  # a bug here must not lose items silently
                delivered, reason = False, f"the recorder failed: {e!r}"
            with self._cond:
                if delivered:
                    steps = sum(1 for i in items if i[0] == "step")
                    self.report.steps_delivered += steps
                    self.report.returns_delivered += len(items) - steps
                else:
                    self._give_up_locked(items, reason)
                    if self.report.session_closed and self._items:
                        rest = [i for _, i in self._items]
                        self._items.clear()
                        self._give_up_locked(rest, "the session is gone")
                self._in_flight = 0
                self._cond.notify_all()

"""Finished episodes' returns on their way to the server, and the steps that carry them: the
one return machinery of the server-mapped wrappers (:mod:`grl_client.rl.remote`).

``report="batched"`` (default): a return waits for the wrapper's next step and rides in the same
``ActBatch`` (``ActBatchRequest.returns``, reported before the step acts), so each step is one
round trip even when every episode is one step long. A return never waits longer than
``max_delay`` seconds (default 1 s, far below the server's episode lease): when no step comes —
an evaluation env between evaluations, PPO's update phase — the background thread sends it
alone. ``"async"``: each return is its own ``ReportReturn``, sent in order by the background
thread without the step waiting. ``"sync"``: each ``ReportReturn`` is sent and waited for when
the episode ends. A failed report is raised by the next step or :meth:`Returns.flush`.

Across a server restart or failover (with a :class:`~grl_client.retry.Retrying` client) some
returns are lost or of unknown outcome and some episodes are gone from the server. With
``on_lost="raise"`` (default) the error is raised, so a run never trains on silently with a
return missing from the server's record. ``on_lost="skip"``: a return whose answer was lost (a
transport error: it may or may not have been counted) or whose episode the server no longer
knows (``NOT_FOUND``), and a step of such an episode, are counted in :attr:`Returns.lost` and
logged instead of raised; the step is sent again as the first step of a new server-side
episode (the env's own episode goes on: SB3's training is unaffected, the server's record of
that episode starts at the step after the loss).
"""

from __future__ import annotations

import logging
import threading
import time

from .. import errors
from ..client import Client, return_request, unwrap_result

_log = logging.getLogger(__name__)


def _as_new_episode(request):
    """``request`` (an ``ActRequest``) as the first step of a new episode."""
    fresh = type(request)()
    fresh.CopyFrom(request)
    fresh.episode_id, fresh.step = "", 0
    return fresh


class Returns:
    """Sends finished episodes' returns as ``report`` says and acts the wrapper's steps (see the
    module docs): :meth:`finished` takes a return, :meth:`act` / :meth:`steps` act (with the
    pending returns when batched), :meth:`flush` delivers what is left, :meth:`close` flushes
    and stops the background thread. ``mode``, ``max_delay`` and ``on_lost`` are a
    :class:`~grl_client.rl.common.WrapperConfig`'s ``report``, ``report_max_delay`` and
    ``on_lost`` (checked there)."""

    def __init__(self, client: Client, mode: str = "batched", max_delay: float = 1.0, on_lost: str = "raise") -> None:
        self.client, self.mode, self.max_delay, self.on_lost = client, mode, float(max_delay), on_lost
        #: What was skipped with ``on_lost="skip"``: returns whose outcome is unknown, returns
        #: of episodes the server lost, and episodes started again on the server.
        self.lost = {"returns_unknown": 0, "returns_lost": 0, "episodes_restarted": 0}
        self._lost_lock = threading.Lock()
        self._cond = threading.Condition()
        self._pending: list = []  # ReportReturnRequests not sent yet
        self._oldest: float | None = None  # time.monotonic() of the oldest pending return
        self._sending = False  # the background thread is sending returns outside the lock
        self._error: BaseException | None = None
        self._closed = False
        self._thread = None
        if mode != "sync":
            self._thread = threading.Thread(target=self._run, name=f"grl-returns-{mode}", daemon=True)
            self._thread.start()

    # -- the background thread ----------------------------------------------------------------
    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._pending:
                    self._cond.wait()
                elif self.mode == "batched":
                    due = self._oldest + self.max_delay
                    if time.monotonic() < due:
                        self._cond.wait(due - time.monotonic())
                        continue
                    try:
                        self._send_locked([])
                    except BaseException as e:  # raised by the next step or flush
                        self._error = self._error or e
                else:
                    self._report_each_unlocked()

    def _report_each_unlocked(self) -> None:
        """``"async"``: sends the pending returns one ``ReportReturn`` each, in order, with the
        lock released while the calls run (called and returning with the lock held)."""
        todo, self._pending, self._oldest = self._pending, [], None
        self._sending = True
        self._cond.release()
        try:
            for r in todo:
                try:
                    self.client.report_return(r.session_id, r.episode_id, rewards=r.rewards)
                except BaseException as e:
                    if not self._skip_report(e):
                        self._error = self._error or e
        finally:
            self._cond.acquire()
            self._sending = False
            self._cond.notify_all()

    # -- what was lost ------------------------------------------------------------------------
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

    def _lost_episode(self, request, error: BaseException) -> bool:
        """With ``on_lost="skip"``, counts a step refused because the server no longer knows its
        episode (``error`` a ``NotFound``) and returns True: the step is to be sent again as the
        first of a new episode. Else False (raise it)."""
        if self.on_lost != "skip" or not request.episode_id or not isinstance(error, errors.NotFound):
            return False
        self._count_lost("episodes_restarted", error)
        return True

    # -- sending ------------------------------------------------------------------------------
    def _raise_error_locked(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def _send_locked(self, requests: list) -> list:
        """``"batched"``: one ``ActBatch`` with the pending returns and ``requests``; the steps'
        ``ActResult`` s."""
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

    def finished(self, session_id: str, episode_id: str, rewards: list[float]) -> None:
        """An episode ended with ``rewards``: its return goes to the server as ``report`` says."""
        if self.mode == "sync":
            try:
                self.client.report_return(session_id, episode_id, rewards=rewards)
            except BaseException as e:
                if not self._skip_report(e):
                    raise
            return
        with self._cond:
            self._pending.append(return_request(session_id, episode_id, rewards=rewards))
            if self._oldest is None:
                self._oldest = time.monotonic()
            self._cond.notify_all()

    def act_batch(self, requests: list) -> list:
        """The steps' ``ActResult`` s, in one round trip (with the pending returns when batched)."""
        with self._cond:
            self._raise_error_locked()
            if self.mode == "batched":
                return self._send_locked(requests)
        return self.client.act_batch(requests)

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

    def act(self, request):
        """One step's response (an ``ActBatch`` of one when batched, else ``Act``; a lost episode
        started again as in :meth:`steps`)."""
        if self.mode == "batched":
            return self.steps([request])[0]
        with self._cond:
            self._raise_error_locked()
        try:
            return self.client.act(request)
        except errors.NotFound as e:
            if not self._lost_episode(request, e):
                raise
            return self.client.act(_as_new_episode(request))

    def flush(self) -> None:
        """Every finished episode's return has reached the server; re-raises a failed one."""
        with self._cond:
            if self.mode == "batched":
                self._raise_error_locked()
                if self._pending:
                    self._send_locked([])
                return
            while self._pending or self._sending:
                self._cond.wait()
            self._raise_error_locked()

    def close(self) -> None:
        """Flushes, then stops the background thread."""
        try:
            self.flush()
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()
            if self._thread is not None and self._thread is not threading.current_thread():
                self._thread.join(timeout=30)

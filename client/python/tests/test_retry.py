"""``grl_client.retry.Retrying``: which calls are retried after which failures, bounded tries,
the jittered doubling backoff, the "most likely counted" report — with a scripted client — and a
worker loop over gRPC that rides out a server restarted on the same port (``--resume``)."""

from __future__ import annotations

import random
import threading
from pathlib import Path

import pytest

from grl_client import GrpcClient, envs, errors, pb, rl, spec
from grl_client.client import Client
from grl_client.retry import Retrying, RetryPolicy
from local_server import LocalServer, find_binary

REPO = Path(__file__).resolve().parents[3]


class Scripted(Client):
    """Answers each call with the next scripted outcome: an exception to raise, else a default
    response."""

    def __init__(self, outcomes) -> None:
        super().__init__()
        self.outcomes = list(outcomes)
        self.ops: list[str] = []

    def _call(self, op, session_id, request, response_type):
        self.ops.append(op)
        outcome = self.outcomes.pop(0) if self.outcomes else None
        if isinstance(outcome, BaseException):
            raise outcome
        return response_type()


def transport():
    return errors.TransportError("connection reset")


def status(code):
    return errors.status_error(code, "scripted", "test")


def retrying(outcomes, attempts=8):
    waits: list[float] = []
    c = Retrying(Scripted(outcomes), RetryPolicy(max_attempts=attempts), sleep=waits.append, rng=random.Random(1))
    return c, waits


def test_idempotent_calls_ride_out_transport_errors_and_unavailable():
    c, waits = retrying([transport(), status(errors.UNAVAILABLE), transport()])
    c.act(session_id="s", tangent_action=[0.0])
    assert c.inner.ops == ["act"] * 4 and c.retries == 3 and len(waits) == 3
    for op in (lambda: c.get_session("s"), c.list_sessions, c.checkpoint, lambda: c.echo(b"x")):
        c.inner.outcomes = [transport()]
        op()
    assert c.retries == 7


def test_tries_are_bounded_and_the_last_error_is_raised():
    c, waits = retrying([transport()] * 10, attempts=3)
    with pytest.raises(errors.TransportError):
        c.act(session_id="s")
    assert len(c.inner.ops) == 3 and len(waits) == 2


@pytest.mark.parametrize("code", [errors.INVALID_ARGUMENT, errors.NOT_FOUND, errors.RESOURCE_EXHAUSTED, errors.PERMISSION_DENIED])
def test_other_errors_are_raised_at_once(code):
    c, waits = retrying([status(code)])
    with pytest.raises(errors.StatusError):
        c.act(session_id="s")
    assert c.inner.ops == ["act"] and waits == []


def test_create_close_and_batches_with_returns_are_retried_only_when_the_server_refused():
    for call in (
        lambda c: c.create_session(pb.SessionSpec()),
        lambda c: c.close_session("s"),
        lambda c: c.report_and_act([pb.ReportReturnRequest(session_id="s", episode_id="e", episode_return=1.0)], []),
    ):
        c, _ = retrying([transport()])
        with pytest.raises(errors.TransportError):
            call(c)
        assert len(c.inner.ops) == 1, "after a transport error the server may have done it"
        c, _ = retrying([status(errors.UNAVAILABLE)])
        try:
            call(c)
        except errors.DecodeError:  # report_and_act checks the (empty scripted) answer's size
            pass
        assert len(c.inner.ops) == 2, "UNAVAILABLE: the server did nothing"
    c, _ = retrying([transport()])
    c.act_batch([pb.ActRequest(session_id="s")])  # steps only: retried
    assert len(c.inner.ops) == 2


def test_a_report_found_closed_after_a_lost_answer_is_a_transport_error():
    c, _ = retrying([transport(), status(errors.NOT_FOUND)])
    with pytest.raises(errors.TransportError, match="most likely counted"):
        c.report_return("s", "e", 1.0)
    c, _ = retrying([status(errors.UNAVAILABLE), status(errors.NOT_FOUND)])
    with pytest.raises(errors.NotFound):  # refused first: a real NOT_FOUND
        c.report_return("s", "e", 1.0)


def test_a_refusal_with_a_retry_after_is_retried_after_it_never_earlier():
    def refused(millis):
        return errors.status_error(errors.UNAVAILABLE, "all candidates in flight", "act", pb.RetryAfter(millis=millis))

    assert refused(300).retry_after == 0.3 and status(errors.UNAVAILABLE).retry_after is None
    c, waits = retrying([refused(300), refused(300), refused(60_000)])
    c.act(session_id="s")
    assert c.inner.ops == ["act"] * 4 and len(waits) == 3
    assert all(0.3 <= w <= 0.45 for w in waits[:2]), waits  # not the 25-75 ms first backoff
    assert 2.0 <= waits[2] <= 3.0, waits  # capped at max_backoff


def test_backoff_doubles_to_the_cap_with_jitter_in_half_to_one_and_a_half():
    policy = RetryPolicy(max_attempts=20, initial_backoff=0.05, max_backoff=2.0)
    assert [policy.mean_backoff(k) for k in (1, 2, 3, 6, 7, 12)] == [0.05, 0.1, 0.2, 1.6, 2.0, 2.0]
    c = Retrying(Scripted([]), policy, rng=random.Random(3))
    for k in range(1, 12):
        draws = [c.backoff(k) for _ in range(300)]
        mean = policy.mean_backoff(k)
        assert all(0.5 * mean <= d <= 1.5 * mean for d in draws)
        assert max(draws) - min(draws) > 0.8 * mean, "spread over the whole band"
    with pytest.raises(ValueError):
        RetryPolicy(max_attempts=0)


def _restarter(first: LocalServer, workdir: Path, port: str, servers: dict) -> threading.Thread:
    """A thread (not started) that stops ``first`` 0.3 s after its start (SIGTERM: final
    checkpoint) and half a second later resumes its checkpoint on the same port as
    ``servers["second"]``."""

    def restart():
        threading.Event().wait(0.3)
        assert first.stop() == 0
        threading.Event().wait(0.5)
        servers["second"] = LocalServer(find_binary(REPO), workdir, grpc_listen=f"127.0.0.1:{port}", extra_args=["--resume", str(workdir / "checkpoint.json")])

    return threading.Thread(target=restart)


def test_a_worker_rides_out_a_server_restart_on_the_same_port(tmp_path):
    """One-step episodes of an external S³ session through ``Retrying(GrpcClient)`` while the
    server is stopped (SIGTERM: final checkpoint) and another resumes it on the same port half a
    second later. No call raises but reports whose outcome is unknown (their answer was lost),
    and the resumed server counted every acknowledged report (plus at most the unknown ones)."""
    workdir = tmp_path / "srv"
    first = LocalServer(find_binary(REPO), workdir)
    port = first.grpc_addr.rsplit(":", 1)[1]
    client = Retrying(GrpcClient(first.grpc_addr, timeout=2.0), RetryPolicy(max_attempts=40, initial_backoff=0.02, max_backoff=0.3))
    comps, _ = rl.make_components(envs.WahbaQuatEnv.action_manifolds, "grl")
    session = client.create_session(spec.external_session(comps, name="restart")).session_id
    servers: dict = {}

    # The loop starts the restart itself and keeps calling until the second server has answered
    # 100 steps: calls are in flight while no server listens, whatever the machine's speed.
    thread = _restarter(first, workdir, port, servers)
    acknowledged = unknown = steps = after_restart = 0
    while steps < 400 or after_restart < 100:
        assert steps < 20_000, "the second server never came up"
        if steps == 100:
            thread.start()
        step = client.act(session_id=session, tangent_action=[0.01 * (steps % 7), 0.0, 0.0])
        try:
            client.report_return(session, step.episode_id, 1.0)
            acknowledged += 1
        except errors.TransportError as e:
            assert "most likely counted" in str(e), e
            unknown += 1
        except errors.NotFound:  # acted on the first server, reported to the second: the episode was lost
            pass
        steps += 1
        after_restart += "second" in servers
    thread.join()
    assert client.retries > 0, "the restart was ridden out by retries"
    evaluations = client.get_session(session).status.evaluations
    assert acknowledged <= evaluations <= acknowledged + unknown
    assert acknowledged > 0.75 * steps, (acknowledged, steps)
    client.close()
    assert servers["second"].stop() == 0


class Turns(envs.WahbaQuatEnv):
    """Wahba with five steps per episode (the wrapper's episodes stay open across steps)."""

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, _, truncated, info = super().step(action)
        self.t += 1
        return obs, reward, self.t >= 5, truncated, info


@pytest.mark.parametrize("report", ["batched", "async"])
def test_an_action_wrapper_with_on_lost_skip_trains_through_a_server_restart(tmp_path, report):
    """``GrlActionWrapper(Retrying(GrpcClient), on_lost="skip")`` steps five-step episodes while
    the server is stopped and another resumes it on the same port: no step raises, the episode
    open at the stop is started again on the resumed server, and the resumed server counts every
    finished episode except those whose return was lost, and at most those whose return's
    outcome is unknown besides."""
    workdir = tmp_path / "srv"
    first = LocalServer(find_binary(REPO), workdir)
    port = first.grpc_addr.rsplit(":", 1)[1]
    client = Retrying(GrpcClient(first.grpc_addr, timeout=2.0), RetryPolicy(max_attempts=40, initial_backoff=0.02, max_backoff=0.3))
    env = rl.GrlActionWrapper(Turns(n_vectors=3), client, "grl", report=report, on_lost="skip")
    servers: dict = {}

    thread = _restarter(first, workdir, port, servers)
    env.reset(seed=0)
    finished = steps = after_restart = 0
    while steps < 500 or after_restart < 100:
        assert steps < 20_000, "the second server never came up"
        if steps == 100:
            thread.start()
        _, _, terminated, _, _ = env.step([0.01 * (steps % 7), 0.0, 0.0])
        steps += 1
        after_restart += "second" in servers
        if terminated:
            finished += 1
            env.reset()
    thread.join()
    env.flush()
    lost = env.lost
    counted = client.get_session(env.session_id).status.evaluations
    assert client.retries > 0
    print(f"{report}: {finished} episodes, {counted} counted, {client.retries} retries, skipped {lost}")
    if report == "batched":  # an episode is open, or its return waits for the next step, at any time
        assert lost["episodes_restarted"] + lost["returns_lost"] + lost["returns_unknown"] >= 1, lost
    assert finished - lost["returns_lost"] - lost["returns_unknown"] <= counted <= finished - lost["returns_lost"], (finished, counted, lost)
    env.close()
    assert servers["second"].stop() == 0

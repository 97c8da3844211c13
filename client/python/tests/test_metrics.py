"""The server's ``/metrics`` endpoint during a load run: a real ``grl-server`` started with
``--metrics 127.0.0.1:0``, workers over gRPC and Zenoh driving ``Act`` / ``ReportReturn`` through
the client, scrapes parsed with the Prometheus project's own text-format parser
(``prometheus_client.parser``) while the load runs and after it. The counters must be exactly the
calls the workers made, by transport, RPC and status code; the histograms' counts the same; the
open-episode and per-session gauges the session's state; a closed session's series gone."""

from __future__ import annotations

import collections
import math
import threading
import time
import urllib.error
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from grl_client import GrpcClient, ZenohClient, errors, spec
from grl_client._gen import grl_pb2 as pb
from local_server import LocalServer, find_binary

WORKERS = 4  # two over gRPC, two over Zenoh
EPISODES = 12  # per worker, each of HORIZON steps
HORIZON = 4
SCRAPE_TIMEOUT = 10.0


@pytest.fixture(scope="module")
def metrics_server(tmp_path_factory):
    try:
        binary = find_binary()
    except FileNotFoundError as e:
        pytest.fail(str(e))
    s = LocalServer(binary, tmp_path_factory.mktemp("grl-metrics"), extra_args=["--metrics", "127.0.0.1:0"])
    assert s.metrics_addr is not None, "the server printed no metrics line"
    yield s
    assert s.stop() == 0, "grl-server did not exit cleanly on SIGTERM"


def get(addr: str, path: str = "/metrics") -> tuple[int, str, str]:
    """Status, content type and body of one GET."""
    try:
        with urllib.request.urlopen(f"http://{addr}{path}", timeout=SCRAPE_TIMEOUT) as r:
            return r.status, r.headers["Content-Type"], r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.headers["Content-Type"], e.read().decode()


def scrape(addr: str) -> dict:
    """The parsed exposition: family name -> family."""
    status, content_type, body = get(addr)
    assert status == 200, body
    assert content_type == "text/plain; version=0.0.4; charset=utf-8"
    return {f.name: f for f in text_string_to_metric_families(body)}


def samples(families: dict, family: str, sample: str | None = None) -> dict:
    """``{frozenset(labels): value}`` of one family's samples named ``sample`` (default: the
    family's own name)."""
    f = families.get(family)
    if f is None:
        return {}
    name = sample or family
    return {frozenset(s.labels.items()): s.value for s in f.samples if s.name == name}


def rpc_name(op: str) -> str:
    """The client's operation name as the server's ``rpc`` label (``report_return`` ->
    ``ReportReturn``)."""
    return "".join(w.capitalize() for w in op.split("_"))


def code_name(code: int) -> str:
    return pb.StatusCode.Name(code).removeprefix("STATUS_CODE_")


class Calls:
    """The load generator's own count of every call it made, by (transport, RPC, status code)."""

    def __init__(self) -> None:
        self.counts: collections.Counter = collections.Counter()
        self._lock = threading.Lock()

    def run(self, transport: str, client, op: str, *args, **kwargs):
        code, result = "OK", None
        try:
            result = getattr(client, op)(*args, **kwargs)
        except errors.StatusError as e:
            code = code_name(e.code)
            result = e
        with self._lock:
            self.counts[(transport, rpc_name(op), code)] += 1
        return result

    def expected(self) -> dict:
        with self._lock:
            return {frozenset({"transport": t, "rpc": r, "code": c}.items()): float(n) for (t, r, c), n in self.counts.items()}


def new_episode(transport: str, client, session_id: str, calls: Calls):
    """The first step of a new episode, retried while every candidate of the generation is out
    (``UNAVAILABLE``, counted like any answer)."""
    deadline = time.monotonic() + 60.0
    while True:
        r = calls.run(transport, client, "act", session_id=session_id, step=0)
        if not isinstance(r, errors.Unavailable):
            assert not isinstance(r, Exception), r
            return r
        assert time.monotonic() < deadline, "no candidate became free"
        time.sleep(0.005)


def worker(transport: str, client, session_id: str, calls: Calls, seed: int, done: threading.Barrier) -> None:
    """EPISODES whole episodes of HORIZON steps, one Act on a session that does not exist, and,
    once every worker is done (an open episode holds its candidate, which could stall the others'
    generation), one episode left open."""
    for e in range(EPISODES):
        episode = new_episode(transport, client, session_id, calls).episode_id
        for step in range(1, HORIZON):
            r = calls.run(transport, client, "act", session_id=session_id, episode_id=episode, step=step)
            assert not isinstance(r, Exception), r
        r = calls.run(transport, client, "report_return", session_id, episode, episode_return=float(seed * 100 + e))
        assert not isinstance(r, Exception), r
    missing = calls.run(transport, client, "act", session_id=f"no-such-session-{seed}")
    assert isinstance(missing, errors.NotFound), missing
    done.wait(timeout=60.0)
    new_episode(transport, client, session_id, calls)


def test_metrics_during_a_load_run_count_every_call(metrics_server):
    addr = metrics_server.metrics_addr
    calls = Calls()
    grpc = [GrpcClient(metrics_server.grpc_addr) for _ in range(WORKERS // 2)]
    zenoh = [ZenohClient([metrics_server.zenoh_endpoint]) for _ in range(WORKERS - WORKERS // 2)]
    try:
        components = [spec.Component(spec.Sphere3())]
        info = calls.run("grpc", grpc[0], "create_session", spec.cmaes_session(components, HORIZON, name="load \"run\"", seed=5, horizon=HORIZON))
        sid = info.session_id
        generation_size = info.status.generation_size
        assert generation_size > WORKERS, "every worker finds a pending candidate"
        fresh = scrape(addr)
        session = frozenset({"session": sid}.items())
        best, mean = samples(fresh, "grl_session_best_return")[session], samples(fresh, "grl_session_mean_return")[session]
        assert math.isinf(best) and best < 0 and math.isnan(mean), "-Inf and NaN before any return"

        clients = [("grpc", c) for c in grpc] + [("zenoh", c) for c in zenoh]
        failures: list = []
        done = threading.Barrier(WORKERS)

        def run(*args) -> None:
            try:
                worker(*args)
            except BaseException as e:  # noqa: BLE001 - reported by the test below
                failures.append(e)
                done.abort()

        threads = [threading.Thread(target=run, args=(t, c, sid, calls, i, done)) for i, (t, c) in enumerate(clients)]
        for t in threads:
            t.start()
        # Scrapes while the load runs: they parse, and no counter goes down.
        seen: dict = {}
        scrapes = 0
        deadline = time.monotonic() + 120.0
        while any(t.is_alive() for t in threads) and time.monotonic() < deadline:
            families = scrape(addr)
            scrapes += 1
            for labels, value in samples(families, "grl_rpc_handled", "grl_rpc_handled_total").items():
                assert value >= seen.get(labels, 0.0), (dict(labels), value, seen.get(labels))
                seen[labels] = value
            time.sleep(0.02)
        for t in threads:
            t.join(timeout=60.0)
            assert not t.is_alive(), "a worker did not finish"
        assert not failures, failures
        assert scrapes >= 1

        families = scrape(addr)
        expected = calls.expected()
        handled = samples(families, "grl_rpc_handled", "grl_rpc_handled_total")
        assert handled == expected, "the counters are exactly the calls made"
        reported = WORKERS * EPISODES
        assert expected[frozenset({"transport": "zenoh", "rpc": "ReportReturn", "code": "OK"}.items())] == reported / 2
        assert expected[frozenset({"transport": "grpc", "rpc": "Act", "code": "NOT_FOUND"}.items())] == WORKERS / 2

        # The histograms count the same calls; their buckets are cumulative up to +Inf.
        assert samples(families, "grl_rpc_duration_seconds", "grl_rpc_duration_seconds_count") == expected
        buckets = collections.defaultdict(list)
        for s in families["grl_rpc_duration_seconds"].samples:
            if s.name == "grl_rpc_duration_seconds_bucket":
                labels = dict(s.labels)
                le = float(labels.pop("le"))
                buckets[frozenset(labels.items())].append((le, s.value))
        assert set(buckets) == set(expected)
        for labels, series in buckets.items():
            series.sort()
            values = [v for _, v in series]
            assert values == sorted(values), (dict(labels), series)
            assert series[-1] == (float("inf"), expected[labels])
        sums = samples(families, "grl_rpc_duration_seconds", "grl_rpc_duration_seconds_sum")
        assert all(v > 0 for v in sums.values())

        # The sessions' gauges: one episode left open per worker, the generations completed.
        assert samples(families, "grl_sessions")[frozenset()] == 1
        assert samples(families, "grl_open_episodes")[frozenset()] == WORKERS
        assert samples(families, "grl_session_open_episodes")[session] == WORKERS
        now = calls.run("grpc", grpc[0], "get_session", sid)
        generation = samples(families, "grl_session_generation")[session]
        assert generation == now.status.generation == reported // generation_size
        assert samples(families, "grl_session_evaluations")[session] == generation * generation_size
        assert samples(families, "grl_session_generation_size")[session] == generation_size
        assert samples(families, "grl_session_episodes_started", "grl_session_episodes_started_total")[session] == reported + WORKERS
        assert samples(families, "grl_session_best_return")[session] == now.status.best_return
        info = samples(families, "grl_session_info")
        assert info == {frozenset({"session": sid, "name": 'load "run"', "learner": "cmaes"}.items()): 1.0}
        assert samples(families, "grl_health_serving")[frozenset()] == 1
        assert samples(families, "grl_journal_seq")[frozenset()] >= reported + 1, "every return and the creation"

        calls.run("grpc", grpc[0], "close_session", sid)
        after = scrape(addr)
        assert samples(after, "grl_sessions")[frozenset()] == 0
        for f in after.values():
            for s in f.samples:
                assert s.labels.get("session") != sid, f"{s.name} still has the closed session"
        assert samples(after, "grl_rpc_handled", "grl_rpc_handled_total") == calls.expected()
    finally:
        for c in grpc + zenoh:
            c.close()


def test_other_paths_are_not_found(metrics_server):
    status, _, _ = get(metrics_server.metrics_addr, "/")
    assert status == 404
    status, _, _ = get(metrics_server.metrics_addr, "/metrics/extra")
    assert status == 404

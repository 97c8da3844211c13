"""Owner-routed sessions through the Python Zenoh client: a plain Zenoh router (the
``eclipse-zenoh`` wheel in router mode, what ``zenohd`` runs) and two real ``grl-server``
processes A and B, peers connected to it, each with ``--metrics``. A session created on B
over gRPC is routed to B's own queryable (declared within the reconciler's 200 ms). Zenoh calls
on it from a client connected to A reach B alone: the
servers' ``grl_rpc_handled`` counters (parsed with ``prometheus_client``'s own parser) show
every ``Act`` answered by B and none by A; a session no server holds is ``NOT_FOUND`` through
every server's fallback."""

from __future__ import annotations

import socket
import time
import urllib.request

import zenoh

import pytest
from prometheus_client.parser import text_string_to_metric_families

from grl_client import GrpcClient, ZenohClient, errors, spec
from local_server import LocalServer, find_binary

CALLS = 25


def zenoh_acts(metrics_addr: str) -> float:
    """Zenoh ``Act`` calls the server answered, any code."""
    with urllib.request.urlopen(f"http://{metrics_addr}/metrics", timeout=10) as r:
        body = r.read().decode()
    total = 0.0
    for family in text_string_to_metric_families(body):
        if family.name != "grl_rpc_handled":
            continue
        for s in family.samples:
            if s.name == "grl_rpc_handled_total" and s.labels.get("transport") == "zenoh" and s.labels.get("rpc") == "Act":
                total += s.value
    return total


@pytest.fixture(scope="module")
def two_servers(tmp_path_factory):
    try:
        binary = find_binary()
    except FileNotFoundError as e:
        pytest.fail(str(e))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(conf)
    peer = ["--zenoh-mode", "peer", "--zenoh-connect", endpoint, "--metrics", "127.0.0.1:0"]
    a = LocalServer(binary, tmp_path_factory.mktemp("grl-a"), extra_args=peer)
    b = LocalServer(binary, tmp_path_factory.mktemp("grl-b"), extra_args=peer)
    yield endpoint, a, b
    b.stop()
    a.stop()
    router.close()


def test_a_session_is_served_by_its_owner_alone(two_servers):
    router, a, b = two_servers
    at_b = GrpcClient(b.grpc_addr, timeout=5.0)
    at_router = ZenohClient([router], timeout=5.0)
    try:
        created = at_b.create_session(spec.external_session([spec.Component(spec.Sphere3())], name="routed")).session_id
        # B's reconciler declares the session's queryable within 200 ms, and the declaration
        # reaches the router A shortly after.
        deadline = time.monotonic() + 10.0
        while True:
            try:
                at_router.get_session(created)
                break
            except errors.GrlError:
                assert time.monotonic() < deadline, "the router's client never reached B's session"
                time.sleep(0.05)
        time.sleep(1.0)
        before = (zenoh_acts(a.metrics_addr), zenoh_acts(b.metrics_addr))
        episode = ""
        for step in range(CALLS):
            r = at_router.act(session_id=created, episode_id=episode, step=step, tangent_action=[0.0, 0.01, 0.0])
            episode = r.episode_id
        after = (zenoh_acts(a.metrics_addr), zenoh_acts(b.metrics_addr))
        assert after[1] - before[1] == CALLS, f"B answered {after[1] - before[1]} of {CALLS} Acts"
        assert after[0] - before[0] == 0, f"A answered {after[0] - before[0]} Acts of a session it does not hold"
        # No server holds this one: every fallback answers NOT_FOUND, once each.
        with pytest.raises(errors.NotFound):
            at_router.act(session_id="held-nowhere", tangent_action=[0.0, 0.0, 0.0])
        final = (zenoh_acts(a.metrics_addr), zenoh_acts(b.metrics_addr))
        assert (final[0] - after[0], final[1] - after[1]) == (1, 1), "an unheld session's query reaches every server once"
        at_b.close_session(created)
    finally:
        at_router.close()
        at_b.close()

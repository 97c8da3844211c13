"""The client against a real grl-server, over gRPC and Zenoh: every operation, the mapping the
server returns compared with independent numpy formulas, and typed errors carrying the server's
message."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

import grl_client as g
from grl_client import spec

import reference_geometry as geo


def external(client, *components, name="test"):
    return client.create_session(spec.external_session(list(components), name=name))


def test_session_lifecycle(client):
    info = external(client, spec.Component(spec.Sphere3()), spec.Component(spec.Spd(3), "cholesky"), spec.Component(spec.Euclidean(2), "passthrough"))
    assert info.action_dim == 3 + 6 + 2
    assert info.spec.learner.WhichOneof("kind") == "external"
    assert client.get_session(info.session_id).session_id == info.session_id
    assert info.session_id in [s.session_id for s in client.list_sessions()]
    closed = client.close_session(info.session_id)
    assert closed.session_id == info.session_id
    with pytest.raises(g.NotFound) as e:
        client.get_session(info.session_id)
    assert info.session_id in e.value.message


def test_echo_and_checkpoint(client):
    assert client.echo(b"\x00grl\xff") == b"\x00grl\xff"
    ck = client.checkpoint()
    assert ck.path.endswith("checkpoint.json")


def test_act_maps_like_the_formulas(client):
    rng = np.random.default_rng(1)
    base = rng.standard_normal(4)
    base /= np.linalg.norm(base)
    grl = external(client, spec.Component(spec.Sphere3(), "grl", base=base)).session_id
    gpp = external(client, spec.Component(spec.Sphere3(), "gpp", base=base)).session_id
    spd_base = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 0.5]])
    spd = external(client, spec.Component(spec.Spd(3), "grl", base=spd_base)).session_id
    chol = external(client, spec.Component(spec.Spd(3), "cholesky", base=spd_base)).session_id
    for _ in range(5):
        c = rng.uniform(-1, 1, 3)
        r = client.act(session_id=grl, tangent_action=c)
        q = spec.from_point(r.action[0])
        want = geo.sphere_exp_coords(base, c)
        want = want if np.dot(want, base) >= 0 else -want  # returned on the base's hemisphere
        np.testing.assert_allclose(q, want, atol=1e-12)
        np.testing.assert_allclose(list(r.tangent_action), c, atol=0)
        client.report_return(grl, r.episode_id, episode_return=0.0)

        x = rng.uniform(-1, 1, 4)
        r = client.act(session_id=gpp, tangent_action=x)
        np.testing.assert_allclose(spec.from_point(r.action[0]), (base + x) / np.linalg.norm(base + x), atol=1e-12)
        client.report_return(gpp, r.episode_id, rewards=[0.5, 0.25])

        v = rng.uniform(-1, 1, 6)
        r = client.act(session_id=spd, tangent_action=v)
        np.testing.assert_allclose(spec.from_point(r.action[0]), geo.spd_exp_coords(spd_base, v), rtol=1e-10, atol=1e-12)
        client.report_return(spd, r.episode_id, episode_return=1.0)

        r = client.act(session_id=chol, tangent_action=v)
        np.testing.assert_allclose(spec.from_point(r.action[0]), geo.cholesky_param(spd_base, v), rtol=1e-10, atol=1e-12)
        client.report_return(chol, r.episode_id, episode_return=1.0)
    status = client.get_session(gpp).status
    assert status.evaluations == 5
    assert status.best_return == pytest.approx(0.75)


def test_trajectory_steps_and_retry(client):
    sid = external(client, spec.Component(spec.Sphere3(), "grl", local="previous_action")).session_id
    r0 = client.act(session_id=sid, tangent_action=[0.1, 0.0, 0.0])
    r1 = client.act(session_id=sid, episode_id=r0.episode_id, step=1, tangent_action=[0.1, 0.0, 0.0])
    # previous_action base: transported coordinates walk the geodesic about x: 2 * 0.1 rad twice.
    np.testing.assert_allclose(spec.from_point(r1.action[0]), [math.cos(0.2), math.sin(0.2), 0, 0], atol=1e-12)
    again = client.act(session_id=sid, episode_id=r0.episode_id, step=1, tangent_action=[0.1, 0.0, 0.0])
    assert again == r1  # a repeated step returns the same answer
    with pytest.raises(g.FailedPrecondition) as e:
        client.act(session_id=sid, episode_id=r0.episode_id, step=5, tangent_action=[0.1, 0.0, 0.0])
    assert e.value.code == g.errors.FAILED_PRECONDITION and e.value.message
    client.report_return(sid, r0.episode_id, rewards=[1.0, 2.0])


BAD_INPUTS = [
    ("wrong dimension", dict(tangent_action=[0.1, 0.2]), g.InvalidArgument, "expected 3 values, got 2"),
    ("NaN", dict(tangent_action=[0.1, float("nan"), 0.0]), g.InvalidArgument, "tangent_action"),
    ("infinity", dict(tangent_action=[0.1, float("inf"), 0.0]), g.InvalidArgument, "tangent_action"),
    ("non-unit reference", dict(tangent_action=[0.0, 0.0, 0.0], reference=[spec.to_point(spec.Sphere3(), [2.0, 0, 0, 0])]), g.InvalidArgument, "reference"),
    ("reference of the wrong manifold", dict(tangent_action=[0.0, 0.0, 0.0], reference=[spec.to_point(spec.Euclidean(2), [1.0, 0.0])]), g.InvalidArgument, "reference"),
]


@pytest.mark.parametrize("what,kwargs,exc,fragment", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_raises_the_typed_error_with_the_servers_message(client, grpc_client, what, kwargs, exc, fragment):
    sid = external(client, spec.Component(spec.Sphere3())).session_id
    with pytest.raises(exc) as e:
        client.act(session_id=sid, **kwargs)
    assert e.value.code == exc.CODE
    assert fragment in e.value.message, e.value.message
    assert str(e.value).startswith(g.errors._CODE_NAMES[exc.CODE])
    # The same request over gRPC gets the same message (the Zenoh error carries it unchanged).
    with pytest.raises(exc) as e2:
        grpc_client.act(session_id=sid, **kwargs)
    assert e2.value.message == e.value.message
    # A rejected call changes nothing: the session still serves a good step.
    assert client.act(session_id=sid, tangent_action=[0.0, 0.0, 0.0]).action[0].quaternion.w == 1.0


def test_unknown_session_and_episode(client):
    with pytest.raises(g.NotFound) as e:
        client.act(session_id="no-such-session", tangent_action=[0.0, 0.0, 0.0])
    assert "no-such-session" in e.value.message
    sid = external(client, spec.Component(spec.Sphere3())).session_id
    with pytest.raises(g.NotFound):
        client.report_return(sid, "no-such-episode", episode_return=1.0)


def test_bad_session_spec(client):
    bad = spec.external_session([spec.Component(spec.Spd(3), "grl", base=-np.eye(3))])
    with pytest.raises(g.InvalidArgument) as e:
        client.create_session(bad)
    assert e.value.message


def test_act_batch_items_fail_independently(client):
    sid = external(client, spec.Component(spec.Sphere3())).session_id
    results = client.act_batch(
        [
            g.act_request(sid, tangent_action=[0.0, 0.0, 0.5]),
            g.act_request(sid, tangent_action=[0.0, 0.5]),
            g.act_request("no-such-session", tangent_action=[0.0, 0.0, 0.5]),
        ]
    )
    assert len(results) == 3
    r = g.unwrap_result(results[0])
    np.testing.assert_allclose(spec.from_point(r.action[0]), [math.cos(0.5), 0, 0, math.sin(0.5)], atol=1e-12)
    with pytest.raises(g.InvalidArgument) as e:
        g.unwrap_result(results[1])
    assert "expected 3 values, got 2" in e.value.message
    with pytest.raises(g.NotFound):
        g.unwrap_result(results[2])


def test_zenoh_refuses_wildcard_session_ids_locally(zenoh_client):
    before = zenoh_client.calls["act"]
    for bad in ["", "a/b", "*", "x$*", "x?y", "x#y"]:
        with pytest.raises(g.InvalidArgument):
            zenoh_client.act(session_id=bad, tangent_action=[0.0, 0.0, 0.0])
    assert zenoh_client.calls["act"] == before  # nothing was sent


def test_zenoh_tells_not_here_from_the_holders_not_found(zenoh_client):
    """A server that does not hold a session marks its NOT_FOUND (Error.session_unknown); for a
    session this client saw held, answers only of that kind mean its holder did not answer."""
    from grl_client import client as gc
    from grl_client import errors

    # End to end: a session the server holds is remembered; an unknown id is plain NotFound.
    sid = external(zenoh_client, spec.Component(spec.Sphere3())).session_id
    assert sid in zenoh_client._known
    with pytest.raises(g.NotFound):
        zenoh_client.act(session_id="never-held", tangent_action=[0.0, 0.0, 0.0])
    assert "never-held" not in zenoh_client._known
    with pytest.raises(g.NotFound):  # the holder's own NOT_FOUND (no such episode)
        zenoh_client.report_return(sid, "no-such-episode", episode_return=1.0)
    # The choice among answers, as when the holder has gone away.
    not_here = gc._NotHeld(errors.status_error(errors.NOT_FOUND, f"session '{sid}' not found", "act"))
    with pytest.raises(g.NotFound):
        zenoh_client._choose("k", [not_here], known=False)
    with pytest.raises(g.TransportError):
        zenoh_client._choose("k", [not_here], known=True)
    holder = errors.status_error(errors.NOT_FOUND, "no such episode", "act")
    with pytest.raises(g.NotFound):
        zenoh_client._choose("k", [not_here, holder], known=True)
    # In a batch the server marks the item of a session it does not hold. A batch with an item
    # of a session this client saw held but that no answering server holds (its holder gone) is
    # a transport error as a whole; its other items may have been acted on.
    step = lambda s: g.pb.ActRequest(session_id=s, tangent_action=[0.0, 0.0, 0.0])  # noqa: E731
    results = zenoh_client.act_batch([step("never-held"), step(sid)])
    assert results[0].error.code == errors.NOT_FOUND and results[0].error.session_unknown
    assert results[1].WhichOneof("result") == "response"
    zenoh_client._remember("gone-away")
    with pytest.raises(g.TransportError, match="gone-away"):
        zenoh_client.act_batch([step(sid), step("gone-away")])
    zenoh_client.close_session(sid)
    assert sid not in zenoh_client._known


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_transport_errors():
    c = g.GrpcClient(f"127.0.0.1:{_free_port()}", timeout=2.0)
    with pytest.raises(g.TransportError):
        c.echo()
    c.close()
    for bad in ["udp/127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0", 'tcp/"x":1']:
        with pytest.raises(g.TransportError):
            g.ZenohClient([bad])
    with pytest.raises(g.TransportError):
        g.ZenohClient([])
    with pytest.raises(g.TransportError) as e:
        g.ZenohClient([f"tcp/127.0.0.1:{_free_port()}"])  # nothing listens there
    assert "cannot connect" in str(e.value)
    with pytest.raises(ValueError):
        g.connect("http://127.0.0.1:1")


def test_connect_urls(server):
    with g.connect(f"grpc://{server.grpc_addr}") as c:
        assert c.echo(b"a") == b"a"
    with g.connect(f"zenoh://{server.zenoh_endpoint}") as c:
        assert c.echo(b"b") == b"b"


def test_calls_are_counted(client):
    before = client.calls["echo"]
    for _ in range(3):
        client.echo()
    assert client.calls["echo"] - before == 3


def test_every_proto_status_code_has_its_exception_class():
    """The proto's StatusCode enum is the one list of codes, gRPC's table: every code has its
    gRPC name in the message, and each code the server sends maps to its own StatusError
    subclass."""
    from grl_client import errors
    from grl_client._gen import grl_pb2

    codes = {v.number: v.name for v in grl_pb2.DESCRIPTOR.enum_types_by_name["StatusCode"].values}
    assert codes.pop(0) == "STATUS_CODE_OK"
    assert sorted(codes) == list(range(1, 17)), "gRPC's table (grpc/doc/statuscodes.md)"
    server_codes = [3, 5, 7, 8, 9, 13, 14, 16]
    for number, name in codes.items():
        err = errors.status_error(number, "why")
        assert str(err) == f"{name.removeprefix('STATUS_CODE_')}: why"
        if number in server_codes:
            assert type(err) is not errors.StatusError and err.CODE == number, name
        else:
            assert type(err) is errors.StatusError, name


def test_a_failed_candidate_carries_its_detail(client):
    """An ``act`` whose candidate's action cannot be formed (CMA-ES with σ₀ = 25 on SPD(2)) raises
    ``FailedPrecondition`` with the ``FailedCandidate`` detail — generation, candidate, reason —
    over gRPC (``grpc-status-details-bin``) and Zenoh (the error payload) alike; it survives
    pickling (a worker process raising it)."""
    import pickle

    info = client.create_session(spec.cmaes_session([spec.Component(spec.Spd(2))], 1, seed=3, sigma0=25.0, horizon=1))
    lam = info.status.generation_size
    failed = []
    for attempt in range(3 * lam):
        try:
            r = client.act(session_id=info.session_id)
        except g.FailedPrecondition as e:
            f = e.failed_candidate
            assert f is not None, e
            assert (f.generation, f.candidate < lam) == (attempt // lam, True), f
            assert "cannot be formed" in f.reason
            assert pickle.loads(pickle.dumps(e)).failed_candidate == f
            failed.append((f.generation, f.candidate))
            continue
        client.report_return(info.session_id, r.episode_id, 0.0)
    assert failed, "σ₀ = 25 on SPD(2) fails some candidates"
    assert len(set(failed)) == len(failed)
    assert client.get_session(info.session_id).status.generation == 3


def test_a_start_waits_for_the_next_generation_or_is_refused_with_a_hint(client):
    """With every candidate in flight, a start without ``wait_ms`` raises ``Unavailable`` with the
    server's ``retry_after``; a start with ``wait_ms`` is answered once the generation's last
    return arrives, with a candidate of the next generation; one whose wait passes raises the
    refusal (over gRPC and Zenoh, whose call timeouts grow by the wait)."""
    import threading

    info = client.create_session(spec.cmaes_session([spec.Component(spec.Sphere3())], 1, seed=4, horizon=1))
    sid, lam = info.session_id, info.status.generation_size
    running = [client.act(session_id=sid) for _ in range(lam)]
    with pytest.raises(g.Unavailable) as refused:
        client.act(session_id=sid)
    assert refused.value.retry_after is not None and refused.value.retry_after >= 0.001, refused.value
    answer = {}
    waiter = threading.Thread(target=lambda: answer.update(r=client.act(session_id=sid, wait_ms=30_000)))
    waiter.start()
    for r in running:
        assert "r" not in answer, "answered before the generation turned"
        client.report_return(sid, r.episode_id, 1.0)
    waiter.join(timeout=60)
    assert answer["r"].generation == 1 and answer["r"].step == 0
    for _ in range(lam - 1):
        client.act(session_id=sid)
    with pytest.raises(g.Unavailable) as passed:
        client.act(session_id=sid, wait_ms=100)
    assert passed.value.retry_after is not None

"""``grl_client.wire``: the hand-written encoding of the recorder's messages parses, with the
generated protobuf classes, to exactly the message the protobuf runtime builds from the same
values — for every manifold kind, random values (zeros, negative zero, extremes included),
optional fields set and unset."""

from __future__ import annotations

import numpy as np
import pytest

from grl_client import pb, wire
from grl_client.spec import Euclidean, Spd, Sphere3, to_point

MANIFOLDS = [Sphere3(), Spd(1), Spd(3), Euclidean(1), Euclidean(5)]


def random_value(m, rng):
    if isinstance(m, Sphere3):
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)
    if isinstance(m, Spd):
        b = rng.normal(size=(m.dim, m.dim))
        return b @ b.T + np.eye(m.dim)
    return rng.normal(size=m.dim) * 10.0 ** rng.integers(-300, 300)


def runtime_step(ms, episode_id, step, x, action, reference, t) -> pb.StepRecord:
    st = pb.StepRecord(episode_id=episode_id, step=step, time_unix_ns=t)
    st.tangent_action.extend(np.asarray(x, float).tolist())
    st.action.extend(to_point(m, a) for m, a in zip(ms, action))
    if reference is not None:
        st.reference.extend(to_point(m, r) for m, r in zip(ms, reference))
    return st


@pytest.mark.parametrize("seed", range(40))
def test_step_records_parse_to_the_runtimes_message(seed):
    rng = np.random.default_rng(seed)
    ms = [MANIFOLDS[i] for i in rng.integers(0, len(MANIFOLDS), rng.integers(1, 4))]
    action = [random_value(m, rng) for m in ms]
    reference = None if seed % 3 == 0 else [random_value(m, rng) for m in ms]
    x = rng.normal(size=rng.integers(0, 12))
    if seed % 4 == 1 and x.size:
        x[0] = -0.0
    if seed % 5 == 2:  # zeros inside points too
        action = [np.zeros_like(a) if isinstance(m, Euclidean) else a for m, a in zip(ms, action)]
    step = 0 if seed % 2 else int(rng.integers(1, 2**32))
    t = 0 if seed % 7 == 0 else int(rng.integers(1, 2**63))
    episode_id = "é-" * int(rng.integers(0, 40)) + str(seed)
    got = pb.StepRecord.FromString(wire.step_record(ms, episode_id, step, x, action, reference, t))
    want = runtime_step(ms, episode_id, step, x, action, reference, t)
    assert got == want
    np.testing.assert_array_equal(np.array(got.tangent_action), x)  # bit for bit, -0.0 included
    assert [np.signbit(v) for v in got.tangent_action] == [bool(np.signbit(v)) for v in x]


@pytest.mark.parametrize("ret", [None, 0.0, -1.5, 1e300])
def test_returns_and_whole_requests_parse_to_the_runtimes_message(ret):
    rng = np.random.default_rng(7)
    rewards = rng.normal(size=5).tolist()
    got = pb.ReportReturnRequest.FromString(wire.report_return("ep-3", rewards, ret))
    want = pb.ReportReturnRequest(episode_id="ep-3", rewards=rewards)
    if ret is not None:
        want.episode_return = ret
    assert got == want and got.HasField("episode_return") == (ret is not None)
    ms = [Sphere3()]
    steps = [wire.step_record(ms, f"e-{i}", i, [0.1 * i], [np.array([1.0, 0, 0, 0])], None, 10 + i) for i in range(3)]
    req = pb.RecordStepsRequest.FromString(
        wire.record_steps_request("session-1", "sender-9", 2**40 + 3, steps, [wire.report_return("ep-3", rewards, ret)])
    )
    assert (req.session_id, req.sender_id, req.sequence) == ("session-1", "sender-9", 2**40 + 3)
    assert [s.episode_id for s in req.steps] == ["e-0", "e-1", "e-2"] and list(req.returns) == [want]
    assert req.steps[1] == runtime_step(ms, "e-1", 1, [0.1], [np.array([1.0, 0, 0, 0])], None, 11)


def test_varints_and_shapes():
    for n in [0, 1, 127, 128, 300, 2**32, 2**63 - 1]:
        assert pb.StepRecord.FromString(b"\x10" + wire.varint(n) if n < 2**32 else b"\x38" + wire.varint(n)) in (
            pb.StepRecord(step=n) if n < 2**32 else pb.StepRecord(time_unix_ns=n),
        )
    with pytest.raises(ValueError, match="shape"):
        wire.point(Sphere3(), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        wire.point(Spd(2), np.eye(3))
    with pytest.raises(ValueError, match="one action"):
        wire.step_record([Sphere3()], "e", 0, [0.0], [], None, 0)

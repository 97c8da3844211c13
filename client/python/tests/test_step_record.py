"""The package's one encoder of step records (the extension's, :func:`grl_client.native.step_record`
and ``Mapper.map_record``): what it writes parses, with the generated protobuf classes, to exactly
the message the protobuf runtime builds from the same values — for every manifold kind, random
values (zeros, negative zero, extremes included), optional fields set and unset — and the
recorder's ``RecordStepsRequest`` carries the encoded steps and the episode ends unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from grl_client import native, pb
from grl_client.recorder import AsyncRecorder
from grl_client.spec import Euclidean, Spd, Sphere3, to_point

pytestmark = pytest.mark.skipif(not native.AVAILABLE, reason=f"extension not built: {native.IMPORT_ERROR}")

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
    got = pb.StepRecord.FromString(native.step_record(ms, episode_id, step, x, action, reference, t))
    want = runtime_step(ms, episode_id, step, x, action, reference, t)
    assert got == want
    np.testing.assert_array_equal(np.array(got.tangent_action), x)  # bit for bit, -0.0 included
    assert [np.signbit(v) for v in got.tangent_action] == [bool(np.signbit(v)) for v in x]


class _Capture:
    """A client that keeps the ``RecordStepsRequest`` s it is sent and acknowledges them."""

    def __init__(self) -> None:
        self.requests: list = []

    def record_steps(self, request):
        self.requests.append(request)
        return pb.RecordStepsResponse()


@pytest.mark.parametrize("ret", [None, 0.0, -1.5, 1e300])
def test_returns_and_whole_requests_parse_to_the_runtimes_message(ret):
    rng = np.random.default_rng(7)
    rewards = rng.normal(size=5).tolist()
    want = pb.ReportReturnRequest(episode_id="ep-3", rewards=rewards)
    if ret is not None:
        want.episode_return = ret
    ms = [Sphere3()]
    client = _Capture()
    rec = AsyncRecorder(client, "session-1", ms, sender_id="sender-9", max_delay=0.5)
    for i in range(3):
        rec.step_encoded(native.step_record(ms, f"e-{i}", i, [0.1 * i], [np.array([1.0, 0, 0, 0])], None, 10 + i))
    rec.episode_end("ep-3", rewards, ret)
    assert rec.close().complete
    (req,) = client.requests
    got = req.returns[0]
    assert got == want and got.HasField("episode_return") == (ret is not None)
    assert (req.session_id, req.sender_id, req.sequence) == ("session-1", "sender-9", 1)
    assert [s.episode_id for s in req.steps] == ["e-0", "e-1", "e-2"] and list(req.returns) == [want]
    assert req.steps[1] == runtime_step(ms, "e-1", 1, [0.1], [np.array([1.0, 0, 0, 0])], None, 11)


def test_varints_and_shapes():
    for n in [0, 1, 127, 128, 300, 2**32 - 1, 2**32, 2**63 - 1]:
        step, t = (n, 0) if n < 2**32 else (0, n)
        assert pb.StepRecord.FromString(native.step_record([], "", step, [], [], None, t)) in (
            pb.StepRecord(step=n) if n < 2**32 else pb.StepRecord(time_unix_ns=n),
        )
    with pytest.raises(ValueError, match="shape"):
        native.step_record([Sphere3()], "e", 0, [0.0], [np.zeros(3)], None, 0)
    with pytest.raises(ValueError, match="shape"):
        native.step_record([Spd(2)], "e", 0, [0.0], [np.eye(3)], None, 0)
    with pytest.raises(ValueError, match="parts for 1 action components"):
        native.step_record([Sphere3()], "e", 0, [0.0], [], None, 0)

"""The committed generated code equals what grpcio-tools makes from proto/grl/v1/grl.proto now."""

import re
from pathlib import Path

import grl_client
import codegen

REPO = Path(__file__).resolve().parents[3]
COMMITTED = Path(grl_client.__file__).resolve().parent / "_gen"


def test_generated_code_matches_the_proto(tmp_path):
    written = codegen.generate(REPO / "proto", tmp_path)
    assert [p.name for p in written] == list(codegen.GENERATED)
    for name in codegen.GENERATED:
        fresh = (tmp_path / name).read_text()
        committed = (COMMITTED / name).read_text()
        assert fresh == committed, (
            f"grl_client/_gen/{name} is out of date with proto/grl/v1/grl.proto; "
            "regenerate with `python tools/codegen.py` in client/python"
        )


def test_drift_is_detected(tmp_path):
    """A changed proto produces different code (the comparison above can fail)."""
    proto = tmp_path / "proto" / "grl" / "v1"
    proto.mkdir(parents=True)
    text = (REPO / "proto" / "grl" / "v1" / "grl.proto").read_text()
    (proto / "grl.proto").write_text(text.replace("message EchoRequest {\n  bytes payload = 1;", "message EchoRequest {\n  bytes payload = 1;\n  uint32 extra = 2;"))
    written = codegen.generate(tmp_path / "proto", tmp_path / "out")
    assert written[0].read_text() != (COMMITTED / "grl_pb2.py").read_text()


def test_descriptor_is_the_repo_proto():
    pb = grl_client.pb
    assert pb.DESCRIPTOR.name == "grl/v1/grl.proto"
    assert pb.DESCRIPTOR.package == "grl.v1"
    assert "reference" in pb.ActRequest.DESCRIPTOR.fields_by_name
    assert pb.ActRequest.DESCRIPTOR.fields_by_name["reference"].number == 7
    # The methods as the proto's text declares them (read here with a regular expression, not
    # through any compiler), in order: a stale _gen differs.
    text = (REPO / "proto" / "grl" / "v1" / "grl.proto").read_text()
    service = text.split("service GrlService {", 1)[1]
    declared = re.findall(r"^\s*rpc\s+(\w+)\s*\(\s*(\w+)\s*\)\s*returns\s*\(\s*(\w+)\s*\)", service, re.M)
    assert len(declared) >= 10
    assert [(m.name, m.input_type.name, m.output_type.name) for m in pb.DESCRIPTOR.services_by_name["GrlService"].methods] == [
        tuple(d) for d in declared
    ]


def test_rpc_options_are_the_documented_roles_and_retry_rules():
    """The method options as protoc (grpcio-tools) compiled them — an independent compiler of the
    proto the Rust build reads with protox — say what docs/security.md's role table says, and
    the Python client's retry sets and Zenoh keys follow them."""
    from grl_client import client, retry

    pb = grl_client.pb
    table = (REPO / "docs" / "security.md").read_text().split("## Roles per RPC")[1]
    lines = table.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("| `"))
    rows = []
    for line in lines[first:]:
        if not line.startswith("| `"):
            break
        rows.append(line.split("|"))
    documented = {cells[1].strip().strip("`"): cells[2].strip() for cells in rows}
    roles = {name: rules.role for name, rules, _ in client.RPCS.values()}
    assert set(documented) == set(roles), "one row per RPC"
    for name, worker in documented.items():
        assert worker == ("yes" if roles[name] == pb.ROLE_WORKER else "no"), name
    assert retry.IDEMPOTENT | retry.REFUSED_ONLY | {"act_batch"} == set(client.RPCS)
    assert retry.REFUSED_ONLY == {op for op, (_, _, level) in client.RPCS.items() if level == 0}
    assert client.zenoh_key("act", "s1") == "grl/v1/sessions/s1/act"
    assert client.zenoh_key("echo") == "grl/v1/echo"


class _Captured(grl_client.client.Client):
    """A client whose transport records what it was asked to send."""

    def __init__(self):
        super().__init__()
        self.sent = []

    def _call(self, op, session_id, request, response_type):
        self.sent.append((op, session_id, request, response_type))
        return response_type()


def test_every_rpc_is_a_client_method_with_the_proto_types():
    """A method per RPC, hand-written or generated from the descriptor, and ``call`` routes a
    request by the RPC's options: the session id from the request for per-session RPCs, none for
    global ones; the response type the proto names."""
    from grl_client import client

    c = _Captured()
    for op, (request_type, response_type) in client.MESSAGES.items():
        assert callable(getattr(c, op)), op
        request = request_type(session_id="s-7") if "session_id" in request_type.DESCRIPTOR.fields_by_name else request_type()
        assert isinstance(c.call(op, request), response_type)
        sent_op, session_id, sent, sent_type = c.sent[-1]
        assert (sent_op, sent, sent_type) == (op, request, response_type)
        assert session_id == ("s-7" if op in client.PER_SESSION_OPS else ""), op
    # Generated methods (no hand-written signature): the request, or its fields as keywords.
    assert "generated from the proto" in client.Client.checkpoint.__doc__
    assert isinstance(c.checkpoint(), grl_client.pb.CheckpointResponse)
    c.record_steps(session_id="s-9", sender_id="w", sequence=3)
    assert c.sent[-1][1] == "s-9" and c.sent[-1][2].sequence == 3
    import pytest

    with pytest.raises(TypeError, match="not a RecordStepsRequest"):
        c.call("record_steps", grl_client.pb.ActRequest())
    with pytest.raises(ValueError, match="not an RPC"):
        c.call("no_such_rpc", grl_client.pb.EchoRequest())
    with pytest.raises(TypeError, match="not both"):
        c.record_steps(grl_client.pb.RecordStepsRequest(), sequence=1)

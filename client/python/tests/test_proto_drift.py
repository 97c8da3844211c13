"""The committed generated code equals what grpcio-tools makes from proto/grl/v1/grl.proto now."""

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
    assert [m.name for m in pb.DESCRIPTOR.services_by_name["GrlService"].methods] == [
        "CreateSession", "GetSession", "ListSessions", "CloseSession", "Act", "ActBatch", "ReportReturn", "Checkpoint", "Echo", "RecordSteps",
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

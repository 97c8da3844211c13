"""TLS and tokens against the real ``grl-server`` binary (docs/security.md): certificates made
at run time with ``grl-server certs``, a token file with a worker and an admin, gRPC and Zenoh
over TLS; roles, missing and wrong tokens, and a client that trusts another CA."""

from __future__ import annotations

import os
import subprocess

import pytest

from grl_client import GrpcClient, PermissionDenied, TransportError, Unauthenticated, ZenohClient, auth, spec
from local_server import LocalServer, find_binary

from pathlib import Path

REPO = Path(__file__).resolve().parents[3]

WORKER = "py-worker-token-0123456789"
ADMIN = "py-admin-token-0123456789"


@pytest.fixture(scope="module")
def secure_server(tmp_path_factory):
    binary = find_binary(REPO)
    lab = tmp_path_factory.mktemp("lab")
    for name in ("certs", "other"):
        subprocess.run([str(binary), "certs", "--out", str(lab / name)], check=True, capture_output=True)
    tokens = lab / "tokens.toml"
    tokens.write_text(
        f'[[token]]\nname = "py-worker"\nrole = "worker"\ntoken = "{WORKER}"\n\n'
        f'[[token]]\nname = "py-admin"\nrole = "admin"\ntoken = "{ADMIN}"\n'
    )
    os.chmod(tokens, 0o600)
    config = lab / "server.toml"
    c = lab / "certs"
    config.write_text(
        f'[grpc.tls]\ncert = "{c / "server.pem"}"\nkey = "{c / "server.key"}"\n\n'
        f'[zenoh.tls]\ncert = "{c / "server.pem"}"\nkey = "{c / "server.key"}"\n\n'
        f'[auth]\ntokens = "{tokens}"\n'
    )
    server = LocalServer(binary, lab, extra_args=["--config", str(config)], zenoh_listen="tls/127.0.0.1:0")
    yield server, lab
    assert server.stop() == 0


def test_auth_matches_the_rust_wire_format():
    # The same inputs as the Rust unit test `requests_round_trip_and_verify` (grl_proto::auth).
    text, nonce = auth.sign_request("s3cret-token-0123", "grl/v1/echo", b"abc", nonce=bytes([7] * 16), unix_ms=1_700_000_000_123)
    parts = text.split(" ")
    assert parts[0] == "grl-auth1" and parts[1] == auth.token_id("s3cret-token-0123") and parts[3] == "1700000000123"
    mac = auth.reply_mac("tok", True, nonce, "grl/v1/echo", b"body")
    assert auth.verify_reply("tok", True, nonce, "grl/v1/echo", b"body", mac)
    assert not auth.verify_reply("tok", False, nonce, "grl/v1/echo", b"body", mac)
    assert auth.parse_reply_attachment(b"grl-auth1 " + mac.hex().encode()) == mac
    assert auth.split_error_mac(b"\x08\x10" + bytes([0x7A, 32]) + mac) == (b"\x08\x10", mac)


@pytest.mark.parametrize("transport", ["grpc", "zenoh"])
def test_roles_over_tls(secure_server, transport):
    server, lab = secure_server
    ca = str(lab / "certs" / "ca.pem")

    def client(token):
        if transport == "grpc":
            return GrpcClient(server.grpc_addr, timeout=5.0, tls_ca=ca, tls_domain="localhost", token=token)
        return ZenohClient([server.zenoh_endpoint], timeout=5.0, tls_ca=ca, token=token)

    admin, worker, anonymous, stranger = client(ADMIN), client(WORKER), client(None), client("py-unknown-token-000000")
    try:
        info = admin.create_session(spec.external_session([spec.Component(spec.Sphere3())], name="py-sec"))
        step = worker.act(session_id=info.session_id, tangent_action=[0.0, 0.0, 0.0])
        worker.report_return(info.session_id, step.episode_id, episode_return=1.0)
        assert worker.get_session(info.session_id).session_id == info.session_id
        with pytest.raises(PermissionDenied):
            worker.close_session(info.session_id)
        with pytest.raises(PermissionDenied):
            worker.list_sessions()
        with pytest.raises(Unauthenticated):
            anonymous.echo(b"x")
        with pytest.raises(Unauthenticated):
            stranger.get_session(info.session_id)
        admin.close_session(info.session_id)
    finally:
        for c in (admin, worker, anonymous, stranger):
            c.close()


def test_another_ca_is_refused(secure_server):
    server, lab = secure_server
    other = str(lab / "other" / "ca.pem")
    c = GrpcClient(server.grpc_addr, timeout=5.0, tls_ca=other, tls_domain="localhost", token=ADMIN)
    with pytest.raises(TransportError):
        c.echo(b"x")
    c.close()
    with pytest.raises(TransportError):
        ZenohClient([server.zenoh_endpoint], timeout=5.0, tls_ca=other, token=ADMIN)

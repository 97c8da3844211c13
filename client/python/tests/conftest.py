"""Fixtures: a real ``grl-server`` binary started once per test session on ephemeral loopback
ports (gRPC and Zenoh), and clients over both transports.

The binary is ``$GRL_SERVER_BIN`` if set, else ``$CARGO_TARGET_DIR/debug/grl-server`` (default
target dir ``<repo>/target``); ``scripts/test-python.sh`` builds it first. The server prints
``grl-server: gRPC listening on ADDR`` and ``grl-server: zenoh listening on EP`` on stdout;
:class:`local_server.LocalServer` (``client/python/tools``) waits (bounded) for both lines, and the fixture stops
the server with SIGTERM at the end and checks that it exits 0.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

from local_server import LocalServer, find_binary

REPO = Path(__file__).resolve().parents[3]

os.environ.setdefault("OMP_NUM_THREADS", "1")
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass


@pytest.fixture(scope="session", autouse=True)
def _contained_temp_dir(tmp_path_factory):
    """What the libraries under test write to the temp directory (SB3's logger makes a folder per
    model, in this process and in the example scripts the tests run) goes under pytest's own
    temp directory, which pytest prunes, instead of piling up in /tmp."""
    inside = str(tmp_path_factory.mktemp("tmp"))
    before = (os.environ.get("TMPDIR"), tempfile.tempdir)
    os.environ["TMPDIR"], tempfile.tempdir = inside, inside
    yield
    if before[0] is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = before[0]
    tempfile.tempdir = before[1]


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    try:
        binary = find_binary(REPO)
    except FileNotFoundError as e:
        pytest.fail(str(e))
    s = LocalServer(binary, tmp_path_factory.mktemp("grl-server"))
    yield s
    assert s.stop() == 0, "grl-server did not exit cleanly on SIGTERM"


@pytest.fixture(scope="session")
def grpc_client(server):
    from grl_client import GrpcClient

    c = GrpcClient(server.grpc_addr)
    yield c
    c.close()


@pytest.fixture(scope="session")
def zenoh_client(server):
    from grl_client import ZenohClient

    c = ZenohClient([server.zenoh_endpoint])
    yield c
    c.close()


@pytest.fixture(params=["grpc", "zenoh"])
def client(request, grpc_client, zenoh_client):
    """The same test over gRPC and over Zenoh."""
    return grpc_client if request.param == "grpc" else zenoh_client

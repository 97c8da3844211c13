"""The Python client on another host, through a stock Zenoh router on a third: three network
namespaces made by the test (veths on a bridge in a fourth, private namespace; addresses from
198.18.0.0/15, nothing on the machine's own network), torn down at the end, also on failure.

- host ``router``: a plain Zenoh router of the same zenoh release as the server's (the
  ``eclipse-zenoh`` wheel opening a session in router mode — what ``zenohd`` runs, without its
  plugins);
- host ``server``: ``grl-server`` in peer mode connected to the router, its gRPC on its own
  address;
- host ``worker``: a Python process that trains a G-RL action wrapper session over Zenoh through
  the router, then reads the session back over gRPC straight from the server's host.

Root only (network namespaces); skipped with the reason elsewhere.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from grl_client.server import LocalServer, find_binary

REPO = Path(__file__).resolve().parents[3]
PREFIX = f"grl-lab-py{os.getpid()}"
TIMEOUT = 120


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


class Lab:
    """Hosts ``names`` at 198.18.1.1, .2, … on one bridge (see the module docs)."""

    def __init__(self, names: list[str]) -> None:
        self.switch = f"{PREFIX}-sw"
        self.hosts: dict[str, tuple[str, str]] = {}
        ip("netns", "add", self.switch)
        try:
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            ip("-n", self.switch, "link", "set", "br0", "up")
            for i, name in enumerate(names):
                ns, addr, port = f"{PREFIX}-{name}", f"198.18.1.{i + 1}", f"p{i}"
                ip("netns", "add", ns)
                self.hosts[name] = (ns, addr)
                ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
                ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
                ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
                ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise

    def addr(self, name: str) -> str:
        return self.hosts[name][1]

    def prefix(self, name: str) -> list[str]:
        """The command prefix that runs a program on host ``name``."""
        return ["ip", "netns", "exec", self.hosts[name][0]]

    def close(self) -> None:
        for ns, _ in self.hosts.values():
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.switch], capture_output=True)


@pytest.fixture
def lab():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("multi-host test needs root and iproute2 (network namespaces)")
    probe = subprocess.run(["ip", "netns", "add", f"{PREFIX}-probe"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"network namespaces are not available here: {probe.stderr.strip()}")
    subprocess.run(["ip", "netns", "del", f"{PREFIX}-probe"], capture_output=True)
    lab = Lab(["router", "server", "worker"])
    yield lab
    lab.close()


ROUTER = """
import sys, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", '["%s"]')
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
print("router listening", flush=True)
sys.stdin.read()
session.close()
"""

WORKER = """
import json, sys
import numpy as np
from grl_client import GrpcClient, ZenohClient, envs, wrapper
router, server = sys.argv[1], sys.argv[2]
client = ZenohClient([router])
env = wrapper.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl")
rng = np.random.default_rng(0)
env.reset(seed=0)
steps, finite = 0, True
for _ in range(40):
    _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, size=env.action_space.shape))
    finite &= bool(np.isfinite(reward))
    steps += 1
    if terminated or truncated:
        env.reset()
env.close()  # reports the last episode's return (the wrapper reports one with the next step)
over_zenoh = client.get_session(env.session_id).status.evaluations
direct = GrpcClient(server).get_session(env.session_id).status.evaluations
print(json.dumps(dict(steps=steps, finite=finite, over_zenoh=over_zenoh, direct=direct)))
"""


def test_python_worker_trains_through_a_router_on_another_host(lab, tmp_path):
    router_ep = f"tcp/{lab.addr('router')}:7447"
    router = subprocess.Popen(
        [*lab.prefix("router"), sys.executable, "-c", ROUTER % router_ep],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert router.stdout is not None
        assert router.stdout.readline().strip() == "router listening", router.stderr.read() if router.stderr else ""
        server_addr = lab.addr("server")
        server = LocalServer(
            find_binary(REPO), tmp_path / "server",
            grpc_listen=f"{server_addr}:50051",
            zenoh_listen=f"tcp/{server_addr}:7447",
            extra_args=["--zenoh-mode", "peer", "--zenoh-connect", router_ep, "--insecure"],
            command_prefix=lab.prefix("server"),
        )
        try:
            worker = subprocess.run(
                [*lab.prefix("worker"), sys.executable, "-c", textwrap.dedent(WORKER), router_ep, f"{server_addr}:50051"],
                capture_output=True, text=True, timeout=TIMEOUT,
            )
            assert worker.returncode == 0, worker.stderr
            result = json.loads(worker.stdout.strip().splitlines()[-1])
            # Every Wahba step is one episode: each was reported through the router, and the
            # server's own gRPC on its host counts the same.
            assert result == dict(steps=40, finite=True, over_zenoh=40, direct=40), result
        finally:
            assert server.stop() == 0, (tmp_path / "server" / "server.stderr").read_text()
    finally:
        router.kill()
        router.wait()

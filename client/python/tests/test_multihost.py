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

A second test puts a Python worker and the robot bridge (with the TM5 emulator on its host) on
two hosts behind one router, with a primary and a standby server on two more, and cuts the
primary's power mid-run: both workers ride out the failover.

Root only (network namespaces); skipped with the reason elsewhere.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from local_server import LocalServer, find_binary, stop_process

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

    def power_cut(self, name: str) -> None:
        """The host's link goes down first (no FIN reaches anyone), then every process on it."""
        ns = self.hosts[name][0]
        ip("-n", ns, "link", "set", "eth0", "down")
        for pid in subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split():
            subprocess.run(["kill", "-9", pid], capture_output=True)

    def close(self) -> None:
        for ns, _ in self.hosts.values():
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.switch], capture_output=True)


@pytest.fixture
def lab(request):
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("multi-host test needs root and iproute2 (network namespaces)")
    probe = subprocess.run(["ip", "netns", "add", f"{PREFIX}-probe"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"network namespaces are not available here: {probe.stderr.strip()}")
    subprocess.run(["ip", "netns", "del", f"{PREFIX}-probe"], capture_output=True)
    lab = Lab(request.param)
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
from grl_client import GrpcClient, ZenohClient, envs, rl
router, server = sys.argv[1], sys.argv[2]
client = ZenohClient([router])
env = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl")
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


@pytest.mark.parametrize("lab", [["router", "server", "worker"]], indirect=True)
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


class Logged:
    """A process on a test host whose stdout and stderr go to one file, searched by the test."""

    def __init__(self, args: list[str], log: Path, cwd: Path) -> None:
        self.log = log
        self._file = open(log, "w")
        self.proc = subprocess.Popen(args, stdout=self._file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd)

    def text(self) -> str:
        return re.sub(r"\x1b\[[0-9;]*m", "", self.log.read_text(errors="replace"))

    def count(self, needle: str) -> int:
        return self.text().count(needle)

    def wait_for(self, needle: str, n: int = 1, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while self.count(needle) < n:
            assert self.proc.poll() is None or self.count(needle) >= n, f"exited ({self.proc.returncode}) before {n}× {needle!r}:\n{self.text()[-6000:]}"
            assert time.monotonic() < deadline, f"no {n}× {needle!r} within {timeout} s:\n{self.text()[-6000:]}"
            time.sleep(0.1)

    def stop(self) -> int:
        code = stop_process(self.proc)
        self._file.close()
        return code


RETRYING_WORKER = """
import json, os, sys
from grl_client import RetryPolicy, Retrying, ZenohClient, envs, errors, rl, spec
router, progress, stop = sys.argv[1], sys.argv[2], sys.argv[3]
client = Retrying(ZenohClient([router], timeout=1.0), RetryPolicy(max_attempts=60, initial_backoff=0.05, max_backoff=0.5))
comps, _ = rl.make_components(envs.WahbaQuatEnv.action_manifolds, "grl")
session = client.create_session(spec.external_session(comps, name="py-worker")).session_id
counts = dict(session=session, acknowledged=0, unknown=0, lost=0, steps=0)
while not os.path.exists(stop):
    step = client.act(session_id=session, tangent_action=[0.01 * (counts["steps"] % 7), 0.0, 0.0])
    try:
        client.report_return(session, step.episode_id, 1.0)
        counts["acknowledged"] += 1
    except errors.TransportError as e:  # the answer was lost: counted or not, nobody can say
        assert "most likely counted" in str(e), e
        counts["unknown"] += 1
    except errors.NotFound:  # acted on the primary, reported to the standby: the episode was lost
        counts["lost"] += 1
    counts["steps"] += 1
    counts["retries"] = client.retries
    with open(progress + ".tmp", "w") as f:
        json.dump(counts, f)
    os.replace(progress + ".tmp", progress)
print(json.dumps(counts), flush=True)
"""


COUNT_EVALUATIONS = """
import json, sys
from grl_client import GrpcClient
client = GrpcClient(sys.argv[1], timeout=10.0)
def counted(info):  # the completed generations' returns and those of the current one so far
    s = info.status
    return s.evaluations + (s.generation_size - s.pending - info.open_episodes if s.generation_size else 0)
print(json.dumps([counted(client.get_session(s)) for s in sys.argv[2:]]))
"""


def _progress(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {"acknowledged": 0}


def _wait(what: str, condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _binary_beside(server: Path, name: str) -> Path:
    path = server.parent / name
    if not path.is_file():
        pytest.skip(f"no {name} beside {server}: build the workspace (`cargo test --workspace --no-run --profile test`)")
    return path


@pytest.mark.parametrize("lab", [["router", "primary", "standby", "robot", "worker"]], indirect=True)
def test_python_worker_and_robot_bridge_ride_out_a_failover_through_a_router(lab, tmp_path):
    """Hosts: a stock Zenoh router; a primary (``--name A``) and a standby (``--standby-for A``)
    sharing a checkpoint directory; the robot's PC (the TM5 emulator and ``grl-robot-bridge``,
    transport Zenoh through the router); a Python worker (``Retrying(ZenohClient)``, one-step
    episodes of an external S³ session). Both create their sessions through the router. Mid-run
    the primary's host loses power. The standby takes over; the bridge stops the motion before
    it gives up each interrupted episode, waits for a server and completes all its episodes; the
    worker trains on. On the standby, each session counts every acknowledged return and at
    most the returns whose answer was lost besides."""
    server_bin = find_binary(REPO)
    bridge_bin, emulator_bin = _binary_beside(server_bin, "grl-robot-bridge"), _binary_beside(server_bin, "tm-emulator")
    router_ep = f"tcp/{lab.addr('router')}:7447"
    router = subprocess.Popen(
        [*lab.prefix("router"), sys.executable, "-c", ROUTER % router_ep],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    procs: list[Logged] = []
    try:
        assert router.stdout is not None
        assert router.stdout.readline().strip() == "router listening"
        (tmp_path / "shared").mkdir()

        def server(host: str, extra: list[str]) -> Logged:
            addr = lab.addr(host)
            args = [*lab.prefix(host), str(server_bin), "--grpc-listen", f"{addr}:50051", "--insecure", "--lease", "2"]
            args += ["--zenoh-mode", "peer", "--zenoh-listen", f"tcp/{addr}:7447", "--zenoh-connect", router_ep]
            args += ["--zenoh-lease-ms", "1000", "--checkpoint-interval", "1", "--no-record", "--log", "info,zenoh=warn"]
            args += ["--checkpoint", str(tmp_path / "shared" / "checkpoint.json"), *extra]
            procs.append(Logged(args, tmp_path / f"{host}.log", tmp_path))
            return procs[-1]

        primary = server("primary", ["--name", "A"])
        primary.wait_for("serving as A (epoch 1)")
        standby = server("standby", ["--name", "B", "--standby-for", "A"])
        standby.wait_for("server A is alive")

        robot = tmp_path / "robot"
        robot.mkdir()
        emulator = Logged(
            [*lab.prefix("robot"), str(emulator_bin), "--listen-node", "127.0.0.1:5890", "--ethernet-slave", "127.0.0.1:5891",
             "--zenoh-listen", "tcp/127.0.0.1:7448", "--time-scale", "8", "--camera-rate", "100", "--camera-latency", "0"],
            tmp_path / "emulator.log", robot,
        )
        procs.append(emulator)
        emulator.wait_for("tm-emulator ready")
        (robot / "bridge.toml").write_text(
            '[robot]\nlisten_node = "127.0.0.1:5890"\nethernet_slave = "127.0.0.1:5891"\n'
            f'[server]\ntransport = "zenoh"\nzenoh = ["{router_ep}"]\ncall_timeout_s = 2.0\n'
            '[camera]\nzenoh = ["tcp/127.0.0.1:7448"]\nsettle_s = 0.02\n'
            "[task]\nsteps = 4\n[learner]\nrollouts_per_generation = 5\n"
        )
        episodes = 24
        bridge = Logged(
            [*lab.prefix("robot"), "env", "RUST_LOG=info,zenoh=warn", str(bridge_bin), "--config", str(robot / "bridge.toml"), "--episodes", str(episodes)],
            tmp_path / "bridge.log", robot,
        )
        procs.append(bridge)
        progress, stop = tmp_path / "worker-progress.json", tmp_path / "worker-stop"
        worker = subprocess.Popen(
            [*lab.prefix("worker"), sys.executable, "-c", textwrap.dedent(RETRYING_WORKER), router_ep, str(progress), str(stop)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            bridge.wait_for("episode: return", 4, timeout=90)
            _wait("the worker's first 30 returns", lambda: _progress(progress)["acknowledged"] >= 30, 60)
            lab.power_cut("primary")
            cut = time.monotonic()
            standby.wait_for("serving as B (epoch 2)", timeout=60)
            took_over = time.monotonic() - cut
            assert bridge.proc.wait(timeout=240) == 0, bridge.text()[-6000:]
            at_end = _progress(progress)["acknowledged"]
            _wait("30 more of the worker's returns", lambda: _progress(progress)["acknowledged"] >= at_end + 30, 60)
            stop.touch()
            out, err = worker.communicate(timeout=60)
        finally:
            if worker.poll() is None:
                worker.kill()
                worker.communicate()
        assert worker.returncode == 0, err
        counts = json.loads(out.strip().splitlines()[-1])

        log = bridge.text()
        returns, abandoned = log.count("episode: return"), log.count("episode abandoned")
        assert returns == episodes, log[-6000:]
        assert abandoned >= 1, f"no episode met the failover:\n{log[-6000:]}"
        # Motion stops first: every abandoned episode is preceded by its stop since the one before.
        for before in log.split("episode abandoned")[:-1]:
            tail = before.rsplit("episode: return", 1)[-1]
            assert "motion stopped" in tail, f"an episode was abandoned before the motion stopped:\n{tail[-3000:]}"
        bridge_session = re.search(r"session created.*?session=(\S+)", log)
        assert bridge_session, log[:3000]

        # Counted on the standby, read over its own gRPC from the worker's host.
        query = subprocess.run(
            [*lab.prefix("worker"), sys.executable, "-c", COUNT_EVALUATIONS, f"{lab.addr('standby')}:50051", counts["session"], bridge_session.group(1)],
            capture_output=True, text=True, timeout=60,
        )
        assert query.returncode == 0, query.stderr
        worker_evals, bridge_evals = json.loads(query.stdout.strip().splitlines()[-1])
        assert counts["retries"] > 0, counts
        assert counts["acknowledged"] <= worker_evals <= counts["acknowledged"] + counts["unknown"], (counts, worker_evals)
        # An abandoned episode whose report was sent may have been counted by the dying primary.
        assert returns <= bridge_evals <= returns + abandoned, (returns, abandoned, bridge_evals)
        print(f"standby served {took_over:.1f} s after the cut; worker {counts}; bridge {returns} returns, {abandoned} abandoned, {bridge_evals} counted")
    finally:
        for p in reversed(procs):
            p.stop()
        router.kill()
        router.wait()

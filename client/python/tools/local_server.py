"""Starting a local ``grl-server`` binary as a child process (a development tool for the tests,
examples and benchmarks; not part of the installed package): ephemeral loopback ports for gRPC and Zenoh, read back from the lines the server
prints on stdout (``grl-server: gRPC listening on ADDR``, ``grl-server: zenoh listening on
EP``), bounded waits, SIGTERM on :meth:`LocalServer.stop` (also on ``with`` exit)."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import tempfile
import threading
import time
from pathlib import Path

STARTUP_TIMEOUT = 60.0


#: The repository, found from this file inside ``<repo>/client/python/tools``.
REPO = Path(__file__).resolve().parents[3]


def find_binary(repo: Path | None = None) -> Path:
    """``$GRL_SERVER_BIN``, else ``$CARGO_TARGET_DIR/debug/grl-server`` (``<repo>/target``
    when unset). Raises ``FileNotFoundError`` naming the path and the build command."""
    env = os.environ.get("GRL_SERVER_BIN")
    if env:
        p = Path(env)
        if not p.is_file():
            raise FileNotFoundError(f"GRL_SERVER_BIN={env} is not a file")
        return p
    repo = repo or REPO
    p = Path(os.environ.get("CARGO_TARGET_DIR", repo / "target")) / "debug" / "grl-server"
    if not p.is_file():
        raise FileNotFoundError(f"no grl-server binary at {p}: run `cargo build -p grl-server --profile test` or set GRL_SERVER_BIN")
    return p


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """Stops ``proc`` if it still runs — SIGTERM, then SIGKILL after ``timeout`` seconds — and
    returns its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class LocalServer:
    """A running grl-server (recording off unless ``record_dir`` is given)."""

    def __init__(
        self,
        binary: Path | None = None,
        workdir: Path | None = None,
        record_dir: Path | None = None,
        extra_args: list[str] | None = None,
        zenoh_listen: str = "tcp/127.0.0.1:0",
        grpc_listen: str = "127.0.0.1:0",
        command_prefix: list[str] | None = None,
    ) -> None:
        """``command_prefix`` runs the binary through another program (e.g. ``["ip", "netns",
        "exec", NS]`` on a test host); ``grpc_listen`` / ``zenoh_listen`` are passed as given."""
        binary = Path(binary) if binary else find_binary()
        self._tmp = None
        if workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="grl-server-")
            workdir = Path(self._tmp.name)
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        args = [*(command_prefix or []), str(binary), "--grpc-listen", grpc_listen, "--zenoh-listen", zenoh_listen, "--checkpoint", str(self.workdir / "checkpoint.json")]
        args += ["--record-dir", str(record_dir)] if record_dir else ["--no-record"]
        args += extra_args or []
        self.stderr_path = self.workdir / "server.stderr"
        self._stderr = open(self.stderr_path, "w")
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._stderr, text=True, cwd=self.workdir)
        lines: queue.Queue = queue.Queue()

        def pump() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        self.grpc_addr: str | None = None
        self.zenoh_endpoint: str | None = None
        #: ``HOST:PORT`` of the ``/metrics`` endpoint when started with ``--metrics`` (it is
        #: printed before the gRPC line).
        self.metrics_addr: str | None = None
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while self.grpc_addr is None or self.zenoh_endpoint is None:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                line = None
            if line is None:
                self.stop()
                raise RuntimeError(f"grl-server did not print its endpoints within {STARTUP_TIMEOUT} s; stderr:\n{self.stderr_path.read_text()}")
            if m := re.match(r"grl-server: gRPC listening on (\S+)", line):
                self.grpc_addr = m.group(1)
            elif m := re.match(r"grl-server: zenoh listening on (\S+)", line):
                self.zenoh_endpoint = m.group(1)
            elif m := re.match(r"grl-server: metrics listening on http://(\S+)/metrics", line):
                self.metrics_addr = m.group(1)

    @property
    def grpc_url(self) -> str:
        return f"grpc://{self.grpc_addr}"

    @property
    def zenoh_url(self) -> str:
        return f"zenoh://{self.zenoh_endpoint}"

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after 30 s; returns the exit code."""
        stop_process(self.proc)
        if not self._stderr.closed:
            self._stderr.close()
        return self.proc.returncode

    def __enter__(self) -> "LocalServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()

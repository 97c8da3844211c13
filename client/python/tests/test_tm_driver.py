"""Third-party Techman drivers against ``tm-emulator``: the emulator must pass for a TM5-900 with
clients it was not written with.

- **techmanpy 1.2** (PyPI, asyncio): its TMSCT client (script ids ``SCTpy0, 1, …`` per
  connection, a request sent again after five reads without its answer, TMSTA packets ignored,
  ``CPERR`` raised), its stateless TMSTA client (one write, ONE ``read()`` taken as the reply)
  and its TMSVR client (the Ethernet Slave, ``{…}`` arrays). Motion, queue tags, waits, the
  priority commands, two connections in a row, the status and the Ethernet Slave's items, each
  checked against the Ethernet Slave's pose and joints.
- **tmr_ros2** (Techman's ROS 2 driver, ``tm_driver``): the packets it writes — a whole PVT
  trajectory in one ``TMSCT`` packet (``PVTEnter(0|1)``, ``PVTPoint(…)`` lines with five fixed
  decimals, ``PVTExit()``), its fixed script ids (``PvtTraj``, ``Tag``), ``QueueTag(tag,wait)``
  and lower-case checksum hex — sent over a raw socket by a framing helper written here from the
  protocol (``$HEADER,LEN,DATA,*CS\\r\\n``, CS = XOR of the bytes between ``$`` and ``*``).

Each test starts its own emulator (realtime clock ×``TIME_SCALE``, ephemeral loopback ports read
from its ready line) and stops it with SIGINT. ``tm-emulator`` is taken beside
``$GRL_SERVER_BIN`` (as ``test_multihost``), else from ``$CARGO_TARGET_DIR/debug``. Every await
is bounded (``bounded``), and each test as a whole (``run``).
"""

from __future__ import annotations

import asyncio
import math
import os
import queue
import re
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import techmanpy

REPO = Path(__file__).resolve().parents[3]
HOST = "127.0.0.1"
TIME_SCALE = 4.0
#: The longest a single request may take (wall seconds).
STEP = 10.0
#: The longest a whole test may take (wall seconds).
TEST = 60.0
#: The emulator's default start pose (mm, degrees): tool pointing down.
START = [400.0, -120.0, 400.0, 180.0, 0.0, 90.0]
MM, DEG = 0.01, 0.001


# ---------------------------------------------------------------------------------------------
# The emulator


def _emulator_binary() -> Path:
    candidates = []
    if os.environ.get("GRL_SERVER_BIN"):
        candidates.append(Path(os.environ["GRL_SERVER_BIN"]).parent / "tm-emulator")
    candidates.append(Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "debug" / "tm-emulator")
    for c in candidates:
        if c.is_file():
            return c
    pytest.fail(f"no tm-emulator at {[str(c) for c in candidates]}: `cargo build -p grl-robot-bridge --bin tm-emulator`")


@dataclass
class Emulator:
    proc: subprocess.Popen
    listen_node: int
    ethernet_slave: int
    log: Path


@pytest.fixture
def emu(tmp_path):
    log = tmp_path / "tm-emulator.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [str(_emulator_binary()), "--listen-node", f"{HOST}:0", "--ethernet-slave", f"{HOST}:0",
             "--zenoh-listen", f"tcp/{HOST}:0", "--clock", "realtime", "--time-scale", str(TIME_SCALE),
             "--camera-rate", "5"],
            stdout=subprocess.PIPE, stderr=err, text=True,
        )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(l) for l in proc.stdout], daemon=True).start()
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"tm-emulator not ready within 30 s: {log.read_text()[-2000:]}")
            m = re.search(r"tm-emulator ready listen_node=\S+:(\d+) ethernet_slave=\S+:(\d+)", line)
            if m:
                break
        yield Emulator(proc, int(m.group(1)), int(m.group(2)), log)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def run(coro) -> None:
    """Runs a test's coroutine, bounded as a whole."""
    asyncio.run(asyncio.wait_for(coro, TEST))


async def bounded(aw, timeout: float = STEP):
    return await asyncio.wait_for(aw, timeout)


# techmanpy hard-codes the ports (TMSCT_client.PORT = 5890, TMSVR_client.PORT = 5891) and reads
# them into `_robot_port` when a client is made; setting that attribute on the client before
# connecting is the least invasive way to reach the emulator's ephemeral ports (no subclass, no
# change to the class attribute other tests could see).
def sct(emu: Emulator):
    c = techmanpy.connect_sct(robot_ip=HOST, conn_timeout=3, suppress_warns=True)
    c._robot_port = emu.listen_node
    return c


def sta(emu: Emulator):
    c = techmanpy.connect_sta(robot_ip=HOST, conn_timeout=3)
    c._robot_port = emu.listen_node
    return c


def svr(emu: Emulator):
    c = techmanpy.connect_svr(robot_ip=HOST, conn_timeout=3)
    c._robot_port = emu.ethernet_slave
    return c


async def tool_pose(emu: Emulator) -> list[float]:
    async with svr(emu) as s:
        return [float(v) for v in await bounded(s.get_value("Coord_Robot_Tool"))]


async def joints(emu: Emulator) -> list[float]:
    async with svr(emu) as s:
        return [float(v) for v in await bounded(s.get_value("Joint_Angle"))]


# ---------------------------------------------------------------------------------------------
# Poses: TM's (x, y, z) mm and (Rx, Ry, Rz) degrees with R = Rz·Ry·Rx


def _rotation(rx: float, ry: float, rz: float) -> list[list[float]]:
    a, b, c = (math.radians(v) for v in (rx, ry, rz))
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return [
        [cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa],
        [sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa],
        [-sb, cb * sa, cb * ca],
    ]


def angle_deg(p: list[float], q: list[float]) -> float:
    """The rotation angle between the orientations of two poses (degrees)."""
    r, s = _rotation(*p[3:6]), _rotation(*q[3:6])
    trace = sum(r[k][i] * s[k][i] for i in range(3) for k in range(3))
    return math.degrees(math.acos(max(-1.0, min(1.0, (trace - 1.0) / 2.0))))


def dist_mm(p: list[float], q: list[float]) -> float:
    return math.dist(p[:3], q[:3])


def assert_pose(got: list[float], want: list[float], mm: float = MM, deg: float = DEG) -> None:
    assert len(got) == 6, got
    assert dist_mm(got, want) <= mm and angle_deg(got, want) <= deg, f"at {got}, expected {want}"


def assert_joints(got: list[float], want: list[float], deg: float = DEG) -> None:
    assert len(got) == 6 and all(abs(a - b) <= deg for a, b in zip(got, want)), f"at {got}, expected {want}"


def assert_between_on_segment(p: list[float], a: list[float], b: list[float]) -> None:
    """`p` strictly between `a` and `b` (more than 1 mm from each) on the segment a–b."""
    ab = [b[i] - a[i] for i in range(3)]
    n = math.sqrt(sum(v * v for v in ab))
    s = sum((p[i] - a[i]) * ab[i] for i in range(3)) / n
    off = math.sqrt(max(0.0, dist_mm(p, a) ** 2 - s * s))
    assert 1.0 < s < n - 1.0, f"{p} is not strictly between {a} and {b} (s = {s:.3f} of {n:.3f} mm)"
    assert off < 0.01, f"{p} is {off} mm off the line {a} – {b}"


def moved(p: list[float], deltas: list[float]) -> list[float]:
    return [v + d for v, d in zip(p, deltas)]


# A long straight line: 150 mm at 50 mm/s is 3 s emulated (0.75 s wall at ×4).
LONG_GOAL = moved(START, [150.0, 0.0, 0.0, 0.0, 0.0, 0.0])
LONG_SPEED_MM_S = 50


async def start_long_line(conn, tag: int) -> None:
    t = conn.start_transaction()
    t.move_to_point_line(LONG_GOAL, LONG_SPEED_MM_S, 200, speed_is_velocity=True)
    t.set_queue_tag(tag)
    await bounded(t.submit())


# ---------------------------------------------------------------------------------------------
# techmanpy


def test_ptp_to_a_point_then_wait_for_its_queue_tag(emu):
    target = [450.0, -80.0, 380.0, 180.0, 0.0, 90.0]

    async def body():
        assert_pose(await tool_pose(emu), START)
        async with sct(emu) as conn:
            t = conn.start_transaction()
            t.move_to_point_ptp(target, 0.5, 200)
            t.set_queue_tag(1)
            await bounded(t.submit())
            await bounded(conn.wait_for_queue_tag(1))
        assert_pose(await tool_pose(emu), target)

    run(body())


def test_joint_ptp_reaches_the_joint_angles(emu):
    async def body():
        start = await joints(emu)
        target = moved(start, [10.0, -5.0, 5.0, 3.0, -4.0, 15.0])
        async with sct(emu) as conn:
            await bounded(conn.move_to_joint_angles_ptp(target, 0.5, 200))
            await bounded(conn.set_queue_tag(2, wait_for_completion=True))
        assert_joints(await joints(emu), target)

    run(body())


def test_line_and_pvt_in_one_transaction_and_in_separate_packets(emu):
    line_goal = [480.0, -60.0, 360.0, 180.0, 0.0, 90.0]
    pvt_1 = [[470.0, -80.0, 370.0, 180.0, 0.0, 90.0], [450.0, -100.0, 390.0, 178.0, 2.0, 88.0],
             [420.0, -110.0, 400.0, 180.0, 0.0, 90.0]]
    pvt_2 = [[430.0, -140.0, 390.0, 180.0, 0.0, 90.0], [460.0, -150.0, 380.0, 179.0, -1.0, 91.0],
             [440.0, -130.0, 385.0, 180.0, 0.0, 92.0]]
    still = [0.0] * 6

    async def body():
        async with sct(emu) as conn:
            await bounded(conn.move_to_point_line(line_goal, 0.5, 200))
            await bounded(conn.set_queue_tag(3, wait_for_completion=True))
            assert_pose(await tool_pose(emu), line_goal)
            # One transaction: one packet. The durations are ms (techmanpy divides by 1000).
            t = conn.start_transaction()
            t.enter_point_pvt_mode()
            for p in pvt_1:
                t.add_pvt_point(p, still, 300)
            t.exit_pvt_mode()
            t.set_queue_tag(4)
            await bounded(t.submit())
            await bounded(conn.wait_for_queue_tag(4))
            assert_pose(await tool_pose(emu), pvt_1[-1])
            # One packet per call: the PVT mode holds across the connection's packets.
            await bounded(conn.enter_point_pvt_mode())
            for p in pvt_2:
                await bounded(conn.add_pvt_point(p, still, 300))
            await bounded(conn.exit_pvt_mode())
            await bounded(conn.set_queue_tag(5, wait_for_completion=True))
        assert_pose(await tool_pose(emu), pvt_2[-1])

    run(body())


def test_queue_tag_with_wait_returns_after_the_motion(emu):
    target = [430.0, -60.0, 350.0, 180.0, 0.0, 90.0]

    async def body():
        async with sct(emu) as conn:
            await bounded(conn.move_to_point_ptp(target, 0.3, 200))
            await bounded(conn.set_queue_tag(6, wait_for_completion=True))
            # Read at once: the motion is over when the tag's reply comes.
            assert_pose(await tool_pose(emu), target)

    run(body())


def test_wait_queue_tag_times_out_while_the_arm_moves(emu):
    async def body():
        async with sct(emu) as conn:
            await start_long_line(conn, 7)
            t0 = time.monotonic()
            await bounded(conn.wait_for_queue_tag(7, timeout=500))
            elapsed = time.monotonic() - t0
            pose = await tool_pose(emu)
            # 500 ms emulated = 0.125 s wall (some slack for timer granularity).
            assert elapsed >= 0.8 * 0.5 / TIME_SCALE, f"WaitQueueTag(7,500) returned after {elapsed:.3f} s wall"
            assert dist_mm(pose, START) > 1.0, f"the arm has not started: {pose}"
            assert dist_mm(pose, LONG_GOAL) > 1.0, f"the arm is there already (the wait did not time out): {pose}"
            await bounded(conn.stop_motion())

    run(body())


def test_stop_motion_stops_the_arm_between_start_and_goal(emu):
    async def body():
        async with sct(emu) as conn:
            await start_long_line(conn, 8)
            await asyncio.sleep(0.3)
            await bounded(conn.stop_motion())
            first = await tool_pose(emu)
            await asyncio.sleep(0.3)
            second = await tool_pose(emu)
            assert_pose(second, first, mm=1e-6, deg=1e-6)
            assert_between_on_segment(first, START, LONG_GOAL)
            assert angle_deg(first, START) <= DEG, "a line without rotation keeps the orientation"

    run(body())


def test_pause_holds_the_arm_and_resume_finishes_the_motion(emu):
    async def body():
        async with sct(emu) as conn:
            await start_long_line(conn, 9)
            await asyncio.sleep(0.25)
            await bounded(conn.pause_project())
            await asyncio.sleep(0.1)
            first = await tool_pose(emu)
            await asyncio.sleep(0.3)
            second = await tool_pose(emu)
            assert_pose(second, first, mm=1e-6, deg=1e-6)
            assert_between_on_segment(first, START, LONG_GOAL)
            await bounded(conn.resume_project())
            await bounded(conn.wait_for_queue_tag(9))
        assert_pose(await tool_pose(emu), LONG_GOAL)

    run(body())


def test_exit_listen_leaves_the_listen_node(emu):
    async def body():
        async with sta(emu) as status:
            assert await bounded(status.is_listen_node_active()) is True
        async with sct(emu) as conn:
            await bounded(conn.exit_listen())
        async with sta(emu) as status:
            assert await bounded(status.is_listen_node_active()) is False

    run(body())


def test_two_connections_in_a_row_both_number_from_sctpy0(emu):
    """techmanpy numbers its script ids per connection: the second connection's ``SCTpy0`` is
    a new script, not the first connection's answered from memory — the arm moves again."""
    first = [450.0, -60.0, 380.0, 180.0, 0.0, 90.0]
    other = [380.0, -150.0, 420.0, 180.0, 0.0, 90.0]

    async def ptp_and_wait(conn, target):
        t = conn.start_transaction()
        t.move_to_point_ptp(target, 0.5, 200)
        t.set_queue_tag(10, wait_for_completion=True)
        await bounded(t.submit())

    async def body():
        async with sct(emu) as conn:
            await ptp_and_wait(conn, first)  # SCTpy0
            assert_pose(await tool_pose(emu), first)
            await ptp_and_wait(conn, other)  # SCTpy1
            assert_pose(await tool_pose(emu), other)
        async with sct(emu) as conn:
            await ptp_and_wait(conn, first)  # SCTpy0 again, the same script
        assert_pose(await tool_pose(emu), first)

    run(body())


def test_tmsta_status_and_two_digit_queue_tags(emu):
    async def body():
        async with sta(emu) as status:
            assert await bounded(status.is_listen_node_active()) is True
        async with sct(emu) as conn:
            await bounded(conn.move_to_point_ptp([420.0, -100.0, 390.0, 180.0, 0.0, 90.0], 0.5, 200))
            await bounded(conn.set_queue_tag(8, wait_for_completion=True))
        async with sta(emu) as status:
            # techmanpy reads the tag `08` as the int 8 (a bare `8` would stay a string and the
            # reply's value would be lost) and `true` as True.
            assert await bounded(status.get_queue_tag_status(8)) is True
        async with sta(emu) as status:
            assert await bounded(status.get_queue_tag_status(13)) is None, "tag 13 was never queued"

    run(body())


def test_tmsvr_items_reads_writes_and_read_only(emu):
    async def body():
        async with svr(emu) as s:
            assert await bounded(s.get_value("Robot_Model")) == "TM5-900"
            both = await bounded(s.get_values({"Joint_Angle", "Coord_Robot_Tool"}))
            assert set(both) == {"Joint_Angle", "Coord_Robot_Tool"}, both
            assert_pose([float(v) for v in both["Coord_Robot_Tool"]], START)
            assert len(both["Joint_Angle"]) == 6
            await bounded(s.set_value("Ctrl_DO3", 1))
            assert await bounded(s.get_value("Ctrl_DO3")) == 1
            await bounded(s.set_value("Ctrl_DO3", 0))
            assert await bounded(s.get_value("Ctrl_DO3")) == 0
            with pytest.raises(techmanpy.TMSVRError):
                await bounded(s.set_value("Coord_Robot_Tool", [1.0, 2.0, 3.0, 180.0, 0.0, 90.0]))
        assert_pose(await tool_pose(emu), START)

    run(body())


# ---------------------------------------------------------------------------------------------
# tmr_ros2's packets over a raw socket


def frame(header: str, data: str) -> bytes:
    """``$HEADER,LEN,DATA,*CS\\r\\n`` with the checksum in lower-case hex, as tm_driver writes it
    (``std::hex`` without ``std::uppercase``)."""
    body = f"{header},{len(data.encode())},{data},"
    cs = 0
    for byte in body.encode():
        cs ^= byte
    return f"${body}*{cs:02x}\r\n".encode()


class Raw:
    """A TCP client writing exact bytes and reading whole packets (checked), bounded."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection((HOST, port), timeout=STEP)
        self.buf = b""

    def close(self) -> None:
        self.sock.close()

    def packet(self) -> tuple[str, str]:
        """The next packet as (header, data); its length and checksum are checked."""
        while b"\r\n" not in self.buf:
            chunk = self.sock.recv(65536)
            assert chunk, f"the emulator closed the connection (left: {self.buf!r})"
            self.buf += chunk
        line, self.buf = self.buf.split(b"\r\n", 1)
        m = re.fullmatch(rb"\$([A-Z]+),(\d+),(.*),\*([0-9A-Fa-f]{2})", line, re.S)
        assert m, f"not a packet: {line!r}"
        header, length, data, cs = m.groups()
        assert int(length) == len(data), f"LEN {length} for {len(data)} bytes: {line!r}"
        x = 0
        for byte in line[1:line.rindex(b"*")]:
            x ^= byte
        assert int(cs, 16) == x, f"checksum {cs!r}, computed {x:02X}: {line!r}"
        return header.decode(), data.decode()

    def script(self, script_id: str, script: str) -> str:
        """Sends a TMSCT script and returns the data of its reply (TMSTA pushes skipped)."""
        self.sock.sendall(frame("TMSCT", f"{script_id},{script}"))
        while True:
            header, data = self.packet()
            if header == "TMSTA":
                continue
            assert header == "TMSCT", f"{header},{data}"
            if data.startswith(f"{script_id},"):
                return data


def fixed(values) -> str:
    """tm_driver's decimals: ``std::fixed << std::setprecision(5)``."""
    return ",".join(f"{v:.5f}" for v in values)


def pvt_trajectory(mode: int, points: list[list[float]], start: list[float], segment_s: float) -> str:
    """tm_driver's ``set_pvt_traj``: ``PVTEnter(mode)``, one ``PVTPoint(pos…, vel…, t)`` per
    point (velocities: the mean of the two segments around the point, zero at the end), ``PVTExit()``."""
    lines = [f"PVTEnter({mode})"]
    way = [start, *points]
    for i, p in enumerate(points, start=1):
        if i == len(points):
            vel = [0.0] * 6
        else:
            vel = [(way[i + 1][k] - way[i - 1][k]) / (2 * segment_s) for k in range(6)]
        lines.append(f"PVTPoint({fixed(p)},{fixed(vel)},{segment_s:.5f})")
    lines.append("PVTExit()")
    return "\r\n".join(lines)


def test_tmr_ros2_pvt_trajectories_each_in_one_packet(emu):
    raw = Raw(emu.listen_node)
    try:
        # Joint PVT (degrees), from the arm's joints.
        j0 = asyncio.run(asyncio.wait_for(joints(emu), STEP))
        joint_points = [moved(j0, [4.0 * k, -2.0 * k, 3.0 * k, 1.0 * k, -2.0 * k, 5.0 * k]) for k in (1, 2, 3)]
        data = raw.script("PvtTraj", pvt_trajectory(0, joint_points, j0, 0.4))
        assert data == "PvtTraj,OK", data
        # tm_driver's set_tag(tag, wait): QueueTag(1,1), id "Tag", answered after the motion.
        assert raw.script("Tag", "QueueTag(1,1)") == "Tag,OK"
        got = asyncio.run(asyncio.wait_for(joints(emu), STEP))
        assert_joints(got, [round(v, 5) for v in joint_points[-1]])
        # Cartesian PVT (mm, degrees) in one packet, with the same script id.
        p0 = asyncio.run(asyncio.wait_for(tool_pose(emu), STEP))
        pose_points = [
            [430.0, -100.0, 390.0, 180.0, 0.0, 90.0],
            [450.0, -90.0, 380.0, 179.0, 1.0, 89.0],
            [460.0, -80.0, 370.0, 180.0, 0.0, 90.0],
        ]
        data = raw.script("PvtTraj", pvt_trajectory(1, pose_points, p0, 0.4))
        assert data == "PvtTraj,OK", data
        assert raw.script("Tag", "QueueTag(2,1)") == "Tag,OK"
        assert_pose(asyncio.run(asyncio.wait_for(tool_pose(emu), STEP)), pose_points[-1])
        # Its PTP and Line scripts (tm_command.cpp): five fixed decimals, `true`/`false`, a
        # Line("CAP") speed in mm/s; WaitQueueTag(tag, timeout ms) with id "WaitTag".
        ptp_j = moved(j0, [-5.0, 3.0, -4.0, 2.0, 3.0, -10.0])
        assert raw.script("PTPJ", f'PTP("JPP",{fixed(ptp_j)},20,200,0,false)') == "PTPJ,OK"
        assert raw.script("Tag", "QueueTag(3,0)") == "Tag,OK"
        assert raw.script("WaitTag", "WaitQueueTag(3,10000)") == "WaitTag,OK"
        assert_joints(asyncio.run(asyncio.wait_for(joints(emu), STEP)), [round(v, 5) for v in ptp_j])
        line_goal = [470.0, -110.0, 360.0, 180.0, 0.0, 90.0]
        assert raw.script("Line", f'Line("CAP",{fixed(line_goal)},200,200,0,false)') == "Line,OK"
        assert raw.script("Tag", "QueueTag(4,1)") == "Tag,OK"
        assert_pose(asyncio.run(asyncio.wait_for(tool_pose(emu), STEP)), line_goal)
    finally:
        raw.close()

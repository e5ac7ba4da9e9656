"""The UR simulator over raw sockets (no ur_rtde): handshake, recipes, ownership, dashboard, CLI."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from simulators.ur_controller import URControllerSim, free_loopback_host
from simulators.ur_controller import rtde_codec as rc
from tests.contract.ur_fixtures import PROJECT_ROOT, running_sim

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sim() -> Iterator[URControllerSim]:
    with running_sim(control_port=0) as s:
        yield s


class RawClient:
    def __init__(self, host: str) -> None:
        self.sock = socket.create_connection((host, 30004), timeout=3.0)
        self.framer = rc.Framer()
        self.queue: list[tuple[int, bytes]] = []

    def request(self, msg_type: int, payload: bytes = b"") -> tuple[int, bytes]:
        self.sock.sendall(rc.encode(msg_type, payload))
        return self.next()

    def next(self) -> tuple[int, bytes]:
        while not self.queue:
            data = self.sock.recv(65536)
            assert data, "connection closed"
            self.queue += self.framer.feed(data)
        return self.queue.pop(0)

    def close(self) -> None:
        self.sock.close()


def test_rtde_handshake_outputs_and_streaming(sim: URControllerSim) -> None:
    c = RawClient(sim.config.host)
    try:
        assert c.request(rc.REQUEST_PROTOCOL_VERSION, b"\x00\x02") == (ord("V"), b"\x01")
        assert c.request(rc.GET_URCONTROL_VERSION) == (ord("v"), struct.pack(">IIII", 5, 15, 0, 0))
        t, reply = c.request(rc.SETUP_OUTPUTS, struct.pack(">d", 125.0) + b"timestamp,actual_TCP_pose,bogus,")
        assert t == ord("O") and reply == b"\x01DOUBLE,VECTOR6D,NOT_FOUND"
        t, reply = c.request(rc.SETUP_OUTPUTS, struct.pack(">d", 125.0) + b"timestamp,actual_TCP_pose,")
        assert reply == b"\x01DOUBLE,VECTOR6D"
        assert c.request(rc.START) == (ord("S"), b"\x01")
        stamps = []
        for _ in range(10):
            t, payload = c.next()
            assert t == ord("U") and payload[0] == 1 and len(payload) == 1 + 8 + 48
            ts, *pose = struct.unpack(">d6d", payload[1:])
            stamps.append(ts)
        gaps = np.diff(stamps)
        assert np.all(gaps > 0) and np.median(gaps) == pytest.approx(0.008, abs=0.003)  # 125 Hz requested
        np.testing.assert_allclose(np.array(pose[:3]) * 1000.0, sim.tcp2base_now()[:3, 3], atol=1e-6)
        # PAUSE is answered even while streaming (data packages may precede the answer)
        c.sock.sendall(rc.encode(rc.PAUSE))
        while (msg := c.next())[0] == ord("U"):
            pass
        assert msg == (ord("P"), b"\x01")
    finally:
        c.close()


def test_input_recipes_are_numbered_per_connection_and_owned(sim: URControllerSim) -> None:
    a, b = RawClient(sim.config.host), RawClient(sim.config.host)
    try:
        assert a.request(rc.SETUP_INPUTS, b"input_int_register_0,") == (ord("I"), b"\x01INT32")
        assert a.request(rc.SETUP_INPUTS, b"input_int_register_0,input_double_register_0,") == (
            ord("I"),
            b"\x02INT32,DOUBLE",
        )
        _, reply = b.request(rc.SETUP_INPUTS, b"input_int_register_0,")
        assert reply == b"\x01IN_USE"
        # input accepted without START: an IO-style write lands in the registers
        a.sock.sendall(rc.encode(rc.DATA_PACKAGE, b"\x02" + struct.pack(">id", 7, 2.5)))
        deadline = time.monotonic() + 2.0
        while sim.in_int[0] != 7 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sim.in_int[0] == 7 and sim.in_double[0] == 2.5
        a.close()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:  # ownership is released when the socket closes
            c = RawClient(sim.config.host)
            _, reply = c.request(rc.SETUP_INPUTS, b"input_int_register_0,")
            c.close()
            if reply == b"\x01INT32":
                break
            time.sleep(0.05)
        assert reply == b"\x01INT32"
    finally:
        a.close()
        b.close()


def _dashboard(host: str, commands: list[str]) -> list[str]:
    with socket.create_connection((host, 29999), timeout=3.0) as s:
        f = s.makefile("rw")
        out = [f.readline().strip()]
        for cmd in commands:
            f.write(cmd + "\n")
            f.flush()
            out.append(f.readline().strip())
        return out


def test_dashboard_answers_and_the_power_sequence_after_an_emergency_stop(sim: URControllerSim) -> None:
    greeting, version, serial, remote, stop, mode = _dashboard(
        sim.config.host,
        ["PolyscopeVersion", "get serial number", "is in remote control", "stop", "robotmode"],
    )
    assert greeting == "Connected: Universal Robots Dashboard Server"
    assert version.startswith("URSoftware 5.15.0.0")
    assert serial.isdigit() and remote == "true" and stop == "Stopped" and mode == "Robotmode: RUNNING"
    sim.inject("emergency_stop")
    answers = _dashboard(sim.config.host, ["safetystatus", "power on", "robotmode"])
    assert answers[1] == "Safetystatus: ROBOT_EMERGENCY_STOP" and answers[3] == "Robotmode: POWER_OFF"
    sim.inject("clear")
    answers = _dashboard(
        sim.config.host, ["power on", "robotmode", "brake release", "robotmode", "safetymode"]
    )
    assert answers[2] == "Robotmode: IDLE" and answers[4] == "Robotmode: RUNNING"
    assert answers[5] == "Safetymode: NORMAL"
    sim.inject("protective_stop")
    assert _dashboard(sim.config.host, ["unlock protective stop", "nonsense"])[1:] == [
        "Protective stop releasing",
        "could not understand: 'nonsense'",
    ]
    assert sim.safety_mode == 1


def test_tcp_pose_at_interpolates_the_cycle_history(sim: URControllerSim) -> None:
    time.sleep(0.05)
    t = time.monotonic() - 0.01
    np.testing.assert_allclose(sim.tcp_pose_at(t), sim.tcp2base_now(), atol=1e-9)  # standing still
    with pytest.raises(ValueError):
        sim.tcp_pose_at(time.monotonic() + 10.0)


def _start_cli(host: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "simulators.ur_controller", "--host", host, "--model", "ur10e"]
    return subprocess.Popen(
        [*cmd, "--control-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(PROJECT_ROOT),
    )


def test_cli_prints_ready_and_stops_on_sigterm() -> None:
    for _attempt in range(3):  # a parallel test may take the probed address first: exit 3, try another
        host = free_loopback_host()
        proc = _start_cli(host)
        assert proc.stdout is not None and proc.stderr is not None
        line = proc.stdout.readline()
        if line or proc.wait(timeout=10.0) != 3:
            break
    try:
        assert "ready" in line and "ur10e" in line, (
            proc.stderr.read() if proc.stderr and proc.poll() is not None else line
        )
        assert _dashboard(host, ["get robot model"])[1] == "UR10"
        proc.terminate()
        assert proc.wait(timeout=10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5.0)

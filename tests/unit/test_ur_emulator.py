"""The control-script register protocol, cycle by cycle, against a plain fake host."""

from __future__ import annotations

import numpy as np

from simulators.ur_controller.arm import Arm
from simulators.ur_controller.emulator import DONE, READY, ScriptEmulator
from simulators.ur_controller.script_upload import UploadedProgram
from station.kinematics import get_model


class FakeHost:
    def __init__(self) -> None:
        self.arm = Arm(get_model("ur5e"))
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.never_ready = False
        self.ended: list[str] = []
        self.protective: list[str] = []

    def trigger_protective_stop(self, reason: str) -> None:
        self.protective.append(reason)

    def end_program(self, reason: str) -> None:
        self.ended.append(reason)


def _setup(offset: int = 0) -> tuple[FakeHost, ScriptEmulator]:
    host = FakeHost()
    emu = ScriptEmulator(host, UploadedProgram("rtde_control", "", offset, offset))
    emu.start()
    return host, emu


def _cycle(host: FakeHost, emu: ScriptEmulator, n: int = 1) -> None:
    for _ in range(n):
        host.arm.step(0.002)
        emu.tick()


def test_ready_done_clear_handshake_for_set_tcp() -> None:
    host, emu = _setup()
    assert host.out_int[0] == READY
    host.in_int[0] = 29
    host.in_double[:6] = [0, 0, 0.1, 0, 0, 0]
    _cycle(host, emu)
    assert host.out_int[0] == DONE
    assert host.arm.tcp_offset_m == [0, 0, 0.1, 0, 0, 0]
    _cycle(host, emu, 3)  # the command stays in the register: executed once only
    assert emu.commands_seen == [29]
    host.in_int[0] = 0
    _cycle(host, emu)
    assert host.out_int[0] == READY


def test_query_results_are_written_with_done_in_the_upper_range() -> None:
    host, emu = _setup(offset=24)
    host.in_int[24] = 43  # getForwardKinematics()
    _cycle(host, emu)
    assert host.out_int[24] == DONE
    pose = host.out_double[24:30]
    np.testing.assert_allclose(np.array(pose[:3]) * 1000.0, host.arm.tcp2base()[:3, 3], atol=1e-9)


def test_blocking_move_writes_done_only_after_the_motion() -> None:
    host, emu = _setup()
    q = list(host.arm.q + np.array([0.05, 0, 0, 0, 0, 0]))
    host.in_int[0], host.in_int[1] = 1, 0
    host.in_double[:8] = [*q, 1.0, 4.0]
    _cycle(host, emu)
    assert host.arm.moving and host.out_int[0] == READY
    cycles = 0
    while host.out_int[0] != DONE and cycles < 1000:
        _cycle(host, emu)
        cycles += 1
    assert not host.arm.moving and cycles > 10
    np.testing.assert_allclose(host.arm.q, q, atol=1e-12)


def test_async_move_reports_progress_and_stop_finishes_it() -> None:
    host, emu = _setup()
    target = host.arm.tcp2base().copy()
    target[0, 3] += 100.0
    from simulators.ur_controller.arm import matrix_to_pose_m

    host.in_int[0], host.in_int[1] = 3, 1
    host.in_double[:8] = [*matrix_to_pose_m(target), 0.1, 0.5]
    _cycle(host, emu)
    assert host.out_int[0] == DONE  # returns at once
    word = host.out_int[2]
    assert word & (1 << 15)  # running
    host.in_int[0] = 0
    _cycle(host, emu, 50)
    assert host.arm.moving
    host.in_int[0], host.in_int[1] = 33, 0  # stopL, blocking
    host.in_double[0] = 0.5
    _cycle(host, emu)
    assert not host.out_int[2] & (1 << 15)  # the async move was killed: finished
    while host.arm.moving:
        assert host.out_int[0] != DONE
        _cycle(host, emu)
    _cycle(host, emu)
    assert host.out_int[0] == DONE
    assert host.arm.tcp2base()[0, 3] < target[0, 3] - 50.0


def test_stop_script_and_protective_stop_commands_reach_the_host() -> None:
    host, emu = _setup()
    host.in_int[0] = 31
    _cycle(host, emu)
    assert host.protective == ["triggerProtectiveStop"]
    host.in_int[0] = 0
    _cycle(host, emu)
    host.in_int[0] = 255
    _cycle(host, emu)
    assert host.ended == ["stopScript"]


def test_realtime_commands_run_every_cycle_and_never_ready_writes_zero() -> None:
    host, emu = _setup()
    host.in_int[0] = 26  # getStepTime (RT)
    _cycle(host, emu, 3)
    assert host.out_int[0] == READY and host.out_double[0] == 0.002
    assert emu.commands_seen == []
    host.never_ready = True
    host.in_int[0] = 0
    _cycle(host, emu)
    assert host.out_int[0] == 0

"""Each injected controller fault, and the driver's resulting safety state and error code.

Every test has its own simulator on its own 127.0.6.x address and its own driver (whose ur_rtde client runs
in the driver's child process, so the client's crash on a control-connection drop kills only that child).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from drivers.ur import URRobot
from simulators.ur_controller import FaultError, URControllerSim
from station.errors import CommError, DeviceError, ErrorCode, StationError
from station.interfaces import SafetyState
from tests.contract.ur_fixtures import connected_robot, robot, running_sim, ur_sim

pytestmark = [pytest.mark.xdist_group("ur-contract"), pytest.mark.timeout(120)]
__all__ = ["robot", "ur_sim"]  # fixtures used by name below


def _wait_for(cond: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _move_in_background(
    robot: URRobot, dx_mm: float, speed_mm_s: float = 100.0
) -> tuple[threading.Thread, list]:
    target = robot.pose().tcp2base.copy()
    target[0, 3] += dx_mm
    failures: list[BaseException] = []

    def move() -> None:
        try:
            robot.move_linear(target, speed_mm_s, 1000.0)
        except BaseException as exc:
            failures.append(exc)

    t = threading.Thread(target=move)
    t.start()
    return t, failures


def _control(sim: URControllerSim, doc: dict) -> dict:
    with socket.create_connection((sim.config.host, sim.port("control")), timeout=3.0) as s:
        s.sendall((json.dumps(doc) + "\n").encode())
        f = s.makefile("r")
        reply: dict = json.loads(f.readline())
        return reply


def _arm_pose(sim: URControllerSim) -> np.ndarray:
    with sim.lock:
        return sim.arm.tcp2base().copy()


@pytest.mark.parametrize(
    ("kind", "expected"),
    [
        ("protective_stop", SafetyState.PROTECTIVE_STOP),
        ("emergency_stop", SafetyState.EMERGENCY_STOP),
        ("safeguard_stop", SafetyState.SAFEGUARD_STOP),
    ],
)
def test_safety_stop_during_a_move_raises_device_and_latches(
    ur_sim: URControllerSim, robot: URRobot, kind: str, expected: SafetyState
) -> None:
    mover, failures = _move_in_background(robot, 120.0)
    time.sleep(0.4)
    assert _control(ur_sim, {"inject": kind}) == {"ok": True}
    mover.join(10.0)
    assert len(failures) == 1 and isinstance(failures[0], DeviceError), failures
    assert failures[0].code == ErrorCode.DEVICE and failures[0].device == "robot"
    assert robot.safety_state() == expected
    assert _wait_for(lambda: not ur_sim.arm.moving, 1.0)
    # the published pose trails the arm's state by a cycle (more on a loaded machine): let it catch up
    assert _wait_for(lambda: np.allclose(ur_sim.tcp2base_now(), _arm_pose(ur_sim), atol=1e-9), 1.0)
    # latched: the driver refuses to move, and the arm does not move by itself
    pose = ur_sim.tcp2base_now()
    with pytest.raises(DeviceError):
        robot.move_linear(robot.pose().tcp2base, 100.0, 1000.0)
    time.sleep(0.2)
    np.testing.assert_allclose(ur_sim.tcp2base_now(), pose, atol=1e-9)


def test_emergency_stop_needs_release_then_acknowledge(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("emergency_stop")
    assert _wait_for(lambda: robot.safety_state() == SafetyState.EMERGENCY_STOP)
    robot.timeout_s = 0.5  # how long acknowledge_stop waits for the arm to power on
    with pytest.raises(StationError):
        robot.acknowledge_stop()  # the button is still pressed: power on is refused
    assert robot.safety_state() == SafetyState.EMERGENCY_STOP
    robot.timeout_s = 3.0
    ur_sim.inject("clear")  # button released
    robot.acknowledge_stop()  # power on, brake release, restart the script
    assert robot.safety_state() == SafetyState.NORMAL
    assert ur_sim.robot_mode == 7
    start = robot.pose().tcp2base
    target = start.copy()
    target[2, 3] += 15.0
    robot.move_linear(target, 100.0, 1000.0)


def test_script_crash_during_a_move(ur_sim: URControllerSim, robot: URRobot) -> None:
    mover, failures = _move_in_background(robot, 120.0)
    time.sleep(0.4)
    ur_sim.inject("script_crash")
    mover.join(10.0)
    assert len(failures) == 1 and isinstance(failures[0], DeviceError)
    assert failures[0].detail.get("reason") == "not_running"
    assert robot.safety_state() == SafetyState.NORMAL  # a crash is not a safety stop
    with pytest.raises(DeviceError):
        robot.move_linear(robot.pose().tcp2base, 100.0, 1000.0)
    robot.acknowledge_stop()  # restarts the control script
    robot.move_linear(robot.pose().tcp2base, 100.0, 1000.0)


def test_never_playing_after_a_restart_is_a_device_error(ur_sim: URControllerSim, robot: URRobot) -> None:
    robot.timeout_s = 1.0  # how long acknowledge_stop waits for the script to play
    ur_sim.inject("never_playing")
    ur_sim.inject("script_crash")
    assert _wait_for(lambda: not robot.program_running())
    with pytest.raises(DeviceError, match="control script"):
        robot.acknowledge_stop()
    ur_sim.inject("clear")
    robot.acknowledge_stop()
    robot.move_linear(robot.pose().tcp2base, 100.0, 1000.0)


def test_never_ready_makes_moves_fail(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("never_ready")
    time.sleep(0.1)  # several stream periods, so the client's copy of the handshake word is 0 too
    before = ur_sim.tcp2base_now()
    target = robot.pose().tcp2base.copy()
    target[2, 3] += 20.0
    with pytest.raises(DeviceError):
        robot.move_linear(target, 100.0, 1000.0)  # the client gives up waiting for ready after 3-4 s
    np.testing.assert_allclose(ur_sim.tcp2base_now(), before, atol=1e-9)


def test_freeze_stream_makes_pose_stale_then_recovers(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("freeze_stream", duration_s=0.9)  # shorter than the client's 2.5 s read deadline
    time.sleep(0.65)
    with pytest.raises(CommError, match="stale"):
        robot.pose()
    assert _wait_for(lambda: _pose_ok(robot), 3.0)


def _pose_ok(robot: URRobot) -> bool:
    try:
        robot.pose()
    except CommError:
        return False
    return True


def test_slow_stream_still_interpolates(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("slow_stream", rate_hz=20.0, duration_s=5.0)
    time.sleep(0.3)
    n0 = len(robot.history)
    time.sleep(0.5)
    assert len(robot.history) - n0 <= 15  # about 10 states in 0.5 s instead of about 62
    t = time.monotonic() - 0.1
    np.testing.assert_allclose(robot.pose_at(t), ur_sim.tcp_pose_at(t), atol=1e-6)


def test_receive_drop_is_comm_and_reconnect_recovers(ur_sim: URControllerSim, robot: URRobot) -> None:
    assert ur_sim.inject("drop_connection", target="receive")["dropped"] == 1
    assert _wait_for(lambda: not _pose_ok(robot), 3.0)
    with pytest.raises(CommError):
        robot.pose()
    robot.reconnect()
    np.testing.assert_allclose(robot.pose().tcp2base, ur_sim.tcp2base_now(), atol=1e-6)


def test_control_drop_crashes_only_the_child_and_reconnect_recovers(
    ur_sim: URControllerSim, robot: URRobot
) -> None:
    """The known ur_rtde 1.6.5 crash: its own reconnect after a control-socket drop (SIGSEGV).

    Whether the client dies is the client's business (it did within about a second in every run here);
    the contract is that the station process survives, sees COMM errors while the child is gone, and
    gets a working driver back from reconnect().
    """
    pid = robot.child_pid
    ur_sim.inject("drop_connection", target="control")
    if _wait_for(lambda: not robot.alive, 6.0):
        with pytest.raises(CommError, match="exited"):
            robot.pose()
        with pytest.raises(CommError):
            robot.move_linear(ur_sim.tcp2base_now(), 100.0, 1000.0)
        assert robot.safety_state() == SafetyState.UNKNOWN
    robot.reconnect()
    assert robot.child_pid != pid and robot.alive
    start = robot.pose().tcp2base
    target = start.copy()
    target[2, 3] += 10.0
    robot.move_linear(target, 100.0, 1000.0)


def test_control_drop_with_refusal_window_then_reconnect(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("drop_connection", target="control", refuse_s=1.0)
    target = robot.pose().tcp2base.copy()
    target[2, 3] += 10.0
    with pytest.raises((CommError, DeviceError)):
        time.sleep(0.3)
        robot.move_linear(target, 100.0, 1000.0)
    assert _wait_for(lambda: not ur_sim.faults.refusing(time.monotonic()), 5.0)
    robot.reconnect()
    robot.move_linear(target, 100.0, 1000.0)


def test_io_drop_is_detected_by_the_output_confirmation(ur_sim: URControllerSim, robot: URRobot) -> None:
    robot.timeout_s = 1.0  # how long set_digital_out waits for the stream to confirm
    ur_sim.inject("drop_connection", target="io")
    with pytest.raises(CommError, match="not confirmed"):
        robot.set_digital_out(5, True)
    assert ur_sim.digital_out_bits & (1 << 5) == 0
    robot.reconnect()
    robot.set_digital_out(5, True)
    assert ur_sim.digital_out_bits & (1 << 5)


def test_dashboard_drop_does_not_disturb_motion(ur_sim: URControllerSim, robot: URRobot) -> None:
    ur_sim.inject("drop_connection", target="dashboard")
    target = robot.pose().tcp2base.copy()
    target[1, 3] += 10.0
    robot.move_linear(target, 100.0, 1000.0)
    assert float(np.linalg.norm(ur_sim.tcp2base_now()[:3, 3] - target[:3, 3])) < 0.01


def test_refused_connections_fail_a_bounded_connect(ur_sim: URControllerSim) -> None:
    ur_sim.inject("refuse_connections", duration_s=30.0)
    with pytest.raises(CommError) as info:
        URRobot(ur_sim.config.host, frequency_hz=125.0, timeout_s=2.0, connect_timeout_s=8.0, max_attempts=2)
    assert info.value.detail["max_attempts"] == 2
    ur_sim.inject("clear")
    with connected_robot(ur_sim) as r:
        assert r.safety_state() == SafetyState.NORMAL


@pytest.mark.parametrize(
    ("kind", "params", "message"),
    [
        ("remote_control_off", {}, "remote control"),
        ("not_found", {"variable": "actual_TCP_pose"}, "actual_TCP_pose"),
    ],
)
def test_connect_time_faults_are_comm_errors(kind: str, params: dict, message: str) -> None:
    with running_sim() as sim:
        sim.inject(kind, **params)
        with pytest.raises(CommError) as info:
            URRobot(sim.config.host, frequency_hz=125.0, timeout_s=2.0, connect_timeout_s=8.0, max_attempts=1)
        assert message in str(info.value.__cause__) + str(info.value)


def test_bad_inject_requests_are_answered_with_errors(ur_sim: URControllerSim) -> None:
    assert _control(ur_sim, {"inject": "meteor_strike"})["ok"] is False
    assert _control(ur_sim, {"inject": "drop_connection", "target": "printer"})["ok"] is False
    assert _control(ur_sim, {"hello": 1})["ok"] is False
    with pytest.raises(FaultError):
        ur_sim.inject("freeze_stream", duration_s=-1)
    state = _control(ur_sim, {"query": "state"})
    assert state["ok"] and state["state"]["safety_mode"] == 1

"""Robot contract: the real URRobot driver (ur_rtde in its child process) against the UR simulator.

One simulator and one connected driver serve the whole module (connecting costs about a second); every
test leaves the arm stopped and unlatched. Tolerances are geometric; no test asserts wall-clock speed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.ur import URRobot
from simulators.ur_controller import URControllerSim
from station.errors import CommError, DeviceError, ErrorCode, InputError
from station.geometry import make_transform
from station.interfaces import Robot, SafetyState
from tests.contract.ur_fixtures import connected_robot, running_sim

pytestmark = [pytest.mark.xdist_group("ur-contract"), pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def cell() -> Iterator[tuple[URControllerSim, URRobot]]:
    with running_sim(control_port=0) as sim, connected_robot(sim, frequency_hz=500.0) as robot:
        yield sim, robot


@pytest.fixture
def sim(cell: tuple[URControllerSim, URRobot]) -> URControllerSim:
    return cell[0]


@pytest.fixture
def robot(cell: tuple[URControllerSim, URRobot]) -> Iterator[URRobot]:
    r = cell[1]
    yield r
    # leave the shared arm usable for the next test
    if r.safety_state() != SafetyState.NORMAL:
        cell[0].inject("clear")
        r.acknowledge_stop()


def _offset(t: np.ndarray, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> np.ndarray:
    out = t.copy()
    out[:3, 3] += [dx, dy, dz]
    return out


def test_driver_satisfies_the_robot_protocol(robot: URRobot) -> None:
    assert isinstance(robot, Robot)
    assert robot.safety_state() == SafetyState.NORMAL


def test_pose_matches_the_controller_in_millimetres(sim: URControllerSim, robot: URRobot) -> None:
    p = robot.pose()
    assert abs(p.t_s - time.monotonic()) < 0.5
    np.testing.assert_allclose(p.tcp2base, sim.tcp2base_now(), atol=1e-6)
    assert p.q_rad is not None
    np.testing.assert_allclose(p.q_rad, sim.q_now(), atol=1e-9)
    # the home pose is about half a metre from the base: millimetres, not metres
    assert 300.0 < float(np.linalg.norm(p.tcp2base[:3, 3])) < 900.0


def test_move_linear_reaches_the_target(sim: URControllerSim, robot: URRobot) -> None:
    target = _offset(robot.pose().tcp2base, dx=40.0, dz=-25.0)
    robot.move_linear(target, speed_mm_s=250.0, accel_mm_s2=1200.0)
    assert float(np.linalg.norm(sim.tcp2base_now()[:3, 3] - target[:3, 3])) < 0.01
    assert float(np.linalg.norm(robot.pose().tcp2base[:3, 3] - target[:3, 3])) < robot.position_tolerance_mm


def test_move_joint_reaches_the_joint_target(sim: URControllerSim, robot: URRobot) -> None:
    q0 = robot.pose().q_rad
    assert q0 is not None
    target = q0 + np.array([0.15, -0.05, 0.05, 0.0, 0.1, -0.2])
    robot.move_joint(target, speed_rad_s=1.5, accel_rad_s2=6.0)
    np.testing.assert_allclose(sim.q_now(), target, atol=1e-6)
    robot.move_joint(q0, speed_rad_s=1.5, accel_rad_s2=6.0)


def _sim_pose_when_computed(sim: URControllerSim, t_s: float, timeout_s: float) -> np.ndarray:
    """The simulator's true pose at ``t_s``, once its control loop has got there (a loaded CI machine can
    leave the 500 Hz loop some milliseconds behind the wall clock)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return sim.tcp_pose_at(t_s)
        except ValueError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.002)


def test_pose_at_follows_the_true_trajectory_of_a_100_mm_s_move(sim: URControllerSim, robot: URRobot) -> None:
    """Fly-by capture: the pose at a trigger time, during the cruise phase of a 100 mm/s linear move.

    Only cruise-phase instants are compared: there the path is linear in time, so the result does not
    depend on whether the shared CI machine let the driver see every 2 ms state.
    """
    start = robot.pose().tcp2base
    target = _offset(start, dy=60.0)
    accel = 5000.0  # 20 ms ramps: 0.6 s of the 0.62 s move is cruise
    mover = threading.Thread(target=robot.move_linear, args=(target, 100.0, accel))
    t_start = time.monotonic()
    mover.start()
    errors, lags_s = [], []
    try:
        time.sleep(0.15)
        while mover.is_alive():
            t = time.monotonic() - 0.03  # a trigger 30 ms ago
            if t_start + 0.1 < t < t_start + 0.5:
                # The driver maps host time onto the controller clock by the fastest state's latency (it
                # cannot see the true one), so its answer is the pose of ``lag`` seconds earlier
                offset = robot.history.offset_s
                assert offset is not None
                lag = offset - sim.clock_origin_s
                truth = _sim_pose_when_computed(sim, t - lag, timeout_s=1.0)
                errors.append(float(np.linalg.norm(robot.pose_at(t)[:3, 3] - truth[:3, 3])))
                lags_s.append(lag)
            time.sleep(0.02)
    finally:
        mover.join(10.0)
    assert len(errors) >= 5
    # The stream's fastest latency: 0.15-0.22 ms here, also with both cores busy; 0.54 ms in one CI run (0.054
    # mm at 100 mm/s, where the test used to fail), when the driver process and the simulator's loop, both on
    # this host's clock, kept a phase
    assert min(lags_s) >= 0.0 and max(lags_s) < 0.002, lags_s
    # On a quiet machine every error is < 0.02 mm. When the shared CI machine starves the simulator's 500 Hz
    # loop, a state can carry a pose computed up to one tick (2 ms = 0.2 mm at 100 mm/s) after its stamp:
    # a simulator artefact, not the driver's (a real controller's loop is hard real-time).
    assert float(np.median(errors)) < 0.03, errors
    assert max(errors) < 0.2, errors
    robot.move_linear(start, 250.0, 1200.0)


def test_pose_at_rejects_times_outside_the_history(robot: URRobot) -> None:
    with pytest.raises(InputError):
        robot.pose_at(time.monotonic() - 3600.0)
    with pytest.raises(CommError):
        robot.pose_at(time.monotonic() + 5.0, timeout_s=0.05)


def test_stop_during_a_move_ends_short_and_never_resumes(sim: URControllerSim, robot: URRobot) -> None:
    start = robot.pose().tcp2base
    target = _offset(start, dx=120.0)
    failures: list[BaseException] = []

    def move() -> None:
        try:
            robot.move_linear(target, 150.0, 1500.0)
        except BaseException as exc:
            failures.append(exc)

    mover = threading.Thread(target=move)
    mover.start()
    time.sleep(0.35)
    robot.stop()
    mover.join(10.0)
    assert len(failures) == 1 and isinstance(failures[0], DeviceError)
    assert failures[0].detail["reason"] == "stopped"
    stopped_at = sim.tcp2base_now()[:3, 3]
    travelled = float(np.linalg.norm(stopped_at - start[:3, 3]))
    assert 10.0 < travelled < 115.0
    time.sleep(0.3)
    np.testing.assert_allclose(sim.tcp2base_now()[:3, 3], stopped_at, atol=1e-9)  # still standing
    robot.move_linear(start, 400.0, 3000.0)


def test_set_tcp_moves_the_reported_pose_along_tool_z(sim: URControllerSim, robot: URRobot) -> None:
    flange = robot.pose().tcp2base
    tcp2flange = make_transform(np.zeros(3), [0.0, 0.0, 150.0])
    robot.set_tcp(tcp2flange)
    try:
        expected = flange @ tcp2flange
        deadline = time.monotonic() + 2.0  # the stream shows the new TCP within a few cycles
        while np.abs(robot.pose().tcp2base - expected).max() > 1e-6 and time.monotonic() < deadline:
            time.sleep(0.01)
        np.testing.assert_allclose(robot.pose().tcp2base[:3, 3], expected[:3, 3], atol=1e-6)
        np.testing.assert_allclose(sim.tcp2base_now(), expected, atol=1e-6)
    finally:
        robot.set_tcp(np.eye(4))


def test_digital_output_and_speed_slider(sim: URControllerSim, robot: URRobot) -> None:
    robot.set_digital_out(3, True)
    assert sim.digital_out_bits & 0b1000
    assert robot.digital_out_bits() & 0b1000
    robot.set_digital_out(3, False)
    assert sim.digital_out_bits & 0b1000 == 0
    robot.set_speed_slider(0.5)
    time.sleep(0.05)
    assert sim.arm.speed_fraction == pytest.approx(0.5)
    robot.set_speed_slider(1.0)
    with pytest.raises(InputError):
        robot.set_speed_slider(1.5)


def test_unreachable_target_is_refused_before_anything_moves(sim: URControllerSim, robot: URRobot) -> None:
    far = _offset(robot.pose().tcp2base, dx=2000.0)
    before = sim.tcp2base_now()
    with pytest.raises(InputError):
        robot.move_linear(far, 100.0, 1000.0)
    with pytest.raises(InputError):
        robot.move_joint(np.array([7.0, 0, 0, 0, 0, 0]), 1.0, 1.0)  # beyond the +-2 pi joint range
    np.testing.assert_allclose(sim.tcp2base_now(), before, atol=1e-12)


def test_protective_stop_latches_until_acknowledged(sim: URControllerSim, robot: URRobot) -> None:
    sim.inject("protective_stop")
    deadline = time.monotonic() + 2.0
    while robot.safety_state() != SafetyState.PROTECTIVE_STOP and time.monotonic() < deadline:
        time.sleep(0.01)
    assert robot.safety_state() == SafetyState.PROTECTIVE_STOP
    with pytest.raises(DeviceError) as info:
        robot.move_linear(_offset(robot.pose().tcp2base, dz=10.0), 100.0, 1000.0)
    assert info.value.code == ErrorCode.DEVICE and info.value.device == "robot"
    robot.acknowledge_stop()
    assert robot.safety_state() == SafetyState.NORMAL
    start = robot.pose().tcp2base
    robot.move_linear(_offset(start, dz=10.0), 100.0, 1000.0)
    robot.move_linear(start, 100.0, 1000.0)


def test_close_is_idempotent_and_later_calls_fail_with_comm() -> None:
    with running_sim() as sim:
        robot = URRobot(sim.config.host, frequency_hz=125.0, timeout_s=3.0)
        pid = robot.child_pid
        robot.close()
        robot.close()
        assert not robot.alive and pid is not None
        with pytest.raises(CommError):
            robot.move_linear(np.eye(4), 100.0, 1000.0)
        with pytest.raises(CommError):
            robot.stop()

"""Motion of the simulated arm against closed-form profiles: durations, stop distance, slider, paths."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simulators.ur_controller.arm import HOME_Q_RAD, Arm
from simulators.ur_controller.motion import JointMove, Profile, trapezoid_duration_s
from station.kinematics import forward, get_model

DT = 0.002


def _run(profile: Profile, fraction: float = 1.0, limit_s: float = 60.0) -> float:
    t = 0.0
    while not profile.done and t < limit_s:
        profile.step(DT, fraction)
        t += DT
    return t


@settings(max_examples=60, deadline=None)
@given(
    length=st.floats(0.01, 2.0),
    v_max=st.floats(0.05, 3.0),
    accel=st.floats(0.2, 10.0),
)
def test_profile_duration_matches_the_closed_form(length: float, v_max: float, accel: float) -> None:
    p = Profile(length, v_max, accel)
    t = _run(p)
    assert p.done and p.s == length and p.v == 0.0
    assert t == pytest.approx(trapezoid_duration_s(length, v_max, accel), abs=4 * DT + 0.01 * t)


@settings(max_examples=40, deadline=None)
@given(v_max=st.floats(0.05, 0.5), decel=st.floats(0.5, 5.0))
def test_stop_distance_is_v_squared_over_2a(v_max: float, decel: float) -> None:
    p = Profile(100.0, v_max, 5.0)
    while p.v < v_max:  # reach cruise speed
        p.step(DT, 1.0)
    s0 = p.s
    p.request_stop(decel)
    _run(p)
    assert p.done and p.s < 100.0
    assert p.s - s0 == pytest.approx(v_max**2 / (2 * decel), abs=v_max * DT * 2)


def test_speed_slider_scales_the_cruise_speed() -> None:
    full, half = Profile(1.0, 0.2, 5.0), Profile(1.0, 0.2, 5.0)
    t_full, t_half = _run(full, 1.0), _run(half, 0.5)
    assert t_half == pytest.approx(trapezoid_duration_s(1.0, 0.1, 5.0), abs=4 * DT)
    assert t_half > 1.9 * t_full * 0.95
    stopped = Profile(1.0, 0.2, 5.0)
    _run(stopped, 0.0, limit_s=1.0)
    assert stopped.s == 0.0 and not stopped.done  # slider at 0: the arm waits, it does not finish


def test_joint_move_is_synchronised_across_joints() -> None:
    q0 = np.zeros(6)
    q1 = np.array([0.6, -0.3, 0.15, 0.0, 0.3, -0.6])
    move = JointMove(q0, q1, 1.0, 2.0)
    q = q0
    while not move.done:
        step = move.step(DT, 1.0, q0)
        assert step is not None
        q = step
        frac = q[0] / 0.6
        np.testing.assert_allclose(q, q0 + (q1 - q0) * frac, atol=1e-12)
    np.testing.assert_allclose(q, q1, atol=0)


def test_linear_move_stays_on_the_line_and_ends_on_the_target() -> None:
    arm = Arm(get_model("ur5e"))
    start = arm.tcp2base().copy()
    target = start.copy()
    target[:3, 3] += [120.0, -40.0, 30.0]
    arm.move_linear(target, 250.0, 1200.0)
    direction = (target[:3, 3] - start[:3, 3]) / np.linalg.norm(target[:3, 3] - start[:3, 3])
    while arm.moving:
        assert arm.step(DT) in (None, "finished")
        p = arm.tcp2base()[:3, 3] - start[:3, 3]
        off_line = p - direction * float(p @ direction)
        assert float(np.linalg.norm(off_line)) < 1e-6
        np.testing.assert_allclose(arm.tcp2base()[:3, :3], start[:3, :3], atol=1e-9)
    np.testing.assert_allclose(arm.tcp2base(), target, atol=1e-9)
    np.testing.assert_allclose(forward(arm.model, arm.q), target, atol=1e-9)


def test_stopped_linear_move_ends_short_on_the_same_line() -> None:
    arm = Arm(get_model("ur10e"))
    start = arm.tcp2base().copy()
    target = start.copy()
    target[0, 3] += 200.0
    arm.move_linear(target, 100.0, 500.0)
    for _ in range(200):  # 0.4 s
        arm.step(DT)
    arm.request_stop(500.0)
    while arm.moving:
        arm.step(DT)
    end = arm.tcp2base()[:3, 3]
    assert 20.0 < end[0] - start[0, 3] < 190.0
    np.testing.assert_allclose(end[1:], start[1:3, 3], atol=1e-6)
    assert np.all(arm.qd == 0.0)


def test_tcp_offset_moves_the_tcp_along_flange_z() -> None:
    arm = Arm(get_model("ur5e"), HOME_Q_RAD)
    flange = arm.tcp2base().copy()
    arm.set_tcp([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(arm.tcp2base()[:3, 3], flange[:3, 3] + 150.0 * flange[:3, 2], atol=1e-9)

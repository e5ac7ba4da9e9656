"""The UR driver's pose history: clock offset by sliding minimum, interpolation, safety mapping, units."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ur.convert import pose_m_to_tcp2base, tcp2base_to_pose_m
from drivers.ur.history import PoseHistory, SlidingMinimum
from drivers.ur.safety import is_latching, safety_state
from station.geometry import make_transform
from station.interfaces import SafetyState


def test_sliding_minimum_forgets_old_values() -> None:
    m = SlidingMinimum(window_s=1.0)
    for t, v in [(0.0, 5.0), (0.5, 3.0), (1.0, 4.0), (1.6, 6.0)]:
        m.add(t, v)
    assert m.value == 4.0  # 3.0 at t=0.5 left the window at t=1.6


def test_offset_is_the_fastest_sample_latency_and_pose_at_interpolates() -> None:
    h = PoseHistory()
    rng = np.random.default_rng(1)
    offset = 1000.0
    for k in range(200):
        t_ctrl = k * 0.002
        latency = 0.0001 + rng.uniform(0.0, 0.002)
        pose = make_transform(np.array([0.0, 0.0, 0.1 * t_ctrl]), [100.0 * t_ctrl, 0.0, 0.0])  # 100 mm/s
        h.add(t_ctrl + offset + latency, t_ctrl, pose, np.zeros(6))
    assert h.offset_s == pytest.approx(offset + 0.0001, abs=2e-5)
    assert h.offset_s is not None
    t_host = h.offset_s + 0.2013  # controller time 0.2013 s, between two states
    p = h.pose_at(t_host)
    assert p is not None
    assert p[0, 3] == pytest.approx(20.13, abs=1e-6)
    assert h.pose_at(offset - 1.0) is None
    assert h.pose_at(offset + 10.0) is None
    assert h.wait_covering(offset + 10.0, timeout_s=0.01) is False


def test_repeated_controller_times_are_ignored() -> None:
    h = PoseHistory()
    h.add(1.0, 0.5, np.eye(4), np.zeros(6))
    h.add(1.1, 0.5, np.eye(4), np.zeros(6))
    assert len(h) == 1


@pytest.mark.parametrize(
    ("mode", "bits", "expected"),
    [
        (1, 1, SafetyState.NORMAL),
        (2, 2, SafetyState.REDUCED),
        (3, 4, SafetyState.PROTECTIVE_STOP),
        (1, 4, SafetyState.PROTECTIVE_STOP),  # the bit wins over a stale mode
        (5, 16, SafetyState.SAFEGUARD_STOP),
        (7, 192, SafetyState.EMERGENCY_STOP),
        (6, 0, SafetyState.EMERGENCY_STOP),
        (9, 0, SafetyState.FAULT),
        (42, 0, SafetyState.UNKNOWN),
    ],
)
def test_safety_mapping(mode: int, bits: int, expected: SafetyState) -> None:
    assert safety_state(mode, bits) == expected
    assert is_latching(expected) == expected.is_stopped


def test_metres_become_millimetres_only_at_the_boundary() -> None:
    t = pose_m_to_tcp2base([0.1, -0.2, 0.3, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(t[:3, 3], [100.0, -200.0, 300.0])
    np.testing.assert_allclose(tcp2base_to_pose_m(t), [0.1, -0.2, 0.3, 0.0, 0.0, 1.0], atol=1e-12)

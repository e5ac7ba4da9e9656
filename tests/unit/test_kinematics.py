"""UR5e / UR10e kinematics: published DH values, FK(IK(T)) == T, completeness of the closed-form inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from station.geometry import make_transform
from station.kinematics import (
    forward,
    forward_many,
    forward_tcp,
    get_model,
    inverse,
    inverse_tcp,
    reachable,
)

MODEL_NAMES = ["ur5e", "ur10e"]
angle = st.floats(-math.pi, math.pi, allow_nan=False, allow_infinity=False)
joint_vectors = st.lists(angle, min_size=6, max_size=6).map(np.array)


def _wrap(q: np.ndarray) -> np.ndarray:
    return (q + np.pi) % (2 * np.pi) - np.pi


def _regular(name: str, q: np.ndarray) -> bool:
    """Away from the three singularities, where branches merge or a joint is undetermined."""
    m = get_model(name)
    t = forward(m, q)
    wrist_centre = t[:3, 3] - m.d6 * t[:3, 2]
    shoulder_margin = math.hypot(wrist_centre[0], wrist_centre[1]) - m.d4
    return abs(math.sin(q[4])) > 1e-3 and abs(math.sin(q[2])) > 1e-3 and shoulder_margin > 1e-2


def _contains(solutions: np.ndarray, q: np.ndarray, atol: float) -> bool:
    diff = _wrap(solutions - q)
    return bool(np.any(np.abs(diff).max(axis=1) < atol))


@pytest.mark.parametrize(
    ("name", "zero_pose_mm"),
    [
        # q = 0: x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (the arm stretched out along -x)
        ("ur5e", (-817.2, -232.9, 62.8)),
        ("ur10e", (-1184.25, -290.7, 60.85)),
    ],
)
def test_zero_configuration_matches_published_dh(name: str, zero_pose_mm: tuple[float, float, float]) -> None:
    t = forward(get_model(name), np.zeros(6))
    np.testing.assert_allclose(t[:3, 3], zero_pose_mm, atol=1e-9)
    # flange z points along base -y, flange y along base +z
    np.testing.assert_allclose(t[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_get_model_rejects_unknown_names() -> None:
    assert get_model(" UR5e ").name == "ur5e"
    with pytest.raises(ValueError, match="ur3"):
        get_model("ur3")


def test_single_joint_rotation_about_base_axis() -> None:
    m = get_model("ur5e")
    q = np.array([0.0, -1.0, 1.2, -0.5, 1.0, 0.3])
    t0 = forward(m, q)
    q[0] = 0.4
    t1 = forward(m, q)
    rz = make_transform(np.array([0.0, 0.0, 0.4]), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(t1, rz @ t0, atol=1e-9)


def test_forward_many_matches_forward() -> None:
    m = get_model("ur10e")
    qs = np.random.default_rng(3).uniform(-3, 3, (5, 6))
    batch = forward_many(m, qs)
    for q, t in zip(qs, batch, strict=True):
        np.testing.assert_allclose(t, forward(m, q), atol=1e-12)


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=150, deadline=None)
@given(q=joint_vectors)
def test_inverse_finds_the_configuration_and_every_solution_is_exact(name: str, q: np.ndarray) -> None:
    m = get_model(name)
    # stay away from the wrist singularity (q5 = 0, pi) where q4 + q6 is all that is determined
    assume(abs(math.sin(q[4])) > 1e-3)
    t = forward(m, q)
    sols = inverse(m, t)
    assert 1 <= len(sols) <= 8
    # completeness: whichever of the branches q came from, it is among the solutions
    assert _contains(sols, q, atol=1e-6)
    for s in sols:  # near the elbow singularity precision is ~sqrt(eps) x reach
        np.testing.assert_allclose(forward(m, s), t, atol=1e-4)
    # every solution is distinct
    for i in range(len(sols)):
        for j in range(i + 1, len(sols)):
            assert np.abs(_wrap(sols[i] - sols[j])).max() > 1e-6


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=60, deadline=None)
@given(q=joint_vectors)
def test_solution_set_is_the_same_from_every_member(name: str, q: np.ndarray) -> None:
    m = get_model(name)
    assume(_regular(name, q))
    t = forward(m, q)
    sols = inverse(m, t)
    for s in sols:
        again = inverse(m, forward(m, s))
        assert len(again) == len(sols)
        for r in again:
            assert _contains(sols, r, atol=1e-6)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_all_eight_solutions_in_the_middle_of_the_workspace(name: str) -> None:
    m = get_model(name)
    # a typical working pose: elbow up, tool pointing down, wrist well away from its singularity
    q = np.array([0.4, -1.9, 1.6, -1.3, -1.2, 0.5])
    sols = inverse(m, forward(m, q))
    assert len(sols) == 8
    # the 8 branches: two shoulder values of q1, two wrist signs of q5, two elbow signs of q3
    assert len({round(float(v), 6) for v in sols[:, 0]}) == 2
    assert {int(np.sign(v)) for v in sols[:, 4]} == {-1, 1}
    assert {int(np.sign(v)) for v in sols[:, 2]} == {-1, 1}


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=60, deadline=None)
@given(q=st.lists(st.floats(-6.0, 6.0), min_size=6, max_size=6).map(np.array))
def test_q_near_gives_the_nearest_solution_first(name: str, q: np.ndarray) -> None:
    m = get_model(name)
    assume(abs(math.sin(q[4])) > 1e-3)  # wrist singularity: q4 and q6 are not separable
    assume(abs(math.sin(q[2])) > 1e-3)  # elbow stretched: the elbow-up and -down branches coincide
    sols = inverse(m, forward(m, q), q_near_rad=q)
    # joints beyond +-pi come back in the same turn as q_near, not wrapped
    np.testing.assert_allclose(sols[0], q, atol=1e-6)
    dist = np.linalg.norm(sols - q, axis=1)
    assert np.all(np.diff(dist) >= -1e-12)
    assert np.all(np.abs(sols) <= 2 * np.pi + 1e-12)


def test_wrist_singularity_still_solves_with_q6_from_q_near() -> None:
    m = get_model("ur5e")
    q = np.array([0.2, -1.5, 1.4, -1.0, 0.0, 0.7])  # q5 = 0: wrist 1 and wrist 3 aligned
    t = forward(m, q)
    sols = inverse(m, t, q_near_rad=q)
    assert len(sols) >= 1
    for s in sols:
        np.testing.assert_allclose(forward(m, s), t, atol=1e-5)
    np.testing.assert_allclose(sols[0], q, atol=1e-5)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_reachable_inside_and_outside(name: str) -> None:
    m = get_model(name)
    tcp2flange = make_transform(np.zeros(3), [0.0, 0.0, 150.0])
    q = np.array([0.4, -1.9, 1.6, -1.3, -1.2, 0.5])
    tcp2base = forward_tcp(m, q, tcp2flange)
    assert reachable(m, tcp2base, tcp2flange)
    sols = inverse_tcp(m, tcp2base, tcp2flange, q_near_rad=q)
    np.testing.assert_allclose(sols[0], q, atol=1e-6)
    far = tcp2base.copy()
    far[:3, 3] = [m.max_reach_mm * 1.6, 0.0, 200.0]
    assert not reachable(m, far, tcp2flange)
    assert inverse(m, far).shape == (0, 6)
    # wrist centre on the base axis (inside the d4 cylinder): unreachable for any orientation
    core = np.eye(4)
    core[:3, 3] = [0.0, 0.0, 400.0 + m.d6]
    assert not reachable(m, core)

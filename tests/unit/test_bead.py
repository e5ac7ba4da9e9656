"""Bead metrics on hand-worked sections (DESIGN.md 5), and their invariance to the frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from station.measure.bead import (
    bead_centre_mm,
    bead_height_mm,
    bead_metrics,
    bead_width_mm,
    cross_section_area_mm2,
)

# A, B, C, D, E in a section plane (x across the seam, y up), mm
SEPARATE_TOES = np.array([[0.0, 2.0], [-2.0, 0.5], [2.0, 0.5], [-3.0, 0.0], [3.0, 0.0]])
CONTINUOUS = np.array([[0.5, 1.5], [-2.0, 0.0], [2.0, 0.0], [-2.0, 0.0], [2.0, 0.0]])  # B = D, C = E


def test_width_uses_midpoints_of_b_d_and_c_e() -> None:
    # M_bd = (-2.5, 0.25), M_ce = (2.5, 0.25)
    assert bead_width_mm(SEPARATE_TOES) == pytest.approx(5.0)
    np.testing.assert_allclose(bead_centre_mm(SEPARATE_TOES), [0.0, 0.25, 0.0])


def test_height_is_distance_from_apex_to_the_d_e_base_line() -> None:
    assert bead_height_mm(SEPARATE_TOES) == pytest.approx(2.0)
    tilted = SEPARATE_TOES.copy()
    tilted[4] = [3.0, 1.0]  # base line from (-3, 0) to (3, 1)
    # distance of (0, 2) to the line through (-3, 0) and (3, 1):
    # |(3,2) x (6,1)| / |(6,1)| = |3 - 12| / sqrt(37)
    assert bead_height_mm(tilted) == pytest.approx(9.0 / np.sqrt(37.0))


def test_continuous_stripe_toes_b_equals_d() -> None:
    assert bead_width_mm(CONTINUOUS) == pytest.approx(4.0)
    assert bead_height_mm(CONTINUOUS) == pytest.approx(1.5)


def test_area_of_exact_polygon_profiles() -> None:
    # A trapezoid bead of top 2 mm, bottom 4 mm, height 1 mm on flat ground from x=-5 to 5.
    profile = np.array([[-5, 0], [-3, 0], [-2, 0], [-1, 1], [1, 1], [2, 0], [3, 0], [5, 0]], float)
    kp = np.array([[0, 1], [-2, 0], [2, 0], [-2, 0], [2, 0]], float)
    assert cross_section_area_mm2(kp, profile) == pytest.approx(3.0)
    # The same profile given in the opposite direction gives the same area.
    assert cross_section_area_mm2(kp, profile[::-1]) == pytest.approx(3.0)


def test_area_of_a_parabolic_cap_and_an_overhanging_semicircle() -> None:
    w, h = 6.0, 1.5
    x = np.linspace(-w / 2, w / 2, 2001)
    parabola = np.column_stack([x, h * (1 - (2 * x / w) ** 2)])
    kp = np.array([[0, h], [-3, 0], [3, 0], [-3, 0], [3, 0]])
    assert cross_section_area_mm2(kp, parabola) == pytest.approx(2.0 / 3.0 * w * h, rel=1e-6)
    # A circle segment bigger than a half circle overhangs its base chord: x is not monotonic.
    r, c = 2.0, 1.0
    t = np.linspace(-np.arcsin(c / r), np.pi + np.arcsin(c / r), 4001)  # right toe, over the top, left toe
    arc = np.column_stack([r * np.cos(t), c + r * np.sin(t)])[::-1]
    half = np.sqrt(r**2 - c**2)
    kp = np.array([[0, c + r], [-half, 0], [half, 0], [-half, 0], [half, 0]])
    expected = np.pi * r**2 - (r**2 * np.arccos(c / r) - c * half)  # circle minus the cap below y = 0
    assert cross_section_area_mm2(kp, arc) == pytest.approx(expected, rel=1e-5)


def test_a_dip_below_the_base_line_counts_negative() -> None:
    profile = np.array([[-2, 0], [0, -1], [2, 0]], float)
    kp = np.array([[0, 0.5], [-2, 0], [2, 0], [-2, 0], [2, 0]], float)
    assert cross_section_area_mm2(kp, profile) == pytest.approx(-2.0)


@given(
    st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    st.lists(st.floats(-500, 500), min_size=3, max_size=3),
)
def test_metrics_do_not_depend_on_the_frame(rotvec: list[float], shift: list[float]) -> None:
    x = np.linspace(-3, 3, 61)
    profile2 = np.column_stack([x, np.clip(1.5 * (1 - (x / 2) ** 2), 0, None)])
    kp2 = np.array([[0, 1.5], [-2, 0], [2, 0], [-2, 0], [2, 0]], float)
    flat = bead_metrics(kp2, profile2)
    rot = Rotation.from_rotvec(rotvec)
    lift = lambda p: rot.apply(np.column_stack([p, np.zeros(len(p))])) + shift  # noqa: E731
    moved = bead_metrics(lift(kp2), lift(profile2))
    assert moved.width_mm == pytest.approx(flat.width_mm, abs=1e-9)
    assert moved.height_mm == pytest.approx(flat.height_mm, abs=1e-9)
    assert moved.area_mm2 == pytest.approx(flat.area_mm2, abs=1e-9)


def test_degenerate_key_points_are_refused() -> None:
    with pytest.raises(ValueError, match="5 x 3"):
        bead_width_mm(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="D and E coincide"):
        bead_height_mm(np.zeros((5, 3)))

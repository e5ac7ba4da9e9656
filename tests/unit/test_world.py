"""World geometry: seams of lines and arcs, bead profiles along them, defects, substrates, boards."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulators.world import (
    ArcSegment,
    Bead,
    CalibrationBoard,
    Defect,
    LineSegment,
    Part,
    Seam,
    Substrate,
    board_facing,
    random_part,
)
from station.geometry import invert, make_transform, transform_points


def l_and_arc_seam() -> Seam:
    return Seam(
        (LineSegment((0.0, 0.0), (100.0, 0.0)), ArcSegment((100.0, 50.0), 50.0, -math.pi / 2, math.pi / 2))
    )


def test_seam_points_and_closest_agree() -> None:
    seam = l_and_arc_seam()
    assert seam.length_mm == pytest.approx(100.0 + 25.0 * math.pi)
    for s in (10.0, 99.0, 120.0, 170.0):
        p, t = seam.point(s)
        normal_left = np.array([-t[1], t[0]])
        for lateral in (-3.0, 0.0, 2.5):
            q = p + lateral * normal_left
            s_found, d_found = seam.closest(np.array([q[0]]), np.array([q[1]]))
            assert s_found[0] == pytest.approx(s, abs=1e-9)
            assert d_found[0] == pytest.approx(lateral, abs=1e-9)
    end, tangent = seam.point(seam.length_mm)
    assert np.allclose(end, [150.0, 50.0]) and np.allclose(tangent, [0.0, 1.0], atol=1e-12)


def test_bead_width_and_height_vary_smoothly() -> None:
    bead = Bead(
        width_mm=6.0,
        height_mm=2.0,
        width_variation=((0.1, 80.0, 0.3),),
        height_variation=((0.08, 50.0, 1.0),),
    )
    s = np.linspace(10.0, 190.0, 2000)
    w, h, _ = bead.profile_at(s, 200.0)
    assert np.all((w > 5.0) & (w < 7.0)) and np.all((h > 1.7) & (h < 2.3))
    assert np.max(np.abs(np.diff(w))) < 0.01 and np.max(np.abs(np.diff(h))) < 0.01  # no jumps at 0.09 mm


def test_defects_change_the_bead_locally() -> None:
    defects = (
        Defect("gap", 50.0, 10.0),
        Defect("neck", 100.0, 10.0, 0.5),
        Defect("blob", 150.0, 10.0, 0.5),
        Defect("offset", 250.0, 20.0, 3.0),
    )
    bead = Bead(width_mm=6.0, height_mm=2.0, defects=defects)
    w, h, off = bead.profile_at(np.array([50.0, 100.0, 150.0, 200.0, 250.0]), 400.0)
    assert h[0] == 0.0 and w[0] == 0.0
    assert h[1] == pytest.approx(1.0) and w[1] == pytest.approx(3.0)
    assert h[2] == pytest.approx(3.0) and w[2] == pytest.approx(9.0)
    assert h[3] == pytest.approx(2.0) and off[3] == pytest.approx(0.0)
    assert off[4] == pytest.approx(3.0)
    thick = bead.thickness(np.array([250.0, 250.0]), np.array([3.0, 0.0]), 400.0)
    assert thick[0] == pytest.approx(2.0) and thick[1] < thick[0]  # the crown moved sideways by 3 mm


def test_cylinder_intersection_lands_on_the_surface() -> None:
    for convex in (True, False):
        sub = Substrate(kind="cylinder", radius_mm=400.0, axis_angle_rad=0.4, convex=convex)
        rng = np.random.default_rng(1)
        o = np.column_stack([rng.uniform(-40, 40, 50), rng.uniform(-40, 40, 50), np.full(50, 150.0)])
        d = np.column_stack([rng.normal(0, 0.2, 50), rng.normal(0, 0.2, 50), -np.ones(50)])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t = sub.intersect(o, d)
        p = o + t[:, None] * d
        assert np.all(np.isfinite(t))
        assert np.allclose(p[:, 2], sub.height_mm(p[:, 0], p[:, 1]), atol=1e-9)


def test_part_surface_is_substrate_plus_bead_and_normals_are_unit() -> None:
    seam = Seam((LineSegment((0.0, 0.0), (100.0, 0.0)),))
    part = Part(Substrate(), seam, Bead(width_mm=4.0, height_mm=1.0))
    z, b = part.surface_z(np.array([50.0, 50.0, 50.0]), np.array([0.0, 1.0, 3.0]))
    assert np.allclose(b, [1.0, 0.75, 0.0]) and np.allclose(z, b)
    n = part.normals(np.array([50.0, 50.0]), np.array([0.0, 1.0]))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.allclose(n[0], [0.0, 0.0, 1.0], atol=1e-6) and n[1, 1] > 0.3  # flank leans away from the seam


def test_random_parts_are_reproducible_and_in_range() -> None:
    a = random_part(np.random.default_rng(5))
    b = random_part(np.random.default_rng(5))
    assert a.bead == b.bead and a.seam == b.seam and a.substrate == b.substrate
    for seed in range(30):
        part = random_part(np.random.default_rng(seed))
        assert part.bead is not None
        assert 2.0 <= part.bead.width_mm <= 15.0
        assert 0.5 <= part.bead.height_mm <= 6.0


def test_board_facing_puts_the_board_centre_on_the_camera_axis() -> None:
    cam2base = make_transform(np.array([0.2, 0.1, -0.3]), [100.0, 200.0, 300.0])
    board = board_facing(cam2base, CalibrationBoard(), 210.0)
    w, h = board.size_mm
    centre_cam = transform_points(invert(cam2base) @ board.board2base, np.array([[w / 2, h / 2, 0.0]]))
    assert np.allclose(centre_cam, [[0.0, 0.0, 210.0]])
    assert board.inner_corners_mm().shape == ((board.squares_x - 1) * (board.squares_y - 1), 3)


def test_a_bead_evaluated_once_still_copies_from_its_fields() -> None:
    """Caches live outside the instance: ``Bead(**bead.__dict__)`` (used to add defects) keeps working."""
    bead = Bead(width_mm=6.0, height_mm=2.0, width_variation=((0.1, 50.0, 0.3),))
    w0, h0, _ = bead.profile_at(np.array([10.0, 20.0]), 100.0)
    copy = Bead(**{**bead.__dict__, "defects": (Defect("neck", 60.0, 10.0, 0.5),)})
    w1, h1, _ = copy.profile_at(np.array([10.0, 20.0]), 100.0)
    assert np.array_equal(w0, w1) and np.array_equal(h0, h1)
    assert w0[0] == pytest.approx(6.0 * (1.0 + 0.1 * math.sin(2 * math.pi * 10.0 / 50.0 + 0.3)), abs=1e-12)


def test_closest_point_pruning_matches_a_plain_search_over_every_segment() -> None:
    """Segments are visited nearest first and pruned; the answer is the plain minimum over all of them."""
    from simulators.world import _segment_closest, random_seam

    rng = np.random.default_rng(4)
    for _ in range(20):
        seam = random_seam(rng)
        x, y = rng.uniform(-150, 450, 2000), rng.uniform(-350, 350, 2000)
        s, d = seam.closest(x, y)
        best = np.full(x.shape, np.inf)
        s_ref, d_ref = np.zeros_like(x), np.zeros_like(x)
        start = 0.0
        for seg in seam.segments:
            dist, s_k, d_k = _segment_closest(seg, start, x, y)
            better = dist < best
            best, s_ref, d_ref = (
                np.where(better, dist, best),
                np.where(better, s_k, s_ref),
                np.where(better, d_k, d_ref),
            )
            start += seg.length_mm
        assert np.array_equal(s, s_ref) and np.array_equal(d, d_ref)
        assert np.allclose(np.abs(d), best, atol=1e-9)

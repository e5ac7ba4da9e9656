"""A gap's toe from each camera's own sub-pixel stripe end (substrate_end_toe with cameras, run ends)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from station.measure.bead import D, E, bead_width_mm
from station.measure.toes import ToeSettings, analyse_section, substrate_end_toe

ROT = Rotation.from_rotvec([2.6, 0.3, -0.2]).as_matrix()
ORIGIN = np.array([3.0, -2.0, 205.0])
SHARP = ToeSettings(blur_mm=0.01)


def to_cam(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Section coordinates (x across the bead, z up) to the camera frame, with up towards the camera."""
    local = np.column_stack([x, np.zeros_like(x), z])
    pts = local @ ROT.T + ORIGIN
    if float((ROT @ [0, 0, 1.0]) @ -ORIGIN) > 0:
        return pts
    return local @ (ROT @ np.diag([1, -1, -1])).T + ORIGIN


def two_camera_gap_cloud(
    first_left: float, first_right: float, pitch: float = 0.06
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Black glue on a 6 mm parabolic cap (toes at x = -3, 3), the flank dark below 80 % of the height.
    Each camera samples the substrate every ``pitch`` mm; on the right its substrate run starts at
    ``first_left`` / ``first_right`` (mm past the toe). Returns (x, z, from_left)."""
    xs, zs, sides = [], [], []
    for is_left, first, shift in ((True, first_left, 0.0), (False, first_right, 0.007)):
        x = np.arange(-8.0, 8.0, pitch) + shift
        z = np.where(np.abs(x) < 3.0, 1.5 * (1 - (x / 3.0) ** 2), 0.0)
        keep = ~((np.abs(x) < 3.0) & (z < 0.8 * 1.5))  # the dark flanks
        keep &= ~((x >= 3.0) & (x < 3.0 + first))  # this camera's stripe resumes only at 3 + first
        xs.append(x[keep])
        zs.append(z[keep])
        sides.append(np.full(int(np.sum(keep)), is_left))
    x, z, side = np.concatenate(xs), np.concatenate(zs), np.concatenate(sides)
    return x, z, side


def test_without_cameras_the_toe_is_the_first_point_moved_back_half_a_step() -> None:
    s = np.array([0.0, 0.5, 0.53, 0.56, 0.59, 0.62])
    assert substrate_end_toe(s, 0, steps=0.5) == pytest.approx(0.5 - 0.015)
    unknown = np.full(len(s), -1)
    assert substrate_end_toe(s, 0, steps=0.5, cam=unknown) == pytest.approx(0.5 - 0.015)


def test_each_camera_gives_its_run_end_and_the_toe_is_their_mean() -> None:
    s = np.array([0.0, 0.50, 0.507, 0.56, 0.567, 0.62, 0.627, 0.68])
    cam = np.array([1, 0, 1, 0, 1, 0, 1, 0])  # the gap's first points: right camera, then left
    ends = np.full(len(s), np.nan)
    ends[1], ends[2] = 0.47, 0.52  # each camera's sub-pixel end of its substrate run
    assert substrate_end_toe(s, 0, cam=cam, end_s=ends) == pytest.approx(0.495)
    # a camera without a run end keeps its first point, moved back half a step
    ends[2] = np.nan
    spacing = (0.68 - 0.50) / 6
    assert substrate_end_toe(s, 0, cam=cam, end_s=ends) == pytest.approx(0.5 * (0.47 + 0.507 - 0.5 * spacing))
    # a run end far from its point (another run's) is not taken
    ends[1] = 0.1
    assert substrate_end_toe(s, 0, cam=cam, end_s=ends, run_end_steps=8.0) == pytest.approx(
        0.5 * (0.5 - 0.5 * spacing + 0.507 - 0.5 * spacing)
    )


def test_a_camera_whose_stripe_resumes_far_out_does_not_count() -> None:
    # the left camera's substrate stripe starts 0.3 mm (ten spacings) out: the bead hides it there
    s = np.array([0.0, 0.50, 0.53, 0.56, 0.59, 0.62, 0.65, 0.80, 0.83, 0.86])
    cam = np.array([1, 0, 0, 0, 0, 0, 0, 1, 1, 1])
    spacing = (0.86 - 0.50) / 8
    assert substrate_end_toe(s, 0, cam=cam, camera_steps=4.0) == pytest.approx(0.5 - 0.5 * spacing)


def test_the_section_takes_the_mean_of_both_cameras_ends_at_a_gap() -> None:
    x, z, from_left = two_camera_gap_cloud(first_left=0.02, first_right=0.05)
    pts = to_cam(x, z)
    # each camera's sub-pixel end of its right substrate run: 0.03 mm inside and 0.01 mm outside the toe
    end_x = np.full(len(x), np.nan)
    for is_left, e in ((True, 3.0 - 0.03), (False, 3.0 + 0.01)):
        mine = np.flatnonzero((from_left == is_left) & (x >= 3.0))
        end_x[mine[np.argmin(x[mine])]] = e
    run_end = np.full((len(x), 3), np.nan)
    has = np.isfinite(end_x)
    run_end[has] = to_cam(end_x[has], np.zeros(int(np.sum(has))))
    # a point under the substrate (a corner artefact, dropped) must not shift the cameras' labels
    pts = np.vstack([to_cam(np.array([-5.0]), np.array([-0.2])), pts])
    from_left = np.concatenate([[True], from_left])
    run_end = np.vstack([np.full((1, 3), np.nan), run_end])
    sec = analyse_section(pts, settings=SHARP, from_left=from_left, run_end_mm=run_end)
    assert sec is not None and "right_stripe_gap" in sec.flags
    e_x = float((sec.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0]))
    assert abs(e_x) == pytest.approx(3.0 - 0.01, abs=0.003)  # the mean of -0.03 and +0.01
    # the cloud alone (no cameras): the first point after the gap, half a step back
    plain = analyse_section(pts, settings=SHARP)
    assert plain is not None
    e_plain = float(
        (plain.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0])
    )
    assert abs(abs(e_plain) - 3.0) > 0.005
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(
        float(np.linalg.norm(sec.keypoints_mm[E] - sec.keypoints_mm[D])), abs=1e-9
    )


def test_labels_of_the_wrong_length_are_ignored() -> None:
    x, z, from_left = two_camera_gap_cloud(first_left=0.02, first_right=0.05)
    pts = to_cam(x, z)
    plain = analyse_section(pts, settings=SHARP)
    odd = analyse_section(pts, settings=SHARP, from_left=from_left[:-1], run_end_mm=np.zeros((3, 3)))
    assert plain is not None and odd is not None
    np.testing.assert_allclose(odd.keypoints_mm, plain.keypoints_mm)


def test_a_long_hole_after_a_shallow_flank_fading_into_its_foot_is_a_gap() -> None:
    """Black glue's shallow flank fades to a dim film just above the substrate (one point, under the fit
    band's floor) before its stripe vanishes; the substrate's stripe resumes 0.38 mm further out, at the
    toe (x = 3). The hole is a gap: the toe is where the stripe resumes, not at the dim point."""
    pitch = 0.03
    x = np.arange(-8.0, 8.0, pitch)
    z = np.where(np.abs(x) < 3.0, 1.5 * (1 - (x / 3.0) ** 2), 0.0)
    keep = ~((x > 2.5) & (x < 3.0))  # the dark film: no stripe from x = 2.5 to the toe ...
    film = np.array([2.62]), np.array([0.022])  # ... but one dim point on it, under the noise floor
    xs, zs = np.concatenate([x[keep], film[0]]), np.concatenate([z[keep], film[1]])
    order = np.argsort(xs)
    pts = to_cam(xs[order], zs[order])
    sec = analyse_section(pts, settings=SHARP)
    assert sec is not None and "right_stripe_gap" in sec.flags
    e_x = float((sec.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0]))
    assert abs(e_x) == pytest.approx(3.0, abs=0.03)
    # the earlier rule (a long gap starts at the band floor or above) ended the bead at the dim point
    old = analyse_section(pts, settings=ToeSettings(blur_mm=0.01, long_gap_start_fraction=1.0))
    assert old is not None
    e_old = float((old.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0]))
    assert abs(e_old) < 2.9


def test_a_hole_in_the_middle_of_a_tall_flank_is_not_the_gap_to_the_substrate() -> None:
    """A 6 mm cap (toes at x = +-6) whose right flank loses its stripe for 0.26 mm from 0.97 to 0.43 mm above
    the substrate (a speckle dropout), then runs on down to the toe: the toe is the flank's, at x = 6."""
    x = np.arange(-10.0, 10.0, 0.02)
    z = np.where(np.abs(x) < 6.0, 6.0 * (1 - (x / 6.0) ** 2), 0.0)
    hole = (x > 0) & (z < 0.97) & (z > 0.43)
    pts = to_cam(x[~hole], z[~hole])
    sec = analyse_section(pts, settings=SHARP)
    assert sec is not None and "right_stripe_gap" not in sec.flags
    e_x = float((sec.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0]))
    assert abs(e_x) == pytest.approx(6.0, abs=0.03)
    # with the end allowed as high as 3 band floors (0.72 mm here) the hole's end became the toe
    loose = analyse_section(pts, settings=ToeSettings(blur_mm=0.01, long_gap_end_mm=10.0))
    assert loose is not None and "right_stripe_gap" in loose.flags
    e_loose = float(
        (loose.keypoints_mm[E] - to_cam(np.array([0.0]), np.array([0.0]))[0]) @ (ROT @ [1.0, 0, 0])
    )
    assert abs(e_loose) < 5.9

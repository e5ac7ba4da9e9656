"""Ground truth of the optics simulator checked against its own images and geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from simulators.optics import (
    TRUTH_KEYS,
    Effects,
    RenderedPair,
    SectionConfig,
    default_rig,
    head_pose_at,
    render_pair_at,
    render_random_section,
    write_dataset,
)
from simulators.world import Bead, LineSegment, Part, Seam, Substrate, World, profile_shape
from station.calibration.files import load_stereo
from station.geometry import compose
from station.measure.bead import bead_height_mm, bead_width_mm

QUIET = Effects().without_noise()


@pytest.fixture(scope="module")
def pairs() -> list[RenderedPair]:
    return [render_random_section(seed, bead_present=True) for seed in (3, 8, 21, 34)]


def straight_part(bead: Bead, substrate: Substrate | None = None) -> Part:
    return Part(
        substrate or Substrate(texture_contrast=0.0), Seam((LineSegment((0.0, 0.0), (300.0, 0.0)),)), bead
    )


def test_truth_has_exactly_the_design_keys(pairs: list[RenderedPair]) -> None:
    for p in pairs:
        assert tuple(p.truth) == TRUTH_KEYS
        assert p.left.shape == (1024, 1280) and p.left.dtype == np.uint8
        assert p.right.shape == (1024, 1280) and p.right.dtype == np.uint8
        assert p.truth["image_size"] == [1280, 1024]
        assert np.asarray(p.truth["keypoints_left_px"]).shape == (5, 2)
        assert np.asarray(p.truth["keypoints_cam_mm"]).shape == (5, 3)
        json.dumps(p.truth)  # plain JSON types only


def test_keypoints_reproject_and_triangulate(pairs: list[RenderedPair]) -> None:
    for p in pairs:
        rig = p.stereo.rig
        kp = np.asarray(p.truth["keypoints_cam_mm"])
        kl, kr = rig.project(kp)
        assert np.max(np.abs(kl - np.asarray(p.truth["keypoints_left_px"]))) < 0.01
        assert np.max(np.abs(kr - np.asarray(p.truth["keypoints_right_px"]))) < 0.01
        tri = rig.triangulate(p.truth["keypoints_left_px"], p.truth["keypoints_right_px"])
        assert np.max(np.abs(tri - kp)) < 0.001


def test_width_and_height_follow_from_the_keypoints(pairs: list[RenderedPair]) -> None:
    for p in pairs:
        kp = np.asarray(p.truth["keypoints_cam_mm"])
        assert p.truth["width_mm"] == pytest.approx(bead_width_mm(kp), abs=1e-9)
        assert p.truth["height_mm"] == pytest.approx(bead_height_mm(kp), abs=1e-9)
        assert 1.5 < p.truth["width_mm"] < 20.0
        assert 0.3 < p.truth["height_mm"] < 8.0
        assert 0.0 < p.truth["area_mm2"] < p.truth["width_mm"] * p.truth["height_mm"]


def test_bbox_contains_the_keypoints(pairs: list[RenderedPair]) -> None:
    for p in pairs:
        for side in ("left", "right"):
            x1, y1, x2, y2 = p.truth[f"bbox_{side}_px"]
            kp = np.asarray(p.truth[f"keypoints_{side}_px"])
            inside = (kp[:, 0] >= x1) & (kp[:, 0] <= x2) & (kp[:, 1] >= y1) & (kp[:, 1] <= y2)
            assert inside.all()


def test_the_same_seed_gives_the_same_pair() -> None:
    a = render_random_section(77)
    b = render_random_section(77)
    c = render_random_section(78)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert a.truth == b.truth
    assert not np.array_equal(a.left, c.left)


@pytest.mark.parametrize(
    ("family", "param", "area_factor", "tol_mm"),
    [
        ("parabolic", 0.0, 2.0 / 3.0, 1e-6),
        # vertical flanks: the diverging fan shadows a sliver of substrate beyond each toe (B != D)
        ("elliptic", 0.0, np.pi / 4.0, 1e-4),
        ("slumped", 4.0, 0.8, 1e-6),
    ],
)
def test_truth_matches_the_bead_geometry_on_a_flat_part(
    family: str, param: float, area_factor: float, tol_mm: float
) -> None:
    """Laser perpendicular to a straight seam on a plane: width, height, area are the bead's own."""
    bead = Bead(glue="white", family=family, width_mm=8.0, height_mm=2.5, family_param=param)
    part = straight_part(bead)
    rig = default_rig()
    cam2base = compose(head_pose_at(part, 150.0, rig.spec.geometry.stand_off_mm), rig.cam2head)
    p = render_pair_at(World(parts=(part,)), cam2base, rig, 0, effects=QUIET)
    assert p.truth["bead_present"]
    assert p.truth["width_mm"] == pytest.approx(8.0, abs=tol_mm)
    assert p.truth["height_mm"] == pytest.approx(2.5, abs=tol_mm)
    # the polyline area converges to the analytic one as the stripe sampling is dense
    assert p.truth["area_mm2"] == pytest.approx(area_factor * 8.0 * 2.5, rel=2e-3)


def test_profile_families_peak_at_one_and_vanish_at_the_toes() -> None:
    xi = np.linspace(-1.2, 1.2, 2401)
    for family, param in [
        ("parabolic", 0),
        ("elliptic", 0),
        ("contact_angle", 0),
        ("slumped", 4),
        ("asymmetric", 0.5),
    ]:
        f = profile_shape(family, xi, param, 0.6)
        assert f.max() == pytest.approx(1.0, abs=1e-3)
        assert np.all(f[np.abs(xi) >= 1.0] == 0.0)
        assert np.all(f >= 0.0)
    skew = profile_shape("asymmetric", xi, 0.5, 0.6)
    assert xi[np.argmax(skew)] > 0.05  # the crown moves towards the skew


def test_visible_keypoints_lie_on_the_drawn_stripe() -> None:
    """On white glue (no noise) the stripe's peak across it is within 1 px of each visible key point."""
    bead = Bead(glue="white", family="parabolic", width_mm=7.0, height_mm=2.0)
    part = straight_part(bead, Substrate(albedo=0.3, texture_contrast=0.0))
    rig = default_rig()
    cam2base = compose(head_pose_at(part, 120.0, rig.spec.geometry.stand_off_mm), rig.cam2head)
    eff = QUIET.model_copy(update={"laser_peak_fullwell": 0.5, "blooming": False})
    p = render_pair_at(World(parts=(part,)), cam2base, rig, 0, effects=eff)
    assert p.visible_left is not None and p.visible_right is not None
    for side, vis in (("left", p.visible_left), ("right", p.visible_right)):
        img = (p.left if side == "left" else p.right).astype(float)
        for (u, v), seen in zip(np.asarray(p.truth[f"keypoints_{side}_px"]), vis, strict=True):
            if not seen:
                continue
            col = round(u)
            rows = np.arange(int(v) - 6, int(v) + 8)
            prof = img[rows, col]
            k = int(np.argmax(prof))
            # sub-pixel peak by a parabola through the maximum and its neighbours
            if 0 < k < len(prof) - 1:
                a, b, c = prof[k - 1], prof[k], prof[k + 1]
                k = k + 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else k
            assert abs(rows[0] + k - v) < 1.0, (side, u, v, rows[0] + k)


def test_laser_shadow_separates_b_from_d() -> None:
    """An elliptic bead (vertical flanks) lit obliquely shadows the substrate: B and D differ on that side."""
    bead = Bead(glue="white", family="elliptic", width_mm=6.0, height_mm=3.0)
    part = straight_part(bead)
    rig = default_rig()
    jitter = np.array([np.radians(15.0), 0.0, 0.0, 0.0, 0.0])
    cam2base = compose(head_pose_at(part, 150.0, rig.spec.geometry.stand_off_mm, jitter), rig.cam2head)
    p = render_pair_at(World(parts=(part,)), cam2base, rig, 0, effects=QUIET)
    kp = np.asarray(p.truth["keypoints_cam_mm"])
    gaps = [np.linalg.norm(kp[1] - kp[3]), np.linalg.norm(kp[2] - kp[4])]
    assert max(gaps) > 0.1  # one toe is shadowed
    assert min(gaps) < 1e-6  # the other runs on continuously (B = D exactly)


def test_a_gap_has_no_bead() -> None:
    p = render_random_section(5, bead_present=False)
    assert p.truth["bead_present"] is False
    assert p.truth["keypoints_cam_mm"] is None and p.truth["bbox_left_px"] is None
    assert p.truth["width_mm"] == 0.0


def test_a_section_whose_laser_beside_the_bead_meets_no_surface_is_no_section() -> None:
    """Render 7000232 (a training render of 13 December) had a NaN toe D, a NaN box and NaN width: the laser
    beside the bead ran off the part. That is no complete section, as when the bead runs off the fan."""
    p = render_random_section(7000232)
    assert p.truth["bead_present"] is False
    assert p.truth["keypoints_left_px"] is None and p.truth["width_mm"] == 0.0


def test_epipolar_lines_cross_the_stripe_steeply(pairs: list[RenderedPair]) -> None:
    for p in pairs:
        kl = np.asarray(p.truth["keypoints_left_px"])
        stripe_dir = kl[4] - kl[3]
        lines = p.stereo.rig.epipolar_lines(kl[3:5], "left")  # lines in the right image
        kr = np.asarray(p.truth["keypoints_right_px"])
        stripe_r = (kr[4] - kr[3]) / np.linalg.norm(kr[4] - kr[3])
        for a, b, _ in lines:
            line_dir = np.array([-b, a])
            angle = np.degrees(np.arccos(abs(float(line_dir @ stripe_r))))
            assert angle >= 45.0
        assert np.linalg.norm(stripe_dir) > 10


def test_resolution_of_the_default_rig() -> None:
    rig = default_rig()
    assert rig.left.image_size_px == (1280, 1024)
    assert 0.05 <= rig.mm_per_px_at(200.0) <= 0.08
    assert np.any(rig.left.dist != 0) and np.any(rig.right.dist != 0)


def test_write_dataset_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = write_dataset(tmp_path / "ds", 2, 9, config=SectionConfig())
    names = sorted(f.name for f in out.iterdir())
    assert names == [
        "0000.json",
        "0000_L.png",
        "0000_R.png",
        "0001.json",
        "0001_L.png",
        "0001_R.png",
        "stereo.yaml",
    ]
    st = load_stereo(out / "stereo.yaml")
    assert st.rig.baseline_mm == pytest.approx(default_rig().stereo_rig.baseline_mm, abs=1e-9)
    truth = json.loads((out / "0001.json").read_text())
    assert tuple(truth) == TRUTH_KEYS


def test_rig_fixed_transforms_are_computed_once_and_handed_out_as_copies() -> None:
    from station.geometry import invert

    rig = default_rig()
    first = rig.laser2cam
    first[0, 3] += 5.0  # a caller's edit must not reach the rig's cached value
    assert rig.laser2cam.tobytes() == invert(rig.cam2head).tobytes()
    assert rig.cam2cam_r.tobytes() == compose(invert(rig.cam_r2head), rig.cam2head).tobytes()
    assert rig.cam2cam_r is not rig.cam2cam_r
    assert rig.cam2cam_r.flags.writeable

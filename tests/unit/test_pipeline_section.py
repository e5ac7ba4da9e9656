"""The section geometry in the laser plane (toes.py): toes, apex, gaps, no bead, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from station.measure.bead import A, B, C, D, E, bead_height_mm, bead_width_mm
from station.measure.toes import (
    ToeSettings,
    analyse_section,
    ghost_points,
    safe_analyse_section,
    substrate_end_toe,
)

# A section frame placed 200 mm in front of the camera: x across the bead, z up towards the camera.
ROT = Rotation.from_rotvec([2.6, 0.3, -0.2]).as_matrix()
ORIGIN = np.array([3.0, -2.0, 205.0])


def to_cam(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    local = np.column_stack([x, np.zeros_like(x), z])
    pts = local @ ROT.T + ORIGIN
    # "up" must point towards the camera at the origin
    return (
        pts if float((ROT @ [0, 0, 1.0]) @ -ORIGIN) > 0 else local @ (ROT @ np.diag([1, -1, -1])).T + ORIGIN
    )


def profile(width: float = 6.0, height: float = 1.5, step: float = 0.02, noise: float = 0.0, seed: int = 0):  # type: ignore[no-untyped-def]
    x = np.arange(-8.0, 8.0, step)
    z = np.where(np.abs(x) < width / 2, height * (1 - (2 * x / width) ** 2), 0.0)
    z = z + np.random.default_rng(seed).normal(0.0, noise, z.shape)
    return x, z


def truth_keypoints(width: float = 6.0, height: float = 1.5) -> np.ndarray:
    x = np.array([0.0, -width / 2, width / 2, -width / 2, width / 2])
    z = np.array([height, 0.0, 0.0, 0.0, 0.0])
    return to_cam(x, z)


SHARP = ToeSettings(blur_mm=0.01)


def test_toes_and_apex_of_a_clean_parabolic_cap() -> None:
    x, z = profile()
    sec = analyse_section(to_cam(x, z), initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None and not sec.flags
    kp = sec.keypoints_mm
    assert bead_width_mm(kp) == pytest.approx(6.0, abs=0.02)
    assert bead_height_mm(kp) == pytest.approx(1.5, abs=0.005)
    assert np.linalg.norm(kp[A] - truth_keypoints()[A]) < 0.05
    np.testing.assert_allclose(kp[B], kp[D])
    np.testing.assert_allclose(kp[C], kp[E])


def test_noise_and_no_seed_still_find_the_section() -> None:
    x, z = profile(noise=0.005, seed=3)
    sec = analyse_section(to_cam(x, z), settings=ToeSettings(blur_mm=0.05))
    assert sec is not None
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.1)
    assert bead_height_mm(sec.keypoints_mm) == pytest.approx(1.5, abs=0.02)


def test_the_seed_orients_d_before_e() -> None:
    x, z = profile(width=5.0)
    seed = truth_keypoints(width=5.0)[[0, 2, 1, 4, 3]]  # left and right swapped
    sec = analyse_section(to_cam(x, z), initial_keypoints_mm=seed, settings=SHARP)
    assert sec is not None
    assert np.linalg.norm(sec.keypoints_mm[D] - seed[D]) < 0.05  # D follows the seed's D


def test_the_seed_rule_for_a_gap_takes_the_seed_and_keeps_b_apart_from_d() -> None:
    x, z = profile()
    keep = ~((x > -3.4) & (x < -2.5))  # no stripe from the substrate up the left flank (a laser shadow)
    seed = truth_keypoints()
    seed[B] = to_cam(np.array([-2.55]), np.array([1.5 * (1 - (2 * 2.55 / 6) ** 2)]))[0]
    seed[D] = to_cam(np.array([-3.35]), np.array([0.0]))[0]
    cfg = ToeSettings(blur_mm=0.01, gap_toe="seed")
    sec = analyse_section(to_cam(x[keep], z[keep]), initial_keypoints_mm=seed, settings=cfg)
    assert sec is not None
    assert "left_stripe_gap" in sec.flags
    assert np.linalg.norm(sec.keypoints_mm[D] - seed[D]) < 0.02
    assert np.linalg.norm(sec.keypoints_mm[B] - seed[B]) < 0.02
    assert "right_stripe_gap" not in sec.flags


def dark_flank_cloud(step: float = 0.02, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Black glue: the stripe runs on the substrate right up to the toes (x = -3, 3) and vanishes on the
    flanks below 80 % of the height (the glue swallows the laser there)."""
    x, z = profile(step=step, noise=noise, seed=seed)
    dark = (np.abs(x) < 3.0) & (z < 0.8 * 1.5)
    return to_cam(x[~dark], z[~dark])


def test_a_gap_at_a_toe_puts_the_toe_where_the_stripe_lands_on_the_substrate_not_at_the_seed() -> None:
    seed = truth_keypoints()
    seed[[B, D]] = to_cam(np.array([-2.6, -2.6]), np.zeros(2))  # the cascade 0.4 mm inside the bead
    seed[[C, E]] = to_cam(np.array([3.35, 3.35]), np.zeros(2))  # ... and 0.35 mm out on the substrate
    sec = analyse_section(dark_flank_cloud(), initial_keypoints_mm=seed, settings=SHARP)
    assert sec is not None
    assert {"left_stripe_gap", "right_stripe_gap"} <= set(sec.flags)
    kp = sec.keypoints_mm
    truth = truth_keypoints()
    assert np.linalg.norm(kp[D] - truth[D]) < 0.03
    assert np.linalg.norm(kp[E] - truth[E]) < 0.03
    np.testing.assert_allclose(kp[B], kp[D])
    assert bead_width_mm(kp) == pytest.approx(6.0, abs=0.04)
    # the seed rule (the previous behaviour) follows the cascade into the gap instead
    old = analyse_section(
        dark_flank_cloud(), initial_keypoints_mm=seed, settings=ToeSettings(blur_mm=0.01, gap_toe="seed")
    )
    assert old is not None
    assert abs(bead_width_mm(old.keypoints_mm) - 6.0) > 0.2


def test_a_gap_without_a_seed_still_gives_the_data_toe_and_no_unseeded_flag() -> None:
    sec = analyse_section(dark_flank_cloud(), settings=SHARP)
    assert sec is not None
    assert not any(f.endswith("_toe_in_unseeded_gap") for f in sec.flags)
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.04)


def test_gap_toes_are_repeatable_under_fresh_noise() -> None:
    widths = []
    for k in range(5):
        cloud = dark_flank_cloud(noise=0.01, seed=10 + k)
        sec = analyse_section(
            cloud, initial_keypoints_mm=truth_keypoints(), settings=ToeSettings(blur_mm=0.05)
        )
        assert sec is not None
        widths.append(bead_width_mm(sec.keypoints_mm))
    assert float(np.std(widths, ddof=1)) < 0.02
    assert abs(float(np.mean(widths)) - 6.0) < 0.04


def test_substrate_end_toe_steps_back_towards_the_bead() -> None:
    s = np.array([0.0, 0.5, 0.52, 0.54, 0.56, 0.58])  # outward: the last flank point, then the substrate
    assert substrate_end_toe(s, 0, steps=1.0) == pytest.approx(0.5 - 0.02)
    assert substrate_end_toe(-s, 0, steps=1.0) == pytest.approx(-0.5 + 0.02)
    assert substrate_end_toe(s, 0, steps=0.0) == pytest.approx(0.5)


def test_a_flank_too_steep_to_sample_lands_at_its_toe() -> None:
    x = np.arange(-8.0, 8.0, 0.02)
    z = np.where(np.abs(x) < 1.5, 1.0 * (1 - np.abs(x / 1.5) ** 20), 0.0)  # slumped: steep toes at +-1.5
    # no stripe on the flank between 3 % and 55 % of the height: a hole shorter than a gap, across the band
    hole = (np.abs(x) < 1.5) & (z > 0.03) & (z < 0.55)
    assert float(np.ptp(x[hole & (x < 0)])) + 0.02 < ToeSettings().gap_min_mm
    seed = truth_keypoints(width=3.0, height=1.0)
    cloud = to_cam(x[~hole], z[~hole])
    sec = analyse_section(cloud, initial_keypoints_mm=seed, settings=SHARP)
    assert sec is not None
    assert not any(f.endswith("_stripe_gap") for f in sec.flags)
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(3.0, abs=0.05)
    old = analyse_section(
        cloud, initial_keypoints_mm=seed, settings=ToeSettings(blur_mm=0.01, steep_landing=False)
    )
    assert old is not None
    assert abs(bead_width_mm(old.keypoints_mm) - 3.0) > abs(bead_width_mm(sec.keypoints_mm) - 3.0)


def test_points_under_the_substrate_are_dropped() -> None:
    x, z = profile()
    z = z.copy()
    z[(x > 4.0) & (x < 4.2)] = -0.5  # a mismatch cluster under the part
    sec = analyse_section(to_cam(x, z), initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.03)


def test_a_flat_stripe_is_no_bead_and_an_unseen_zone_says_so() -> None:
    x = np.arange(-8.0, 8.0, 0.02)
    flat = analyse_section(
        to_cam(x, np.zeros_like(x)), initial_keypoints_mm=truth_keypoints(), settings=SHARP
    )
    assert flat is not None and "no_bead_in_profile" in flat.flags
    assert np.all(np.isnan(flat.keypoints_mm))
    outside = np.abs(x) > 3.5  # the bead zone has no stripe at all (black glue)
    unseen = analyse_section(
        to_cam(x[outside], np.zeros(int(outside.sum()))),
        initial_keypoints_mm=truth_keypoints(),
        settings=SHARP,
    )
    assert unseen is not None and "bead_zone_unseen" in unseen.flags


def test_too_few_or_degenerate_points_give_no_section() -> None:
    assert analyse_section(np.zeros((5, 3))) is None
    same = np.tile([[1.0, 2.0, 200.0]], (40, 1))
    assert safe_analyse_section(same) is None or np.all(np.isnan(safe_analyse_section(same).keypoints_mm))  # type: ignore[union-attr]
    assert safe_analyse_section(np.full((40, 3), np.nan)) is None


def steep_toe_cloud(
    straggler: bool = True, noise: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A slumped bead (width 3 mm, height 1 mm, steep toes at +-1.5 mm) whose stripe is missing from the
    substrate up to 45 % of the height: 0.12 mm of flank, a hole shorter than the old 0.25 mm gap. With
    ``straggler``, a second centre beside the last flank sample at almost the same height (a point from the
    other camera), as in rendered sections: the band then holds two points of equal height."""
    x = np.arange(-8.0, 8.0, 0.03)
    z = np.where(np.abs(x) < 1.5, 1.0 * (1 - np.abs(x / 1.5) ** 5), 0.0)
    hole = (np.abs(x) < 1.5) & (z < 0.45)
    xs, zs = x[~hole], z[~hole]
    if straggler:
        last = np.nonzero(np.abs(xs) < 1.5)[0][[0, -1]]
        xs = np.concatenate([xs, xs[last] + np.sign(xs[last]) * 0.025])
        zs = np.concatenate([zs, zs[last] + 0.002])
    zs = zs + np.random.default_rng(seed).normal(0.0, noise, zs.shape)
    return to_cam(xs, zs), truth_keypoints(width=3.0, height=1.0)


def test_a_short_hole_between_a_steep_flank_and_the_substrate_is_a_gap() -> None:
    cloud, seed = steep_toe_cloud()
    sec = analyse_section(cloud, initial_keypoints_mm=seed, settings=ToeSettings(blur_mm=0.05))
    assert sec is not None
    assert {"left_stripe_gap", "right_stripe_gap"} <= set(sec.flags)
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(3.0, abs=0.05)
    # with the old threshold (0.25 mm, 2.5 blurs) the hole was no gap: the two band points of equal height
    # (the old band reached 50 % of the height) gave a flank line that ran back into the bead, and the toe
    # was clamped to the last flank sample
    old = analyse_section(
        cloud,
        initial_keypoints_mm=seed,
        settings=ToeSettings(blur_mm=0.05, gap_min_mm=0.25, gap_min_blurs=2.5, band_high_fraction=0.5),
    )
    assert old is not None
    assert bead_width_mm(old.keypoints_mm) < 3.0 - 0.2


def test_steep_toes_with_short_holes_are_repeatable_under_fresh_noise() -> None:
    widths = []
    for k in range(6):
        cloud, seed = steep_toe_cloud(noise=0.01, seed=20 + k)
        sec = analyse_section(cloud, initial_keypoints_mm=seed, settings=ToeSettings(blur_mm=0.06))
        assert sec is not None
        widths.append(bead_width_mm(sec.keypoints_mm))
    assert float(np.std(widths, ddof=1)) < 0.01
    assert abs(float(np.mean(widths)) - 3.0) < 0.05


def test_a_reflection_under_the_bead_is_not_taken_for_the_substrate() -> None:
    x, z = profile()
    # glossy glue reflects the stripe onto the substrate; the reflection triangulates into the laser plane
    # under the bead's right flank, at about the substrate's height, over 0.1 mm
    ghost_x = np.arange(1.2, 1.3, 0.02)
    ghost_z = np.full_like(ghost_x, 0.005)
    cloud = to_cam(np.concatenate([x, ghost_x]), np.concatenate([z, ghost_z]))
    sec = analyse_section(cloud, initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.03)
    kept = analyse_section(
        cloud,
        initial_keypoints_mm=truth_keypoints(),
        settings=ToeSettings(blur_mm=0.01, ghost_drop_mm=0.0, foot_confirm_mm=0.0),
    )
    assert kept is not None
    assert bead_width_mm(kept.keypoints_mm) < 6.0 - 1.0  # the ghost became the right flank's foot


def test_ghost_points_need_higher_points_on_both_sides() -> None:
    s = np.array([0.0, 0.02, 0.04, 0.06, 0.08, 0.10])
    h = np.array([0.5, 0.5, 0.0, 0.5, 0.0, 0.0])  # a dip at 0.04; a steep toe at 0.08
    ghosts = ghost_points(s, h, reach_mm=0.05, drop_mm=0.1)
    assert ghosts.tolist() == [False, False, True, False, False, False]


def test_ghost_points_above_need_lower_points_on_both_sides() -> None:
    s = np.array([0.0, 0.02, 0.04, 0.06, 0.08, 0.10])
    h = np.array([0.0, 0.0, 0.5, 0.0, 0.5, 0.5])  # a spike at 0.04; a steep flank's top at 0.08
    ghosts = ghost_points(s, h, reach_mm=0.05, drop_mm=0.1, above=True)
    assert ghosts.tolist() == [False, False, True, False, False, False]


def test_a_reflection_over_the_flank_higher_than_the_crown_is_not_the_apex() -> None:
    """Glossy white glue threw groups of a few points far above its flank (a rendered 5.1 mm bead), the top
    group higher than the crown: the apex's running median took it and the height read 1.4 mm low."""
    x, z = profile(width=6.0, height=1.5)
    steps = [(-2.2, 0.9), (-2.0, 1.3), (-1.8, 1.75)]  # groups of 4 points 0.6-1.2 mm over the flank
    gx = np.concatenate([np.linspace(x0, x0 + 0.04, 4) for x0, _ in steps])
    gz = np.concatenate([np.full(4, h0) for _, h0 in steps])
    cloud = to_cam(np.concatenate([x, gx]), np.concatenate([z, gz]))
    sec = analyse_section(cloud, initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_height_mm(sec.keypoints_mm) == pytest.approx(1.5, abs=0.01)
    kept = analyse_section(
        cloud,
        initial_keypoints_mm=truth_keypoints(),
        settings=ToeSettings(blur_mm=0.01, ghost_above_reach_mm=0.0),
    )
    assert kept is not None
    assert abs(bead_height_mm(kept.keypoints_mm) - 1.5) > 0.1


def test_a_seed_zone_ending_on_a_long_shallow_flank_grows_to_its_toe() -> None:
    """O-Net reads an asymmetric bead (a long shallow left flank, a steep right one) as a symmetric one and
    puts D well inside; with 1 mm of substrate beyond the toe the flank's foot then tilted the substrate
    line and the toe landed on the flank."""
    x = np.arange(-8.0, 8.0, 0.02)
    z = np.where((x >= -7) & (x < 0), 1.5 * (1 - (x / 7) ** 2), 0.0)
    z = np.where((x >= 0) & (x < 3), 1.5 * (1 - (x / 3) ** 2), z)
    z = z + np.random.default_rng(1).normal(0.0, 0.01, z.shape)
    seed = to_cam(np.array([0.0, -3.5, 3.0, -3.5, 3.0]), np.array([1.5, 0, 0, 0, 0]))
    grown = analyse_section(to_cam(x, z), initial_keypoints_mm=seed, settings=SHARP)
    assert grown is not None
    assert bead_width_mm(grown.keypoints_mm) == pytest.approx(10.0, abs=0.06)
    assert bead_height_mm(grown.keypoints_mm) == pytest.approx(1.5, abs=0.01)
    fixed = analyse_section(
        to_cam(x, z), initial_keypoints_mm=seed, settings=ToeSettings(blur_mm=0.01, zone_growth_passes=0)
    )
    assert fixed is not None
    assert bead_width_mm(fixed.keypoints_mm) < 10.0 - 1.0


def test_a_short_hole_in_a_shallow_flank_is_no_gap() -> None:
    x, z = profile()
    # a sampling hole of 0.15 mm in the left flank, from 19 % down to 10 % of the height: not on the substrate
    keep = ~((x > -2.85) & (x < -2.7))
    sec = analyse_section(to_cam(x[keep], z[keep]), initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert "left_stripe_gap" not in sec.flags
    assert np.linalg.norm(sec.keypoints_mm[D] - truth_keypoints()[D]) < 0.05


def wavy_cap_cloud(seed: int, amplitude_mm: float = 0.02) -> np.ndarray:
    """A shallow parabolic cap (6 mm x 0.8 mm) whose stripe wanders like a speckled one: a sum of random
    waves of 0.2-0.5 mm period across the whole section, as rendered stripes show."""
    rng = np.random.default_rng(seed)
    x = np.arange(-8.0, 8.0, 0.03)
    z = np.where(np.abs(x) < 3.0, 0.8 * (1 - (x / 3.0) ** 2), 0.0)
    for _ in range(6):
        period = rng.uniform(0.2, 0.5)
        z = z + amplitude_mm / np.sqrt(3.0) * np.sin(2 * np.pi * x / period + rng.uniform(0, 2 * np.pi))
    return to_cam(x, z)


def test_toes_of_a_wavy_flank_are_steadier_with_a_line_than_with_a_free_quadratic() -> None:
    seed_kp = truth_keypoints(width=6.0, height=0.8)
    cfg = ToeSettings(blur_mm=0.08)
    always_quadratic = ToeSettings(blur_mm=0.08, curvature_sigmas=0.0)
    widths, widths_quadratic = [], []
    for k in range(12):
        cloud = wavy_cap_cloud(100 + k)
        sec = analyse_section(cloud, initial_keypoints_mm=seed_kp, settings=cfg)
        old = analyse_section(cloud, initial_keypoints_mm=seed_kp, settings=always_quadratic)
        assert sec is not None and old is not None
        widths.append(bead_width_mm(sec.keypoints_mm))
        widths_quadratic.append(bead_width_mm(old.keypoints_mm))
    # (both read the toes about 0.05 mm inside: the waves lift the noise floor that ends the flank band)
    assert abs(float(np.mean(widths)) - 6.0) < 0.15
    assert abs(float(np.mean(widths)) - 6.0) < abs(float(np.mean(widths_quadratic)) - 6.0)
    assert float(np.std(widths, ddof=1)) < 0.8 * float(np.std(widths_quadratic, ddof=1))


def test_glints_on_the_crown_do_not_raise_the_apex() -> None:
    x, z = profile(width=6.0, height=1.5)
    z = z.copy()
    # single points well above the crown, a different few in every frame (the previous rule, a 5-point
    # moving average's top refined by a local parabola, read 1.54 mm here)
    glints = np.array([-0.3, -0.2, -0.06, 0.04, 0.16, 0.3])
    z[np.searchsorted(x, glints)] += 0.2
    sec = analyse_section(to_cam(x, z), initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_height_mm(sec.keypoints_mm) == pytest.approx(1.5, abs=0.01)
    # the highest point (a running median of one, no clipping) takes a glint for the top
    naive = analyse_section(
        to_cam(x, z),
        initial_keypoints_mm=truth_keypoints(),
        settings=ToeSettings(blur_mm=0.01, apex_median_points=1, apex_top_fraction=0.0, apex_reach_mm=0.02),
    )
    assert naive is not None
    assert bead_height_mm(naive.keypoints_mm) > 1.6


def test_a_short_crown_ending_in_a_glint_keeps_its_top() -> None:
    # black glue: a few crown samples only, and the last one a glint 0.2 mm above the surface
    x, z = profile(width=6.0, height=1.5)
    crown = (np.abs(x) < 3.0) & ((x < -0.3) | (x > -0.1))
    sub = np.abs(x) >= 3.0
    keep = sub | ~crown
    xs, zs = x[keep], z[keep].copy()
    zs[np.nonzero(np.abs(xs) < 3.0)[0][-1]] += 0.2
    sec = analyse_section(to_cam(xs, zs), initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_height_mm(sec.keypoints_mm) == pytest.approx(1.5, abs=0.015)  # the previous rule: 1.537


def test_substrate_end_toe_does_not_follow_the_pairing_of_the_two_cameras_samples() -> None:
    # the substrate after a gap: one sample per pixel from each camera, paired closely or evenly spread
    toes = []
    for offset in (0.004, 0.015, 0.03):
        cols = 0.5 + 0.06 * np.arange(10)
        after = np.sort(np.concatenate([cols, cols + offset]))
        s = np.concatenate([[0.0], after])
        toes.append(substrate_end_toe(s, 0, steps=0.5))
    assert float(np.ptp(toes)) < 0.01
    assert toes[0] == pytest.approx(0.5 - 0.5 * 0.03, abs=0.005)


def test_a_reflection_wider_than_the_ghost_reach_is_no_foot() -> None:
    # a run of reflected points 0.1 mm long at the substrate's height in a hole of the right flank: too
    # long for ghost_points (its middle has no higher point within its reach), but the flank rises again
    # right after it, so it is not where the flank meets the substrate
    x, z = profile()
    hole = (x > 1.15) & (x < 1.35)
    ghost_x = np.arange(1.2, 1.31, 0.02)
    cloud = to_cam(
        np.concatenate([x[~hole], ghost_x]), np.concatenate([z[~hole], np.full_like(ghost_x, 0.005)])
    )
    sec = analyse_section(cloud, initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.03)
    unconfirmed = analyse_section(
        cloud, initial_keypoints_mm=truth_keypoints(), settings=ToeSettings(blur_mm=0.01, foot_confirm_mm=0.0)
    )
    assert unconfirmed is not None
    assert bead_width_mm(unconfirmed.keypoints_mm) < 6.0 - 1.0


def test_a_cluster_of_reflections_above_the_substrate_is_not_the_bead() -> None:
    # six points 2 mm up beside the bead (a reflection triangulated into the laser plane): higher than the
    # crown, and a short moving average's highest point, but only 0.1 mm wide
    x, z = profile(width=6.0, height=1.5)
    spike_x = np.linspace(-4.6, -4.5, 6)
    cloud = to_cam(np.concatenate([x, spike_x]), np.concatenate([z, np.full_like(spike_x, 2.0)]))
    sec = analyse_section(cloud, initial_keypoints_mm=truth_keypoints(), settings=SHARP)
    assert sec is not None and "degenerate_section" not in sec.flags
    assert bead_width_mm(sec.keypoints_mm) == pytest.approx(6.0, abs=0.03)
    assert bead_height_mm(sec.keypoints_mm) == pytest.approx(1.5, abs=0.01)
    # without the apex zone's running median (and without the rule that drops points high over the
    # profile on both sides, which takes this cluster too)
    short = analyse_section(
        cloud,
        initial_keypoints_mm=truth_keypoints(),
        settings=ToeSettings(blur_mm=0.01, apex_zone_mm=0.0, ghost_above_reach_mm=0.0),
    )
    assert (
        short is None
        or "degenerate_section" in short.flags
        or abs(bead_width_mm(short.keypoints_mm) - 6.0) > 1.0
    )

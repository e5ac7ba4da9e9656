"""Each image-formation effect does what it models (measured on one fixed section)."""

from __future__ import annotations

import numpy as np
import pytest

from simulators.optics import Effects, RenderedPair, default_rig, head_pose_at, render_pair_at
from simulators.world import Bead, LineSegment, Part, Seam, Substrate, World
from station.geometry import compose

BASE = (
    Effects()
    .without_noise()
    .model_copy(update={"blooming": False, "vignetting": False, "laser_peak_fullwell": 0.5})
)


def render(
    effects: Effects, *, glue: str = "white", translucent: bool = False, stand_off_mm: float = 200.0
) -> RenderedPair:
    bead = Bead(glue=glue, family="parabolic", width_mm=7.0, height_mm=2.0, translucent=translucent)
    part = Part(
        Substrate(albedo=0.4, texture_contrast=0.0), Seam((LineSegment((0.0, 0.0), (300.0, 0.0)),)), bead
    )
    rig = default_rig()
    cam2base = compose(head_pose_at(part, 150.0, stand_off_mm), rig.cam2head)
    return render_pair_at(World(parts=(part,)), cam2base, rig, 5, effects=effects, ambient_fullwell=0.05)


def stripe_column(p: RenderedPair, u: int) -> np.ndarray:
    return p.left[:, u].astype(float)


def width_px(col: np.ndarray, half_window: int = 12) -> float:
    """RMS width of the stripe's cross-profile above the background, around its peak."""
    k = int(np.argmax(col))
    col = col[max(k - half_window, 0) : k + half_window + 1]
    v = np.arange(len(col))
    w = np.clip(col - min(col[0], col[-1]), 0, None)
    c = (w * v).sum() / w.sum()
    return float(np.sqrt((w * (v - c) ** 2).sum() / w.sum()))


@pytest.fixture(scope="module")
def plain() -> RenderedPair:
    return render(BASE)


def test_glue_kinds_differ_in_brightness() -> None:
    peaks = {}
    for glue in ("white", "blue", "black"):
        p = render(BASE.model_copy(update={"specular_glints": False}), glue=glue)
        u, v = np.asarray(p.truth["keypoints_left_px"])[0]
        peaks[glue] = p.left[int(v) - 5 : int(v) + 6, round(u)].max()
    assert peaks["white"] > peaks["blue"] > peaks["black"]
    assert peaks["black"] < 30  # barely above the background


def test_speckle_adds_correlated_multiplicative_noise(plain: RenderedPair) -> None:
    speckled = render(BASE.model_copy(update={"speckle": True}))
    v = int(np.asarray(plain.truth["keypoints_left_px"])[3, 1])
    row_plain = plain.left[v - 4 : v + 5, 100:500].max(axis=0).astype(float)
    row_speckle = speckled.left[v - 4 : v + 5, 100:500].max(axis=0).astype(float)
    assert row_speckle.std() > 3 * row_plain.std() + 1.0
    # neighbouring pixels are correlated (grain of about 2 px)
    r = row_speckle - row_speckle.mean()
    assert float((r[:-1] * r[1:]).mean() / (r * r).mean()) > 0.3


def test_subsurface_scattering_broadens_the_stripe_on_translucent_glue(plain: RenderedPair) -> None:
    trans = render(BASE, translucent=True)
    u = round(np.asarray(plain.truth["keypoints_left_px"])[0, 0])
    assert width_px(stripe_column(trans, u)) > 1.2 * width_px(stripe_column(plain, u))


def test_defocus_widens_the_stripe_away_from_focus(plain: RenderedPair) -> None:
    near = render(BASE, stand_off_mm=188.0)
    u = 200  # on the substrate, left of the bead
    sharp = width_px(stripe_column(plain, u))
    blurred = width_px(stripe_column(near, u))
    no_defocus = width_px(
        stripe_column(render(BASE.model_copy(update={"defocus": False}), stand_off_mm=188.0), u)
    )
    assert blurred > sharp and blurred > no_defocus


def test_blooming_spreads_saturated_charge() -> None:
    hot = BASE.model_copy(update={"laser_peak_fullwell": 4.0})
    without = render(hot)
    with_bloom = render(hot.model_copy(update={"blooming": True}))
    assert (with_bloom.left == 255).sum() > (without.left == 255).sum()


def test_sensor_noise_and_texture_add_fine_grain(plain: RenderedPair) -> None:
    import cv2

    noisy = render(Effects().model_copy(update={"exposure_jitter": 0.0}))

    def grain(img: np.ndarray) -> float:
        patch = img[0:300, 0:300].astype(np.float32)
        return float((patch - cv2.GaussianBlur(patch, (0, 0), 3.0)).std())

    assert grain(noisy.left) > 2.0 * grain(plain.left) + 0.2


@pytest.mark.parametrize(("sigma_px", "width_tol"), [(1.0, 0.05), (5.0, 0.02), (10.0, 0.02), (14.0, 0.02)])
def test_splat_keeps_energy_centroid_and_width_of_every_spot(sigma_px: float, width_tol: float) -> None:
    """Wide spots go through a coarser grid; energy and centroid stay exact and the width within 2 % (narrow
    spots: within the bilinear splat's sub-pixel variance)."""
    from simulators.optics.imaging import SIGMA_LEVELS_PX, splat

    px = np.array([[300.37, 200.71]])
    img = splat((480, 640), px, np.array([1000.0]), np.array([sigma_px])).astype(np.float64)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    total = img.sum()
    cx, cy = (img * xx).sum() / total, (img * yy).sum() / total
    sx = np.sqrt((img * (xx - cx) ** 2).sum() / total)
    level = SIGMA_LEVELS_PX[np.argmin(np.abs(np.log(np.sqrt(sigma_px**2 - 1 / 6)) - np.log(SIGMA_LEVELS_PX)))]
    assert total == pytest.approx(1000.0, rel=1e-5)
    assert (cx, cy) == pytest.approx((300.37, 200.71), abs=1e-3)
    assert sx == pytest.approx(np.sqrt(level**2 + 1 / 6), rel=width_tol)

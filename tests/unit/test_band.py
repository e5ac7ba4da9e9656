"""The stripe band finder (station/measure/band.py) on synthetic stripe images."""

from __future__ import annotations

import numpy as np
import pytest

from station.measure.band import (
    BLOCK_PX,
    BandSettings,
    StripeBand,
    find_stripe_band,
    noise_floor,
    pixel_noise,
    stripe_can_stand_out,
)

H, W = 256, 320


def _background(seed: int = 0, level: float = 8.0, sigma: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(level, sigma, (H, W))


def _draw_stripe(
    img: np.ndarray, centre_rows: np.ndarray, peak: float = 180.0, sigma_px: float = 1.5
) -> None:
    """A Gaussian line profile across rows, centred at centre_rows[c] in column c (NaN: no stripe there)."""
    rows = np.arange(H)[:, None]
    c = np.asarray(centre_rows, dtype=float)[None, :]
    profile = peak * np.exp(-0.5 * ((rows - c) / sigma_px) ** 2)
    img += np.where(np.isnan(c), 0.0, np.nan_to_num(profile))


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_horizontal_stripe_gives_its_rows_and_the_full_width() -> None:
    img = _background()
    _draw_stripe(img, np.full(W, 120.0))
    band = find_stripe_band(_u8(img))
    assert band is not None
    assert 115 <= band.row0 <= 119 and 121 <= band.row1 <= 125
    assert band.col0 == 0 and band.col1 == W - 1


def test_a_bead_bump_and_a_tilt_widen_the_rows() -> None:
    img = _background(1)
    cols = np.arange(W, dtype=float)
    centre = 60.0 + 0.25 * cols  # tilt: 80 rows over the width
    bump = np.where(np.abs(cols - 160) < 30, -25.0 * np.cos((cols - 160) / 30 * np.pi / 2), 0.0)
    _draw_stripe(img, centre + bump)
    band = find_stripe_band(_u8(img))
    assert band is not None
    lo, hi = float(np.min(centre + bump)), float(np.max(centre + bump))
    assert lo - 5 <= band.row0 <= lo and hi <= band.row1 <= hi + 5


def test_a_broken_stripe_counts_every_piece_and_drops_the_gaps_columns() -> None:
    img = _background(2)
    centre = np.full(W, np.nan)
    centre[20:100] = 50.0  # three pieces at different rows, gaps between them
    centre[140:200] = 90.0
    centre[240:300] = 170.0
    _draw_stripe(img, centre)
    band = find_stripe_band(_u8(img))
    assert band is not None
    assert 45 <= band.row0 <= 49 and 171 <= band.row1 <= 175
    assert 16 <= band.col0 <= 20 and 299 <= band.col1 <= 303


def test_a_steep_stripe_in_one_column_group_is_found_by_its_length() -> None:
    img = _background(3)
    img[40:200, :] += 200.0 * np.exp(-0.5 * ((np.arange(W)[None, :] - 161.0) / 0.8) ** 2)
    band = find_stripe_band(_u8(img))
    assert band is not None
    assert 38 <= band.row0 <= 41 and 198 <= band.row1 <= 201
    assert 156 <= band.col0 <= 160 and 161 <= band.col1 <= 167


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((H, W), np.uint8),
        np.full((H, W), 255, np.uint8),
        _u8(_background(4, level=100.0, sigma=30.0)),  # pure noise
        np.full((H, W), 60, np.uint8),
    ],
    ids=["black", "saturated", "noise", "flat"],
)
def test_no_stripe_gives_none(image: np.ndarray) -> None:
    assert find_stripe_band(image) is None


def test_isolated_speckle_and_a_lone_glint_do_not_extend_the_band() -> None:
    img = _background(5)
    _draw_stripe(img, np.full(W, 128.0))
    rng = np.random.default_rng(6)
    for r, c in zip(rng.integers(0, 100, 40), rng.integers(0, W, 40), strict=True):
        img[r, c] = 255.0  # single hot pixels far above the stripe
    img[220:222, 50:52] = 255.0  # one 2 x 2 glint far below
    band = find_stripe_band(_u8(img))
    assert band is not None
    assert 123 <= band.row0 <= 126 and 130 <= band.row1 <= 133


def test_a_dim_stripe_below_the_contrast_floor_is_not_a_stripe() -> None:
    img = _background(7)
    _draw_stripe(img, np.full(W, 100.0), peak=12.0)
    assert find_stripe_band(_u8(img)) is None
    assert find_stripe_band(_u8(img), BandSettings(min_contrast_grey=6.0, sigma_k=2.0)) is not None


def test_noise_floor_is_the_background_median_and_robust_sigma() -> None:
    median, sigma = noise_floor(_u8(_background(8, level=40.0, sigma=3.0)), BandSettings())
    assert median == pytest.approx(40.0, abs=1.0)
    assert sigma == pytest.approx(3.0, rel=0.35)


def test_odd_width_and_bad_input() -> None:
    img = _background(9)[:, :317]
    img[100:104, :] += 150.0
    band = find_stripe_band(_u8(img))
    assert band is not None and band.col1 == 316
    with pytest.raises(ValueError):
        find_stripe_band(np.zeros((10, 10, 3), np.uint8))


def _blocks_agree_with_the_span(band: StripeBand) -> np.ndarray:
    blocks = band.blocks
    assert blocks is not None and blocks.shape[1] == 4
    assert blocks[:, 0].min() == band.col0 and blocks[:, 1].max() == band.col1
    assert blocks[:, 2].min() == band.row0 and blocks[:, 3].max() == band.row1
    assert np.all(blocks[:, 1] - blocks[:, 0] < BLOCK_PX) and np.all(blocks[1:, 0] > blocks[:-1, 1])
    assert np.all(blocks[:, 2] <= blocks[:, 3])
    return blocks


def test_blocks_follow_a_tilted_stripe_column_by_column() -> None:
    img = _background(10)
    centre = 60.0 + 0.25 * np.arange(W, dtype=float)
    _draw_stripe(img, centre)
    band = find_stripe_band(_u8(img))
    assert band is not None
    blocks = _blocks_agree_with_the_span(band)
    assert blocks.shape[0] == W // BLOCK_PX
    for c0, c1, r0, r1 in blocks:  # each block spans only its own piece of the line (4 rows + blur)
        assert centre[c0] - 5 <= r0 and r1 <= centre[c1] + 5
        assert r1 - r0 <= 12


def test_blocks_of_a_broken_stripe_skip_the_gaps() -> None:
    img = _background(11)
    centre = np.full(W, np.nan)
    centre[20:100] = 50.0
    centre[240:300] = 170.0
    _draw_stripe(img, centre)
    band = find_stripe_band(_u8(img))
    assert band is not None
    blocks = _blocks_agree_with_the_span(band)
    assert not np.any((blocks[:, 0] >= 112) & (blocks[:, 1] <= 224))  # nothing lit in the gap
    left, right = blocks[blocks[:, 0] < 112], blocks[blocks[:, 0] >= 224]
    assert np.all(np.abs(left[:, 2:] - 50) <= 5) and np.all(np.abs(right[:, 2:] - 170) <= 5)


def test_only_a_frame_whose_noise_floor_reaches_full_scale_cannot_hold_a_stripe() -> None:
    rng = np.random.default_rng(12)
    assert not stripe_can_stand_out(rng.integers(0, 256, (H, W), dtype=np.uint8))  # uniform noise
    assert not stripe_can_stand_out(np.full((H, W), 255, np.uint8))  # saturated
    assert not stripe_can_stand_out(np.clip(rng.normal(128, 40, (H, W)), 0, 255).astype(np.uint8))
    assert stripe_can_stand_out(np.zeros((H, W), np.uint8))  # black: a stripe could show
    dark_noise = np.clip(rng.normal(40, 15, (H, W)), 0, 255).astype(np.uint8)
    assert stripe_can_stand_out(dark_noise)  # 40 + 8 x 15 = 160: a bright stripe would stand out
    assert find_stripe_band(dark_noise) is None


def test_a_mottled_background_does_not_hide_a_stripe_that_crosses_it() -> None:
    """A smooth, unevenly lit background varies far more than its pixels do (rendered frame 0186 of set
    1050000: MAD 12 grey, pixel noise 1.2): the median + 8 robust sigmas lay over most of the stripe, the
    band held a piece of it, and P-Net never scanned the bead. The background's tail caps the threshold."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(13)
    texture = gaussian_filter(rng.normal(0.0, 1.0, (H, W)), 10.0)
    img = 37.0 + 16.0 * texture / texture.std() + rng.normal(0.0, 1.0, (H, W))
    _draw_stripe(img, np.full(W, 124.0), peak=100.0)  # between sampled rows, as on a 1024-row frame
    image = _u8(img)
    _, sigma = noise_floor(image, BandSettings())
    assert sigma > 12.0  # the mottling, not the pixels' noise
    uncapped = find_stripe_band(image, BandSettings(tail_pct=None))
    assert uncapped is None or uncapped.groups_used < 0.5 * W / 4
    band = find_stripe_band(image)
    assert band is not None
    assert band.col0 <= 4 and band.col1 >= W - 5 and band.groups_used >= 0.9 * W / 4
    assert 116 <= band.row0 <= 123 and 125 <= band.row1 <= 132


def test_pixel_noise_is_the_sigma_of_independent_noise_and_ignores_smooth_light() -> None:
    rng = np.random.default_rng(14)
    ramp = np.linspace(20.0, 120.0, W)[None, :] + np.linspace(0.0, 60.0, H)[:, None]
    noise = pixel_noise(_u8(ramp + rng.normal(0.0, 3.0, (H, W))), BandSettings())
    assert noise is not None and noise == pytest.approx(3.0, rel=0.15)
    assert pixel_noise(np.zeros((H, 1), np.uint8), BandSettings()) is None

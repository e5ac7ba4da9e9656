"""Where the stripe leaves its line (stripe_bumps.py): the bump rescue's candidate places."""

from __future__ import annotations

import numpy as np

from station.measure.band import find_stripe_band
from station.measure.stripe_bumps import BUMP_SQUARE_SHARES, MIN_SQUARE_PX, Bump, bump_squares, stripe_bumps

H, W = 240, 640


def _frame(centre_rows: np.ndarray, peak: float = 160.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.arange(H)[:, None]
    img = rng.normal(12.0, 2.0, (H, W)) + peak * np.exp(-0.5 * ((rows - centre_rows[None, :]) / 1.5) ** 2)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_a_small_bump_on_a_straight_stripe_is_found_at_its_middle() -> None:
    cols = np.arange(W, dtype=float)
    centre = 100.0 + 0.05 * cols  # a slight tilt
    bead = np.abs(cols - 300.0) < 12.0  # 24 px wide, 4 px high
    centre = centre - np.where(bead, 4.0 * (1.0 - ((cols - 300.0) / 12.0) ** 2), 0.0)
    image = _frame(centre)
    band = find_stripe_band(image)
    assert band is not None
    bumps = stripe_bumps(image, band)
    assert len(bumps) == 1
    (bump,) = bumps
    assert abs(bump.x_px - 300.0) <= 2.0
    assert 8 <= bump.length_px <= 30
    line = 100.0 + 0.05 * 300.0
    assert line - 4.0 < bump.y_px < line  # half-way towards its top


def test_a_straight_stripe_and_a_steep_one_have_no_bumps() -> None:
    cols = np.arange(W, dtype=float)
    image = _frame(100.0 + 0.05 * cols, seed=1)
    band = find_stripe_band(image)
    assert band is not None and stripe_bumps(image, band) == []
    steep = np.ascontiguousarray(image.T)  # 640 rows, 240 columns: a stripe along the rows
    band = find_stripe_band(steep)
    assert band is not None and band.height_px > band.width_px
    assert stripe_bumps(steep, band) == []


def test_a_dark_stretch_of_the_stripe_is_a_bump_too() -> None:
    """A black bead's flanks and top barely light: the stripe breaks where it lies."""
    cols = np.arange(W, dtype=float)
    image = _frame(100.0 + 0.0 * cols, seed=2)
    image[:, 400:430] = np.clip(image[:, 400:430].astype(int) // 12, 0, 255).astype(np.uint8)
    band = find_stripe_band(image)
    assert band is not None
    bumps = stripe_bumps(image, band)
    assert len(bumps) == 1 and abs(bumps[0].x_px - 414.5) <= 3.0 and 26 <= bumps[0].length_px <= 40


def test_bump_squares_are_two_matlab_squares_per_bump() -> None:
    squares = bump_squares([Bump(100.0, 50.0, 20), Bump(300.0, 60.0, 5)])
    assert squares.shape == (4, 5) and np.all(squares[:, 4] == 1.0)
    sides = squares[:, 2] - squares[:, 0] + 1.0  # inclusive 1-based bounds: the side in pixels
    shares = BUMP_SQUARE_SHARES
    np.testing.assert_allclose(sides, [shares[0] * 20, shares[1] * 20, MIN_SQUARE_PX, MIN_SQUARE_PX])
    centre = 0.5 * (squares[:, 0] + squares[:, 2]) - 1.0  # 0-based
    assert np.all(np.abs(centre - [100.0, 100.0, 300.0, 300.0]) <= 0.5)
    assert bump_squares([]).shape == (0, 5)


def test_runs_a_widened_bump_reaches_give_no_second_bump() -> None:
    """A long, uneven bump (several runs over 1.5 px joined by columns over 0.6 px) is one bump."""
    cols = np.arange(W, dtype=float)
    centre = np.full(W, 100.0)
    for c in (200.0, 230.0, 260.0):  # three 2.5 px humps on a 1 px plateau
        centre -= np.where(np.abs(cols - c) < 6.0, 1.5, 0.0)
    centre -= np.where(np.abs(cols - 230.0) < 40.0, 1.0, 0.0)
    image = _frame(centre, seed=3)
    band = find_stripe_band(image)
    assert band is not None
    bumps = stripe_bumps(image, band)
    assert len(bumps) == 1 and abs(bumps[0].x_px - 230.0) <= 4.0 and bumps[0].length_px >= 60

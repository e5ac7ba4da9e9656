"""The full-stripe baseline (Mao et al. style): column centroids over the whole image, the same section."""

from __future__ import annotations

import numpy as np
import pytest

from station.bench.synthetic import render_synthetic
from station.errors import InputError
from station.measure.baselines.full_stripe import column_centroids, measure_full_stripe


def test_column_centroids_follow_a_horizontal_stripe() -> None:
    yy = np.arange(200, dtype=float)[:, None]
    img = np.clip(10 + 180 * np.exp(-0.5 * (yy - 87.3) ** 2 / 1.5**2) + np.zeros((1, 300)), 0, 255).astype(
        np.uint8
    )
    curve = column_centroids(img)
    assert len(curve) == 300
    assert np.allclose(curve.points_px[:, 1], 87.3, atol=0.05)
    assert len(column_centroids(np.zeros((50, 50), np.uint8))) == 0


def test_full_stripe_measures_the_synthetic_bead() -> None:
    pair = render_synthetic(41, width_mm=7.0, height_mm=2.0)
    res = measure_full_stripe(pair.left, pair.right, pair.stereo)
    assert res.detected, res.flags
    assert res.method == "full-stripe"
    assert abs(res.width_mm - pair.truth["width_mm"]) < 0.3
    assert abs(res.height_mm - pair.truth["height_mm"]) < 0.05
    assert {"stripe", "match", "section", "total"} <= set(res.timing_ms)


def test_full_stripe_without_a_bead_says_so() -> None:
    flat = render_synthetic(42, bead_present=False)
    res = measure_full_stripe(flat.left, flat.right, flat.stereo)
    assert not res.detected and res.flags


def test_full_stripe_checks_the_image_size() -> None:
    pair = render_synthetic(43, half_length_mm=3.0)
    with pytest.raises(InputError, match="stereo calibration"):
        measure_full_stripe(pair.left[:100], pair.right, pair.stereo)

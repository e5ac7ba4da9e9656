"""toes.py's closed-form fits and median against NumPy's own (the section calls them a dozen times)."""

from __future__ import annotations

import numpy as np
import pytest

from station.measure.stripe import median_f64
from station.measure.toes import _inverse_00, _polyfit, _running_median, fit_plane, ghost_points


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("n", [1, 2, 3, 7, 200])
def test_polyfit_equals_numpy(degree: int, n: int) -> None:
    rng = np.random.default_rng(degree * 100 + n)
    x = np.sort(rng.uniform(-8.0, 8.0, n)) + 200.0  # far from 0, as section coordinates can be
    y = 0.3 * (x - 200.0) ** 2 - 1.2 * x + rng.normal(0.0, 0.01, n)
    got = _polyfit(x, y, degree)
    deg = min(degree, max(n - 1, 0))
    want = np.polyfit(x, y, deg) if n > deg else np.array([np.mean(y)])
    assert len(got) == len(want)
    np.testing.assert_allclose(np.polyval(got, x), np.polyval(want, x), atol=1e-9)


def test_polyfit_of_a_vertical_line_behaves_like_numpy() -> None:
    x, y = np.full(5, 2.0), np.arange(5.0)
    with pytest.warns(np.exceptions.RankWarning):
        want = np.polyfit(x, y, 1)
    with pytest.warns(np.exceptions.RankWarning):
        got = _polyfit(x, y, 1)
    np.testing.assert_allclose(got, want)


@pytest.mark.parametrize("n", [1, 2, 5, 6, 101])
def test_median_equals_numpy(n: int) -> None:
    a = np.random.default_rng(n).normal(size=n)
    assert median_f64(a) == float(np.median(a))


def _running_median_plain(values: np.ndarray, k: int) -> np.ndarray:
    """The running median as np.median over sliding windows, the ends taking the first and last window's."""
    k = max(1, min(k, len(values)))
    k -= 1 - k % 2
    if k <= 1:
        return values.astype(np.float64)
    half = k // 2
    mid = np.median(np.lib.stride_tricks.sliding_window_view(values, k), axis=1)
    return np.concatenate([np.full(half, mid[0]), mid, np.full(half, mid[-1])])


@pytest.mark.parametrize("k", [1, 2, 3, 5, 7, 8, 41])
@pytest.mark.parametrize("n", [1, 4, 7, 60])
def test_running_median_equals_numpy(n: int, k: int) -> None:
    rng = np.random.default_rng(10 * n + k)
    values = np.round(rng.normal(size=n), 1)  # ties too
    assert np.array_equal(_running_median(values, k), _running_median_plain(values, k))
    if n >= 7:
        values[n // 2] = np.nan  # the windows over a NaN are NaN, as np.median makes them
        assert np.array_equal(_running_median(values, k), _running_median_plain(values, k), equal_nan=True)


def _ghost_points_plain(s: np.ndarray, h: np.ndarray, reach_mm: float, drop_mm: float) -> np.ndarray:
    n = len(s)
    out = np.zeros(n, dtype=bool)
    for i in range(n):
        left = h[(s >= s[i] - reach_mm) & (np.arange(n) < i)]
        right = h[(s <= s[i] + reach_mm) & (np.arange(n) > i)]
        out[i] = (
            len(left) > 0 and len(right) > 0 and left.max() > h[i] + drop_mm and right.max() > h[i] + drop_mm
        )
    return out


@pytest.mark.parametrize("seed", range(6))
def test_ghost_points_equal_a_point_by_point_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 80))
    s = np.sort(np.round(rng.uniform(0.0, 3.0, n), 1 + seed % 2))  # repeated s when rounded coarsely
    h = rng.normal(size=n)
    reach, drop = float(rng.uniform(0.05, 0.6)), float(rng.uniform(0.0, 1.0))
    got = ghost_points(s, h, reach_mm=reach, drop_mm=drop)
    assert np.array_equal(got, _ghost_points_plain(s, h, reach, drop))


def test_ghost_points_finds_a_reflection_under_the_profile() -> None:
    s = np.linspace(0.0, 1.0, 21)
    h = np.ones(21)
    h[10] = 0.0
    got = ghost_points(s, h, reach_mm=0.1, drop_mm=0.5)
    assert got[10] and np.count_nonzero(got) == 1


def test_inverse_00_equals_pinv() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        h = rng.uniform(0.0, 1.0, 30)
        design = np.column_stack([h**2, h, np.ones(30)])
        m = design.T @ design
        assert _inverse_00(m) == pytest.approx(float(np.linalg.pinv(m)[0, 0]), rel=1e-9)
    singular = np.ones((3, 3))
    assert _inverse_00(singular) == float(np.linalg.pinv(singular)[0, 0])


def test_fit_plane_equals_the_plain_refit() -> None:
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-5, 5, 300), rng.uniform(-1, 1, 300), rng.normal(0.0, 0.01, 300)])
    pts[:20, 2] += 0.5  # outliers
    inl = np.ones(len(pts), dtype=bool)
    for _ in range(3):
        origin = pts[inl].mean(axis=0)
        normal = np.linalg.svd(pts[inl] - origin, full_matrices=False)[2][2]
        new = np.abs((pts - origin) @ normal) <= 0.05
        if np.array_equal(new, inl):
            break
        inl = new
    got_origin, got_normal, got_inl = fit_plane(pts, 0.05)
    assert np.array_equal(got_origin, origin) and np.array_equal(got_normal, normal)
    assert np.array_equal(got_inl, inl) and not got_inl[:20].any()


def _steep_drop_onto_a_tail() -> tuple[np.ndarray, np.ndarray]:
    """One side from the apex outwards, sampled every 0.06 mm: the bead 2.4 mm high up to s = 0.54, the
    drop to the substrate between two samples, then a low tail along it (0.2 mm at s = 0.6 falling to 0 at
    s = 1.27) and the substrate."""
    s = np.arange(0.0, 3.0, 0.06)
    h = np.where(s < 0.57, 2.4, np.maximum(0.2 - 0.3 * (s - 0.6), 0.0))
    return s, h


def test_a_steep_drop_onto_a_low_tail_lands_at_its_toe_and_a_sampled_flank_is_fitted() -> None:
    from station.measure.toes import _flank_toe

    kw = dict(low=0.06, high=0.96, floor=0.02, blur_mm=0.08, exclusion_blurs=1.5, landing=True)
    s, h = _steep_drop_onto_a_tail()
    # without the rule the line through the tail lands at its foot, 0.6 mm out
    assert _flank_toe(s, h, **kw) == pytest.approx(1.2, abs=0.07)  # type: ignore[arg-type]
    assert _flank_toe(s, h, drop_fraction=0.3, **kw) == pytest.approx(0.6)  # type: ignore[arg-type]
    # a flank with samples across the band is fitted and extrapolated as before, whatever the setting
    s2 = np.arange(0.0, 3.0, 0.02)
    h2 = np.maximum(2.4 * (1.0 - s2), 0.0)
    for frac in (0.0, 0.3):
        assert _flank_toe(s2, h2, drop_fraction=frac, **kw) == pytest.approx(1.0, abs=0.02)  # type: ignore[arg-type]

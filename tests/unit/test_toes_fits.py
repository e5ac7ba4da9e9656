"""toes.py's closed-form fits and median against NumPy's own (the section calls them a dozen times)."""

from __future__ import annotations

import numpy as np
import pytest

from station.measure.toes import _median, _polyfit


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
    assert _median(a) == float(np.median(a))

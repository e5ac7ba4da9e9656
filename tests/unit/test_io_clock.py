"""Board clock estimate from synthetic round trips with known offset, drift and asymmetric delays."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.io_board.clock import BoardClock
from station.errors import CommError


def _feed(clock: BoardClock, offset_s: float, drift_ppm: float, span_s: float, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for t_host in np.linspace(100.0, 100.0 + span_s, n):
        out_s = 50e-6 + rng.exponential(200e-6)  # request travel, with occasional long delays
        back_s = 50e-6 + rng.exponential(200e-6)
        t_read = t_host + out_s
        t_board_s = (t_read - offset_s) * (1 + drift_ppm * 1e-6)
        clock.add(t_host, t_read + back_s, round(t_board_s * 1e6))


def _true_host(offset_s: float, drift_ppm: float, t_board_us: int) -> float:
    return t_board_us * 1e-6 / (1 + drift_ppm * 1e-6) + offset_s


def test_offset_without_drift_within_the_round_trip_bound() -> None:
    clock = BoardClock()
    _feed(clock, offset_s=-1234.5, drift_ppm=0.0, span_s=2.0, n=40, seed=1)
    t_board_us = round((101.0 + 1234.5) * 1e6)
    error_s = clock.to_host_s(t_board_us) - _true_host(-1234.5, 0.0, t_board_us)
    assert abs(error_s) < 200e-6
    assert clock.uncertainty_s < 300e-6


def test_drift_is_estimated_over_a_long_window() -> None:
    clock = BoardClock()
    _feed(clock, offset_s=10.0, drift_ppm=80.0, span_s=60.0, n=120, seed=2)
    assert clock.drift_ppm == pytest.approx(-80.0, abs=10.0)  # host gains on a fast board clock
    t_board_us = round((155.0 - 10.0) * 1.00008 * 1e6)
    assert abs(clock.to_host_s(t_board_us) - _true_host(10.0, 80.0, t_board_us)) < 300e-6


def test_reset_and_empty_clock() -> None:
    clock = BoardClock()
    with pytest.raises(CommError):
        clock.to_host_s(0)
    clock.add(1.0, 1.001, 500_000)
    assert clock.sample_count == 1
    assert clock.to_host_s(500_000) == pytest.approx(1.0005)
    clock.reset()
    assert clock.sample_count == 0

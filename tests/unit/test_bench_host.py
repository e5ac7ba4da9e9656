"""The host-speed reference beside the benches: a positive, repeatable-order timing of a fixed workload."""

from __future__ import annotations

import cv2
import pytest

from station.bench.host import host_speed, reference_ms


def test_reference_is_a_positive_timing_and_leaves_opencv_threads_as_they_were() -> None:
    before = cv2.getNumThreads()
    value = reference_ms(repeats=3)
    assert value > 0.0
    assert cv2.getNumThreads() == before


def test_host_speed_reports_the_median_and_the_range() -> None:
    doc = host_speed([3.0, 1.0, 2.0, 10.0])
    assert doc["reference_ms"] == pytest.approx(2.5)
    assert doc["reference_ms_range"] == [1.0, 10.0]

"""Shared test helpers: a plausible stereo rig and files written into tmp_path."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

from station.geometry import PinholeCamera, StereoRig, make_transform

# CI runs the property tests on a fixed, reproducible set of examples (a red CI must mean a change broke
# something, not that a new random example turned up); HYPOTHESIS_PROFILE=explore draws new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def converging_rig(
    focal_px: float = 3200.0,
    baseline_mm: float = 120.0,
    convergence_deg: float = 30.0,
    dist: tuple[float, ...] = (-0.08, 0.12, 0.0005, -0.0003, -0.02),
) -> StereoRig:
    """Two cameras on a baseline along x, both toed in towards a point 200 mm ahead of the left camera."""
    k = np.array([[focal_px, 0.0, 640.0], [0.0, focal_px * 1.001, 512.0], [0.0, 0.0, 1.0]])
    left = PinholeCamera(k, np.array(dist), (1280, 1024))
    right = PinholeCamera(
        k * [[1.0, 1, 1.002], [1, 1.0, 0.998], [1, 1, 1]], np.array(dist) * 0.9, (1280, 1024)
    )
    angle = np.radians(convergence_deg)
    # right camera centre at +x baseline in the left frame, rotated about y towards the left optical axis
    r_cam_r2cam = make_transform(np.array([0.0, -angle, 0.0]), [baseline_mm, 0.0, 0.0])
    cam2cam_r = np.asarray(np.linalg.inv(r_cam_r2cam), dtype=np.float64)
    return StereoRig(left, right, cam2cam_r[:3, :3], cam2cam_r[:3, 3])


@pytest.fixture
def rig() -> StereoRig:
    return converging_rig()

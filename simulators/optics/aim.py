"""Aiming the rig: the robot pose that puts the laser across a seam section (what a recipe waypoint is)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from simulators.optics.dataset import head_pose_at
from simulators.optics.rig import Rig, default_rig
from simulators.world import Part
from station.geometry import FloatArray, compose, invert


def aim_cam2base(
    part: Part,
    s_mm: float,
    rig: Rig | None = None,
    *,
    stand_off_mm: float | None = None,
    jitter: ArrayLike | None = None,
) -> FloatArray:
    """Left-camera pose in the base frame that aims the laser plane across the seam at arclength ``s_mm``
    (perpendicular to the seam, along the surface normal, at the rig's stand-off)."""
    r = rig or default_rig()
    stand_off = r.spec.geometry.stand_off_mm if stand_off_mm is None else stand_off_mm
    j = None if jitter is None else np.asarray(jitter, dtype=np.float64)
    return compose(part.part2base, head_pose_at(part, s_mm, stand_off, j), r.cam2head)


def aim_tcp2base(
    part: Part,
    s_mm: float,
    rig: Rig | None = None,
    *,
    stand_off_mm: float | None = None,
    jitter: ArrayLike | None = None,
) -> FloatArray:
    """The flange (zero TCP) pose for the same aim: ``tcp2base = cam2base . cam2tcp^-1``."""
    r = rig or default_rig()
    return compose(aim_cam2base(part, s_mm, r, stand_off_mm=stand_off_mm, jitter=jitter), invert(r.cam2tcp))

"""Unit conversion at the driver's boundary: RTDE speaks metres, the station millimetres.

This is the only place in the UR driver where metres appear; everything above it is mm, rad and s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from station.geometry import matrix_to_pose, pose_to_matrix

FloatArray = NDArray[np.float64]
MM_PER_M = 1000.0


def pose_m_to_tcp2base(pose_m: Sequence[float]) -> FloatArray:
    """RTDE pose ``[x, y, z, rx, ry, rz]`` (m, rotation vector) -> ``tcp2base`` 4 x 4 (mm)."""
    p = np.asarray(pose_m, dtype=np.float64).reshape(6).copy()
    p[:3] *= MM_PER_M
    return pose_to_matrix(p)


def tcp2base_to_pose_m(tcp2base: FloatArray) -> list[float]:
    """``tcp2base`` 4 x 4 (mm) -> RTDE pose (m, rotation vector)."""
    p = matrix_to_pose(tcp2base)
    p[:3] /= MM_PER_M
    return [float(v) for v in p]


def mm_to_m(value_mm: float) -> float:
    return float(value_mm) / MM_PER_M


def m_to_mm(value_m: float) -> float:
    return float(value_m) * MM_PER_M

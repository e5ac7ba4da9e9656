"""Bead cross-section metrics from the five key points and the stripe profile (DESIGN.md 5).

Key points are ordered A (apex), B, C (ends of the stripe on the bead, left and right), D, E (ends of the
stripe on the substrate, left and right). Points may be in any metric frame (mm); the metrics are
frame-independent. Where the stripe runs continuously from substrate onto bead, B = D and C = E.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from station.geometry import FloatArray

KEYPOINT_NAMES = ("A", "B", "C", "D", "E")
A, B, C, D, E = range(5)


def _keypoints(keypoints_mm: ArrayLike) -> FloatArray:
    kp = np.asarray(keypoints_mm, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[0] != 5 or kp.shape[1] not in (2, 3):
        raise ValueError(f"key points must be 5 x 3 (or 5 x 2) in order A..E, got shape {kp.shape}")
    if kp.shape[1] == 2:
        kp = np.column_stack([kp, np.zeros(5)])
    return kp


def toe_midpoints(keypoints_mm: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """M_bd and M_ce: the midpoints of B-D (left toe) and C-E (right toe)."""
    kp = _keypoints(keypoints_mm)
    return 0.5 * (kp[B] + kp[D]), 0.5 * (kp[C] + kp[E])


def bead_width_mm(keypoints_mm: ArrayLike) -> float:
    """Width = |M_bd - M_ce|."""
    m_bd, m_ce = toe_midpoints(keypoints_mm)
    return float(np.linalg.norm(m_ce - m_bd))


def bead_height_mm(keypoints_mm: ArrayLike) -> float:
    """Height = distance from A to the line through D and E (the base line on the substrate)."""
    kp = _keypoints(keypoints_mm)
    b0, b1, b2 = (kp[E] - kp[D]).tolist()
    length = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if length == 0.0:
        raise ValueError("D and E coincide: the base line of the bead is undefined")
    a0, a1, a2 = (kp[A] - kp[D]).tolist()
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0  # (A - D) x (E - D)
    return math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) / length


def bead_centre_mm(keypoints_mm: ArrayLike) -> FloatArray:
    """Bead centre on the base: the midpoint between the two toe midpoints."""
    m_bd, m_ce = toe_midpoints(keypoints_mm)
    out: FloatArray = 0.5 * (m_bd + m_ce)
    return out


def section_axes(keypoints_mm: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Origin D, unit u along D->E and unit v perpendicular to it towards A, in the section plane."""
    kp = _keypoints(keypoints_mm)
    u = kp[E] - kp[D]
    u /= np.linalg.norm(u)
    a = kp[A] - kp[D]
    v = a - np.dot(a, u) * u
    norm_v = float(np.linalg.norm(v))
    if norm_v == 0.0:
        raise ValueError("A lies on the base line D-E: the bead has no height")
    return kp[D], u, v / norm_v


def cross_section_area_mm2(keypoints_mm: ArrayLike, profile_mm: ArrayLike) -> float:
    """Signed area between the stripe profile and the base line D-E.

    ``profile_mm`` is the stripe polyline (N x 3, or N x 2 in the section plane) in the order it runs along
    the stripe. The part between the profile points nearest D and E is closed by the chord D-E and its area
    is computed with the shoelace formula in section-plane coordinates; material above the base line counts
    positive, a dip below it negative. Works for overhanging (non-monotonic) profiles.
    """
    kp = _keypoints(keypoints_mm)
    prof = np.asarray(profile_mm, dtype=np.float64)
    if prof.ndim != 2 or prof.shape[1] not in (2, 3) or len(prof) < 2:
        raise ValueError(f"profile must be N x 3 (or N x 2) with N >= 2, got shape {prof.shape}")
    if prof.shape[1] == 2:
        prof = np.column_stack([prof, np.zeros(len(prof))])
    origin, u, v = section_axes(kp)
    to_d, to_e = prof - kp[D], prof - kp[E]
    i_d = int(np.argmin(np.einsum("ij,ij->i", to_d, to_d)))  # nearest by squared distance: the same point
    i_e = int(np.argmin(np.einsum("ij,ij->i", to_e, to_e)))
    inner = prof[i_d + 1 : i_e] if i_d <= i_e else prof[i_e + 1 : i_d][::-1]
    poly = np.vstack([kp[D], inner, kp[E]]) - origin
    x, y = poly @ u, poly @ v
    # Shoelace over the closed polygon D -> profile -> E -> D; traversal D->E above the line is clockwise
    # in (u, v), hence the minus sign.
    twice = float(x[:-1] @ y[1:] - x[1:] @ y[:-1]) + float(x[-1] * y[0] - x[0] * y[-1])
    return -0.5 * twice


@dataclass(frozen=True)
class BeadMetrics:
    width_mm: float
    height_mm: float
    area_mm2: float | None
    centre_mm: FloatArray

    def as_dict(self) -> dict[str, object]:
        return {
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
            "area_mm2": self.area_mm2,
            "centre_mm": self.centre_mm.tolist(),
        }


def bead_metrics(keypoints_mm: ArrayLike, profile_mm: ArrayLike | None = None) -> BeadMetrics:
    kp = _keypoints(keypoints_mm)
    area = None if profile_mm is None else cross_section_area_mm2(kp, profile_mm)
    return BeadMetrics(bead_width_mm(kp), bead_height_mm(kp), area, bead_centre_mm(kp))

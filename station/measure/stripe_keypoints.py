"""The cascade's key points taken from the stripe of one image: toes and apex where the image shows them.

Why: O-Net sees a bead box squeezed into 48 x 48 pixels (one input pixel is 3-6 image pixels for a 150-300
px bead), and L-Net a patch around each point. Neither sees a flat crown or a long shallow flank whole, so
their points wander along the stripe (p95 6-12 px on fresh sets) while lying on it within a pixel. The
stripe itself pins them: its sub-pixel centres (``extract_centres``, Steger) run along the substrate line,
up the flanks and over the crown, and toes.py's section analysis finds the toes (flank fits, gaps) and the
apex (the farthest point from the chord D-E, fitted) from them to a fraction of a pixel.

The image is read as a section in the image plane: s along the network's toe line D-E, h across it towards
its apex, both in pixels scaled by ``MM_PER_PX`` so toes.py's rules (gap lengths, ghost drops, reaches)
read as they do along the stripe in the laser plane. The toes need no calibration: the substrate's stripe
is a straight line in the image, the toes are where the stripe leaves it, and projection keeps both. The
apex is the image's farthest point from D-E, which projection does not keep: along a flat crown the true
apex is a matter of microns of height, the laser plane's perspective moves the image's farthest point by
up to 17 px on the renderer's noise-free profiles, and the apex's p95 stays at 4.2-6.7 px on the
evaluation sets (docs/mtcnn-training.md).

Not MTCNN as published (the networks' points stay on the detection as ``network_keypoints_px``). A box
where the stripe shows no section keeps the networks' points.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from station.geometry import FloatArray
from station.measure.bead import A, D, E
from station.measure.stripe import extract_centres, stripe_axis, stripe_roi
from station.measure.toes import ToeSettings, safe_analyse_section

# the scale that makes an image pixel read as the laser-plane length it covers at this rig's working
# distance (0.057 mm at 206 mm): toes.py's mm thresholds then mean what they mean in the pipeline
MM_PER_PX = 0.057
DEPTH_MM = 200.0  # the image plane's section is placed this far in front of a virtual camera at the origin
# flags of a section the stripe does not carry; the networks' points are kept
UNRELIABLE = frozenset({"degenerate_section", "left_toe_not_found", "right_toe_not_found"})


@dataclass(frozen=True)
class StripeKeypointSettings:
    """How the stripe around a detection is read: the ROI (the box widened along the stripe, for the
    substrate line, and across it), the guard against another feature, toes.py's rules (fewest points too)."""

    along: float = 0.3  # share of the box's length along the stripe, each side ...
    min_along_px: float = 40.0  # ... and at least this many pixels
    across: float = 0.15  # share of the box's size across the stripe, each side
    # the stripe's points may move each network point by at most this share of the networks' D-E length
    # (and ``min_shift_px``): a section found beyond that is another feature of the stripe, not this bead
    max_shift_share: float = 0.35
    min_shift_px: float = 8.0
    # a reading is incomplete (``StripeReading.complete``) with a point this near the ROI's edge (the
    # section may go on beyond it) or without the crown (``apex_unseen``): better seeds may read it whole
    edge_px: float = 2.0
    # the ROI of a second reading where the first is not whole (``wider``): a box short of a tall black
    # bead's crown (16 px of a 41 px bead) or of a long flank
    wider_along: float = 0.6
    wider_across: float = 2.0
    toes: ToeSettings = field(default_factory=ToeSettings)

    def wider(self) -> StripeKeypointSettings:
        """These settings with the wider ROI."""
        return replace(self, along=self.wider_along, across=self.wider_across)


@dataclass(frozen=True)
class StripeReading:
    """The key points A..E (5 x 2, 0-based px) the stripe around a detection shows, and whether the section
    lay whole inside the ROI with its crown seen."""

    points_px: FloatArray
    complete: bool


class _Frame:
    """Image pixels <-> the section plane toes.py reads (s along D-E, h towards the apex, scaled)."""

    def __init__(self, points_px: FloatArray) -> None:
        self.origin = points_px[D]
        u = points_px[E] - points_px[D]
        self.u = u / np.linalg.norm(u)
        v = np.array([-self.u[1], self.u[0]])
        self.v = v if float((points_px[A] - 0.5 * (points_px[D] + points_px[E])) @ v) >= 0.0 else -v

    def to_section(self, px: FloatArray) -> FloatArray:
        d = np.asarray(px, dtype=np.float64) - self.origin
        s, h = d @ self.u, d @ self.v
        # h towards the virtual camera at the origin: toes.py's "up" (axis_r) is towards the cameras
        return np.column_stack([s * MM_PER_PX, np.zeros_like(s), DEPTH_MM - h * MM_PER_PX])

    def to_image(self, mm: FloatArray) -> FloatArray:
        s, h = mm[:, 0] / MM_PER_PX, (DEPTH_MM - mm[:, 2]) / MM_PER_PX
        return self.origin + np.outer(s, self.u) + np.outer(h, self.v)


def keypoints_from_stripe(
    grey: np.ndarray,
    box_px: tuple[float, float, float, float],
    points_px: FloatArray,
    settings: StripeKeypointSettings | None = None,
) -> FloatArray | None:
    """Key points A..E (5 x 2, 0-based px) from the stripe around a detection; None: the stripe shows none.

    ``points_px`` (the networks' A..E) orient the section and seed the bead zone; ``box_px`` (0-based,
    inclusive) places the ROI.
    """
    reading = read_stripe(grey, box_px, points_px, settings)
    return None if reading is None else reading.points_px


def read_stripe(
    grey: np.ndarray,
    box_px: tuple[float, float, float, float],
    points_px: FloatArray,
    settings: StripeKeypointSettings | None = None,
) -> StripeReading | None:
    """As :func:`keypoints_from_stripe`, with whether the reading is complete."""
    cfg = settings or StripeKeypointSettings()
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.shape != (5, 2) or not np.all(np.isfinite(pts)) or np.linalg.norm(pts[E] - pts[D]) < 2.0:
        return None
    axis = stripe_axis(pts[E] - pts[D])
    roi = stripe_roi(box_px, axis, cfg.along, cfg.across, cfg.min_along_px)
    curve = extract_centres(grey, roi, axis=axis, subpixel_ends=False)
    if len(curve) < cfg.toes.min_points:  # too few for a section: toes.py would say so, later
        return None
    frame = _Frame(pts)
    toes = replace(cfg.toes, blur_mm=float(np.sqrt(2.0) * curve.sigma_px * MM_PER_PX))
    section = safe_analyse_section(
        frame.to_section(curve.points_px), initial_keypoints_mm=frame.to_section(pts), settings=toes
    )
    if section is None or UNRELIABLE.intersection(section.flags):
        return None  # a flat profile (no bead in it) has NaN key points, refused below
    found = frame.to_image(section.keypoints_mm)
    if not bool(np.all(np.isfinite(found))):
        return None
    reach = max(cfg.min_shift_px, cfg.max_shift_share * float(np.linalg.norm(pts[E] - pts[D])))
    if float(np.max(np.linalg.norm(found - pts, axis=1))) > reach:
        return None
    x1, y1, x2, y2 = roi
    inside = np.minimum(found - np.array([x1, y1]), np.array([x2, y2]) - found)
    complete = "apex_unseen" not in section.flags and float(inside.min()) >= cfg.edge_px
    return StripeReading(found, complete)

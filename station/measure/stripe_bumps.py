"""Where the laser stripe leaves its straight line: candidate places of a bead too small for P-Net.

Why: the networks miss tiny beads (0.7-3.3 mm wide, 0.2-0.7 mm high: 20-60 x 10 px, often a neck where a
small bead thins) because no P-Net window frames them, yet O-Net scores a square placed on one 0.6-0.98
and the stripe around it reads as a bead's section. So where the cascade finds nothing, the stripe itself
says where to put such squares: a bead lifts, bends or breaks the stripe over its width.

The stripe's line is fitted to the band's plain blocks (band.py). In every column of the band the stripe
is the brightest row of a 3 x 3-smoothed strip 30 rows either side of the line; a column whose stripe is
more than ``DEVIATION_PX`` off the line, or not lit (a black bead's dim flank, a gap), is off. A run of
off columns (gaps up to 3 columns bridged) is widened while the stripe stays ``WEAK_DEVIATION_PX`` off,
and gives one bump: its middle column, the row half-way to its largest deviation, and its length. Stripes
steeper than 45 degrees are left alone (the line is fitted as a function of the column).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from station.measure.band import StripeBand, plain_blocks

DEVIATION_PX = 1.5  # a column this far off the line is part of a bump ...
WEAK_DEVIATION_PX = 0.6  # ... and a bump reaches out while its columns stay this far off
MIN_RUN_COLUMNS = 4  # shorter runs are speckle
BRIDGE_COLUMNS = 3  # on columns within a run may be this many apart
STRIP_HALF_ROWS = 30  # rows either side of the line searched for the stripe
MIN_CONTRAST_GREY = 15.0  # a column is lit when its stripe peak is this far above the strip's median
MAX_LENGTH_PX = 300  # longer runs are no small bead (P-Net frames those)
MIN_PLAIN_BLOCKS = 4  # fewer plain blocks fit no line worth judging by


@dataclass(frozen=True)
class Bump:
    """A place where the stripe leaves its line: centre (0-based px) and length along the columns (px)."""

    x_px: float
    y_px: float
    length_px: int


def stripe_bumps(grey: NDArray[np.uint8], band: StripeBand) -> list[Bump]:
    """The bumps of the stripe in ``band`` (of ``grey``), left to right; [] without a line to judge by."""
    blocks = band.blocks
    if blocks is None or band.height_px > band.width_px:
        return []
    plain = plain_blocks(blocks)
    if int(plain.sum()) < MIN_PLAIN_BLOCKS:
        return []
    f = blocks.astype(np.float64)
    slope, intercept = np.polyfit(0.5 * (f[plain, 0] + f[plain, 1]), 0.5 * (f[plain, 2] + f[plain, 3]), 1)
    height = grey.shape[0]
    cols = np.arange(band.col0, band.col1 + 1)
    line = intercept + slope * cols
    r0 = int(max(0, np.floor(line.min()) - STRIP_HALF_ROWS))
    r1 = int(min(height, np.ceil(line.max()) + STRIP_HALF_ROWS + 1))
    if r1 - r0 < 3:
        return []
    strip = cv2.GaussianBlur(grey[r0:r1, band.col0 : band.col1 + 1].astype(np.float32), (3, 3), 0)
    lit = strip.max(axis=0) > np.median(strip, axis=0) + MIN_CONTRAST_GREY
    deviation = np.where(lit, strip.argmax(axis=0) + r0 - line, np.nan)
    off_px = np.abs(np.nan_to_num(deviation, nan=99.0))  # an unlit column is off
    core = np.convolve((off_px > DEVIATION_PX).astype(np.float64), np.ones(3) / 3.0, "same") > 0.5
    weak = off_px > WEAK_DEVIATION_PX
    bumps: list[Bump] = []
    n, k = cols.size, 0
    while k < n:
        if not core[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and any(core[min(n - 1, j + step)] for step in range(1, BRIDGE_COLUMNS + 1)):
            j += 1
        if j - k + 1 >= MIN_RUN_COLUMNS:
            lo, hi = k, j
            while lo > 0 and (weak[lo - 1] or weak[max(0, lo - 2)]):
                lo -= 1
            while hi < n - 1 and (weak[hi + 1] or weak[min(n - 1, hi + 2)]):
                hi += 1
            run = deviation[lo : hi + 1]
            seen = run[np.isfinite(run)]
            peak = float(np.abs(seen).max()) if seen.size else 0.0
            side = float(np.sign(seen.mean())) if seen.size else 0.0
            x = 0.5 * float(cols[lo] + cols[hi])
            length = int(cols[hi] - cols[lo] + 1)
            if length <= MAX_LENGTH_PX:
                bumps.append(Bump(x, float(intercept + slope * x + 0.5 * side * peak), length))
            j = hi  # the widened bump holds every run it reached
        k = j + 1
    return bumps


BUMP_SQUARE_SHARES = (1.3, 1.7)  # square sides as shares of a bump's length (the run is the bead's middle)
MIN_SQUARE_PX = 20.0


def bump_squares(bumps: list[Bump]) -> NDArray[np.float64]:
    """Squares around the bumps as MATLAB boxes (1-based, N x 5 with score 1), two sides per bump."""
    rows = []
    for bump in bumps:
        for share in BUMP_SQUARE_SHARES:
            side = max(MIN_SQUARE_PX, share * bump.length_px)
            x1, y1 = bump.x_px - side / 2.0 + 1.0, bump.y_px - side / 2.0 + 1.0
            rows.append([x1, y1, bump.x_px + side / 2.0, bump.y_px + side / 2.0, 1.0])
    return np.array(rows, dtype=np.float64).reshape(-1, 5)

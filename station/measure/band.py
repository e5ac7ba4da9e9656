"""Where the laser stripe lies in an image: the row and column span of its bright pixels.

Why: a bead box always contains laser-stripe pixels (the substrate toes D and E lie on the stripe), so a
P-Net window that cannot touch the stripe cannot become a bead. The cascade's ``stripe_band`` option runs
P-Net only on the pyramid rows and columns whose windows can reach the span found here (mtcnn.py).

The search is cheap (about 1 ms on a 1280 x 1024 image). The image is reduced to groups of 4 columns (a
group is lit when any of its columns is), so a steep stripe narrower than a group is not lost. A pixel counts
as stripe when it and the pixel below it are above the noise floor (background median + ``sigma_k`` robust
sigmas, at least ``min_contrast_grey`` above the background, capped near the background's upper tail where
the background is mottled rather than noisy: ``stripe_threshold``), which drops single-pixel speckle; and only
when the next group, row or diagonal neighbour is stripe too, which drops small isolated glints (a stripe
runs on in some direction). The span is that of the remaining pixels.

Dim parts of the stripe (black glue on the bead) may be missed; the toes on the substrate are what matters,
and the caller adds a margin of at least a window's size. Works for any orientation (each column group
contributes the top and bottom of its stripe pixels) and for a stripe broken into pieces (each piece
counts). Returns ``None`` when nothing stripe-like is found; the caller decides what then (the cascade
scans the whole image). ``StripeBand.blocks`` also gives the rows per block of 16 columns, so the cascade
can follow a tilted or curved stripe with column tiles instead of one rectangle over its whole row span.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class StripeBand:
    """The stripe's bounding span in 0-based pixels, inclusive: rows row0..row1, columns col0..col1."""

    row0: int
    row1: int
    col0: int
    col1: int
    threshold_grey: float
    groups_used: int
    # per block of BLOCK_PX columns that holds stripe pixels: (col0, col1, row0, row1), inclusive, N x 4;
    # None: only the bounding span is known (the cascade then scans that whole rectangle)
    blocks: NDArray[np.int64] | None = field(default=None, compare=False, repr=False)

    @property
    def height_px(self) -> int:
        return self.row1 - self.row0 + 1

    @property
    def width_px(self) -> int:
        return self.col1 - self.col0 + 1


GROUP_PX = 4  # columns per group: four bool bytes are tested at once as one uint32
BLOCK_PX = 16  # columns per block of the per-column row spans (``StripeBand.blocks``)


@dataclass(frozen=True)
class BandSettings:
    sigma_k: float = 8.0  # noise floor: background median + this many robust sigmas ...
    min_contrast_grey: float = 20.0  # ... but at least this far above the background ...
    tail_pct: float | None = 99.0  # ... and not far above this percentile (stripe_threshold; None: no cap)
    min_pixels: int = 6  # fewer stripe pixels (of the 4-column groups) than this: no stripe
    sample_step_px: int = 8  # background statistics from every 8th row and column


def _sample_histogram(image: NDArray[np.uint8], settings: BandSettings) -> NDArray[np.float64]:
    step = settings.sample_step_px
    return np.bincount(image[::step, ::step].ravel(), minlength=256).astype(np.float64)


def _median_and_sigma(hist: NDArray[np.float64]) -> tuple[float, float]:
    half = 0.5 * hist.sum()
    median = int(np.searchsorted(np.cumsum(hist), half))
    dev = np.abs(np.arange(256) - median)
    dev_hist = np.bincount(dev, weights=hist, minlength=256)
    mad = int(np.searchsorted(np.cumsum(dev_hist), half))
    return float(median), max(1.4826 * mad, 0.5)


def noise_floor(image: NDArray[np.uint8], settings: BandSettings) -> tuple[float, float]:
    """Background median and robust sigma (1.4826 MAD) of a sparse sample, from its grey histogram."""
    return _median_and_sigma(_sample_histogram(image, settings))


def pixel_noise(image: NDArray[np.uint8], settings: BandSettings) -> float | None:
    """The pixel-to-pixel noise sigma, from the sample points' differences to their right neighbours
    (mean |difference| x sqrt(pi) / 2, exact for Gaussian noise); None for an image one pixel wide."""
    step = settings.sample_step_px
    left = image[::step, : image.shape[1] - 1 : step]
    if left.size == 0:
        return None
    right = image[::step, 1::step][:, : left.shape[1]]
    return float(np.abs(left.astype(np.int16) - right).mean()) * math.sqrt(math.pi) / 2.0


def stripe_threshold(image: NDArray[np.uint8], settings: BandSettings) -> float:
    """The grey a stripe pixel must exceed: the background median + max(``sigma_k`` robust sigmas,
    ``min_contrast_grey``), but no more than the background's ``tail_pct`` percentile + max(``sigma_k``
    pixel-noise sigmas, ``min_contrast_grey``), and never less than the median + ``min_contrast_grey``.

    Why the cap: the robust sigma measures how the whole background varies, and an unevenly lit or
    textured one varies smoothly by far more than its pixels do. On such a frame (a black bead on a bright,
    mottled substrate: median 37, MAD 12, pixel noise 1.2 grey) the median + 8 sigmas was 179 grey and found
    26 column groups of a stripe that crosses the whole image, so P-Net never saw the bead. Pixel noise
    (independent from pixel to pixel) keeps the robust sigma: its tail lies near the median + 2.3 sigmas.
    """
    hist = _sample_histogram(image, settings)
    median, sigma = _median_and_sigma(hist)
    threshold = median + max(settings.sigma_k * sigma, settings.min_contrast_grey)
    noise = pixel_noise(image, settings)
    if noise is None or settings.tail_pct is None:
        return threshold
    cumulative = np.cumsum(hist)
    tail = float(np.searchsorted(cumulative, settings.tail_pct / 100.0 * cumulative[-1]))
    capped = tail + max(settings.sigma_k * noise, settings.min_contrast_grey)
    return max(median + settings.min_contrast_grey, min(threshold, capped))


def _group_any(above: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """H x ceil(W / 4): is any of each group of 4 columns set (4 bool bytes read as one uint32)."""
    width = above.shape[1]
    full = width - width % GROUP_PX
    parts = []
    if full:
        block = np.ascontiguousarray(above[:, :full])
        parts.append(block.view(np.uint32) != 0)
    if full < width:
        parts.append(above[:, full:].any(axis=1, keepdims=True))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)


def stripe_can_stand_out(image: NDArray[np.uint8], settings: BandSettings | None = None) -> bool:
    """Whether any pixel could be a stripe pixel: the noise floor lies below full scale.

    Why: a frame of noise (a failing sensor or cable) or a saturated one has no stripe to find, and
    telling it from a dim stripe (which the cascade then looks for in the whole image, 40-110 ms) costs a
    sparse histogram instead of a whole-image scan that takes 0.2-1.2 s on such frames.
    """
    return stripe_threshold(image, settings or BandSettings()) < 255.0


def find_stripe_band(image: NDArray[np.uint8], settings: BandSettings | None = None) -> StripeBand | None:
    """The stripe's row and column span, or None when no stripe is found (empty, dark, flat or noise)."""
    cfg = settings or BandSettings()
    if image.ndim != 2 or image.shape[0] < 2 or image.shape[1] < 1 or image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 mono H x W image with H >= 2, got {image.dtype} {image.shape}")
    height, width = image.shape
    threshold = stripe_threshold(image, cfg)
    if threshold >= 255.0:
        return None  # a saturated or very noisy frame: nothing can stand out (stripe_can_stand_out)
    # x > t is x > floor(t) for integer x: a uint8 comparison, 10x cheaper than numpy's float one
    grouped = _group_any(image > np.uint8(max(0, math.floor(threshold))))
    mask = grouped[:-1] & grouped[1:]  # two rows in a row: speckle is one pixel tall
    rows_any = np.nonzero(mask.any(axis=1))[0]
    if rows_any.size == 0:
        return None
    r0, r1 = max(0, int(rows_any[0]) - 1), int(rows_any[-1]) + 2
    part = mask[r0:r1]
    near = np.zeros_like(part)  # the pixel above or below is stripe ...
    near[1:] |= part[:-1]
    near[:-1] |= part[1:]
    column = part | near  # ... or one in the column group to the left or right (incl. diagonals)
    near[:, 1:] |= column[:, :-1]
    near[:, :-1] |= column[:, 1:]
    supported = part & near
    if int(np.count_nonzero(supported)) < cfg.min_pixels:
        return None
    rows = np.nonzero(supported.any(axis=1))[0] + r0
    groups = np.nonzero(supported.any(axis=0))[0]
    return StripeBand(
        row0=int(rows[0]),
        row1=int(min(height - 1, rows[-1] + 1)),  # +1: a stripe pixel's pair partner below it
        col0=int(groups[0] * GROUP_PX),
        col1=int(min(width - 1, (groups[-1] + 1) * GROUP_PX - 1)),
        threshold_grey=float(threshold),
        groups_used=int(groups.size),
        blocks=_block_spans(supported, r0, (height, width), (int(groups[0]), int(groups[-1]))),
    )


def _block_spans(
    supported: NDArray[np.bool_], row_offset: int, image_hw: tuple[int, int], lit_groups: tuple[int, int]
) -> NDArray[np.int64]:
    """(col0, col1, row0, row1) of the stripe pixels in each block of BLOCK_PX columns that has any.

    Rows and columns are counted as for the band (first to last stripe row of the block, +1 for the pair
    partner below; the first and last blocks cut to the first and last lit group), so the blocks together
    span exactly the band's rectangle, and each holds its own part of the stripe.
    """
    per_block = BLOCK_PX // GROUP_PX  # 4 groups: their 4 bool bytes read as one uint32, as in _group_any
    n_rows, n_groups = supported.shape
    pad = (-n_groups) % per_block
    if pad:
        supported = np.concatenate([supported, np.zeros((n_rows, pad), dtype=bool)], axis=1)
    lit = np.ascontiguousarray(supported).view(np.uint32) != 0
    idx = np.nonzero(lit.any(axis=0))[0]
    top = np.argmax(lit, axis=0)[idx] + row_offset
    bottom = n_rows - 1 - np.argmax(lit[::-1], axis=0)[idx] + row_offset
    col0 = np.maximum(idx * BLOCK_PX, lit_groups[0] * GROUP_PX)
    col1 = np.minimum((idx + 1) * BLOCK_PX, (lit_groups[1] + 1) * GROUP_PX) - 1
    height, width = image_hw
    col1 = np.minimum(col1, width - 1)
    return np.column_stack([col0, col1, top, np.minimum(height - 1, bottom + 1)]).astype(np.int64)


PLAIN_MIN_BLOCKS = 8  # fewer stripe blocks than this: no line to judge them by, none is plain
PLAIN_FIT_LINES = 16  # candidate lines per spacing (block pairs half and a quarter of the stripe apart)


def plain_blocks(
    blocks: NDArray[np.int64], centre_tol_px: float = 1.0, span_tol_px: float = 2.0
) -> NDArray[np.bool_]:
    """Which stripe blocks (``StripeBand.blocks``) are plain substrate: on the stripe's straight line and
    no thicker than its typical block, with a plain block on either side (a block next to a gap or to a
    block that is not plain is not plain).

    Why: a bead lifts, bends, thickens or breaks the stripe (on every rendered bead at least one block in
    its box is off the line by more than a pixel, thicker by more than 2 px, or missing), so a P-Net window
    that sees only plain blocks sees bare substrate. The line is the best of a few block-pair lines (most
    blocks within ``centre_tol_px``: a bead covering up to a third of the stripe does not move it), refit
    by least squares on its inliers. A curved, stepped or noisy stripe has few plain blocks: nothing is
    then skipped, only nothing gained.
    """
    n = int(blocks.shape[0])
    if n < PLAIN_MIN_BLOCKS:
        return np.zeros(n, dtype=bool)
    f = blocks.astype(np.float64)
    x = 0.5 * (f[:, 0] + f[:, 1])
    y = 0.5 * (f[:, 2] + f[:, 3])
    i = np.concatenate(
        [(np.arange(PLAIN_FIT_LINES) * (n - a - 1)) // (PLAIN_FIT_LINES - 1) for a in (n // 2, n // 4)]
    )
    j = i + np.repeat([n // 2, n // 4], PLAIN_FIT_LINES)
    slope = (y[j] - y[i]) / (x[j] - x[i])
    near = np.abs(y - (y[i, None] + slope[:, None] * (x - x[i, None]))) <= centre_tol_px
    inliers = near[int(np.argmax(near.sum(axis=1)))]
    xs, ys = x[inliers], y[inliers]
    xm, ym = float(xs.mean()), float(ys.mean())
    slope_fit = float(((xs - xm) * (ys - ym)).sum() / max(((xs - xm) ** 2).sum(), 1e-12))
    span = f[:, 3] - f[:, 2]
    plain = np.abs(y - ym - slope_fit * (x - xm)) <= centre_tol_px
    plain &= span <= np.partition(span, n // 2)[n // 2] + span_tol_px
    # a neighbour that is missing (a gap) or not plain makes a block not plain
    step = np.diff(blocks[:, 0] // BLOCK_PX) == 1
    both = plain.copy()
    both[1:] &= plain[:-1] & step
    both[:-1] &= plain[1:] & step
    both[0] = both[-1] = False
    return both


def busy_columns(band: StripeBand, plain: NDArray[np.bool_]) -> NDArray[np.int64]:
    """The column intervals (K x 2, source px, inclusive) of the band that are not plain substrate: its
    blocks that are not plain, and the gaps where no block is."""
    blocks = band.blocks
    assert blocks is not None and plain.shape[0] == blocks.shape[0]
    edges = [band.col0]  # alternating starts and ends of the busy runs
    inside = True  # busy from the band's first column until a plain block starts
    for c0, flat in zip(blocks[:, 0].tolist(), plain.tolist(), strict=True):
        if flat and inside:
            edges.append(c0 - 1)
            inside = False
        elif not flat and not inside:
            edges.append(c0)
            inside = True
    if inside:
        edges.append(band.col1)
    spans = np.array(edges, dtype=np.int64).reshape(-1, 2)
    return spans[spans[:, 1] >= spans[:, 0]]

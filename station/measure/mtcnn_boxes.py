"""Box, crop and pyramid arithmetic of the MTCNN cascade, in the reference MATLAB semantics.

Boxes are 1-based and inclusive here, as in the reference ports, so the arithmetic matches them exactly
(docs/mtcnn.md 2). Public because training-data generation must square and crop exactly the way the
cascade does (``square_boxes``, ``fix_boxes``, ``crop_patches``), and because the stripe band's tiles and
the integral-image levels (``band_tiles``, ``area_level``) are checked against whole-image resampling.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from station.measure.band import StripeBand

PNET_STRIDE_PX = 2
PNET_CELL_PX = 12


def nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, method: str = "Union") -> np.ndarray:
    """Greedy NMS with +1 areas (MATLAB nms.m); returns kept indices, highest score first.

    A box survives when its overlap with every kept box is <= threshold. 'Min' divides the intersection by
    the smaller area. 'Union' runs in OpenCV's NMS when it gives the same answer: OpenCV's IoU without +1
    of boxes one pixel wider is the +1 IoU, it keeps the same "<= threshold" boxes, and it breaks score ties
    by the lowest index where MATLAB takes the highest, so the boxes go in reversed.
    """
    if boxes.shape[0] <= 1:  # nothing to suppress
        return np.zeros(boxes.shape[0], dtype=np.intp)
    if method != "Min":
        fast = _nms_union_opencv(boxes, scores, threshold)
        if fast is not None:
            return fast
    return nms_reference(boxes, scores, threshold, method)


def nms_reference(
    boxes: np.ndarray, scores: np.ndarray, threshold: float, method: str = "Union"
) -> np.ndarray:
    """The MATLAB nms.m loop in numpy (what :func:`nms` must equal)."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    x1, y1, x2, y2 = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    area = (x2 - x1 + 1) * (y2 - y1 + 1)
    order = np.argsort(scores, kind="stable")
    keep: list[int] = []
    while order.size > 0:
        i = int(order[-1])
        keep.append(i)
        rest = order[:-1]
        xx1 = np.maximum(x1[i], x1[rest])
        yy1 = np.maximum(y1[i], y1[rest])
        xx2 = np.minimum(x2[i], x2[rest])
        yy2 = np.minimum(y2[i], y2[rest])
        inter = np.maximum(0.0, xx2 - xx1 + 1) * np.maximum(0.0, yy2 - yy1 + 1)
        if method == "Min":
            overlap = inter / np.minimum(area[i], area[rest])
        else:
            overlap = inter / (area[i] + area[rest] - inter)
        order = rest[overlap <= threshold]
    return np.asarray(keep, dtype=np.intp)


def _nms_union_opencv(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray | None:
    """``nms(..., "Union")`` by cv2.dnn.NMSBoxes, or None where it could differ (scores not float32 or <= 0,
    degenerate boxes)."""
    s32 = np.asarray(scores, dtype=np.float32)
    if not (bool((s32 == scores).all()) and float(s32.min()) > 0.0):
        return None
    n = boxes.shape[0]
    rects = np.empty((n, 4), dtype=np.float64)  # reversed: (x, y, w + 1, h + 1)
    rev = boxes[::-1]
    rects[:, :2] = rev[:, :2]
    np.subtract(rev[:, 2:4], rev[:, :2], out=rects[:, 2:])
    rects[:, 2:] += 1.0
    if not float(rects[:, 2:].min()) > 0.0:
        return None
    found = cv2.dnn.NMSBoxes(rects, s32[::-1].copy(), 0.0, float(threshold))  # type: ignore[arg-type]
    return n - 1 - np.asarray(found, dtype=np.intp).ravel()


def square_boxes(boxes: np.ndarray) -> np.ndarray:
    """rerec: re-centre each box to a square of side max(w, h) with w = x2 - x1 (no +1)."""
    out = boxes.astype(np.float64, copy=True)
    w = out[:, 2] - out[:, 0]
    h = out[:, 3] - out[:, 1]
    side = np.maximum(w, h)
    out[:, 0] = out[:, 0] + w * 0.5 - side * 0.5
    out[:, 1] = out[:, 1] + h * 0.5 - side * 0.5
    out[:, 2] = out[:, 0] + side
    out[:, 3] = out[:, 1] + side
    return out


def fix_boxes(boxes: np.ndarray) -> np.ndarray:
    """MATLAB ``fix``: truncate toward zero (not floor)."""
    return np.trunc(boxes)


def regress(boxes: np.ndarray, offsets: np.ndarray, plus_one: bool) -> np.ndarray:
    """Apply (dx1, dy1, dx2, dy2) scaled by the box size (bbreg; P-Net calibration uses no +1)."""
    extra = 1.0 if plus_one else 0.0
    w = boxes[:, 2] - boxes[:, 0] + extra
    h = boxes[:, 3] - boxes[:, 1] + extra
    out = boxes.astype(np.float64, copy=True)
    out[:, 0] += offsets[:, 0] * w
    out[:, 1] += offsets[:, 1] * h
    out[:, 2] += offsets[:, 2] * w
    out[:, 3] += offsets[:, 3] * h
    return out


def crop_patches(
    image: np.ndarray, boxes: np.ndarray, size_px: int, integral: np.ndarray | None = None
) -> np.ndarray:
    """Zero-padded crops of integer MATLAB boxes (1-based, inclusive), resized to size_px (INTER_AREA).

    ``image`` is H x W (mono) or H x W x C; returns float32 N x H x W x C in raw pixel values. Boxes at
    least ``size_px`` on each side are area averages, computed for all boxes at once from the integral image
    (``integral``: ``cv2.integral(image)``, made here when not given); the zero padding outside the image
    adds nothing to an integral, so the positions are only clamped. Smaller boxes (an up-scaling, where
    OpenCV's INTER_AREA interpolates instead) are resized one by one from a zero-padded canvas.
    """
    img = image if image.ndim == 3 else image[:, :, None]
    height, width, channels = img.shape
    n = boxes.shape[0]
    out = np.zeros((n, size_px, size_px, channels), dtype=np.float32)
    if n == 0:
        return out
    ib = boxes[:, :4].astype(np.int64)
    w = ib[:, 2] - ib[:, 0] + 1
    h = ib[:, 3] - ib[:, 1] + 1
    big = (w >= size_px) & (h >= size_px)
    if np.any(big):
        table = cv2.integral(image) if integral is None else integral
        k = np.nonzero(big)[0]
        steps = np.arange(size_px + 1, dtype=np.float64)
        sx, sy = w[k] / size_px, h[k] / size_px
        pos_x = np.clip((ib[k, 0] - 1)[:, None] + steps[None, :] * sx[:, None], 0.0, float(width))
        pos_y = np.clip((ib[k, 1] - 1)[:, None] + steps[None, :] * sy[:, None], 0.0, float(height))
        ix = np.minimum(np.floor(pos_x).astype(np.intp), width - 1)
        iy = np.minimum(np.floor(pos_y).astype(np.intp), height - 1)
        extra = (1,) * (table.ndim - 2)  # a channel axis for colour images
        wx = (pos_x - ix).reshape(k.size, 1, size_px + 1, *extra)
        wy = (pos_y - iy).reshape(k.size, size_px + 1, 1, *extra)
        stride = table.shape[1]  # corner (r, c) of the table's first two axes is row r * stride + c
        flat = table.reshape(-1, *table.shape[2:])
        at = iy[:, :, None] * stride + ix[:, None, :]
        top = flat[at].astype(np.float64)
        top += (flat[at + 1] - top) * wx
        bottom = flat[at + stride].astype(np.float64)
        bottom += (flat[at + (stride + 1)] - bottom) * wx
        grid = top + (bottom - top) * wy  # N x (size + 1) x (size + 1) (x C) corner integrals
        area = grid[:, 1:, 1:] - grid[:, :-1, 1:] - grid[:, 1:, :-1] + grid[:, :-1, :-1]
        out[k] = (area / (sx * sy).reshape(-1, 1, 1, *extra)).reshape(k.size, size_px, size_px, channels)
    for j in np.nonzero(~big)[0]:
        bx1, by1 = int(ib[j, 0]), int(ib[j, 1])
        bw, bh = int(w[j]), int(h[j])
        if bw <= 0 or bh <= 0:
            continue
        c0_, r0_ = bx1 - 1, by1 - 1  # 0-based first column/row of the box
        sc0, sr0 = max(c0_, 0), max(r0_, 0)
        sc1, sr1 = min(c0_ + bw, width), min(r0_ + bh, height)
        if sc0 == c0_ and sr0 == r0_ and sc1 == c0_ + bw and sr1 == r0_ + bh:
            canvas = img[sr0:sr1, sc0:sc1].astype(np.float32)  # inside the image: no padding needed
        else:
            canvas = np.zeros((bh, bw, channels), dtype=np.float32)
            if sc1 > sc0 and sr1 > sr0:
                canvas[sr0 - r0_ : sr1 - r0_, sc0 - c0_ : sc1 - c0_] = img[sr0:sr1, sc0:sc1]
        resized = cv2.resize(canvas, (size_px, size_px), interpolation=cv2.INTER_AREA)
        out[j] = resized.reshape(size_px, size_px, channels)
    return out


def normalise(patches_nhwc: np.ndarray) -> np.ndarray:
    """Raw pixels N x H x W x C -> float32 NCHW in (x - 127.5) / 128, C-contiguous."""
    return np.ascontiguousarray(((patches_nhwc.astype(np.float32) - 127.5) * 0.0078125).transpose(0, 3, 1, 2))


def pyramid_scales(height_px: int, width_px: int, min_size_px: float, factor: float) -> list[float]:
    """Scales m * factor^k with m = 12 / min_size while min(H, W) * scale >= 12."""
    m = PNET_CELL_PX / float(min_size_px)
    min_l = min(height_px, width_px) * m
    scales: list[float] = []
    k = 0
    while min_l >= PNET_CELL_PX:
        scales.append(m * factor**k)
        min_l *= factor
        k += 1
    return scales


def generate_boxes(
    prob: np.ndarray,
    reg: np.ndarray,
    scale: float,
    threshold: float,
    row_offset: int = 0,
    col_offset: int = 0,
) -> np.ndarray:
    """P-Net map cells with prob >= threshold -> rows (x1, y1, x2, y2, score, dx1, dy1, dx2, dy2).

    ``row_offset`` / ``col_offset``: the map's first cell in the full level's map (a band of the level).
    """
    rows, cols = np.nonzero(prob >= threshold)
    if rows.size == 0:
        return np.zeros((0, 9))
    return cell_boxes(rows + row_offset, cols + col_offset, prob[rows, cols], reg[:, rows, cols].T, scale)


def cell_boxes(
    rows: np.ndarray,
    cols: np.ndarray,
    score: np.ndarray,
    offsets: np.ndarray,
    scale: float,
    scale_cols: float | None = None,
) -> np.ndarray:
    """Cells (row, column of a level's map) -> rows (x1, y1, x2, y2, score, dx1, dy1, dx2, dy2), 1-based.

    ``scale_cols``: the level's column scale where it differs from its row scale (a wide level)."""
    sx = scale if scale_cols is None else scale_cols
    out = np.empty((rows.size, 9), dtype=np.float64)
    out[:, 0] = np.trunc((PNET_STRIDE_PX * cols + 1) / sx)
    out[:, 1] = np.trunc((PNET_STRIDE_PX * rows + 1) / scale)
    out[:, 2] = np.trunc((PNET_STRIDE_PX * cols + PNET_CELL_PX) / sx)
    out[:, 3] = np.trunc((PNET_STRIDE_PX * rows + PNET_CELL_PX) / scale)
    out[:, 4] = score
    out[:, 5:9] = offsets
    return out


def pnet_map_size(level_px: int) -> int:
    """P-Net output cells along one axis of a level (conv 3, ceil-mode pool 2/2, conv 3, conv 3)."""
    return max(0, math.ceil((level_px - 2) / 2) - 4)


def band_cells(
    lo_px: float, hi_px: float, source_px: int, level_px: int, margin_px: float
) -> tuple[int, int] | None:
    """The P-Net cells (first, last) along one axis whose 12-px windows touch source pixels lo..hi.

    The span is widened by ``margin_px`` each side (source pixels). A level pixel k covers source pixels
    [k s, (k + 1) s) with s = source / level (OpenCV's resize scale); cell r reads level pixels 2r .. 2r + 11.
    """
    n_cells = pnet_map_size(level_px)
    if n_cells == 0:
        return None
    step = source_px / level_px
    a = (lo_px - margin_px) / step  # level coordinate of the span's start ...
    b = (hi_px + 1.0 + margin_px) / step  # ... and end (exclusive)
    first = max(0, math.floor((a - PNET_CELL_PX) / PNET_STRIDE_PX) + 1)
    last = min(n_cells - 1, math.ceil(b / PNET_STRIDE_PX) - 1)
    return (first, last) if last >= first else None


def _cell_ranges(
    lo_px: np.ndarray, hi_px: np.ndarray, source_px: int, level_px: int, margin_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`band_cells` for many spans at once: (first, last) arrays, last < first where none."""
    n_cells = pnet_map_size(level_px)
    step = source_px / level_px
    a = (lo_px - margin_px) / step
    b = (hi_px + 1.0 + margin_px) / step
    first = np.maximum(0, np.floor((a - PNET_CELL_PX) / PNET_STRIDE_PX).astype(np.int64) + 1)
    last = np.minimum(n_cells - 1, np.ceil(b / PNET_STRIDE_PX).astype(np.int64) - 1)
    return first, last


TILE_CELLS = 16  # tiles are planned from chunks of this many cell columns ...
TILE_OVERHEAD_PX = 1200  # ... and merged while that costs fewer level pixels than one more P-Net run


def band_tiles(
    band: StripeBand, image_hw: tuple[int, int], level_hw: tuple[int, int], margin_px: float
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """The P-Net cells of one level to scan, as disjoint tiles ((row first, last), (col first, last)).

    The cell columns of the band's rectangle (:func:`band_cells`) are cut into chunks of TILE_CELLS; a chunk
    gets the rows of the cells whose windows touch a stripe block (``band.blocks``, widened by
    ``margin_px`` source pixels) that any of its columns' windows reach, so every cell that touches the
    stripe is in exactly one tile. A chunk no block reaches (a gap in a broken stripe) gets the rows of the
    chunks on both sides. Neighbouring chunks are merged while one P-Net run over both costs less than
    two. A tilted or curved stripe is so scanned as a staircase instead of its whole row span; a level
    where the blocks cannot save a run's overhead, or a band without blocks, is the one rectangle.
    """
    (height, width), (hs, ws) = image_hw, level_hw
    r_cells = band_cells(band.row0, band.row1, height, hs, margin_px)
    c_cells = band_cells(band.col0, band.col1, width, ws, margin_px)
    if r_cells is None or c_cells is None:
        return []
    rect = [(r_cells, c_cells)]
    blocks = band.blocks
    if blocks is None or blocks.shape[0] < 2 or c_cells[1] - c_cells[0] < 2 * TILE_CELLS:
        return rect
    step_px = height / hs
    spare_rows = (band.row1 - band.row0 + 1) / step_px / PNET_STRIDE_PX  # rows a tile could leave out ...
    if spare_rows * (c_cells[1] - c_cells[0]) * PNET_STRIDE_PX**2 < 2 * TILE_OVERHEAD_PX:
        return rect  # ... at best: not worth a second run
    f64 = blocks.astype(np.float64)
    c_first, c_last = _cell_ranges(f64[:, 0], f64[:, 1], width, ws, margin_px)
    r_first, r_last = _cell_ranges(f64[:, 2], f64[:, 3], height, hs, margin_px)
    k0 = np.arange(c_cells[0], c_cells[1] + 1, TILE_CELLS)
    k1 = np.minimum(k0 + TILE_CELLS - 1, c_cells[1])
    # blocks are in column order, so the ones reaching a chunk are a contiguous run of them
    lo = np.searchsorted(c_last, k0, side="left").tolist()
    hi = np.searchsorted(c_first, k1, side="right").tolist()
    tops, bottoms = r_first.tolist(), r_last.tolist()
    spans: list[tuple[int, int] | None] = [
        (min(tops[i:j]), max(bottoms[i:j])) if j > i else None for i, j in zip(lo, hi, strict=True)
    ]
    for n, span in enumerate(spans):  # a gap: the rows of the reached chunks on both sides
        if span is None:
            before = next((t for t in reversed(spans[:n]) if t is not None), None)
            after = next((t for t in spans[n + 1 :] if t is not None), None)
            sides = [t for t in (before, after) if t is not None]
            spans[n] = (min(t[0] for t in sides), max(t[1] for t in sides)) if sides else r_cells
    return _merge_tiles(spans, k0.tolist(), k1.tolist())


BUSY_MIN_LEVEL_PX = 8 * TILE_OVERHEAD_PX  # smaller band rectangles are scanned whole


def busy_tiles(
    band: StripeBand,
    busy_px: np.ndarray,
    image_hw: tuple[int, int],
    level_hw: tuple[int, int],
    margin_px: float,
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """The tiles of one level whose windows reach a busy stripe column (``busy_px``, K x 2 source columns,
    :func:`station.measure.band.busy_columns`), or :func:`band_tiles`' tiles where those cost no more.

    Each busy interval gets the cell columns whose windows touch it and the rows of the cells whose windows
    touch the stripe blocks those columns reach; intervals closer than a run's overhead are one tile.
    """
    (height, width), (hs, ws) = image_hw, level_hw
    blocks = band.blocks
    r_cells = band_cells(band.row0, band.row1, height, hs, margin_px)
    c_cells = band_cells(band.col0, band.col1, width, ws, margin_px)
    default = band_tiles(band, image_hw, level_hw, margin_px)
    if blocks is None or r_cells is None or c_cells is None:
        return default
    if _tile_cost(*r_cells, *c_cells) < BUSY_MIN_LEVEL_PX:
        return default  # a small level: leaving columns out would not pay for the planning
    step = width / ws
    f = busy_px.astype(np.float64)
    first, last = _cell_ranges(f[:, 0], f[:, 1], width, ws, margin_px)
    r_first, r_last = _cell_ranges(
        blocks[:, 2].astype(np.float64), blocks[:, 3].astype(np.float64), height, hs, margin_px
    )
    firsts = np.maximum(first, c_cells[0]).tolist()
    lasts = np.minimum(last, c_cells[1]).tolist()
    height_px = PNET_STRIDE_PX * (r_cells[1] - r_cells[0]) + PNET_CELL_PX
    runs: list[list[int]] = []
    for a, b in zip(firsts, lasts, strict=True):
        if b < a:
            continue
        if runs and PNET_STRIDE_PX * (a - runs[-1][1]) * height_px < TILE_OVERHEAD_PX:
            runs[-1][1] = max(runs[-1][1], b)
        else:
            runs.append([a, b])
    col0s, col1s = blocks[:, 0], blocks[:, 1]
    tiles = []
    for a, b in runs:  # the blocks under these cells' windows give the rows
        lo_px = PNET_STRIDE_PX * a * step - margin_px
        hi_px = (PNET_STRIDE_PX * b + PNET_CELL_PX) * step + margin_px
        i, j = int(np.searchsorted(col1s, lo_px, "left")), int(np.searchsorted(col0s, hi_px, "right"))
        rows = (int(r_first[i:j].min()), int(r_last[i:j].max())) if j > i else r_cells
        tiles.append((rows, (a, b)))
    if sum(_tile_cost(*r, *c) for r, c in tiles) >= sum(_tile_cost(*r, *c) for r, c in default):
        return default
    return tiles


def _tile_cost(r0: int, r1: int, c0: int, c1: int) -> int:
    """Level pixels P-Net reads for cells r0..r1 x c0..c1, plus the overhead of a run."""
    return (PNET_STRIDE_PX * (r1 - r0) + PNET_CELL_PX) * (
        PNET_STRIDE_PX * (c1 - c0) + PNET_CELL_PX
    ) + TILE_OVERHEAD_PX


def _merge_tiles(
    spans: list[tuple[int, int] | None], k0: list[int], k1: list[int]
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Chunks (rows spans[i], cell columns k0[i]..k1[i]) merged left to right while that is cheaper."""

    tiles: list[tuple[int, int, int, int]] = []
    for span, c0, c1 in zip(spans, k0, k1, strict=True):
        assert span is not None
        r0, r1 = span
        if tiles:
            p0, p1, q0, q1 = tiles[-1]
            m0, m1 = min(p0, r0), max(p1, r1)
            if _tile_cost(m0, m1, q0, c1) <= _tile_cost(p0, p1, q0, q1) + _tile_cost(r0, r1, c0, c1):
                tiles[-1] = (m0, m1, q0, c1)
                continue
        tiles.append((r0, r1, c0, c1))
    return [((a, b), (c, d)) for a, b, c, d in tiles]


def cells_to_level_span(first: int, last: int, level_px: int) -> tuple[int, int]:
    """Level pixels [start, stop) that P-Net needs for cells first..last with exactly the full map's values.

    The start is even (stride 2), and an interior stop leaves an even count for the first pooling, so no
    pooling window is cut short; the last cell of the level takes the level to its end, as the full map does.
    """
    start = PNET_STRIDE_PX * first
    stop = PNET_STRIDE_PX * last + PNET_CELL_PX
    if last >= pnet_map_size(level_px) - 1 or stop >= level_px:
        stop = level_px
    return start, stop


def area_level(
    integral: np.ndarray,
    level_hw: tuple[int, int],
    rows: tuple[int, int],
    cols: tuple[int, int],
) -> np.ndarray:
    """Rows [r0, r1) and columns [c0, c1) of the INTER_AREA resize of an image to level_hw, as uint8.

    ``integral`` is ``cv2.integral`` of the uint8 image (H + 1 x W + 1). The area average of a level pixel is
    the integral over its source rectangle; the integral image is bilinear inside each source pixel, so its
    bilinear interpolation at the rectangle's corners is exact. The result equals OpenCV's INTER_AREA of the
    whole image, cut to the band, up to float rounding (OpenCV's float32 weights: now and then, about 1 level
    pixel in 10^4, one grey apart).
    """
    height, width = integral.shape[0] - 1, integral.shape[1] - 1
    hs, ws = level_hw
    sy, sx = height / hs, width / ws

    row_idx, row_frac = _level_corners(hs, sy, height)
    col_idx, col_frac = _level_corners(ws, sx, width)
    iy, fy = row_idx[rows[0] : rows[1] + 1], row_frac[rows[0] : rows[1] + 1]
    ix, fx = col_idx[cols[0] : cols[1] + 1], col_frac[cols[0] : cols[1] + 1]
    area = _box_integrals(integral, iy, fy, ix, fx)
    # round half to even and saturate, as OpenCV's INTER_AREA does for uint8 (area >= 0 up to rounding)
    return cv2.convertScaleAbs(area, alpha=1.0 / (sy * sx)).reshape(area.shape)


@functools.lru_cache(maxsize=64)
def _level_corners(level_px: int, step: float, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Source positions of a level's pixel edges 0..level_px along one axis: (pixel index, fraction).

    The same for every image of a size, so made once per level (read-only arrays, shared).
    """
    pos = np.minimum(np.arange(0, level_px + 1, dtype=np.float64) * step, float(size))
    idx = np.minimum(np.floor(pos).astype(np.intp), size - 1)
    frac = pos - idx
    idx.flags.writeable = False
    frac.flags.writeable = False
    return idx, frac


def _box_integrals(
    integral: np.ndarray, iy: np.ndarray, fy: np.ndarray, ix: np.ndarray, fx: np.ndarray
) -> np.ndarray:
    """Integrals over the cells of a grid with corners at rows iy + fy and columns ix + fx (float64).

    The integral image is bilinear inside each pixel, so interpolating it bilinearly is exact.
    """
    extra = (1,) * (integral.ndim - 2)  # a channel axis for colour images
    c_lo, c_hi = int(ix[0]), int(ix[-1]) + 2
    n = ix.size
    if 10 * 2 * n <= 7 * (c_hi - c_lo):  # a coarse level: only the columns the corners need ...
        stride = integral.shape[1]  # table corner (r, c) is element r * stride + c of the flat table
        flat = integral.reshape(-1, *integral.shape[2:])
        at = (iy * stride)[:, None] + np.concatenate([ix, ix + 1])[None, :]
        upper = flat[at].astype(np.float64)  # the same arithmetic, element by element
        upper += (flat[at + stride] - upper) * fy.reshape(-1, 1, *extra)
        grid = upper[:, :n]
        grid += (upper[:, n:] - grid) * fx.reshape(1, -1, *extra)
        return grid[1:, 1:] - grid[:-1, 1:] - grid[1:, :-1] + grid[:-1, :-1]
    upper = integral[iy, c_lo:c_hi].astype(np.float64)  # ... else whole rows first (contiguous copies) ...
    upper += (integral[iy + 1, c_lo:c_hi] - upper) * fy.reshape(-1, 1, *extra)
    jx = ix - c_lo
    grid = upper[:, jx]  # ... then the columns: (rows + 1) x (cols + 1) corner integrals
    grid += (upper[:, jx + 1] - grid) * fx.reshape(1, -1, *extra)
    return grid[1:, 1:] - grid[:-1, 1:] - grid[1:, :-1] + grid[:-1, :-1]


# ---------------------------------------------------------------------------------- key-point patches (L-Net)
def keypoint_patch_boxes(points_px: np.ndarray, sides_px: np.ndarray) -> np.ndarray:
    """Integer MATLAB boxes (1-based, inclusive) of the square patches L-Net reads around key points.

    ``points_px`` N x K x 2 (0-based), ``sides_px`` N patch sides (px, rounded, at least 2). Returns
    (N * K) x 4, point-major within each detection. The patch's first 0-based column is
    round(x - side / 2), so a point decodes as side * t + that column (:func:`decode_keypoint_patches`),
    the O-Net convention of px = w * t + x1 - 1.
    """
    n, k = points_px.shape[:2]
    side = np.maximum(2, np.rint(np.asarray(sides_px, np.float64))).astype(np.int64)
    first = np.rint(points_px - side[:, None, None] / 2.0).astype(np.int64)  # N x K x 2, 0-based
    x1, y1 = first[..., 0] + 1, first[..., 1] + 1
    s = np.broadcast_to(side[:, None], (n, k))
    return np.stack([x1, y1, x1 + s - 1, y1 + s - 1], axis=-1).reshape(n * k, 4).astype(np.float64)


def decode_keypoint_patches(boxes: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """L-Net output (N x 2K: x of each patch, then y) on :func:`keypoint_patch_boxes` -> N x K x 2 points."""
    n, k = offsets.shape[0], offsets.shape[1] // 2
    b = boxes.reshape(n, k, 4)
    side = b[..., 2] - b[..., 0] + 1
    px = side * offsets[:, :k] + b[..., 0] - 1
    py = side * offsets[:, k:] + b[..., 1] - 1
    return np.stack([px, py], axis=-1)


def keypoint_targets(boxes: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
    """Training targets of :func:`decode_keypoint_patches`: truth N x K x 2 -> N x 2K (patch fractions)."""
    n, k = truth_px.shape[:2]
    b = boxes.reshape(n, k, 4)
    side = b[..., 2] - b[..., 0] + 1
    tx = (truth_px[..., 0] - (b[..., 0] - 1)) / side
    ty = (truth_px[..., 1] - (b[..., 1] - 1)) / side
    return np.concatenate([tx, ty], axis=1).astype(np.float32)


def local_part(image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image part integer MATLAB boxes cover (clipped to the image), the offset (x, y, x, y, 0) that
    moves them into it, and its integral image.

    Crops of the shifted boxes from the part are those of the boxes from the whole image (up to float
    rounding of the smaller integrals): where a box leaves the part it leaves the image, and the zero
    padding is the same.
    """
    height, width = image.shape[:2]
    c0 = min(width - 1, max(0, int(boxes[:, 0].min()) - 1))
    r0 = min(height - 1, max(0, int(boxes[:, 1].min()) - 1))
    c1 = max(c0 + 1, min(width, int(boxes[:, 2].max())))
    r1 = max(r0 + 1, min(height, int(boxes[:, 3].max())))
    part = np.ascontiguousarray(image[r0:r1, c0:c1])
    offset = np.array([[c0, r0, c0, r0, 0.0]])
    return part, offset, cv2.integral(part)

"""MTCNN cascade (P-Net -> R-Net -> O-Net) with onnxruntime, following the reference MATLAB semantics.

docs/mtcnn.md 2 is the specification: image pyramid (min size, factor 0.709, ceil level sizes, INTER_AREA on
the uint8 image), box generation (stride 2, 12-pixel cell), 'Union' NMS per scale and across scales, box
regression, squaring (rerec), zero-padded crops resized with INTER_AREA, R-Net and O-Net each run once per
image on one batch, landmark decoding from the pre-regression box, final 'Min' NMS.

Internally boxes use the MATLAB convention (1-based, inclusive), so the arithmetic matches the reference
ports exactly; :meth:`Cascade.detect` returns 0-based OpenCV pixels (DESIGN.md 5). The helpers
``square_boxes``, ``fix_boxes`` and ``crop_patches`` are public because training-data generation must
square and crop exactly the way the cascade does.

Runs any model folder that follows DESIGN.md 6 (input ``image``; outputs ``prob``, ``bbox`` and optionally
``landmarks``), with 1 (mono) or 3 (RGB) input channels read from the model.

Speed (the same detections, faster):

- ``stripe_band`` (on for the bead models through ``cascade.json``, off by default): a bead box contains
  laser-stripe pixels, so each pyramid level is resampled and scanned by P-Net only on the cells whose
  windows can touch the stripe's span (band.py) widened by ``band_margin`` window sides. The scales, the
  cells' values (an even start and an even interior length keep the stride-2 grid and the ceil-mode pooling
  exact) and the boxes are those of the whole image; no stripe found: the whole image is scanned.
  :meth:`Cascade.detect_in` restricts the scan to a region the same way (the stereo search).
- Per-column tiles (``band_tiles``): the band also records the stripe's rows per 16-column block, so each
  level is scanned as a staircase of column tiles, each with the rows its own columns' windows need (every
  cell touching a block once, gaps of a broken stripe bridged), not as one rectangle as tall as a tilted or
  curved stripe's whole row span. Tiles merge while one P-Net run is cheaper than two.
- Band levels are INTER_AREA resamples read off the integral image (``area_level``); R-Net / O-Net crops
  of boxes at least the patch size likewise, all at once (``crop_patches``).
- 'Union' NMS in OpenCV with identical results; R-Net / O-Net batches run in chunks of 32 (cache).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort

from station.errors import ErrorCode, InputError, StationError
from station.measure.band import BandSettings, StripeBand, find_stripe_band

STAGES = ("pnet", "rnet", "onet")
PNET_STRIDE_PX = 2
PNET_CELL_PX = 12
DEFAULT_FACTOR = 0.709
DEFAULT_THRESHOLDS = (0.6, 0.7, 0.7)
DEFAULT_MIN_SIZE_PX = 20.0
SETTINGS_FILE = "cascade.json"
MAX_BATCH = 32  # a batch runs in chunks this big: 100+ R-Net crops at once spill the L2 cache (+10 % time)
DEFAULT_BAND_MARGIN = 0.5  # stripe band: windows within this many window sides of the stripe are scanned


def default_model_dir() -> Path:
    """The shipped bead models (station/measure/models)."""
    return Path(__file__).resolve().parent / "models"


@dataclass(frozen=True)
class Detection:
    """One detected object in 0-based pixels: box (x1, y1, x2, y2), score, key points A..E (5 x 2)."""

    box_px: tuple[float, float, float, float]
    score: float
    keypoints_px: np.ndarray | None

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"box": [float(v) for v in self.box_px], "score": float(self.score)}
        if self.keypoints_px is not None:
            doc["landmarks"] = [[float(x), float(y)] for x, y in self.keypoints_px]
        return doc


def read_settings(model_dir: Path) -> dict[str, Any]:
    """Cascade defaults shipped beside the models (``cascade.json``), else the MATLAB demo's defaults.

    The bead models record the min size that suits the bead sizes they were trained on, and switch the
    stripe band on (P-Net only where a window can touch the laser stripe; off for other models, e.g. faces).
    """
    settings: dict[str, Any] = {
        "min_size_px": DEFAULT_MIN_SIZE_PX,
        "thresholds": list(DEFAULT_THRESHOLDS),
        "factor": DEFAULT_FACTOR,
        "stripe_band": False,
        "band_margin": DEFAULT_BAND_MARGIN,
    }
    path = model_dir / SETTINGS_FILE
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StationError(f"cannot read {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn") from exc
        if not isinstance(doc, dict):
            raise StationError(f"{path}: expected a JSON object", code=ErrorCode.CONFIG, device="mtcnn")
        keys = ("min_size_px", "thresholds", "factor", "stripe_band", "band_margin")
        settings.update({k: doc[k] for k in keys if k in doc})
    return settings


# ---------------------------------------------------------------------------------------------- box helpers
def nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, method: str = "Union") -> np.ndarray:
    """Greedy NMS with +1 areas (MATLAB nms.m); returns kept indices, highest score first.

    A box survives when its overlap with every kept box is <= threshold. 'Min' divides the intersection by
    the smaller area. 'Union' runs in OpenCV's NMS when it gives the same answer: OpenCV's IoU without +1
    of boxes one pixel wider is the +1 IoU, it keeps the same "<= threshold" boxes, and it breaks score ties
    by the lowest index where MATLAB takes the highest, so the boxes go in reversed.
    """
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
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
    if not (np.array_equal(s32, scores) and bool(np.all(s32 > 0.0))):
        return None
    rev = boxes[::-1, :4].astype(np.float64)
    w = rev[:, 2] - rev[:, 0] + 1.0
    h = rev[:, 3] - rev[:, 1] + 1.0
    if not (bool(np.all(w > 0.0)) and bool(np.all(h > 0.0))):
        return None
    rects = np.column_stack([rev[:, 0], rev[:, 1], w, h])
    found = cv2.dnn.NMSBoxes(rects, s32[::-1].copy(), 0.0, float(threshold))  # type: ignore[arg-type]
    kept = np.asarray(found, dtype=np.intp)
    return (boxes.shape[0] - 1 - kept.ravel()).astype(np.intp)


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
        if table.ndim == 2:
            table = table[:, :, None]
        k = np.nonzero(big)[0]
        steps = np.arange(size_px + 1, dtype=np.float64)
        sx, sy = w[k] / size_px, h[k] / size_px
        pos_x = np.clip((ib[k, 0] - 1)[:, None] + steps[None, :] * sx[:, None], 0.0, float(width))
        pos_y = np.clip((ib[k, 1] - 1)[:, None] + steps[None, :] * sy[:, None], 0.0, float(height))
        ix = np.minimum(np.floor(pos_x).astype(np.intp), width - 1)
        iy = np.minimum(np.floor(pos_y).astype(np.intp), height - 1)
        wx = (pos_x - ix)[:, None, :, None]
        wy = (pos_y - iy)[:, :, None, None]
        r0, c0 = iy[:, :, None], ix[:, None, :]
        r1, c1 = r0 + 1, c0 + 1
        top = table[r0, c0].astype(np.float64)
        top += (table[r0, c1] - top) * wx
        bottom = table[r1, c0].astype(np.float64)
        bottom += (table[r1, c1] - bottom) * wx
        grid = top + (bottom - top) * wy  # N x (size + 1) x (size + 1) x C corner integrals
        area = grid[:, 1:, 1:] - grid[:, :-1, 1:] - grid[:, 1:, :-1] + grid[:, :-1, :-1]
        out[k] = area / (sx * sy)[:, None, None, None]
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
    score = prob[rows, cols]
    offsets = reg[:, rows, cols].T
    rows = rows + row_offset
    cols = cols + col_offset
    x1 = np.trunc((PNET_STRIDE_PX * cols + 1) / scale)
    y1 = np.trunc((PNET_STRIDE_PX * rows + 1) / scale)
    x2 = np.trunc((PNET_STRIDE_PX * cols + PNET_CELL_PX) / scale)
    y2 = np.trunc((PNET_STRIDE_PX * rows + PNET_CELL_PX) / scale)
    return np.column_stack([x1, y1, x2, y2, score, offsets])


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


def _merge_tiles(
    spans: list[tuple[int, int] | None], k0: list[int], k1: list[int]
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Chunks (rows spans[i], cell columns k0[i]..k1[i]) merged left to right while that is cheaper."""

    def cost(r0: int, r1: int, c0: int, c1: int) -> int:  # level pixels P-Net reads, plus the run overhead
        return (PNET_STRIDE_PX * (r1 - r0) + PNET_CELL_PX) * (
            PNET_STRIDE_PX * (c1 - c0) + PNET_CELL_PX
        ) + TILE_OVERHEAD_PX

    tiles: list[tuple[int, int, int, int]] = []
    for span, c0, c1 in zip(spans, k0, k1, strict=True):
        assert span is not None
        r0, r1 = span
        if tiles:
            p0, p1, q0, q1 = tiles[-1]
            m0, m1 = min(p0, r0), max(p1, r1)
            if cost(m0, m1, q0, c1) <= cost(p0, p1, q0, q1) + cost(r0, r1, c0, c1):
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

    def corners(start: int, stop: int, step: float, size: int) -> tuple[np.ndarray, np.ndarray]:
        pos = np.minimum(np.arange(start, stop + 1, dtype=np.float64) * step, float(size))
        idx = np.minimum(np.floor(pos).astype(np.intp), size - 1)
        return idx, pos - idx

    iy, fy = corners(rows[0], rows[1], sy, height)
    ix, fx = corners(cols[0], cols[1], sx, width)
    area = _box_integrals(integral, iy, fy, ix, fx)
    # round half to even and saturate, as OpenCV's INTER_AREA does for uint8 (area >= 0 up to rounding)
    return cv2.convertScaleAbs(area, alpha=1.0 / (sy * sx)).reshape(area.shape)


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
        cols = np.concatenate([ix, ix + 1])[None, :]
        upper = integral[iy[:, None], cols].astype(np.float64)  # the same arithmetic, element by element
        upper += (integral[(iy + 1)[:, None], cols] - upper) * fy.reshape(-1, 1, *extra)
        grid = upper[:, :n]
        grid += (upper[:, n:] - grid) * fx.reshape(1, -1, *extra)
        return grid[1:, 1:] - grid[:-1, 1:] - grid[1:, :-1] + grid[:-1, :-1]
    upper = integral[iy, c_lo:c_hi].astype(np.float64)  # ... else whole rows first (contiguous copies) ...
    upper += (integral[iy + 1, c_lo:c_hi] - upper) * fy.reshape(-1, 1, *extra)
    jx = ix - c_lo
    grid = upper[:, jx]  # ... then the columns: (rows + 1) x (cols + 1) corner integrals
    grid += (upper[:, jx + 1] - grid) * fx.reshape(1, -1, *extra)
    return grid[1:, 1:] - grid[:-1, 1:] - grid[1:, :-1] + grid[:-1, :-1]


# --------------------------------------------------------------------------------------------------- runtime
def _session(path: Path, intra_op_threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types; wrap at the boundary
        raise StationError(
            f"cannot load ONNX model {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
        ) from exc


class _Net:
    """One stage's session plus the output names it has (landmarks optional)."""

    def __init__(self, path: Path, intra_op_threads: int) -> None:
        if not path.is_file():
            raise StationError(f"missing model file {path}", code=ErrorCode.CONFIG, device="mtcnn")
        self.session = _session(path, intra_op_threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != "image":
            raise StationError(f"{path}: expected one input named 'image'", code=ErrorCode.CONFIG)
        self.channels = int(inputs[0].shape[1])
        names = [o.name for o in self.session.get_outputs()]
        if "prob" not in names or "bbox" not in names:
            raise StationError(
                f"{path}: outputs must include 'prob' and 'bbox', got {names}", code=ErrorCode.CONFIG
            )
        self.has_landmarks = "landmarks" in names
        self.outputs = ["prob", "bbox"] + (["landmarks"] if self.has_landmarks else [])

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        results: list[list[np.ndarray]] = [[] for _ in self.outputs]
        for start in range(0, batch.shape[0], MAX_BATCH):
            chunk = self.session.run(self.outputs, {"image": batch[start : start + MAX_BATCH]})
            for store, value in zip(results, chunk, strict=True):
                store.append(np.asarray(value))
        return [np.concatenate(r, axis=0) for r in results]


class Cascade:
    """P-Net, R-Net and O-Net sessions built once; :meth:`detect` runs one image through all three."""

    def __init__(
        self,
        model_dir: Path | str | None = None,
        *,
        min_size_px: float | None = None,
        thresholds: Sequence[float] | None = None,
        factor: float | None = None,
        intra_op_threads: int = 1,
        stripe_band: bool | None = None,
        band_margin: float | None = None,
    ) -> None:
        folder = Path(model_dir) if model_dir is not None else default_model_dir()
        defaults = read_settings(folder)
        min_size_px = float(defaults["min_size_px"] if min_size_px is None else min_size_px)
        thresholds = tuple(defaults["thresholds"] if thresholds is None else thresholds)
        factor = float(defaults["factor"] if factor is None else factor)
        stripe_band = bool(defaults["stripe_band"] if stripe_band is None else stripe_band)
        band_margin = float(defaults["band_margin"] if band_margin is None else band_margin)
        if not 0.0 <= band_margin <= 10.0:
            raise InputError(f"band_margin must lie in [0, 10] window sides, got {band_margin}")
        if len(thresholds) != 3:
            raise InputError(f"thresholds must be 3 values (P R O), got {list(thresholds)}")
        if min_size_px < PNET_CELL_PX:
            raise InputError(f"min_size_px must be >= {PNET_CELL_PX}, got {min_size_px}")
        if not 0.0 < factor < 1.0:
            raise InputError(f"factor must lie in (0, 1), got {factor}")
        self.model_dir = folder
        self.min_size_px = float(min_size_px)
        self.thresholds = tuple(float(t) for t in thresholds)
        self.factor = float(factor)
        self.stripe_band = stripe_band
        self.band_margin = band_margin
        self.band_settings = BandSettings()
        self.last_band: StripeBand | None = None  # the band the last stage1 used (None: whole image)
        self.pnet, self.rnet, self.onet = (_Net(folder / f"{s}.onnx", intra_op_threads) for s in STAGES)
        self.channels = self.pnet.channels
        if {self.rnet.channels, self.onet.channels} != {self.channels}:
            raise StationError(
                f"{folder}: the three models disagree on the channel count", code=ErrorCode.CONFIG
            )

    # -- stages (public so training can mine the detections of the earlier stages) --------------------
    def prepare(self, image: np.ndarray) -> np.ndarray:
        """Check the image and bring it to the model's channel count (grey or RGB), uint8."""
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise InputError("image must be a uint8 H x W (mono) or H x W x 3 array")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if self.channels == 1:
            return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return image

    def find_band(self, image: np.ndarray) -> StripeBand | None:
        """The laser stripe's span in a prepared image (None: no stripe found, or the option is off)."""
        if not self.stripe_band or image.shape[0] < 2:
            return None
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        return find_stripe_band(np.asarray(grey, dtype=np.uint8), self.band_settings)

    def stage1(
        self, image: np.ndarray, band: StripeBand | bool | None = True, integral: np.ndarray | None = None
    ) -> np.ndarray:
        """P-Net over the pyramid -> calibrated, squared, fixed boxes (N x 5: x1 y1 x2 y2 score, 1-based).

        With ``stripe_band`` on, each level is resampled and scanned only where a window can touch the
        stripe (``band``: True finds it here, a StripeBand is used as given, None scans the whole image).
        The pyramid scales, the cells' values and the box arithmetic are those of the whole image.
        ``integral``: ``cv2.integral(image)`` if the caller has it.
        """
        if band is True:
            band = self.find_band(image)
        elif band is False:
            band = None
        self.last_band = band
        height, width = image.shape[:2]
        found: list[np.ndarray] = []
        if band is not None and integral is None:
            integral = cv2.integral(image)
        for scale in pyramid_scales(height, width, self.min_size_px, self.factor):
            hs, ws = math.ceil(height * scale), math.ceil(width * scale)
            if band is None or integral is None:
                level = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
                boxes = self._pnet_boxes(level, scale, 0, 0)
            else:
                margin = self.band_margin * PNET_CELL_PX / scale
                parts = []
                for r_cells, c_cells in band_tiles(band, (height, width), (hs, ws), margin):
                    rows = cells_to_level_span(*r_cells, hs)
                    cols = cells_to_level_span(*c_cells, ws)
                    level = area_level(integral, (hs, ws), rows, cols)
                    parts.append(self._pnet_boxes(level, scale, r_cells[0], c_cells[0]))
                if not parts:
                    continue
                boxes = np.concatenate(parts, axis=0)
                if len(parts) > 1:  # the whole map's row-major cell order (NMS breaks score ties by it)
                    boxes = boxes[np.lexsort((boxes[:, 0], boxes[:, 1]))]
            if boxes.shape[0]:
                boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.5, "Union")]
                found.append(boxes)
        if not found:
            return np.zeros((0, 5))
        boxes = np.concatenate(found, axis=0)
        boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.7, "Union")]
        calibrated = regress(boxes[:, :4], boxes[:, 5:9], plus_one=False)
        return np.column_stack([fix_boxes(square_boxes(calibrated)), boxes[:, 4]])

    def _pnet_boxes(self, level: np.ndarray, scale: float, r_first: int, c_first: int) -> np.ndarray:
        """P-Net on (a part of) one pyramid level -> generate_boxes rows in the whole level's cells."""
        level = level.reshape(level.shape[0], level.shape[1], -1)
        prob, reg = self.pnet.run(normalise(level[None]))[:2]
        return generate_boxes(prob[0, 1], reg[0], scale, self.thresholds[0], r_first, c_first)

    def stage2(self, image: np.ndarray, boxes: np.ndarray, integral: np.ndarray | None = None) -> np.ndarray:
        """R-Net on one batch of 24 x 24 crops -> regressed, squared boxes (N x 5, 1-based, not yet fixed)."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5))
        prob, reg = self.rnet.run(normalise(crop_patches(image, boxes, 24, integral)))[:2]
        score = prob[:, 1]
        keep = score > self.thresholds[1]
        kept, score, reg = boxes[keep, :4], score[keep], reg[keep]
        order = nms(kept, score, 0.7, "Union")
        kept, score, reg = kept[order], score[order], reg[order]
        return np.column_stack([square_boxes(regress(kept, reg, plus_one=True)), score])

    def stage3(
        self, image: np.ndarray, boxes: np.ndarray, integral: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """O-Net on one batch of 48 x 48 crops -> final boxes (N x 5, 1-based) and key points (N x 5 x 2)."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5)), (np.zeros((0, 5, 2)) if self.onet.has_landmarks else None)
        fixed = fix_boxes(boxes[:, :4])
        out = self.onet.run(normalise(crop_patches(image, fixed, 48, integral)))
        prob, reg = out[0], out[1]
        score = prob[:, 1]
        keep = score > self.thresholds[2]
        kept, score, reg = fixed[keep], score[keep], reg[keep]
        points: np.ndarray | None = None
        if self.onet.has_landmarks:
            lm = out[2][keep]
            w = (kept[:, 2] - kept[:, 0] + 1)[:, None]
            h = (kept[:, 3] - kept[:, 1] + 1)[:, None]
            px = w * lm[:, :5] + kept[:, 0:1] - 1
            py = h * lm[:, 5:] + kept[:, 1:2] - 1
            points = np.stack([px, py], axis=2)
        final = regress(kept, reg, plus_one=True)
        order = nms(final, score, 0.7, "Min")
        final, score = final[order], score[order]
        if points is not None:
            points = points[order]
        return np.column_stack([final, score]), points

    def detect(self, image_u8: np.ndarray) -> list[Detection]:
        """Detections in 0-based pixels, highest score first."""
        return self._detect(self.prepare(image_u8), True)

    def detect_in(
        self, image_u8: np.ndarray, region_px: tuple[float, float, float, float]
    ) -> list[Detection]:
        """Detections whose P-Net windows can touch ``region_px`` (x1, y1, x2, y2, 0-based, inclusive).

        For a search already narrowed down, e.g. where a box seen by the other camera of a stereo pair can
        appear (pipeline.py). The whole cascade runs as in :meth:`detect`, on the same pyramid, with P-Net
        restricted to the region (to the laser stripe inside it with ``stripe_band``; the whole region when
        no stripe is found there).
        """
        image = self.prepare(image_u8)
        height, width = image.shape[:2]
        x1, y1 = max(0, math.floor(region_px[0])), max(0, math.floor(region_px[1]))
        x2, y2 = min(width - 1, math.ceil(region_px[2])), min(height - 1, math.ceil(region_px[3]))
        if x2 < x1 or y2 < y1:
            return []
        band = StripeBand(row0=y1, row1=y2, col0=x1, col1=x2, threshold_grey=0.0, groups_used=0)
        if self.stripe_band and y2 > y1:
            grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
            crop = np.asarray(grey[y1 : y2 + 1, x1 : x2 + 1], dtype=np.uint8)
            local = find_stripe_band(crop, self.band_settings)
            if local is not None:
                band = replace(
                    local,
                    row0=local.row0 + y1,
                    row1=local.row1 + y1,
                    col0=local.col0 + x1,
                    col1=local.col1 + x1,
                    blocks=None if local.blocks is None else local.blocks + np.array([x1, x1, y1, y1]),
                )
        return self._detect(image, band)

    def _detect(self, image: np.ndarray, band: StripeBand | bool | None) -> list[Detection]:
        integral = cv2.integral(image)  # shared: banded pyramid levels and the R-Net / O-Net crops
        boxes = self.stage2(image, self.stage1(image, band, integral), integral)
        boxes, points = self.stage3(image, boxes, integral)
        result: list[Detection] = []
        for k in range(boxes.shape[0]):
            x1, y1, x2, y2 = (float(v) - 1.0 for v in boxes[k, :4])
            kp = None if points is None else points[k].astype(np.float64)
            result.append(Detection(box_px=(x1, y1, x2, y2), score=float(boxes[k, 4]), keypoints_px=kp))
        result.sort(key=lambda d: -d.score)
        return result

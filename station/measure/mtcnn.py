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
- Tuned graphs (``tune_graph``, bit-identical outputs): the sessions run an in-memory rewrite of each .onnx
  file without onnxruntime's slow PRelu kernel and without the heads the cascade does not read; P-Net's
  class and box heads are one Conv without the map-wide Softmax, which then runs once per image on the
  cells that can pass the threshold only.
- ``max_size_px`` (``cascade.json``; None by default, i.e. every level as published): levels whose P-Net
  window is larger than this are not scanned (the bead models: 2 x the widest bead).

Not the published cascade: :meth:`Cascade.detect_near` runs R-Net and O-Net alone on squares of a size the
other camera of a stereo pair has already seen, where the stripe crosses its epipolar band (half the time
of :meth:`Cascade.detect_in`; other boxes than it finds, so pipeline.py uses it only when asked).
"""

from __future__ import annotations

import functools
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
# P-Net cells whose logit difference is this far below the threshold's logit still get the exact Softmax:
# onnxruntime's float32 Softmax is off the exact sigmoid by ~1e-7, i.e. ~1e-6 in the logit
LOGIT_MARGIN = 1e-3
DEFAULT_BAND_MARGIN = 0.5  # stripe band: windows within this many window sides of the stripe are scanned
NEAR_SHIFT = 0.25  # detect_near: the squares beside the central one are this many sides off it
# keypoint boxes: final boxes overlapping by more than this share of the smaller one are one bead (a laser
# line crosses a seam once); on 300 rendered pairs 0.3 removed duplicates without losing a bead
KEYPOINT_BOX_NMS = 0.3


_Cells = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # rows, cols, class values, box offsets


def default_model_dir() -> Path:
    """The shipped bead models (station/measure/models)."""
    return Path(__file__).resolve().parent / "models"


@dataclass(frozen=True)
class Detection:
    """One detected object in 0-based pixels: box (x1, y1, x2, y2), score, key points A..E (5 x 2)."""

    box_px: tuple[float, float, float, float]
    score: float
    keypoints_px: np.ndarray | None
    # O-Net's regressed box where ``box_px`` frames the key points instead (``keypoint_box_margin_px``)
    regressed_box_px: tuple[float, float, float, float] | None = None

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
        "max_size_px": None,
        "keypoint_box_margin_px": None,
    }
    path = model_dir / SETTINGS_FILE
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StationError(f"cannot read {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn") from exc
        if not isinstance(doc, dict):
            raise StationError(f"{path}: expected a JSON object", code=ErrorCode.CONFIG, device="mtcnn")
        keys = (
            "min_size_px",
            "thresholds",
            "factor",
            "stripe_band",
            "band_margin",
            "max_size_px",
            "keypoint_box_margin_px",
        )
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
    rows: np.ndarray, cols: np.ndarray, score: np.ndarray, offsets: np.ndarray, scale: float
) -> np.ndarray:
    """Cells (row, column of a level's map) -> rows (x1, y1, x2, y2, score, dx1, dy1, dx2, dy2), 1-based."""
    out = np.empty((rows.size, 9), dtype=np.float64)
    out[:, 0] = np.trunc((PNET_STRIDE_PX * cols + 1) / scale)
    out[:, 1] = np.trunc((PNET_STRIDE_PX * rows + 1) / scale)
    out[:, 2] = np.trunc((PNET_STRIDE_PX * cols + PNET_CELL_PX) / scale)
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


# ------------------------------------------------------------------------------------ exact graph tuning
# Why: onnxruntime runs PRelu as a generic broadcasting kernel that cannot join the blocked (NCHWc)
# convolutions (up to a third of a net's time, data dependent). The sessions therefore run a rewritten
# copy of each graph (made in memory; the .onnx files stay as shipped) that computes bit-identical outputs:
# - PRelu before a MaxPool moves behind it when every slope is >= 0 (a non-decreasing function commutes
#   with max), so it runs on a quarter of the values;
# - PRelu(x, a) becomes Max(x, a x) when a <= 1, else Relu(x) + a Min(x, 0) (the same products);
# - heads the cascade does not read (P-Net / R-Net landmarks) are dropped;
# - P-Net's class and box heads become one Conv without the map-wide Softmax (``merge_heads``);
# - R-Net's 28 conv1 channels get 4 zero filters, so the blocked layout needs no conversions
#   (``pad_channels``; kept only where a check run gives the same bits).
# The graph is edited at the protobuf level so the runtime needs no onnx package.
_ONNX_FLOAT = 1  # TensorProto.FLOAT


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _fields(data: bytes) -> list[tuple[int, int, bytes, bytes]]:
    """A protobuf message's fields in order: (number, wire type, payload, the field's whole encoding)."""
    out = []
    pos = 0
    while pos < len(data):
        start = pos
        key, pos = _read_varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            end = _read_varint(data, pos)[1]
        elif wire == 1:
            end = pos + 8
        elif wire == 5:
            end = pos + 4
        elif wire == 2:
            length, pos = _read_varint(data, pos)
            end = pos + length
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if end > len(data):
            raise ValueError("truncated protobuf message")
        out.append((number, wire, data[pos:end], data[start:end]))
        pos = end
    return out


def _len_field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


@dataclass
class _GraphNode:
    """A NodeProto: the fields the rewrite reads, the others (attributes, domain ...) kept as encoded."""

    op_type: str
    inputs: list[str]
    outputs: list[str]
    name: str = ""
    other: bytes = b""  # the encoded fields other than input (1), output (2), name (3), op_type (4)

    @classmethod
    def parse(cls, data: bytes) -> _GraphNode:
        node = cls("", [], [])
        rest = []
        for number, wire, payload, whole in _fields(data):
            if wire == 2 and number == 1:
                node.inputs.append(payload.decode())
            elif wire == 2 and number == 2:
                node.outputs.append(payload.decode())
            elif wire == 2 and number == 3:
                node.name = payload.decode()
            elif wire == 2 and number == 4:
                node.op_type = payload.decode()
            else:
                rest.append(whole)
        node.other = b"".join(rest)
        return node

    def encode(self) -> bytes:
        parts = [_len_field(1, s.encode()) for s in self.inputs]
        parts += [_len_field(2, s.encode()) for s in self.outputs]
        parts += [_len_field(3, self.name.encode()), _len_field(4, self.op_type.encode()), self.other]
        return b"".join(parts)


def _tensor_name(data: bytes) -> str:
    return next((p.decode() for n, w, p, _ in _fields(data) if n == 8 and w == 2), "")


def _float_tensor(data: bytes) -> np.ndarray | None:
    """A float32 TensorProto's values with their shape (None: another type or layout)."""
    dims: list[int] = []
    dtype, raw, floats = 0, b"", []
    for number, wire, payload, _ in _fields(data):
        if number == 1 and wire == 0:
            dims.append(_read_varint(payload, 0)[0])
        elif number == 1 and wire == 2:
            pos = 0
            while pos < len(payload):
                value, pos = _read_varint(payload, pos)
                dims.append(value)
        elif number == 2 and wire == 0:
            dtype = _read_varint(payload, 0)[0]
        elif number == 9 and wire == 2:
            raw = payload
        elif number == 4 and wire in (2, 5):  # packed, or one fixed32 per value
            floats.append(payload)
    if dtype != _ONNX_FLOAT:
        return None
    values = np.frombuffer(raw if raw else b"".join(floats), dtype="<f4")
    if values.size != math.prod(dims):
        return None
    return values.reshape(dims).astype(np.float32)


def _float_initializer(name: str, values: np.ndarray) -> bytes:
    """A float32 TensorProto (dims, data_type, name, raw_data)."""
    body = b"".join(_varint(1 << 3) + _varint(d) for d in values.shape)
    body += _varint(2 << 3) + _varint(_ONNX_FLOAT)
    body += _len_field(8, name.encode()) + _len_field(9, values.astype("<f4").tobytes())
    return body


def _channel_slopes(slopes: np.ndarray | None) -> bool:
    """Slopes that vary over the channel axis only (C x 1 x 1, or one value): PRelu commutes with pooling."""
    return slopes is not None and (slopes.size == 1 or (slopes.ndim == 3 and slopes.shape[1:] == (1, 1)))


HEADS_OUTPUT = "heads"  # a tuned P-Net's one output: 2 class logits, then the 4 box offsets


def tune_graph(
    model: bytes, drop_outputs: Sequence[str] = (), merge_heads: bool = False, pad_channels: bool = False
) -> bytes:
    """An ONNX model (serialised) rewritten to run faster with the same results (see the section notes).

    ``drop_outputs``: graph outputs not wanted (absent ones are ignored); nodes feeding only them go too.
    ``merge_heads``: where ``prob`` is the Softmax of a 1 x 1 Conv beside the ``bbox`` Conv on the same
    features (P-Net), both become one Conv whose output ``heads`` holds the class logits then the box
    offsets: one head and no Softmax over the whole map (:class:`_Net` applies it to the cells it needs).
    ``pad_channels``: see :func:`_pad_conv_channels` (:class:`_Net` checks the result bit for bit).
    """
    top = _fields(model)
    graph_at = next((k for k, f in enumerate(top) if f[0] == 7 and f[1] == 2), None)
    if graph_at is None:
        raise ValueError("not an ONNX model: no graph")
    graph = _fields(top[graph_at][2])
    nodes = [_GraphNode.parse(f[2]) for f in graph if f[0] == 1 and f[1] == 2]
    inits = {_tensor_name(f[2]): f[2] for f in graph if f[0] == 5 and f[1] == 2}
    out_fields = [f for f in graph if f[0] == 12 and f[1] == 2]
    out_names = [_tensor_name_of_value(f[2]) for f in out_fields]
    keep = set(out_names) - set(drop_outputs)
    needed = set(keep)
    kept_nodes: list[_GraphNode] = []
    for node in reversed(nodes):  # ONNX nodes are in topological order
        if needed.intersection(node.outputs):
            kept_nodes.append(node)
            needed.update(node.inputs)
    nodes = kept_nodes[::-1]
    new_inits: dict[str, bytes] = {}
    new_outputs: list[bytes] = []
    merged = _merge_heads(nodes, inits) if merge_heads and {"prob", "bbox"} <= keep else None
    if merged is not None:
        nodes, new_inits = merged
        keep = (keep - {"prob", "bbox"}) | {HEADS_OUTPUT}
        new_outputs.append(_float_value_info(HEADS_OUTPUT, None))
    slopes = {
        n.inputs[1]: _float_tensor(inits[n.inputs[1]])
        for n in nodes
        if n.op_type == "PRelu" and len(n.inputs) == 2 and n.inputs[1] in inits
    }
    if pad_channels:
        nodes, padded = _pad_conv_channels(nodes, inits, slopes, keep)
        new_inits.update(padded)
    nodes = _pool_before_prelu(nodes, slopes, keep)
    rewritten: list[_GraphNode] = []
    for node in nodes:
        a = slopes.get(node.inputs[1]) if node.op_type == "PRelu" and len(node.inputs) == 2 else None
        if a is None or len(node.outputs) != 1:
            rewritten.append(node)
            continue
        (x, slope), (y,), tag = node.inputs, node.outputs, f"tuned/{node.outputs[0]}"
        if float(a.max()) <= 1.0:  # a x <= x for x >= 0 and a x >= x for x < 0 (negative a too)
            rewritten += [
                _GraphNode("Mul", [x, slope], [tag + "/ax"], tag + "/mul"),
                _GraphNode("Max", [x, tag + "/ax"], [y], tag + "/max"),
            ]
        else:  # x > 0: x + a 0; else 0 + a x
            zero = "tuned/zero"
            new_inits[zero] = _float_initializer(zero, np.zeros((), np.float32))
            rewritten += [
                _GraphNode("Relu", [x], [tag + "/pos"], tag + "/relu"),
                _GraphNode("Min", [x, zero], [tag + "/neg"], tag + "/min"),
                _GraphNode("Mul", [tag + "/neg", slope], [tag + "/aneg"], tag + "/mul"),
                _GraphNode("Add", [tag + "/pos", tag + "/aneg"], [y], tag + "/add"),
            ]
    used = {i for n in rewritten for i in n.inputs}
    produced = {o for n in rewritten for o in n.outputs}
    graph_inputs = {_tensor_name_of_value(f[2]) for f in graph if f[0] == 11 and f[1] == 2}
    body = [_len_field(1, n.encode()) for n in rewritten]
    for number, wire, payload, whole in graph:
        if wire == 2 and number == 1:
            continue
        if wire == 2 and number == 5 and _tensor_name(payload) not in used | graph_inputs:
            continue  # an initializer of a dropped head (onnxruntime would warn about it)
        if wire == 2 and number == 13 and _tensor_name_of_value(payload) not in produced:
            continue  # shape information of a tensor the rewrite renamed or dropped
        if wire == 2 and number == 12 and _tensor_name_of_value(payload) not in keep:
            continue
        body.append(whole)
    body += [_len_field(5, t) for t in new_inits.values()] + [_len_field(12, v) for v in new_outputs]
    new_graph = _len_field(7, b"".join(body))
    return b"".join(new_graph if k == graph_at else f[3] for k, f in enumerate(top))


NCHWC_BLOCK = 8  # onnxruntime's blocked layout on AVX2 (16 on AVX-512, a multiple of 8)


def _int_attribute(node: _GraphNode, name: str) -> int | None:
    """An INT attribute of a node (None: absent)."""
    for number, wire, payload, _ in _fields(node.other):
        if number == 5 and wire == 2:
            fields = _fields(payload)
            if any(n == 1 and p == name.encode() for n, _, p, _ in fields):
                return next((_read_varint(p, 0)[0] for n, w, p, _ in fields if n == 3 and w == 0), None)
    return None


def _pad_conv_channels(
    nodes: list[_GraphNode],
    inits: dict[str, bytes],
    slopes: dict[str, np.ndarray | None],
    graph_outputs: set[str],
) -> tuple[list[_GraphNode], dict[str, bytes]]:
    """Conv -> (MaxPool, PRelu)* -> Conv with C > 16 channels between them, C not a multiple of NCHWC_BLOCK:
    the first Conv gets zero filters up to the next multiple, the second zero weights for them.

    Why: onnxruntime keeps such a C in its blocked layout only for the second Conv (padding the channels
    with zeros itself), so it converts the first Conv's output back and forth around the pools (R-Net's 28
    channels: a tenth of its time). With the zero channels in the graph the layout stays blocked; the
    second Conv sees the same numbers in the same layout (its own padding were zeros too).
    """
    readers: dict[str, list[_GraphNode]] = {}
    for node in nodes:
        for name in node.inputs:
            readers.setdefault(name, []).append(node)
    new: dict[str, bytes] = {}
    renamed: dict[int, list[str]] = {}  # id(node) -> its new inputs
    for first in nodes:
        if first.op_type != "Conv" or len(first.inputs) != 3 or len(first.outputs) != 1:
            continue
        w_a, b_a = (_float_tensor(inits.get(n, b"")) for n in first.inputs[1:])
        if w_a is None or b_a is None or w_a.ndim != 4 or b_a.shape != (w_a.shape[0],):
            continue
        channels = w_a.shape[0]
        extra = -channels % NCHWC_BLOCK
        if channels <= 16 or extra == 0 or (_int_attribute(first, "group") or 1) != 1:
            continue
        chain, out = [], first.outputs[0]
        while len(readers.get(out, [])) == 1 and out not in graph_outputs:
            nxt = readers[out][0]
            if nxt.op_type not in ("MaxPool", "PRelu") or nxt.inputs[0] != out or len(nxt.outputs) != 1:
                break
            chain.append(nxt)
            out = nxt.outputs[0]
        users = readers.get(out, [])
        if not chain or len(users) != 1 or out in graph_outputs or users[0].op_type != "Conv":
            continue
        second = users[0]
        if id(first) in renamed or id(second) in renamed:
            continue  # already part of another padded pair
        w_b = _float_tensor(inits.get(second.inputs[1], b"")) if len(second.inputs) >= 2 else None
        if (
            w_b is None
            or w_b.ndim != 4
            or w_b.shape[1] != channels
            or (_int_attribute(second, "group") or 1) != 1
        ):
            continue
        prelus = [n for n in chain if n.op_type == "PRelu"]
        if any(len(n.inputs) != 2 or slopes.get(n.inputs[1]) is None for n in prelus):
            continue
        a_list = [slopes[n.inputs[1]] for n in prelus]
        if any(a is None or a.shape != (channels, 1, 1) for a in a_list):
            continue
        tag = f"tuned/pad/{first.outputs[0]}"
        arrays = {
            tag + "/w_a": np.concatenate([w_a, np.zeros((extra, *w_a.shape[1:]), np.float32)]),
            tag + "/b_a": np.concatenate([b_a, np.zeros(extra, np.float32)]),
            tag + "/w_b": np.concatenate(
                [w_b, np.zeros((w_b.shape[0], extra, *w_b.shape[2:]), np.float32)], 1
            ),
        }
        renamed[id(first)] = [first.inputs[0], tag + "/w_a", tag + "/b_a"]
        renamed[id(second)] = [second.inputs[0], tag + "/w_b", *second.inputs[2:]]
        for k, node in enumerate(prelus):
            a = slopes[node.inputs[1]]
            assert a is not None
            name = f"{tag}/slope{k}"
            arrays[name] = np.concatenate([a, np.zeros((extra, 1, 1), np.float32)])  # 0: PReLU(0) = 0
            slopes[name] = arrays[name]
            renamed[id(node)] = [node.inputs[0], name]
        new.update({name: _float_initializer(name, value) for name, value in arrays.items()})
    out_nodes = [
        _GraphNode(n.op_type, renamed[id(n)], n.outputs, n.name, n.other) if id(n) in renamed else n
        for n in nodes
    ]
    return out_nodes, new


def _merge_heads(
    nodes: list[_GraphNode], inits: dict[str, bytes]
) -> tuple[list[_GraphNode], dict[str, bytes]] | None:
    """prob = Softmax(Conv_c(x)) and bbox = Conv_b(x) -> heads = Conv(x, [W_c; W_b], [b_c; b_b]), or None."""
    producer = {o: n for n in nodes for o in n.outputs}
    soft, box = producer.get("prob"), producer.get("bbox")
    if soft is None or box is None or soft.op_type != "Softmax" or box.op_type != "Conv" or not soft.inputs:
        return None
    cls = producer.get(soft.inputs[0])
    if cls is None or cls.op_type != "Conv" or len(cls.inputs) != 3 or len(box.inputs) != 3:
        return None
    if cls.inputs[0] != box.inputs[0] or cls.other != box.other:
        return None
    if any(cls.outputs[0] in n.inputs for n in nodes if n is not soft):
        return None
    arrays = [_float_tensor(inits.get(name, b"")) for name in (*cls.inputs[1:], *box.inputs[1:])]
    w_c, b_c, w_b, b_b = arrays
    if w_c is None or b_c is None or w_b is None or b_b is None or w_c.shape[0] != 2:
        return None
    if w_c.ndim != 4 or w_c.shape[1:] != w_b.shape[1:] or b_c.ndim != 1 or b_b.ndim != 1:
        return None
    weight, bias = "tuned/heads/weight", "tuned/heads/bias"
    head = _GraphNode("Conv", [cls.inputs[0], weight, bias], [HEADS_OUTPUT], "tuned/heads", cls.other)
    rest = [n for n in nodes if n is not soft and n is not box and n is not cls]
    tensors = {
        weight: _float_initializer(weight, np.concatenate([w_c, w_b])),
        bias: _float_initializer(bias, np.concatenate([b_c, b_b])),
    }
    return [*rest, head], tensors


def _float_value_info(name: str, dims: Sequence[int | str] | None) -> bytes:
    """A ValueInfoProto of a float tensor (``dims``: sizes or symbolic names; None: shape unknown)."""
    tensor = _varint(1 << 3) + _varint(_ONNX_FLOAT)
    if dims is not None:
        shape = b"".join(
            _len_field(1, _len_field(2, d.encode()) if isinstance(d, str) else _varint(1 << 3) + _varint(d))
            for d in dims
        )
        tensor += _len_field(2, shape)
    return _len_field(1, name.encode()) + _len_field(2, _len_field(1, tensor))


def softmax_model(opset: int = 17) -> bytes:
    """An ONNX model: Softmax over the last axis of an n x 2 float tensor (``logits`` -> ``prob``).

    onnxruntime's Softmax computes each row alone, so on P-Net's class logits of some cells it gives what
    P-Net's own Softmax over the whole map gives there, bit for bit.
    """
    axis = _len_field(1, b"axis") + _varint(3 << 3) + _varint(1) + _varint(20 << 3) + _varint(2)  # INT
    node = _GraphNode("Softmax", ["logits"], ["prob"], "softmax", _len_field(5, axis)).encode()
    graph = _len_field(1, node) + _len_field(2, b"softmax")
    graph += _len_field(11, _float_value_info("logits", ["n", 2]))
    graph += _len_field(12, _float_value_info("prob", ["n", 2]))
    opset_id = _len_field(1, b"") + _varint(2 << 3) + _varint(opset)
    return _varint(1 << 3) + _varint(8) + _len_field(7, graph) + _len_field(8, opset_id)


def _tensor_name_of_value(data: bytes) -> str:
    """A ValueInfoProto's name (field 1)."""
    return next((p.decode() for n, w, p, _ in _fields(data) if n == 1 and w == 2), "")


def _pool_before_prelu(
    nodes: list[_GraphNode], slopes: dict[str, np.ndarray | None], graph_outputs: set[str]
) -> list[_GraphNode]:
    """PRelu -> MaxPool becomes MaxPool -> PRelu where PRelu is non-decreasing (slopes >= 0, per channel)
    and its output feeds only that pool."""
    readers: dict[str, list[int]] = {}
    for k, node in enumerate(nodes):
        for name in node.inputs:
            readers.setdefault(name, []).append(k)
    out: list[_GraphNode] = []
    moved: set[int] = set()
    for k, node in enumerate(nodes):
        if k in moved:
            continue
        a = slopes.get(node.inputs[1]) if node.op_type == "PRelu" and len(node.inputs) == 2 else None
        users = readers.get(node.outputs[0], []) if len(node.outputs) == 1 else []
        if (
            a is not None
            and _channel_slopes(a)
            and float(a.min()) >= 0.0
            and len(users) == 1
            and node.outputs[0] not in graph_outputs
        ):
            pool = nodes[users[0]]
            if pool.op_type == "MaxPool" and pool.inputs == node.outputs and len(pool.outputs) == 1:
                mid = f"tuned/{pool.outputs[0]}/pre"
                out += [
                    _GraphNode("MaxPool", [node.inputs[0]], [mid], pool.name, pool.other),
                    _GraphNode("PRelu", [mid, node.inputs[1]], pool.outputs, node.name, node.other),
                ]
                moved.add(users[0])
                continue
        out.append(node)
    return out


# --------------------------------------------------------------------------------------------------- runtime
def _session(model: bytes, label: str, intra_op_threads: int) -> ort.InferenceSession:
    """An onnxruntime session on one thread without spinning (the spinning threads fight the Python glue)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(model, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types; wrap at the boundary
        raise StationError(
            f"cannot load ONNX model {label}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
        ) from exc


def _same_outputs(a: ort.InferenceSession, b: ort.InferenceSession) -> bool:
    """Do two sessions of one net give identical outputs on a fixed random batch (both signs, 3 scales)?"""
    (inp,) = a.get_inputs()
    dims = [d if isinstance(d, int) else 24 for d in inp.shape]
    dims[0] = 6
    rng = np.random.default_rng(20261213)
    batch = (
        rng.standard_normal(dims) * np.array([0.3, 1.0, 3.0]).repeat(2)[:, None, None, None] - 0.3
    ).astype(np.float32)
    names = [o.name for o in a.get_outputs()]
    if names != [o.name for o in b.get_outputs()]:
        return False
    return all(
        np.array_equal(x, y)
        for x, y in zip(a.run(names, {inp.name: batch}), b.run(names, {inp.name: batch}), strict=True)
    )


class _Net:
    """One stage's session plus the output names it has (landmarks optional).

    The session runs the tuned graph (``tune_graph``; ``tune`` False: the file as it is). ``landmarks``
    False drops the landmark head (P-Net and R-Net: the cascade reads the key points from O-Net only).
    ``heads`` (P-Net): one merged class / box head without the map-wide Softmax, see :meth:`run_heads`;
    :meth:`run` still returns ``prob`` and ``bbox`` as the model file would.
    """

    def __init__(
        self,
        path: Path,
        intra_op_threads: int,
        landmarks: bool = True,
        heads: bool = False,
        tune: bool = True,
    ) -> None:
        if not path.is_file():
            raise StationError(f"missing model file {path}", code=ErrorCode.CONFIG, device="mtcnn")
        drop = () if landmarks else ("landmarks",)
        try:
            model = path.read_bytes()
            padded = tune_graph(model, drop, merge_heads=heads, pad_channels=True) if tune else model
            if tune:
                model = tune_graph(model, drop, merge_heads=heads)
        except (OSError, ValueError, IndexError, UnicodeDecodeError) as exc:
            raise StationError(
                f"cannot read ONNX model {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
            ) from exc
        self.session = _session(model, str(path), intra_op_threads)
        if padded != model:  # keep the padded graph only where it computes the same bits here
            candidate = _session(padded, str(path), intra_op_threads)
            if _same_outputs(self.session, candidate):
                self.session = candidate
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != "image":
            raise StationError(f"{path}: expected one input named 'image'", code=ErrorCode.CONFIG)
        self.channels = int(inputs[0].shape[1])
        names = [o.name for o in self.session.get_outputs()]
        self.has_heads = HEADS_OUTPUT in names
        if not self.has_heads and ("prob" not in names or "bbox" not in names):
            raise StationError(
                f"{path}: outputs must include 'prob' and 'bbox', got {names}", code=ErrorCode.CONFIG
            )
        self.has_landmarks = "landmarks" in names
        first = [HEADS_OUTPUT] if self.has_heads else ["prob", "bbox"]
        self.outputs = first + (["landmarks"] if self.has_landmarks else [])
        self._softmax = _session(softmax_model(), "softmax", 1) if self.has_heads else None

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """``prob``, ``bbox`` (and ``landmarks``) of a batch; big batches in chunks of MAX_BATCH."""
        if self.has_heads:
            heads, *rest = (np.asarray(v) for v in self.session.run(self.outputs, {"image": batch}))
            logits = heads[:, :2]
            flat = np.ascontiguousarray(np.moveaxis(logits, 1, -1).reshape(-1, 2))
            prob = np.moveaxis(self.softmax(flat).reshape(*logits.shape[:1], *logits.shape[2:], 2), -1, 1)
            return [np.ascontiguousarray(prob), heads[:, 2:], *rest]
        if batch.shape[0] <= MAX_BATCH:
            return [np.asarray(v) for v in self.session.run(self.outputs, {"image": batch})]
        results: list[list[np.ndarray]] = [[] for _ in self.outputs]
        for start in range(0, batch.shape[0], MAX_BATCH):
            chunk = self.session.run(self.outputs, {"image": batch[start : start + MAX_BATCH]})
            for store, value in zip(results, chunk, strict=True):
                store.append(np.asarray(value))
        return [np.concatenate(r, axis=0) for r in results]

    def run_heads(self, batch: np.ndarray) -> np.ndarray:
        """A merged-head P-Net's output: N x 6 x H x W, the 2 class logits then the 4 box offsets."""
        return np.asarray(self.session.run([HEADS_OUTPUT], {"image": batch})[0])

    def softmax(self, logits: np.ndarray) -> np.ndarray:
        """Class probabilities of n x 2 logits, as the model's own Softmax computes them (bit for bit)."""
        if self._softmax is None:
            raise StationError("this net has no merged heads", code=ErrorCode.CONFIG, device="mtcnn")
        if logits.shape[0] == 0:
            return np.zeros((0, 2), np.float32)
        return np.asarray(self._softmax.run(["prob"], {"logits": logits.astype(np.float32, copy=False)})[0])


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
        max_size_px: float | None = None,
        keypoint_box_margin_px: float | None = None,
    ) -> None:
        folder = Path(model_dir) if model_dir is not None else default_model_dir()
        defaults = read_settings(folder)
        min_size_px = float(defaults["min_size_px"] if min_size_px is None else min_size_px)
        thresholds = tuple(defaults["thresholds"] if thresholds is None else thresholds)
        factor = float(defaults["factor"] if factor is None else factor)
        stripe_band = bool(defaults["stripe_band"] if stripe_band is None else stripe_band)
        band_margin = float(defaults["band_margin"] if band_margin is None else band_margin)
        max_size = defaults["max_size_px"] if max_size_px is None else max_size_px
        kp_margin = (
            defaults["keypoint_box_margin_px"] if keypoint_box_margin_px is None else keypoint_box_margin_px
        )
        if kp_margin is not None and not 0.0 <= float(kp_margin) <= 50.0:
            raise InputError(f"keypoint_box_margin_px must lie in [0, 50] px, got {kp_margin}")
        if max_size is not None and not float(max_size) >= min_size_px:
            raise InputError(f"max_size_px must be >= min_size_px ({min_size_px}), got {max_size}")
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
        # levels whose P-Net window is larger than this (source px) are not scanned; None: all (MTCNN)
        self.max_size_px = None if max_size is None else float(max_size)
        # final box = key-point hull + this margin (None: O-Net's regressed box, MTCNN as published)
        self.keypoint_box_margin_px = None if kp_margin is None else float(kp_margin)
        self.band_settings = BandSettings()
        t1 = self.thresholds[0]
        self._logit_cut = math.log(t1 / (1.0 - t1)) - LOGIT_MARGIN if 0.0 < t1 < 1.0 else -math.inf
        self.last_band: StripeBand | None = None  # the band the last stage1 used (None: whole image)
        self.pnet, self.rnet, self.onet = (
            _Net(folder / f"{s}.onnx", intra_op_threads, landmarks=s == "onet", heads=s == "pnet")
            for s in STAGES
        )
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
        self,
        image: np.ndarray,
        band: StripeBand | bool | None = True,
        integral: np.ndarray | None = None,
        window_px: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """P-Net over the pyramid -> calibrated, squared, fixed boxes (N x 5: x1 y1 x2 y2 score, 1-based).

        With ``stripe_band`` on, each level is resampled and scanned only where a window can touch the
        stripe (``band``: True finds it here, a StripeBand is used as given, None scans the whole image).
        The pyramid scales, the cells' values and the box arithmetic are those of the whole image.
        ``integral``: ``cv2.integral(image)`` if the caller has it. ``window_px`` (smallest, largest): scan
        only the levels whose P-Net window side lies in that range (a bead whose size is already known).
        """
        if band is True:
            band = self.find_band(image)
        elif band is False:
            band = None
        self.last_band = band
        height, width = image.shape[:2]
        if band is not None and integral is None:
            integral = cv2.integral(image)
        # P-Net on every tile of every level first, keeping the cells that can pass the threshold, so that
        # one Softmax run gives all their probabilities (merged heads: P-Net returns logits)
        tiles: list[tuple[int, float, _Cells]] = []
        for k, scale in enumerate(pyramid_scales(height, width, self.min_size_px, self.factor)):
            if self.max_size_px is not None and PNET_CELL_PX / scale > self.max_size_px:
                break  # the scales fall: every later window is larger still
            if window_px is not None and not window_px[0] <= PNET_CELL_PX / scale <= window_px[1]:
                continue
            hs, ws = math.ceil(height * scale), math.ceil(width * scale)
            if band is None or integral is None:
                level = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
                tiles.append((k, scale, self._pnet_cells(level, 0, 0)))
                continue
            margin = self.band_margin * PNET_CELL_PX / scale
            for r_cells, c_cells in band_tiles(band, (height, width), (hs, ws), margin):
                rows = cells_to_level_span(*r_cells, hs)
                cols = cells_to_level_span(*c_cells, ws)
                level = area_level(integral, (hs, ws), rows, cols)
                tiles.append((k, scale, self._pnet_cells(level, r_cells[0], c_cells[0])))
        scores = self._pnet_scores([t[2] for t in tiles])
        found: list[np.ndarray] = []
        per_level: list[np.ndarray] = []
        for n, (k, scale, cells) in enumerate(tiles):
            passing = scores[n] >= self.thresholds[0]
            if np.any(passing):
                c_rows, c_cols, _, offsets = cells
                per_level.append(
                    cell_boxes(c_rows[passing], c_cols[passing], scores[n][passing], offsets[passing], scale)
                )
            if n + 1 == len(tiles) or tiles[n + 1][0] != k:  # the level's last tile
                if per_level:
                    boxes = np.concatenate(per_level, axis=0) if len(per_level) > 1 else per_level[0]
                    if len(per_level) > 1:  # the whole map's row-major cell order (NMS breaks ties by it)
                        boxes = boxes[np.lexsort((boxes[:, 0], boxes[:, 1]))]
                    found.append(boxes[nms(boxes[:, :4], boxes[:, 4], 0.5, "Union")])
                per_level = []
        if not found:
            return np.zeros((0, 5))
        boxes = np.concatenate(found, axis=0)
        boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.7, "Union")]
        calibrated = regress(boxes[:, :4], boxes[:, 5:9], plus_one=False)
        return np.column_stack([fix_boxes(square_boxes(calibrated)), boxes[:, 4]])

    def _pnet_cells(self, level: np.ndarray, r_first: int, c_first: int) -> _Cells:
        """P-Net on (a part of) one pyramid level -> the cells that may pass the P-Net threshold.

        Returns rows and columns in the whole level's map, the cells' class values (n x 2: logits with
        merged heads, else probabilities) and box offsets (n x 4). With logits the cells kept are those
        within LOGIT_MARGIN of the threshold's logit, a superset of the passing ones (the probability
        is a monotone function of the logit difference); :meth:`_pnet_scores` decides.
        """
        level = level.reshape(level.shape[0], level.shape[1], -1)
        batch = normalise(level[None])
        if self.pnet.has_heads:
            heads = self.pnet.run_heads(batch)[0]
            rows, cols = np.nonzero(heads[1] - heads[0] >= self._logit_cut)
            return rows + r_first, cols + c_first, heads[:2, rows, cols].T, heads[2:6, rows, cols].T
        prob, reg = self.pnet.run(batch)[:2]
        rows, cols = np.nonzero(prob[0, 1] >= self.thresholds[0])
        return rows + r_first, cols + c_first, prob[0][:, rows, cols].T, reg[0][:, rows, cols].T

    def _pnet_boxes(self, level: np.ndarray, scale: float, r_first: int, c_first: int) -> np.ndarray:
        """P-Net on (a part of) one pyramid level -> generate_boxes rows in the whole level's cells."""
        cells = self._pnet_cells(level, r_first, c_first)
        score = self._pnet_scores([cells])[0]
        passing = score >= self.thresholds[0]
        rows, cols, _, offsets = cells
        return cell_boxes(rows[passing], cols[passing], score[passing], offsets[passing], scale)

    def _pnet_scores(self, cells: list[_Cells]) -> list[np.ndarray]:
        """The P-Net probability of each tile's kept cells (one Softmax run for all with merged heads)."""
        if not self.pnet.has_heads:
            return [c[2][:, 1] for c in cells]
        logits = [c[2] for c in cells]
        if not logits:
            return []
        prob = self.pnet.softmax(np.concatenate(logits, axis=0))[:, 1]
        return np.split(prob, np.cumsum([len(v) for v in logits])[:-1])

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

    def _final(self, boxes: np.ndarray, points: np.ndarray | None) -> list[Detection]:
        """O-Net's output as detections; with ``keypoint_box_margin_px`` each box frames its key points.

        Why: the bead box is where the stripe runs around its key points, and for a flat bead (160 x 25 px)
        O-Net's landmarks place it better than its box regression from a 160-px square crop does. Boxes of
        one bead then overlap and are merged (``KEYPOINT_BOX_NMS``); O-Net's own box stays on the detection
        (``regressed_box_px``) for a caller that wants its wider reach.
        """
        if self.keypoint_box_margin_px is None or points is None or points.shape[0] == 0:
            return _detections(boxes, points)
        margin = self.keypoint_box_margin_px
        framed = np.column_stack([points.min(axis=1) - margin, points.max(axis=1) + margin]) + 1.0  # 1-based
        keep = nms(framed, boxes[:, 4], KEYPOINT_BOX_NMS, "Min")  # highest score first
        return [
            replace(det, regressed_box_px=_box_0based(boxes[k]))
            for k, det in zip(
                keep, _detections(np.column_stack([framed, boxes[:, 4]]), points, keep), strict=True
            )
        ]

    def detect(self, image_u8: np.ndarray) -> list[Detection]:
        """Detections in 0-based pixels, highest score first."""
        return self._detect(self.prepare(image_u8), True)

    def detect_in(
        self,
        image_u8: np.ndarray,
        region_px: tuple[float, float, float, float],
        window_px: tuple[float, float] | None = None,
    ) -> list[Detection]:
        """Detections whose P-Net windows can touch ``region_px`` (x1, y1, x2, y2, 0-based, inclusive).

        For a search already narrowed down, e.g. where a box seen by the other camera of a stereo pair can
        appear (pipeline.py). The whole cascade runs as in :meth:`detect`, on the same pyramid, with P-Net
        restricted to the region (to the laser stripe inside it with ``stripe_band``; the whole region when
        no stripe is found there) and, with ``window_px`` (smallest, largest side), to the pyramid levels
        whose window could frame a bead of the size the other camera saw.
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
        return self._detect(image, band, window_px)

    def detect_near(
        self, image_u8: np.ndarray, region_px: tuple[float, float, float, float], side_px: float
    ) -> list[Detection]:
        """R-Net and O-Net only, on a few squares of side ``side_px`` around the stripe in ``region_px``.

        Why: in a stereo pair the other camera has already framed the bead, so its size is known and the
        epipolar band (``region_px``, 0-based, inclusive) crosses the stripe where the bead is; P-Net's scan
        of the band's pyramid levels is then not needed (pipeline.py's ``stereo_near`` tries this first and
        falls back to :meth:`detect_in`). The squares sit at the centre of the stripe's span inside the
        region and NEAR_SHIFT sides off it in each direction; R-Net regresses them onto the bead as it does
        P-Net's boxes. The crops are cut from the image part the boxes cover (no whole-image integral). Not
        MTCNN as published: [] when no stripe is found in the region, or nothing passes R-Net and O-Net.
        """
        image = self.prepare(image_u8)
        height, width = image.shape[:2]
        x1, y1 = max(0, math.floor(region_px[0])), max(0, math.floor(region_px[1]))
        x2, y2 = min(width - 1, math.ceil(region_px[2])), min(height - 1, math.ceil(region_px[3]))
        if x2 <= x1 or y2 <= y1 or not side_px >= PNET_CELL_PX:
            return []
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        band = find_stripe_band(np.ascontiguousarray(grey[y1 : y2 + 1, x1 : x2 + 1]), self.band_settings)
        if band is None:
            return []
        cx = x1 + 0.5 * (band.col0 + band.col1) + 1.0  # MATLAB 1-based, as the stages compute
        cy = y1 + 0.5 * (band.row0 + band.row1) + 1.0
        step = NEAR_SHIFT * side_px
        shifts = np.array([[0.0, 0.0], [step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
        first = np.column_stack([cx + shifts[:, 0], cy + shifts[:, 1]]) - 0.5 * side_px
        boxes = np.column_stack([first, first + side_px - 1.0, np.ones(len(shifts))])
        boxes[:, :4] = fix_boxes(boxes[:, :4])
        window, offset, integral = _local_part(image, boxes)
        boxes = self.stage2(window, boxes - offset, integral) + offset
        points: np.ndarray | None = None
        if boxes.shape[0] > 0:
            window, offset, integral = _local_part(image, fix_boxes(boxes))
            boxes, points = self.stage3(window, boxes - offset, integral)
            boxes = boxes + offset
            if points is not None:
                points = points + offset[0, :2].reshape(1, 1, 2)
        return self._final(boxes, points)

    def _detect(
        self, image: np.ndarray, band: StripeBand | bool | None, window_px: tuple[float, float] | None = None
    ) -> list[Detection]:
        integral = cv2.integral(image)  # shared: banded pyramid levels and the R-Net / O-Net crops
        boxes = self.stage2(image, self.stage1(image, band, integral, window_px), integral)
        boxes, points = self.stage3(image, boxes, integral)
        return self._final(boxes, points)


def _box_0based(row: np.ndarray) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = (float(v) - 1.0 for v in row[:4])
    return (x1, y1, x2, y2)


def _detections(
    boxes: np.ndarray, points: np.ndarray | None, order: np.ndarray | None = None
) -> list[Detection]:
    """Final stage rows (1-based boxes, score) and key points -> 0-based detections, highest score first
    (``order``: these rows in this order, already by score)."""
    rows = np.argsort(-boxes[:, 4], kind="stable") if order is None else order
    return [
        Detection(
            box_px=_box_0based(boxes[k]),
            score=float(boxes[k, 4]),
            keypoints_px=None if points is None else points[k].astype(np.float64),
        )
        for k in rows
    ]


def _local_part(image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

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
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort

from station.errors import ErrorCode, InputError, StationError

STAGES = ("pnet", "rnet", "onet")
PNET_STRIDE_PX = 2
PNET_CELL_PX = 12
DEFAULT_FACTOR = 0.709
DEFAULT_THRESHOLDS = (0.6, 0.7, 0.7)
DEFAULT_MIN_SIZE_PX = 20.0
SETTINGS_FILE = "cascade.json"
MAX_BATCH = 512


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

    The bead models record the min size that suits the bead sizes they were trained on.
    """
    settings: dict[str, Any] = {
        "min_size_px": DEFAULT_MIN_SIZE_PX,
        "thresholds": list(DEFAULT_THRESHOLDS),
        "factor": DEFAULT_FACTOR,
    }
    path = model_dir / SETTINGS_FILE
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StationError(f"cannot read {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn") from exc
        if not isinstance(doc, dict):
            raise StationError(f"{path}: expected a JSON object", code=ErrorCode.CONFIG, device="mtcnn")
        settings.update({k: doc[k] for k in ("min_size_px", "thresholds", "factor") if k in doc})
    return settings


# ---------------------------------------------------------------------------------------------- box helpers
def nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, method: str = "Union") -> np.ndarray:
    """Greedy NMS with +1 areas (MATLAB nms.m); returns kept indices, highest score first.

    A box survives when its overlap with every kept box is <= threshold. 'Min' divides the intersection by
    the smaller area.
    """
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


def crop_patches(image: np.ndarray, boxes: np.ndarray, size_px: int) -> np.ndarray:
    """Zero-padded crops of integer MATLAB boxes (1-based, inclusive), resized to size_px (INTER_AREA).

    ``image`` is H x W (mono) or H x W x C; returns float32 N x H x W x C in raw pixel values.
    """
    img = image if image.ndim == 3 else image[:, :, None]
    height, width, channels = img.shape
    out = np.zeros((boxes.shape[0], size_px, size_px, channels), dtype=np.float32)
    for k, (bx1, by1, bx2, by2) in enumerate(boxes[:, :4].astype(np.int64)):
        w = int(bx2 - bx1 + 1)
        h = int(by2 - by1 + 1)
        if w <= 0 or h <= 0:
            continue
        canvas = np.zeros((h, w, channels), dtype=np.float32)
        c0, r0 = int(bx1) - 1, int(by1) - 1  # 0-based first column/row of the box
        sc0, sr0 = max(c0, 0), max(r0, 0)
        sc1, sr1 = min(c0 + w, width), min(r0 + h, height)
        if sc1 > sc0 and sr1 > sr0:
            canvas[sr0 - r0 : sr1 - r0, sc0 - c0 : sc1 - c0] = img[sr0:sr1, sc0:sc1]
        resized = cv2.resize(canvas, (size_px, size_px), interpolation=cv2.INTER_AREA)
        out[k] = resized.reshape(size_px, size_px, channels)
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


def generate_boxes(prob: np.ndarray, reg: np.ndarray, scale: float, threshold: float) -> np.ndarray:
    """P-Net map cells with prob >= threshold -> rows (x1, y1, x2, y2, score, dx1, dy1, dx2, dy2)."""
    rows, cols = np.nonzero(prob >= threshold)
    if rows.size == 0:
        return np.zeros((0, 9))
    x1 = np.trunc((PNET_STRIDE_PX * cols + 1) / scale)
    y1 = np.trunc((PNET_STRIDE_PX * rows + 1) / scale)
    x2 = np.trunc((PNET_STRIDE_PX * cols + PNET_CELL_PX) / scale)
    y2 = np.trunc((PNET_STRIDE_PX * rows + PNET_CELL_PX) / scale)
    score = prob[rows, cols]
    offsets = reg[:, rows, cols].T
    return np.column_stack([x1, y1, x2, y2, score, offsets])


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
    ) -> None:
        folder = Path(model_dir) if model_dir is not None else default_model_dir()
        defaults = read_settings(folder)
        min_size_px = float(defaults["min_size_px"] if min_size_px is None else min_size_px)
        thresholds = tuple(defaults["thresholds"] if thresholds is None else thresholds)
        factor = float(defaults["factor"] if factor is None else factor)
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

    def stage1(self, image: np.ndarray) -> np.ndarray:
        """P-Net over the pyramid -> calibrated, squared, fixed boxes (N x 5: x1 y1 x2 y2 score, 1-based)."""
        height, width = image.shape[:2]
        found: list[np.ndarray] = []
        for scale in pyramid_scales(height, width, self.min_size_px, self.factor):
            hs, ws = math.ceil(height * scale), math.ceil(width * scale)
            level = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
            level = level.reshape(hs, ws, -1)
            prob, reg = self.pnet.run(normalise(level[None]))[:2]
            boxes = generate_boxes(prob[0, 1], reg[0], scale, self.thresholds[0])
            if boxes.shape[0]:
                boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.5, "Union")]
                found.append(boxes)
        if not found:
            return np.zeros((0, 5))
        boxes = np.concatenate(found, axis=0)
        boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.7, "Union")]
        calibrated = regress(boxes[:, :4], boxes[:, 5:9], plus_one=False)
        return np.column_stack([fix_boxes(square_boxes(calibrated)), boxes[:, 4]])

    def stage2(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """R-Net on one batch of 24 x 24 crops -> regressed, squared boxes (N x 5, 1-based, not yet fixed)."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5))
        prob, reg = self.rnet.run(normalise(crop_patches(image, boxes, 24)))[:2]
        score = prob[:, 1]
        keep = score > self.thresholds[1]
        kept, score, reg = boxes[keep, :4], score[keep], reg[keep]
        order = nms(kept, score, 0.7, "Union")
        kept, score, reg = kept[order], score[order], reg[order]
        return np.column_stack([square_boxes(regress(kept, reg, plus_one=True)), score])

    def stage3(self, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """O-Net on one batch of 48 x 48 crops -> final boxes (N x 5, 1-based) and key points (N x 5 x 2)."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5)), (np.zeros((0, 5, 2)) if self.onet.has_landmarks else None)
        fixed = fix_boxes(boxes[:, :4])
        out = self.onet.run(normalise(crop_patches(image, fixed, 48)))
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
        image = self.prepare(image_u8)
        boxes, points = self.stage3(image, self.stage2(image, self.stage1(image)))
        result: list[Detection] = []
        for k in range(boxes.shape[0]):
            x1, y1, x2, y2 = (float(v) - 1.0 for v in boxes[k, :4])
            kp = None if points is None else points[k].astype(np.float64)
            result.append(Detection(box_px=(x1, y1, x2, y2), score=float(boxes[k, 4]), keypoints_px=kp))
        result.sort(key=lambda d: -d.score)
        return result

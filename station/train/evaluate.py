"""Detection quality of a cascade on rendered pairs: recall/precision at IoU 0.5, key-point error per point.

Numpy + OpenCV only (no torch), so ``station mtcnn eval`` and the benches can use it too. Works on
in-memory (image, truth) items or on a folder in the renderer's dataset layout
(``NNNN_L.png``, ``NNNN_R.png``, ``NNNN.json``; the older ``NNNNNN_left.png`` names too).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.errors import InputError
from station.measure.mtcnn import Cascade, Detection
from station.train.samples import Truth, iou

POINT_NAMES = ("A", "B", "C", "D", "E")
MATCH_IOU = 0.5


def iter_dataset(folder: Path) -> Iterator[tuple[str, np.ndarray, Truth]]:
    """(name, image, truth) for both sides of every pair in a rendered dataset folder."""
    docs = sorted(folder.glob("[0-9]*.json"))
    if not docs:
        raise InputError(f"{folder}: no NNNNNN.json ground-truth files")
    for doc_path in docs:
        doc = json.loads(doc_path.read_text())
        for side, short in (("left", "L"), ("right", "R")):
            img_path = doc_path.with_name(f"{doc_path.stem}_{short}.png")
            if not img_path.is_file():  # the older NNNNNN_left.png layout
                img_path = doc_path.with_name(f"{doc_path.stem}_{side}.png")
            image = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise InputError(f"cannot read image {img_path}")
            yield f"{doc_path.stem}_{side}", image, Truth.from_json(doc, side)


def match(detections: list[Detection], truth: Truth) -> tuple[Detection | None, int]:
    """Best-scoring detection with IoU >= 0.5 to the truth box, and the number of false detections."""
    if truth.box_px is None:
        return None, len(detections)
    hit: Detection | None = None
    for det in detections:  # highest score first
        if iou(truth.box_px, np.asarray([det.box_px]))[0] >= MATCH_IOU:
            hit = det
            break
    return hit, len(detections) - (1 if hit is not None else 0)


def evaluate_cascade(cascade: Cascade, items: Iterable[tuple[str, np.ndarray, Truth]]) -> dict[str, Any]:
    """Recall, precision, per-point key-point error (median, p95, max in px) and time per image."""
    n_truth = n_hit = n_det = n_false = 0
    errors: list[np.ndarray] = []
    times_s: list[float] = []
    misses: list[str] = []
    for name, image, truth in items:
        t0 = time.perf_counter()
        dets = cascade.detect(image)
        times_s.append(time.perf_counter() - t0)
        hit, false = match(dets, truth)
        n_det += len(dets)
        n_false += false
        if truth.box_px is not None:
            n_truth += 1
            if hit is None:
                misses.append(name)
            else:
                n_hit += 1
                if hit.keypoints_px is not None and truth.keypoints_px is not None:
                    errors.append(np.linalg.norm(hit.keypoints_px - truth.keypoints_px, axis=1))
    per_point: dict[str, dict[str, float]] = {}
    if errors:
        err = np.stack(errors)
        for k, name in enumerate(POINT_NAMES):
            per_point[name] = {
                "median_px": float(np.median(err[:, k])),
                "p95_px": float(np.percentile(err[:, k], 95)),
                "max_px": float(np.max(err[:, k])),
            }
    t = np.asarray(times_s) if times_s else np.zeros(1)
    return {
        "images": len(times_s),
        "beads": n_truth,
        "detections": n_det,
        "recall": n_hit / n_truth if n_truth else float("nan"),
        "precision": (n_det - n_false) / n_det if n_det else float("nan"),
        "false_detections": n_false,
        "keypoint_error_px": per_point,
        "time_per_image_ms": {"median": float(np.median(t) * 1e3), "p95": float(np.percentile(t, 95) * 1e3)},
        "missed": misses[:20],
    }

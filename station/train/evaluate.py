"""Detection quality of a cascade on rendered pairs: recall/precision at IoU 0.5, key-point error per point.

Numpy + OpenCV only (no torch), so ``station mtcnn eval`` and the benches can use it too. Works on
in-memory (image, truth) items or on a folder in the renderer's dataset layout written by
``station sim render`` (``NNNN_L.png``, ``NNNN_R.png``, ``NNNN.json``, any number of digits; the older
``NNNNNN_left.png`` names too).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.errors import FileFieldError, InputError
from station.measure.mtcnn import Cascade, Detection
from station.train.samples import Truth, iou

POINT_NAMES = ("A", "B", "C", "D", "E")
MATCH_IOU = 0.5
SIDES = (("left", "L"), ("right", "R"))
LAYOUT = "a folder written by `station sim render` (NNNN_L.png, NNNN_R.png and NNNN.json per pair)"


def dataset_pairs(folder: Path | str) -> list[Path]:
    """The ground-truth files of a rendered dataset folder in index order; refuses a missing/empty folder."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder (expected {LAYOUT})")
    docs = sorted((p for p in root.glob("*.json") if p.stem.isdigit()), key=lambda p: (int(p.stem), p.name))
    if not docs:
        raise InputError(f"{root}: no NNNN.json ground-truth files (expected {LAYOUT})")
    return docs


def _read_truth(doc_path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(doc_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{doc_path}: cannot read the ground truth JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise FileFieldError(str(doc_path), "<top level>", "a JSON object (DESIGN.md 6 ground truth)")
    return doc


def _side_truth(doc_path: Path, doc: dict[str, Any], side: str) -> Truth:
    if not doc.get("bead_present", True):
        return Truth(None, None)
    for field, shape in ((f"bbox_{side}_px", (4,)), (f"keypoints_{side}_px", (5, 2))):
        try:
            ok = np.asarray(doc[field], dtype=np.float64).shape == shape
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            expected = "[x1, y1, x2, y2] pixels" if len(shape) == 1 else "5 x 2 pixels (A..E)"
            raise FileFieldError(str(doc_path), field, f"{expected} when bead_present is true")
    return Truth.from_json(doc, side)


def _side_image(doc_path: Path, side: str, short: str) -> np.ndarray:
    path = doc_path.with_name(f"{doc_path.stem}_{short}.png")
    if not path.is_file():  # the older NNNNNN_left.png layout
        older = doc_path.with_name(f"{doc_path.stem}_{side}.png")
        if not older.is_file():
            raise InputError(f"missing image {path} (expected beside {doc_path.name})")
        path = older
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(f"cannot read image {path} (expected an 8-bit PNG)")
    return np.asarray(image, dtype=np.uint8)


def iter_dataset(folder: Path | str, max_pairs: int | None = None) -> Iterator[tuple[str, np.ndarray, Truth]]:
    """(name, image, truth) for both sides of every pair (the first ``max_pairs``) in a rendered folder.

    The folder is checked when this is called; images are read lazily, one at a time.
    """
    docs = dataset_pairs(folder)
    if max_pairs is not None:
        if max_pairs < 1:
            raise InputError(f"max_pairs must be >= 1, got {max_pairs}")
        docs = docs[:max_pairs]
    return _items(docs)


def dataset_glues(folder: Path | str, max_pairs: int | None = None) -> dict[str, str]:
    """Item name (as :func:`iter_dataset` names it) -> the pair's glue kind, for a per-glue breakdown."""
    docs = dataset_pairs(folder)[:max_pairs] if max_pairs is not None else dataset_pairs(folder)
    glues: dict[str, str] = {}
    for doc_path in docs:
        glue = str(_read_truth(doc_path).get("glue", "unknown"))
        for side, _ in SIDES:
            glues[f"{doc_path.stem}_{side}"] = glue
    return glues


def _items(docs: list[Path]) -> Iterator[tuple[str, np.ndarray, Truth]]:
    for doc_path in docs:
        doc = _read_truth(doc_path)
        for side, short in SIDES:
            truth = _side_truth(doc_path, doc, side)
            yield f"{doc_path.stem}_{side}", _side_image(doc_path, side, short), truth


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


def _time_stats_ms(times_s: list[float]) -> dict[str, float]:
    t = np.asarray(times_s) if times_s else np.zeros(1)
    return {"median": float(np.median(t) * 1e3), "p95": float(np.percentile(t, 95) * 1e3)}


def evaluate_cascade(
    cascade: Cascade,
    items: Iterable[tuple[str, np.ndarray, Truth]],
    groups: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Recall, precision, per-point key-point error (median, p95, max in px; median and p95 of its parts
    along and across the true toe line D-E) and time per image.

    Time per image is wall time (``time_per_image_ms``) and process CPU time (``cpu_time_per_image_ms``,
    the fairer figure on a loaded machine) of ``cascade.detect`` alone, not of reading the files.
    ``groups`` (item name -> group, e.g. the glue kind) adds ``per_group`` recall and precision: which
    kind of bead the misses are is what decides the next training data.
    """
    per_group: dict[str, dict[str, int]] = {}
    n_truth = n_hit = n_det = n_false = 0
    errors: list[np.ndarray] = []
    net_errors: list[np.ndarray] = []  # the networks' own points, where the stripe gave the reported ones
    times_s: list[float] = []
    cpu_s: list[float] = []
    misses: list[str] = []
    for name, image, truth in items:
        t0, c0 = time.perf_counter(), time.process_time()
        dets = cascade.detect(image)
        times_s.append(time.perf_counter() - t0)
        cpu_s.append(time.process_time() - c0)
        hit, false = match(dets, truth)
        n_det += len(dets)
        n_false += false
        if groups is not None:
            g = per_group.setdefault(
                groups.get(name, "unknown"), dict.fromkeys(("beads", "hits", "dets", "false"), 0)
            )
            g["dets"] += len(dets)
            g["false"] += false
            g["beads"] += truth.box_px is not None
            g["hits"] += hit is not None
        if truth.box_px is not None:
            n_truth += 1
            if hit is None:
                misses.append(name)
            else:
                n_hit += 1
                if hit.keypoints_px is not None and truth.keypoints_px is not None:
                    true_px = np.asarray(truth.keypoints_px)
                    errors.append(_point_errors(np.asarray(hit.keypoints_px), true_px))
                    net = hit.keypoints_px if hit.network_keypoints_px is None else hit.network_keypoints_px
                    net_errors.append(_point_errors(np.asarray(net), true_px))
    return {
        "images": len(times_s),
        "beads": n_truth,
        "detections": n_det,
        "recall": n_hit / n_truth if n_truth else float("nan"),
        "precision": (n_det - n_false) / n_det if n_det else float("nan"),
        "false_detections": n_false,
        "keypoint_error_px": _per_point(errors),
        # O-Net's (and L-Net's) points before the stripe stage: the networks' own share (stripe_keypoints)
        "network_keypoint_error_px": _per_point(net_errors),
        "time_per_image_ms": _time_stats_ms(times_s),
        "cpu_time_per_image_ms": _time_stats_ms(cpu_s),
        "missed": misses,  # every missed image: what the next training data should cover
        "missed_count": len(misses),
        **(
            {"per_group": {k: _group_figures(v) for k, v in sorted(per_group.items())}}
            if groups is not None
            else {}
        ),
    }


def _per_point(errors: list[np.ndarray]) -> dict[str, dict[str, float]]:
    """Per key point: median, p95 and max distance, and median and p95 of its parts along and across."""
    per_point: dict[str, dict[str, float]] = {}
    if errors:
        err = np.stack(errors)  # items x points x (distance, along, across)
        for k, name in enumerate(POINT_NAMES):
            per_point[name] = {
                "median_px": float(np.median(err[:, k, 0])),
                "p95_px": float(np.percentile(err[:, k, 0], 95)),
                "max_px": float(np.max(err[:, k, 0])),
                "along_median_px": float(np.nanmedian(err[:, k, 1])),
                "along_p95_px": float(np.nanpercentile(err[:, k, 1], 95)),
                "across_median_px": float(np.nanmedian(err[:, k, 2])),
                "across_p95_px": float(np.nanpercentile(err[:, k, 2], 95)),
            }
    return per_point


def _point_errors(found_px: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
    """Per key point: the distance to the truth, and its parts along and across the true toe line D-E.

    Why: along the stripe is where a flat crown or a shallow tail leaves a point ill-defined; across it
    (the bead's height direction in the image) is what the height is read from. NaN parts where D = E.
    """
    diff = found_px - truth_px
    chord = truth_px[4] - truth_px[3]
    length = float(np.hypot(*chord))
    if length < 1e-9:
        parts = np.full((len(diff), 2), np.nan)
    else:
        along = chord / length
        parts = np.abs(np.column_stack([diff @ along, diff @ np.array([-along[1], along[0]])]))
    return np.column_stack([np.hypot(diff[:, 0], diff[:, 1]), parts])


def _group_figures(counts: dict[str, int]) -> dict[str, Any]:
    return {
        "beads": counts["beads"],
        "recall": counts["hits"] / counts["beads"] if counts["beads"] else float("nan"),
        "precision": (counts["dets"] - counts["false"]) / counts["dets"] if counts["dets"] else float("nan"),
        "false_detections": counts["false"],
    }

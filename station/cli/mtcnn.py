"""``station mtcnn detect|eval``: run the bead cascade on one image, or score it on a rendered dataset.

``detect`` prints ``{"detections": [{"box": [x1, y1, x2, y2], "score": s, "landmarks": [[x, y], ...]}]}``
in 0-based pixels (landmarks only when the O-Net has a landmark head; where they come from the stripe,
the bead models' default, ``network_landmarks`` holds the networks'; ``--stripe-keypoints off`` reports the
networks' alone). The image is read with OpenCV (BGR)
and converted to RGB for 3-channel models (the original face weights), to grey for 1-channel models (ours).
``eval`` reports recall and precision at IoU 0.5, key-point error per point and time per image on a folder
written by ``station sim render``. The cascade and onnxruntime are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.cli._output import emit_json
from station.errors import ConfigError, InputError

if TYPE_CHECKING:
    import numpy as np

    from station.measure.mtcnn import Cascade

MODEL_FILES = ("pnet.onnx", "rnet.onnx", "onet.onnx")
MISSED_SHOWN = 20  # missed images named in the readable eval output


def _cascade(args: argparse.Namespace) -> Cascade:
    from station.measure.mtcnn import Cascade, default_model_dir

    folder = Path(args.models) if args.models else default_model_dir()
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such models folder (expected {', '.join(MODEL_FILES)})")
    thresholds = args.thresholds
    if thresholds is not None and not all(0.0 <= t <= 1.0 for t in thresholds):
        raise InputError(f"--thresholds: expected 3 probabilities in [0, 1] (P R O), got {list(thresholds)}")
    passes = args.keypoint_passes
    if passes is not None and not all(0.05 <= v <= 1.0 for v in passes):
        raise InputError(f"--keypoint-passes: expected shares of the box side in [0.05, 1], got {passes}")
    wide = args.wide_levels
    if wide is not None and len(wide) not in (0, 2):
        raise InputError(f"--wide-levels: expected no value (off) or STRETCH MIN_PX, got {wide}")
    return Cascade(
        folder,
        min_size_px=args.min_size,
        thresholds=thresholds,
        factor=args.factor,
        keypoint_passes=passes,
        wide_levels=wide,
        fallback_min_size_px=args.fallback_min_size,
        skip_plain_stripe=None if args.skip_plain_stripe is None else args.skip_plain_stripe == "on",
        stripe_keypoints=None if args.stripe_keypoints is None else args.stripe_keypoints == "on",
    )


def read_image(path: str, channels: int) -> np.ndarray:
    """The image as the model wants it: read as BGR, then RGB (3 channels) or grey (1 channel), uint8."""
    import cv2

    if not Path(path).is_file():
        raise InputError(f"image {path}: no such file")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"image {path}: cannot read it (expected a PNG, JPEG or other OpenCV image file)")
    code = cv2.COLOR_BGR2RGB if channels == 3 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(bgr, code)


def _detect(args: argparse.Namespace) -> int:
    cascade = _cascade(args)
    image = read_image(args.image, cascade.channels)
    detections = [d.to_dict() for d in cascade.detect(image)]
    if args.json:
        emit_json({"detections": detections})
        return 0
    height, width = image.shape[:2]
    points = f"L-Net passes {list(cascade.keypoint_passes)}" if cascade.lnet is not None else "O-Net points"
    if cascade.stripe_keypoints:
        points += ", then the stripe's"
    print(
        f"{len(detections)} detection(s) in {args.image} ({width} x {height} px, "
        f"{cascade.channels}-channel models in {cascade.model_dir}; {points})"
    )
    for k, det in enumerate(detections):
        box = ", ".join(f"{v:.1f}" for v in det["box"])
        print(f"  #{k}  score {det['score']:.3f}  box [{box}]")
        for name, (x, y) in zip("ABCDE", det.get("landmarks", []), strict=False):
            print(f"      {name}  ({x:.1f}, {y:.1f})")
    return 0


def _finite(value: Any) -> Any:
    """NaN (no bead, no detection in the data) -> null, so the JSON stays valid."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f} %"


def _eval(args: argparse.Namespace) -> int:
    from station.train.evaluate import dataset_glues, dataset_pairs, evaluate_cascade, iter_dataset

    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit: expected a number of pairs >= 1, got {args.limit}")
    pairs = dataset_pairs(args.data)  # refuse a missing or empty folder before loading the models
    cascade = _cascade(args)
    glues = dataset_glues(args.data, max_pairs=args.limit)
    metrics = evaluate_cascade(cascade, iter_dataset(args.data, max_pairs=args.limit), groups=glues)
    metrics["per_glue"] = metrics.pop("per_group")
    doc = _finite(
        {
            "data": str(args.data),
            "pairs": min(len(pairs), args.limit or len(pairs)),
            "models": str(cascade.model_dir),
            "min_size_px": cascade.min_size_px,
            "thresholds": list(cascade.thresholds),
            "factor": cascade.factor,
            "wide_levels": list(cascade.wide_levels),
            "fallback_min_size_px": cascade.fallback_min_size_px,
            "skip_plain_stripe": cascade.skip_plain_stripe,
            "stripe_keypoints": cascade.stripe_keypoints,
            "match_iou": 0.5,
            **metrics,
        }
    )
    if args.json:
        emit_json(doc)
        return 0
    print(
        f"{doc['images']} images ({doc['pairs']} pairs, {doc['beads']} with a bead) in {doc['data']}, "
        f"models {doc['models']}"
    )
    print(f"recall    {_pct(doc['recall'])}   precision {_pct(doc['precision'])}   (IoU >= 0.5)")
    for glue, g in doc["per_glue"].items():
        print(
            f"  {glue:<8s} {g['beads']:4d} beads   recall {_pct(g['recall'])}   "
            f"precision {_pct(g['precision'])}"
        )
    tables = [("key-point error before refinement", doc["keypoint_error_px"])]
    if cascade.stripe_keypoints:
        tables = [
            ("key-point error before refinement, from the stripe", doc["keypoint_error_px"]),
            ("the networks' own key points (O-Net, L-Net)", doc["network_keypoint_error_px"]),
        ]
    for title, table in tables:
        print(f"{title} (px; along / across the true toe line D-E):")
        for name, stats in table.items():
            print(
                f"  {name}  median {stats['median_px']:6.2f}   p95 {stats['p95_px']:6.2f}   "
                f"max {stats['max_px']:6.2f}   along {stats['along_median_px']:5.2f} / "
                f"{stats['along_p95_px']:5.2f}   across {stats['across_median_px']:5.2f} / "
                f"{stats['across_p95_px']:5.2f}"
            )
    wall, cpu = doc["time_per_image_ms"], doc["cpu_time_per_image_ms"]
    print(
        f"time per image: median {wall['median']:.1f} ms wall, {cpu['median']:.1f} ms CPU "
        f"(p95 {wall['p95']:.1f} / {cpu['p95']:.1f} ms)"
    )
    if doc["missed"]:
        shown = doc["missed"][:MISSED_SHOWN]  # the table stays readable; --json lists them all
        more = doc["missed_count"] - len(shown)
        print(f"missed: {', '.join(shown)}" + (f" and {more} more (--json lists all)" if more > 0 else ""))
    return 0


def _cascade_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--models", default=None, help="model folder (pnet/rnet/onet.onnx); default: the shipped bead models"
    )
    p.add_argument(
        "--min-size",
        type=float,
        default=None,
        help="smallest object in px (default: the models' cascade.json)",
    )
    p.add_argument(
        "--thresholds",
        type=float,
        nargs=3,
        metavar=("P", "R", "O"),
        default=None,
        help="score thresholds of P-Net, R-Net, O-Net (default: the models' cascade.json)",
    )
    p.add_argument(
        "--factor", type=float, default=None, help="pyramid scale factor in (0, 1) (default 0.709)"
    )
    p.add_argument(
        "--keypoint-passes",
        type=float,
        nargs="*",
        metavar="SHARE",
        default=None,
        help="L-Net passes (patch side / box side) where the folder has lnet.onnx; no value: O-Net's key "
        "points as published (default: the models' cascade.json)",
    )
    p.add_argument(
        "--wide-levels",
        type=float,
        nargs="*",
        metavar="V",
        default=None,
        help="STRETCH MIN_PX: where the square levels frame nothing, P-Net once more on levels STRETCH "
        "times coarser along the stripe, for windows at least MIN_PX long; no value: off, MTCNN as "
        "published (default: the models' cascade.json)",
    )
    p.add_argument(
        "--fallback-min-size",
        type=float,
        default=None,
        metavar="PX",
        help="where the first pass frames nothing, P-Net once more on square windows from PX up to the min "
        "size; 0: off (default: the models' cascade.json)",
    )
    p.add_argument(
        "--skip-plain-stripe",
        choices=("on", "off"),
        default=None,
        help="on: P-Net leaves out the windows that see only plain, straight substrate stripe (with the "
        "stripe band); off: every window touching the stripe, as published (default: the models' "
        "cascade.json)",
    )
    p.add_argument(
        "--stripe-keypoints",
        choices=("on", "off"),
        default=None,
        help="on: each detection's key points from the laser stripe around it (toes where it leaves the "
        "substrate line, apex where it stands highest; the networks' points where it shows no section); "
        "off: the networks' points (default: the models' cascade.json)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON document")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("mtcnn", help="the MTCNN bead detector: detect on an image, evaluate on a dataset")
    verbs = p.add_subparsers(dest="mtcnn_verb", metavar="ACTION", required=True)
    det = verbs.add_parser(
        "detect",
        help="run the cascade on one image: boxes, scores, key points A..E (0-based px)",
        description=__doc__,
    )
    det.add_argument("image", help="image file (read with OpenCV)")
    _cascade_options(det)
    det.set_defaults(handler=_detect)
    ev = verbs.add_parser(
        "eval",
        help="recall, precision (IoU 0.5), key-point error per point and time per image on a rendered folder",
        description=__doc__,
    )
    ev.add_argument(
        "--data", required=True, help="folder written by `station sim render` (NNNN_L/R.png, NNNN.json)"
    )
    ev.add_argument("--limit", type=int, default=None, help="evaluate only the first N pairs")
    _cascade_options(ev)
    ev.set_defaults(handler=_eval)

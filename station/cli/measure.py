"""``station measure LEFT RIGHT --stereo FILE``: one section from one stereo pair, off the cell.

What a quality engineer runs on a saved pair (a recording's frames, a rendered pair, a customer's image)
to see exactly what the station would measure: key points, width, height, area, confidence and flags.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from station.cli._output import emit_json


def _read_mono(path: str, field_name: str) -> Any:
    import cv2

    from station.errors import FileFieldError

    if not Path(path).is_file():
        raise FileFieldError(path, field_name, "an existing image file (8-bit mono PNG)")
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileFieldError(path, field_name, "a decodable image (8-bit mono PNG)")
    return image


def _run(args: argparse.Namespace) -> int:
    from station.calibration.files import load_stereo
    from station.measure.mtcnn import default_model_dir, measurement_cascade
    from station.measure.pipeline import BeadMeasurer, PipelineSettings

    left = _read_mono(args.left, "left image")
    right = _read_mono(args.right, "right image")
    calibration = load_stereo(args.stereo)
    cascade = measurement_cascade(args.models or default_model_dir())
    measurer = BeadMeasurer(calibration, cascade, PipelineSettings(method=args.method))
    result = measurer.measure(left, right)
    doc = result.to_dict()
    if args.json:
        emit_json(doc)
        return 0
    if not result.detected:
        print(f"no bead measured: flags {', '.join(result.flags) or '-'}")
        return 0

    def mm(value: float | None, unit: str = "mm") -> str:
        return "-" if value is None else f"{value:.3f} {unit}"

    print(f"width       {mm(result.width_mm)}")
    print(f"height      {mm(result.height_mm)}")
    print(f"area        {mm(result.area_mm2, 'mm2')}")
    print(f"confidence  {result.confidence:.2f}")
    print(f"flags       {', '.join(result.flags) or '-'}")
    print("time        " + ", ".join(f"{k} {v:.1f} ms" for k, v in result.timing_ms.items()))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("measure", help="measure the bead in one stereo pair (off the cell)")
    p.add_argument("left", help="left image (8-bit mono)")
    p.add_argument("right", help="right image (8-bit mono)")
    p.add_argument("--stereo", required=True, help="stereo calibration file (DESIGN.md 6)")
    p.add_argument("--models", default=None, help="MTCNN model folder (default: the shipped models)")
    p.add_argument(
        "--method", default="ours", choices=["ours", "refined", "cascade"], help="measurement method"
    )
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(handler=_run)

"""``station version``: software and library versions (what a report records)."""

from __future__ import annotations

import argparse
import platform
from typing import Any

from station import __version__
from station.cli._output import emit_json


def versions() -> dict[str, Any]:
    import cv2
    import numpy
    import onnxruntime
    import scipy

    return {
        "station": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "opencv": cv2.__version__,
        "onnxruntime": onnxruntime.__version__,
        "machine": platform.machine(),
    }


def _run(args: argparse.Namespace) -> int:
    info = versions()
    if args.json:
        emit_json(info)
    else:
        for key, value in info.items():
            print(f"{key:12s} {value}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("version", help="print software and library versions")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(handler=_run)

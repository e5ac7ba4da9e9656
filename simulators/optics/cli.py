"""Command line of the optics simulator (``python -m simulators.optics <verb>``).

Verbs: ``render`` writes a dataset (NNNN_L.png, NNNN_R.png, NNNN.json, stereo.yaml), the same files as
``station sim render``;
``write-config`` writes the simulated cell's rig.yaml and its TRUE stereo.yaml and hand_eye.yaml;
``examples`` writes one cropped example pair per glue kind; ``bench`` prints milliseconds per rendered pair.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from station.errors import InputError, StationError

GLUE_CHOICES = ("white", "blue", "black", "mixed")


def _config(path: str | None) -> object:
    from simulators.optics.dataset import SectionConfig
    from simulators.optics.rig import load_rig_spec

    if path is None:
        return None
    return SectionConfig(rig=load_rig_spec(path))


def render_dataset(
    out: str | Path,
    count: int,
    seed: int,
    *,
    glue: str = "mixed",
    config: str | None = None,
    start: int = 0,
    workers: int = 1,
) -> dict[str, object]:
    """Write a dataset (``write_dataset``) from command-line values; returns the summary document.

    Shared by ``python -m simulators.optics render`` and ``station sim render`` so both write the same files.
    """
    from simulators.optics.dataset import write_dataset

    if glue not in GLUE_CHOICES:
        raise InputError(f"--glue must be one of {GLUE_CHOICES}, got {glue!r}")
    t0 = time.perf_counter()
    path = write_dataset(
        out,
        count,
        seed,
        glue=None if glue == "mixed" else glue,
        config=_config(config),  # type: ignore[arg-type]
        start=start,
        workers=workers,
    )
    dt = time.perf_counter() - t0
    return {
        "out": str(path),
        "count": count,
        "seed": seed,
        "glue": glue,
        "start": start,
        "seconds": round(dt, 3),
        "ms_per_pair": round(1000 * dt / max(count, 1), 1),
    }


def _render(args: argparse.Namespace) -> int:
    doc = render_dataset(
        args.out,
        args.count,
        args.seed,
        glue=args.glue,
        config=args.config,
        start=args.start,
        workers=args.workers,
    )
    print(json.dumps(doc))
    return 0


def _write_config(args: argparse.Namespace) -> int:
    from simulators.optics.rig import load_rig_spec, write_cell_files

    spec = load_rig_spec(args.rig) if args.rig else None
    paths = write_cell_files(args.out, spec)
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0


def time_renders(count: int, seed: int) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of ``count`` random sections (seeds seed+1...), after one warm-up render."""
    from simulators.optics.dataset import render_random_section

    render_random_section(seed)  # warm the caches (rays, fixed-pattern noise)
    wall, cpu = [], []
    for i in range(count):
        t0, c0 = time.perf_counter(), time.process_time()
        render_random_section(seed + 1 + i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def _bench(args: argparse.Namespace) -> int:
    import cv2

    cv2.setNumThreads(args.threads)  # one core by default (also set OMP_NUM_THREADS=1 for numpy)
    wall, cpu = time_renders(args.count, args.seed)
    wall.sort()
    cpu.sort()
    doc = {
        "pairs": args.count,
        "wall_ms_median": round(1000 * wall[len(wall) // 2], 1),
        "cpu_ms_median": round(1000 * cpu[len(cpu) // 2], 1),
        "wall_ms_max": round(1000 * wall[-1], 1),
        "cpu_ms_min": round(1000 * cpu[0], 1),
        "opencv_threads": args.threads,
    }
    print(json.dumps(doc))
    return 0


EXAMPLE_SEEDS = {"white": 12, "blue": 17, "black": 14}
CROP_PX = (384, 192)


def _crop(img: NDArray[np.uint8], centre: tuple[float, float]) -> tuple[NDArray[np.uint8], list[int]]:
    a = np.asarray(img)
    h, w = a.shape
    cw, ch = CROP_PX
    x0 = int(min(max(round(centre[0] - cw / 2), 0), w - cw))
    y0 = int(min(max(round(centre[1] - ch / 2), 0), h - ch))
    return a[y0 : y0 + ch, x0 : x0 + cw], [x0, y0]


def _examples(args: argparse.Namespace) -> int:
    import cv2

    from simulators.optics.dataset import render_random_section

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for glue, seed in EXAMPLE_SEEDS.items():
        pair = render_random_section(seed, glue=glue, bead_present=True)
        doc: dict[str, object] = {
            "seed": seed,
            "glue": glue,
            "crop_size_px": list(CROP_PX),
            "truth": pair.truth,
        }
        for side in ("left", "right"):
            x1, y1, x2, y2 = pair.truth[f"bbox_{side}_px"]
            crop, origin = _crop(getattr(pair, side), ((x1 + x2) / 2, (y1 + y2) / 2))
            cv2.imwrite(str(out / f"{glue}_{side}.png"), crop)
            doc[f"crop_{side}_origin_px"] = origin
        (out / f"{glue}.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(json.dumps({"out": str(out), "glues": list(EXAMPLE_SEEDS)}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m simulators.optics", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    r = sub.add_parser("render", help="write a dataset of rendered stereo pairs with ground truth")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--count", "--n", dest="count", type=int, required=True, help="number of pairs")
    r.add_argument("--seed", type=int, default=0, help="dataset seed (same seed, same files)")
    r.add_argument("--glue", choices=GLUE_CHOICES, default="mixed", help="glue kind (default: mixed)")
    r.add_argument("--start", type=int, default=0, help="index of the first pair (split a dataset)")
    r.add_argument("--workers", type=int, default=1, help="render in this many processes")
    r.add_argument(
        "--config", default=None, help="rig YAML (default: the built-in rig = configs/sim-cell/rig.yaml)"
    )
    r.set_defaults(handler=_render)
    w = sub.add_parser("write-config", help="write rig.yaml, the true stereo.yaml and hand_eye.yaml")
    w.add_argument("--out", default="configs/sim-cell", help="output folder (default: configs/sim-cell)")
    w.add_argument("--rig", default=None, help="rig YAML to start from (default: the built-in rig)")
    w.set_defaults(handler=_write_config)
    e = sub.add_parser("examples", help="write one small cropped example pair per glue kind (for the docs)")
    e.add_argument("--out", default="docs/optics-simulator")
    e.set_defaults(handler=_examples)
    b = sub.add_parser("bench", help="time the renderer (ms per pair, one process)")
    b.add_argument("--count", type=int, default=10)
    b.add_argument("--seed", type=int, default=1000)
    b.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    b.set_defaults(handler=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code: int = args.handler(args)
        return code
    except StationError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"INPUT: {exc}", file=sys.stderr)
        return 2


__all__ = ["GLUE_CHOICES", "Path", "build_parser", "main", "render_dataset"]

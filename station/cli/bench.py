"""``station bench``: accuracy and speed of the measurement on freshly rendered sections (paper tables)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from station.cli._output import emit_json


def _accuracy(args: argparse.Namespace) -> int:
    from station.bench.accuracy import GLUES, METHODS, format_table, run_accuracy

    glues = tuple(g for g in (args.glue or ",".join(GLUES)).split(",") if g)
    methods = tuple(m for m in (args.methods or ",".join(METHODS)).split(",") if m)

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"bench: {msg}", file=sys.stderr, flush=True)

    doc = run_accuracy(
        args.n,
        args.seed,
        glues=glues,
        methods=methods,
        calibration=args.calibration,
        stereo_file=args.stereo,
        model_dir=args.models,
        repeats=args.repeats,
        repeat_sections=args.repeat_sections,
        fallback_sigma_px=args.stand_in if args.stand_in is not None else 1.5,
        stand_in=args.stand_in is not None,
        effects=_effects(args.effects),
        progress=progress,
        keypoint_passes=args.keypoint_passes,
        stripe_keypoints=None if args.stripe_keypoints is None else args.stripe_keypoints == "on",
    )
    if args.json:
        emit_json(doc)
    else:
        print(format_table(doc))
    return 0


def _effects(items: list[str] | None) -> dict[str, Any]:
    """``NAME=VALUE`` pairs (YAML scalars: true, 0.2, ...) -> a dict of Effects overrides."""
    import yaml

    from station.errors import ConfigError

    out: dict[str, Any] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--effects: expected NAME=VALUE (e.g. speckle=false), got {item!r}")
        out[name.strip()] = yaml.safe_load(value)
    return out


def _speed(args: argparse.Namespace) -> int:
    from pathlib import Path

    from station.bench import speed

    verb = args.bench_verb
    if verb == "render":
        doc = speed.bench_render(args.count, args.seed)
    elif verb == "cascade":
        stripe = None if args.stripe_keypoints is None else args.stripe_keypoints == "on"
        doc = speed.bench_cascade(args.count, args.seed, args.models, stripe)
    elif verb == "io":
        doc = {**speed.bench_serial(args.count), **{"bench": "io"}}
        trigger = speed.bench_trigger_to_pair(args.pairs, args.seed)
        doc["trigger_to_pair"] = trigger["trigger_to_pair"]
        doc["render_only"] = trigger["render_only"]
    else:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="bench-run-") as tmp:
            out = Path(args.out) if args.out else Path(tmp)
            doc = speed.bench_run(Path(args.recipe), Path(args.config), out)
    if args.json:
        emit_json(doc)
    else:
        _print_speed(doc)
    return 0


def _print_speed(doc: dict[str, object], indent: str = "") -> None:
    for key, value in doc.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            _print_speed(value, indent + "  ")
        else:
            print(f"{indent}{key}: {value}")


def _speed_parsers(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    render = verbs.add_parser("render", help="ms per rendered stereo pair, every optical effect, one core")
    render.add_argument("--count", type=int, default=20)
    render.add_argument("--seed", type=int, default=424242)
    cascade = verbs.add_parser(
        "cascade", help="MTCNN cascade per 1280 x 1024 image and per stage, one thread"
    )
    cascade.add_argument("--count", type=int, default=20, help="rendered pairs (both images are timed)")
    cascade.add_argument("--seed", type=int, default=515151)
    cascade.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    cascade.add_argument(
        "--stripe-keypoints",
        choices=("on", "off"),
        default=None,
        help="key points from the stripe around each detection (default: the models' cascade.json)",
    )
    io = verbs.add_parser(
        "io", help="serial round trip (pty, socket://) and trigger-to-frame-pair through the virtual camera"
    )
    io.add_argument("--count", type=int, default=500, help="round trips per transport")
    io.add_argument("--pairs", type=int, default=20, help="triggers through the virtual camera")
    io.add_argument("--seed", type=int, default=7)
    run = verbs.add_parser(
        "run", help="a recipe in the simulated cell against its pure motion and settle time"
    )
    run.add_argument("--recipe", default="recipes/demo-panel.yaml")
    run.add_argument("--config", default="configs/sim-cell/cell.yaml")
    run.add_argument("--out", default=None, help="keep the run data here (default: a temp folder)")
    for parser in (render, cascade, io, run):
        parser.add_argument("--json", action="store_true", help="print one JSON document")
        parser.set_defaults(handler=_speed)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="accuracy and speed benchmarks of the measurement (rendered data)")
    verbs = p.add_subparsers(dest="bench_verb", metavar="BENCH", required=True)
    acc = verbs.add_parser(
        "accuracy",
        help="render a fresh test set and print MAE, MRE, MT, repeatability and %%GRR per glue and method",
    )
    acc.add_argument("--n", type=int, default=300, help="sections to render (glues in turn; default 300)")
    acc.add_argument("--seed", type=int, default=20261213, help="bench seed (sections derive from it)")
    acc.add_argument("--glue", default=None, help="comma-separated glue kinds (default white,blue,black)")
    acc.add_argument(
        "--methods", default=None, help="comma-separated methods (default ours,refined,cascade,full-stripe)"
    )
    acc.add_argument("--calibration", choices=("true", "estimated"), default="true")
    acc.add_argument(
        "--stereo",
        default=None,
        help="with --calibration estimated: a stereo.yaml to use (default: calibrate from rendered boards)",
    )
    acc.add_argument("--models", default=None, help="cascade model folder (default: the shipped models)")
    acc.add_argument(
        "--keypoint-passes",
        type=float,
        nargs="*",
        metavar="SHARE",
        default=None,
        help="run the cascade's L-Net passes (patch side / box side) as `station mtcnn` does; default: "
        "none, as the measurement pipeline runs it",
    )
    acc.add_argument(
        "--stripe-keypoints",
        choices=("on", "off"),
        default=None,
        help="on: the cascade's key points from the stripe around each detection (as `station mtcnn "
        "--stripe-keypoints on`), so `refined` and `cascade` start from them; default: off, as the "
        "measurement pipeline runs it",
    )
    acc.add_argument(
        "--stand-in",
        type=float,
        default=None,
        metavar="SIGMA_PX",
        help="use the perturbed-truth stand-in (true key points + SIGMA_PX noise) instead of the cascade",
    )
    acc.add_argument("--repeats", type=int, default=3, help="re-renders per bead for repeatability")
    acc.add_argument(
        "--repeat-sections", type=int, default=30, help="beads per glue for repeatability (default 30)"
    )
    acc.add_argument(
        "--effects",
        nargs="+",
        metavar="NAME=VALUE",
        help="change image-formation effects for an error budget, e.g. speckle=false exposure_jitter=0 "
        "(fields of simulators.optics.Effects)",
    )
    acc.add_argument("--json", action="store_true", help="print one JSON document")
    acc.add_argument("--quiet", action="store_true", help="no progress on stderr")
    acc.set_defaults(handler=_accuracy)
    _speed_parsers(verbs)

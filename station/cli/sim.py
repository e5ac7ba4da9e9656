"""``station sim render``: write a dataset of rendered stereo pairs with exact ground truth.

Offline tooling on top of the optical cell simulator (``simulators.optics``; import-linter allows this one
module to import it). Files: ``DIR/NNNN_L.png``, ``DIR/NNNN_R.png``, ``DIR/NNNN.json`` (DESIGN.md 6 ground
truth) per pair and ``DIR/stereo.yaml``, the rig's true calibration. The same seed writes the same files.
The simulator is imported inside the handler so ``station --help`` stays cheap.
"""

from __future__ import annotations

import argparse

from station.cli._output import emit_json
from station.errors import InputError

GLUE_CHOICES = ("white", "blue", "black", "mixed")


def _render(args: argparse.Namespace) -> int:
    if args.n < 0 or args.start < 0 or args.workers < 1:
        raise InputError(
            f"--n and --start must be >= 0 and --workers >= 1, got {args.n}, {args.start}, {args.workers}"
        )
    from simulators.optics.cli import render_dataset

    doc = render_dataset(
        args.out,
        args.n,
        args.seed,
        glue=args.glue,
        config=args.config,
        start=args.start,
        workers=args.workers,
    )
    if args.json:
        emit_json(doc)
    else:
        print(
            f"{doc['count']} pairs ({args.glue} glue, seed {args.seed}) written to {doc['out']} "
            f"in {doc['seconds']} s ({doc['ms_per_pair']} ms per pair)"
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="the optical cell simulator: render datasets with ground truth")
    verbs = p.add_subparsers(dest="sim_verb", metavar="SIM_VERB", required=True)
    r = verbs.add_parser(
        "render",
        help="write N rendered stereo pairs (NNNN_L.png, NNNN_R.png, NNNN.json) and the true stereo.yaml",
        description=__doc__,
    )
    r.add_argument("--out", required=True, help="output folder (created)")
    r.add_argument("--n", "--count", dest="n", type=int, required=True, help="number of pairs")
    r.add_argument("--seed", type=int, default=0, help="dataset seed: the same seed gives the same files")
    r.add_argument("--glue", choices=GLUE_CHOICES, default="mixed", help="glue kind (default: mixed)")
    r.add_argument(
        "--config",
        default=None,
        help="rig YAML (configs/sim-cell/rig.yaml, or a file with 'rig: rig.yaml'); default: built-in rig",
    )
    r.add_argument("--start", type=int, default=0, help="index of the first pair (split one dataset)")
    r.add_argument("--workers", type=int, default=1, help="render in this many processes (same files)")
    r.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    r.set_defaults(handler=_render)

"""``station train mtcnn --out DIR``: train the bead cascade from scratch on rendered pairs (needs torch)."""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

from station.cli._output import emit_json
from station.errors import ConfigError, ErrorCode, InputError, StationError


def _stage_ints(values: list[int], what: str) -> dict[str, int]:
    if len(values) == 1:
        values = values * 3
    if len(values) != 3 or min(values) <= 0:
        raise ConfigError(f"--{what} takes 1 or 3 positive integers (P R O), got {values}")
    return dict(zip(("pnet", "rnet", "onet"), values, strict=True))


def _mtcnn(args: argparse.Namespace) -> int:
    try:
        from station.train.pipeline import TrainConfig, train_cascade
    except ImportError as exc:  # torch is the optional `train` extra
        raise StationError(
            f"training needs the 'train' extra (torch, onnx): {exc}", code=ErrorCode.CONFIG
        ) from exc
    if not 0.0 <= args.landmark_reach <= 1.0:
        raise InputError(f"--landmark-reach must lie in [0, 1] crop sides, got {args.landmark_reach}")
    if args.lnet_per_bead < 0 or args.lnet_epochs <= 0:
        raise InputError(
            "--lnet-per-bead must be >= 0 and --lnet-epochs > 0, "
            f"got {args.lnet_per_bead} and {args.lnet_epochs}"
        )
    if not args.keypoint_passes or not all(0.05 <= v <= 1.0 for v in args.keypoint_passes):
        raise InputError(
            f"--keypoint-passes takes shares of the box side in [0.05, 1], got {args.keypoint_passes}"
        )
    work = Path(args.work_dir) if args.work_dir else Path(tempfile.mkdtemp(prefix="mtcnn-train-"))
    config = TrainConfig(
        out_dir=Path(args.out),
        work_dir=work,
        seed=args.seed,
        train_pairs=args.pairs,
        eval_pairs=args.eval_pairs,
        eval_seed=args.eval_seed,
        patches=_stage_ints(args.patches, "patches"),
        epochs=_stage_ints(args.epochs, "epochs"),
        lr=args.lr,
        batch_size=args.batch_size,
        min_size_px=args.min_size,
        thresholds=tuple(args.thresholds),
        threads=args.threads,
        landmark_reach=args.landmark_reach,
        lnet_per_bead=args.lnet_per_bead,
        lnet_epochs=args.lnet_epochs,
        keypoint_passes=tuple(args.keypoint_passes),
        command="station " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    provenance = train_cascade(config)
    if args.json:
        emit_json(provenance)
    else:
        held = provenance.get("held_out", {})
        print(f"models written to {config.out_dir} (work folder {work})")
        print(
            f"total time {provenance['timings_s']['total_s']:.0f} s; held-out recall {held.get('recall')}, "
            f"precision {held.get('precision')}"
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("train", help="offline training of the measurement models (needs the 'train' extra)")
    verbs = p.add_subparsers(dest="train_verb", metavar="MODEL", required=True)
    m = verbs.add_parser(
        "mtcnn", help="train P-Net, R-Net, O-Net (and L-Net) on rendered stripe pairs and export ONNX"
    )
    m.add_argument(
        "--out", required=True, help="model folder to write (pnet/rnet/onet.onnx, provenance.json)"
    )
    m.add_argument(
        "--work-dir", default=None, help="folder for rendered images and patches (default: a temp dir)"
    )
    m.add_argument("--seed", type=int, default=1, help="training seed (renders use seed*1e6 + i)")
    m.add_argument("--pairs", type=int, default=400, help="rendered training pairs (each gives 2 images)")
    m.add_argument(
        "--patches", type=int, nargs="+", default=[150_000], help="patches per stage: 1 or 3 values"
    )
    m.add_argument("--epochs", type=int, nargs="+", default=[12], help="epochs per stage: 1 or 3 values")
    m.add_argument("--lr", type=float, default=0.001, help="base learning rate (x0.1 at 60 %% and 85 %%)")
    m.add_argument("--batch-size", type=int, default=64)
    m.add_argument(
        "--min-size", type=float, default=None, help="cascade min size px (default: from the data)"
    )
    m.add_argument("--thresholds", type=float, nargs=3, default=[0.6, 0.7, 0.7], metavar=("P", "R", "O"))
    m.add_argument("--eval-pairs", type=int, default=100, help="held-out pairs rendered for the report")
    m.add_argument("--eval-seed", type=int, default=900_000, help="first seed of the held-out pairs")
    m.add_argument("--threads", type=int, default=2, help="torch threads")
    m.add_argument(
        "--landmark-reach",
        type=float,
        default=0.0,
        help="landmark samples may have key points this many crop sides outside the crop (0: all inside)",
    )
    m.add_argument(
        "--lnet-per-bead",
        type=int,
        default=0,
        help="L-Net, the key-point stage after O-Net: patch samples per training bead (0: no L-Net)",
    )
    m.add_argument("--lnet-epochs", type=int, default=12, help="L-Net epochs")
    m.add_argument(
        "--keypoint-passes",
        type=float,
        nargs="+",
        default=[0.5, 0.25],
        help="L-Net passes at run time: patch side as a share of O-Net's box side, one value per pass",
    )
    m.add_argument("--json", action="store_true", help="print the provenance document")
    m.set_defaults(handler=_mtcnn)

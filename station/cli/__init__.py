"""The ``station`` command: one verb per module in this package.

Every verb has ``--help``, returns 0 on success and non-zero with a one-line reason on stderr on failure;
verbs that report results print one JSON document on stdout with ``--json`` (DESIGN.md 6).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from station import __version__
from station.errors import StationError


def verb_modules() -> list[str]:
    """Every public module of this package is a verb with ``register(subparsers)``.

    Registration must stay cheap (no torch, no models): heavy imports belong inside the handlers.
    """
    names = [m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")]
    return [f"{__name__}.{name}" for name in sorted(names)]


EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INVALID_INPUT = 2
EXIT_FAULT = 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="station",
        description="Robot glue-bead inspection station (laser stripe + stereo pair on a UR arm).",
    )
    parser.add_argument("--version", action="version", version=f"station {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name in verb_modules():
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except StationError as exc:
        print(f"station {args.verb}: {exc}", file=sys.stderr)
        return EXIT_INVALID_INPUT if exc.code.value in ("RECIPE", "CALIB", "CONFIG", "INPUT") else EXIT_FAULT
    except KeyboardInterrupt:
        print(f"station {args.verb}: interrupted", file=sys.stderr)
        return 130
    return code

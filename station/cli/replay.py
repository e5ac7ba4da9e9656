"""``station replay RECORDING``: measure a recorded run again and compare with what it measured.

Exit 0 when every section is reproduced exactly (same values, same verdicts), 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys


def _run(args: argparse.Namespace) -> int:
    from station.cli._output import emit_json
    from station.run.replay import replay

    result = replay(args.recording)
    if result.models_changed:
        print(
            f"station replay: the models differ from the recording's ({', '.join(result.models_changed)}); "
            "values can only be reproduced with the models the run used",
            file=sys.stderr,
        )
    if args.json:
        emit_json(
            {
                "reproduced": result.reproduced,
                "max_abs_diff": result.max_abs_diff if result.max_abs_diff != float("inf") else None,
                "verdicts_match": result.verdicts_match,
                "models_changed": result.models_changed,
                "sections": result.sections,
            }
        )
    else:
        for r in result.sections:
            w = r["width_mm"]
            print(
                f"{r['section_id']:>14s}  {r['verdict']:12s} (recorded {r['recorded_verdict']})  "
                f"width {'-' if w is None else f'{w:.4f}'}"
            )
        print(f"reproduced: {result.reproduced} (max |difference| {result.max_abs_diff:.3g})")
    return 0 if result.reproduced else 1


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="replay a recording and check it reproduces the measurements")
    p.add_argument("recording", help="recording folder (from `station run --record DIR`)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(handler=_run)

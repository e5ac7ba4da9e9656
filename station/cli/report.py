"""``station report RUN``: the HTML report (plots, defects, thumbnails, versions) and CSV/JSON/PLY exports."""

from __future__ import annotations

import argparse
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from station.cli._output import emit_json
    from station.errors import InputError
    from station.results.report import build_report
    from station.results.store import Store
    from station.run.session import DB_NAME, data_dir

    data = data_dir(args.data)
    if not (data / DB_NAME).exists():
        raise InputError(f"{data / DB_NAME}: no results database (run a recipe first, or pass --data)")
    store = Store(data / DB_NAME)
    try:
        out = Path(args.out) if args.out else data / "reports" / f"run-{args.run}"
        summary = build_report(store, args.run, out)
    finally:
        store.close()
    if args.json:
        emit_json(summary)
    else:
        print(
            f"run {args.run}: {summary['state']}, verdict {summary['verdict'] or '-'}, "
            f"{summary['sections']} sections, {len(summary['defects'])} defects"
        )
        for d in summary["defects"]:
            print(f"  {d['kind']:14s} seam {d['seam_id']}  {d['s_start_mm']:.1f}..{d['s_end_mm']:.1f} mm")
        print(f"report: {summary['files']['html']}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("report", help="write the report of a stored run (HTML + CSV/JSON/PLY)")
    p.add_argument("run", type=int, help="run id (see `station runs`)")
    p.add_argument("--out", metavar="DIR", help="output folder (default DATA/reports/run-N)")
    p.add_argument("--data", metavar="DIR", help="results folder (default $STATION_DATA or ./station-data)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(handler=_run)

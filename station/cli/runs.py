"""``station runs``: the stored runs, newest first (interrupted runs are marked when the store opens)."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from station.cli._output import emit_json
    from station.results.store import Store
    from station.run.session import DB_NAME, data_dir

    path = data_dir(args.data) / DB_NAME
    if not path.exists():
        rows = []
        latch = None
    else:
        store = Store(path)
        rows = store.runs(args.limit)
        latch = store.active_latch()
        store.close()
    if args.json:
        emit_json({"db": str(path), "safety_latch": latch, "runs": [r.__dict__ for r in rows]})
        return 0
    if latch:
        print(f"SAFETY STOP LATCHED since {latch['set_at']}: {latch.get('message')} (station ack)")
    print(
        f"{'run':>4s}  {'started':29s}  {'recipe':20s}  {'part':14s}  {'state':11s}  {'verdict':7s}  sections"
    )
    for r in rows:
        print(
            f"{r.id:4d}  {r.started_at:29s}  {r.recipe_name[:20]:20s}  {r.part_id[:14]:14s}  {r.state:11s}  "
            f"{r.verdict or '-':7s}  {r.sections_planned}"
            + (f"  (resumes {r.resumed_from})" if r.resumed_from else "")
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("runs", help="list stored runs")
    p.add_argument("--data", metavar="DIR", help="results folder (default $STATION_DATA or ./station-data)")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(handler=_run)

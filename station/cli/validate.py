"""``station validate RECIPE --config CELL``: the three validation stages, and nothing moves.

Parse (file, line and field of every error), static checks against the cell (workspace box, speed and
acceleration limits, inverse-kinematics reachability along the path) and the dry-run estimate of the path
and its duration. ``station run --dry-run --sim`` then drives the path on the simulator.
"""

from __future__ import annotations

import argparse
from typing import Any


def _run(args: argparse.Namespace) -> int:
    from station.cli._output import emit_json
    from station.config import load_config
    from station.recipe import read_recipe
    from station.run.plan import validate

    loaded = load_config(args.config)
    parsed = read_recipe(args.recipe)
    _, hand_eye = loaded.load_calibration()
    report = validate(parsed, loaded.config, hand_eye.cam2tcp)
    doc = report.summary()
    if args.sim and report.ok:
        doc["dry_run"] = _dry_run_on_sim(loaded, parsed, report, hand_eye.cam2tcp)
    if args.json:
        emit_json(doc)
        return 0 if report.ok else 2
    report.raise_if_invalid()
    est = doc["estimate"]
    print(f"recipe {doc['recipe']} for part {doc['part']}: valid on cell {loaded.config.name}")
    print(f"  seams        {', '.join(doc['seams'])}")
    print(f"  sections     {int(est['sections'])}")
    print(f"  path         {est['path_mm']:.0f} mm (TCP, approach to retract)")
    print(f"  motion       {est['motion_s']:.2f} s + settle {est['settle_s']:.2f} s")
    print(f"  estimated    {est['total_s']:.2f} s with capture")
    if "dry_run" in doc:
        d = doc["dry_run"]
        print(f"  dry run      {d['outcome']} on the simulator: {d['total_s']:.2f} s of motion and settle "
              f"(estimate {est['motion_and_settle_s']:.2f} s)")  # fmt: skip
    return 0


def _dry_run_on_sim(loaded: Any, parsed: Any, report: Any, cam2tcp: Any) -> dict[str, Any]:
    """Stage 3 on the simulator: drive the path with the laser off, time it, leave nothing behind."""
    import tempfile
    from pathlib import Path

    from station.errors import StationError
    from station.results.store import Store
    from station.run.engine import RunContext, RunEngine
    from station.run.session import open_devices
    from station.run.simcell import SimCellProcess

    def no_measurement(pair: Any) -> Any:
        raise StationError("a dry run measures nothing")

    with tempfile.TemporaryDirectory() as tmp, SimCellProcess(loaded) as sim:
        cfg = loaded.with_device_params(sim.start())
        devices = open_devices(cfg.config)
        try:
            ctx = RunContext(parsed, cfg, report.plan, cam2tcp, dry_run=True)
            store = Store(Path(tmp) / "dry-run.sqlite")
            summary = RunEngine(
                devices.robot, devices.board, devices.camera, no_measurement, store, ctx
            ).run()
            store.close()
        finally:
            devices.close()
    return {"outcome": summary.outcome.value, "cause": summary.cause, **summary.timing}


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "validate", help="validate a seam recipe against a cell (nothing moves)", description=__doc__
    )
    p.add_argument("recipe", help="seam recipe (YAML)")
    p.add_argument("--config", required=True, help="cell config (YAML)")
    p.add_argument("--sim", action="store_true", help="also drive the path on the simulated cell (laser off)")
    p.add_argument(
        "--json", action="store_true", help="print one JSON document (path, sections, estimate, issues)"
    )
    p.set_defaults(handler=_run)

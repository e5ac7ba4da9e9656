"""``station run RECIPE --config CELL``: inspect a part. Exit 0 part passed, 1 failed, 2 bad input, 3 fault.

The recipe is validated (parse, static checks, duration estimate) before anything moves. Ctrl-C once
stops cleanly (the current section is finished and measured, the arm retracts; resumable with
``--resume``); twice aborts (the arm halts at once). Pause and resume: ``p`` / ``r`` and Enter on the
terminal, or SIGUSR1 / SIGUSR2 (station/cli/_operator.py).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

EXIT_PASSED, EXIT_FAILED, EXIT_FAULT = 0, 1, 3


class Progress:
    """One line per section (sections done, verdict, values, time left); rich colours on a terminal."""

    def __init__(self, stream: Any, planned: int, estimate_s: float) -> None:
        from rich.console import Console

        self.console = Console(
            file=stream, highlight=False, soft_wrap=True, width=None if stream.isatty() else 140
        )
        self.planned = planned
        self.estimate_s = estimate_s
        self.t0 = time.monotonic()
        self.done = 0
        self.todo = planned

    def __call__(self, kind: str, p: dict[str, Any]) -> None:
        if kind == "start":
            self.done = p["sections"] - p["todo"]
            self.todo = p["todo"]
            self.t0 = time.monotonic()
            est = p["estimate"]
            self.console.print(
                f"run {p['run_id']}: {p['todo']} of {p['sections']} sections, "
                f"path {est.get('path_mm', 0):.0f} mm, estimated {est.get('total_s', 0):.1f} s"
            )
        elif kind == "section":
            self.done = p["done"]
            elapsed = time.monotonic() - self.t0
            measured_here = max(1, self.done - (self.planned - self.todo))
            left_s = elapsed / measured_here * max(0, self.planned - self.done)
            colour = {"OK": "green", "NOK": "bold red"}.get(p["verdict"], "yellow")
            fails = ",".join(sorted({f.get("kind", "?") for f in p["failures"]}))

            def v(key: str) -> str:
                return "   -  " if p.get(key) is None else f"{p[key]:6.2f}"

            self.console.print(
                f"[{self.done:3d}/{self.planned}] {p['section_id']:>12s} s={p['s_mm']:7.1f} mm "
                f"[{colour}]{p['verdict'] or '-':>12s}[/{colour}] w {v('width_mm')} h {v('height_mm')} "
                f"off {v('offset_mm')}  {fails:14s} ~{left_s:5.1f} s left"
            )
        elif kind == "state" and p["to"] in ("paused", "stopping", "aborting", "faulted"):
            self.console.print(f"[yellow]run {p['to']}[/yellow]")


def print_table(summary: Any, stream: Any) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(file=stream, highlight=False, width=None if stream.isatty() else 120)
    table = Table(title=f"run {summary.run_id}: sections", show_lines=False)
    for col in ("section", "s (mm)", "verdict", "width", "height", "area", "offset", "failed checks"):
        table.add_column(
            col, justify="right" if col not in ("section", "verdict", "failed checks") else "left"
        )

    def f(v: Any, d: int = 3) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    for r in summary.sections:
        fails = ", ".join(sorted({f"{x.get('kind')}:{x.get('metric')}" for x in r["failures"]}))
        colour = {"OK": "green", "NOK": "red"}.get(r["verdict"], "yellow")
        table.add_row(
            r["section_id"],
            f(r["s_mm"], 1),
            f"[{colour}]{r['verdict']}[/{colour}]",
            f(r["width_mm"]),
            f(r["height_mm"]),
            f(r["area_mm2"], 2),
            f(r["offset_mm"]),
            fails,
        )
    console.print(table)
    if summary.defects:
        dt = Table(title="defects along the seam")
        for col in ("kind", "seam", "from (mm)", "to (mm)", "sections"):
            dt.add_column(col)
        for d in summary.defects:
            dt.add_row(
                d["kind"], d["seam_id"], f(d["s_start_mm"], 1), f(d["s_end_mm"], 1), str(len(d["sections"]))
            )
        console.print(dt)


def summary_doc(summary: Any, report: dict[str, Any] | None) -> dict[str, Any]:
    return {
        "run_id": summary.run_id,
        "outcome": summary.outcome.value,
        "verdict": summary.verdict,
        "reason": summary.reason,
        "cause": summary.cause,
        "sections": [
            {
                k: r[k]
                for k in (
                    "section_id",
                    "seam_id",
                    "s_mm",
                    "status",
                    "verdict",
                    "width_mm",
                    "height_mm",
                    "area_mm2",
                    "offset_mm",
                    "confidence",
                )
            }
            | {"failures": r["failures"]}
            for r in summary.sections
        ],
        "defects": summary.defects,
        "timing": summary.timing,
        "estimate": summary.estimate,
        "report": None if report is None else report["files"],
    }


def _run(args: argparse.Namespace) -> int:
    from station.cli._operator import HINT, install_signals, start_reader
    from station.cli._output import emit_json
    from station.cli.version import versions
    from station.config import load_config, resolved_devices
    from station.recipe import read_recipe
    from station.results.report import build_report
    from station.results.store import Store
    from station.run.engine import RunContext, RunEngine
    from station.run.measure import build_measurer
    from station.run.plan import validate
    from station.run.session import DB_NAME, calibration_facts, data_dir, model_facts, open_devices
    from station.run.simcell import SimCellProcess
    from station.run.states import Outcome

    loaded = load_config(args.config)
    parsed = read_recipe(args.recipe)
    stereo, hand_eye = loaded.load_calibration()
    report = validate(parsed, loaded.config, hand_eye.cam2tcp)
    report.raise_if_invalid()
    data = data_dir(args.data)
    store = Store(data / DB_NAME)
    out = sys.stderr if args.json else sys.stdout
    sim: SimCellProcess | None = None
    devices = None
    try:
        if args.sim:
            sim = SimCellProcess(loaded, data / "sim-cell.log")
            overrides = sim.start()
            loaded = loaded.with_device_params(overrides)
            print(
                f"simulated cell running (pid {sim.proc.pid if sim.proc else '?'}, "
                f"fault injection {sim.ready.get('control')})",
                file=out,
            )
        measurer, model_dir = build_measurer(loaded, stereo)
        devices = open_devices(loaded.config)
        for kind, dev in resolved_devices(loaded.config).items():
            params = ", ".join(f"{k}={v}" for k, v in dev["params"].items())
            print(f"{kind:9s} {dev['class']} ({params})", file=out)
        versions_doc = versions() | {"models": model_facts(model_dir)}
        ctx = RunContext(
            parsed,
            loaded,
            report.plan,
            hand_eye.cam2tcp,
            calibration=calibration_facts(loaded, stereo, hand_eye),
            versions=versions_doc,
            record_dir=None if args.record is None else Path(args.record),
            resume_run=args.resume,
            dry_run=args.dry_run,
        )
        progress = Progress(out, len(report.plan.sections), report.plan.estimate.get("total_s", 0.0))
        engine = RunEngine(
            devices.robot, devices.board, devices.camera, measurer, store, ctx, on_event=progress
        )
        presses = {"n": 0}

        def on_sigint(signum: int, frame: Any) -> None:
            presses["n"] += 1
            if presses["n"] == 1:
                print("stopping after this section (Ctrl-C again to abort)", file=sys.stderr)
                engine.request_stop()
            else:
                print("aborting", file=sys.stderr)
                engine.request_abort()

        # The engine runs in its own thread so that Ctrl-C (handled in the main thread) can overtake a move.
        result: dict[str, Any] = {}

        def target() -> None:
            try:
                result["summary"] = engine.run()
            except BaseException as exc:
                result["error"] = exc

        previous = signal.signal(signal.SIGINT, on_sigint)
        restore_signals = install_signals(engine)
        if sys.stdin.isatty():
            print(HINT, file=out)
            start_reader(sys.stdin, engine, out)
        try:
            worker = threading.Thread(target=target, name="run-engine")
            worker.start()
            while worker.is_alive():
                worker.join(0.2)
        finally:
            signal.signal(signal.SIGINT, previous)
            restore_signals()
        if "error" in result:
            raise result["error"]
        summary = result["summary"]
    finally:
        if devices is not None:
            devices.close()
        if sim is not None:
            sim.stop()
    built = None
    if args.report is not None or args.json:
        out_dir = Path(args.report) if args.report else data / "reports" / f"run-{summary.run_id}"
        built = build_report(store, summary.run_id, out_dir)
    store.close()
    if args.json:
        emit_json(summary_doc(summary, built))
    else:
        print_table(summary, sys.stdout)
        t = summary.timing
        print(
            f"run {summary.run_id}: {summary.outcome.value}; part verdict: {summary.verdict or '-'} "
            f"({summary.reason}); {t.get('total_s', 0):.1f} s, {t.get('s_per_section', 0):.2f} s per section"
        )
        if built is not None:
            print(f"report: {built['files']['html']}")
    if summary.outcome == Outcome.FAULTED:
        return EXIT_FAULT
    if summary.outcome == Outcome.COMPLETED and (summary.verdict == "OK" or args.dry_run):
        return EXIT_PASSED
    return EXIT_FAILED


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="run a seam recipe on the cell (exit 0 passed, 1 failed, 2 invalid input, 3 fault)",
        description=__doc__,
    )
    p.add_argument("recipe", help="seam recipe (YAML)")
    p.add_argument("--config", required=True, help="cell config (YAML)")
    p.add_argument("--record", metavar="DIR", help="record the run (frames, events) into an empty folder")
    p.add_argument("--resume", metavar="RUN", type=int, help="resume an unfinished run from its next section")
    p.add_argument("--sim", action="store_true", help="start the config's simulated cell and run against it")
    p.add_argument("--dry-run", action="store_true", help="motion only: no laser, no capture")
    p.add_argument("--report", metavar="DIR", help="write the HTML report and exports into DIR")
    p.add_argument("--data", metavar="DIR", help="results folder (default $STATION_DATA or ./station-data)")
    p.add_argument("--json", action="store_true", help="print one JSON document (progress goes to stderr)")
    p.set_defaults(handler=_run)

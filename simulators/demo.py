"""``python -m simulators.demo`` (``make demo``): a complete simulated inspection, end to end.

It runs exactly what an operator runs, ``station run recipes/demo-panel.yaml --config
configs/sim-cell/cell.yaml --sim --report DIR``: the station starts the simulated cell as a child process on
free loopback ports, validates the recipe, drives the simulated UR arm through the seam over RTDE, fires
the laser and cameras through the emulated serial board at every section, measures each rendered stereo
pair with the shipped MTCNN models while the arm moves on, judges it, stores it, writes the report and
stops the cell. Then it checks the report against the world's planted defects (a gap, a thin neck, a
stretch off the path): each must be flagged within one section of its true position, and the rest of the
seam must pass. Exit 0 when the inspection completed, whatever the part's verdict.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "recipes" / "demo-panel.yaml"
CONFIG = REPO / "configs" / "sim-cell" / "cell.yaml"
WORLD = REPO / "configs" / "sim-cell" / "world.yaml"
# What each planted defect of the world must be reported as.
EXPECTED_KIND = {"gap": "gap", "neck": "thin", "blob": "excess", "offset": "offset"}


def check_against_world(
    report_json: Path, world_file: Path, pitch_mm: float
) -> tuple[list[dict[str, Any]], int]:
    """Match each planted defect to the reported ones; count the NOK sections no planted defect explains."""
    doc = json.loads(report_json.read_text(encoding="utf-8"))
    world = yaml.safe_load(world_file.read_text(encoding="utf-8"))
    planted = [d for part in world["parts"] for d in (part.get("bead") or {}).get("defects", [])]
    found = doc["defects"]
    rows = []
    explained: set[str] = set()
    for d in planted:
        lo, hi = d["s_mm"] - d["length_mm"] / 2, d["s_mm"] + d["length_mm"] / 2
        kind = EXPECTED_KIND[d["kind"]]
        match = [
            f
            for f in found
            if f["kind"] == kind and f["s_start_mm"] <= hi + pitch_mm and f["s_end_mm"] >= lo - pitch_mm
        ]
        for f in match:
            explained.update(f["sections"])
        rows.append(
            {
                "planted": d["kind"],
                "true_mm": [round(lo, 1), round(hi, 1)],
                "reported": kind if match else None,
                "reported_mm": [[f["s_start_mm"], f["s_end_mm"]] for f in match],
                "found": bool(match),
            }
        )
    unexplained = sum(1 for s in doc["sections"] if s["verdict"] != "OK" and s["section_id"] not in explained)
    return rows, unexplained


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="demo-output", help="folder for the results and the report")
    parser.add_argument("--recipe", default=str(RECIPE))
    parser.add_argument("--config", default=str(CONFIG))
    parser.add_argument(
        "--bench",
        action="store_true",
        help="also drive the same recipe with --dry-run (motion and settle only) and print the ratio",
    )
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    data, report = out / "data", out / "report"
    cmd = [
        sys.executable, "-m", "station.cli", "run", args.recipe, "--config", args.config, "--sim",
        "--data", str(data), "--report", str(report),
    ]  # fmt: skip
    print("$ station " + " ".join(cmd[3:]), flush=True)
    t0 = time.monotonic()
    code = subprocess.call(cmd, cwd=REPO, timeout=1800)
    elapsed = time.monotonic() - t0
    if code not in (0, 1):
        print(f"demo: the inspection did not complete (station run exited {code}); see {data}/sim-cell.log")
        return code or 1
    recipe = yaml.safe_load(Path(args.recipe).read_text(encoding="utf-8"))
    pitch = float(recipe["seams"][0]["path"]["pitch_mm"])
    rows, unexplained = check_against_world(report / "sections.json", WORLD, pitch)
    print("\nplanted defects (configs/sim-cell/world.yaml) against the report:")
    for r in rows:
        where = ", ".join(f"{a:.0f}..{b:.0f} mm" for a, b in r["reported_mm"]) or "-"
        status = "found" if r["found"] else "MISSED"
        print(f"  {r['planted']:7s} true {r['true_mm'][0]:6.1f}..{r['true_mm'][1]:6.1f} mm -> "
              f"{r['reported'] or '-':7s} at {where:24s} {status}")  # fmt: skip
    print(f"  other sections not OK: {unexplained}")
    run = json.loads((report / "sections.json").read_text(encoding="utf-8"))["run"]
    timing = run.get("timing") or {}
    n = max(1, int(run["sections_planned"]))
    total = float(timing.get("total_s") or 0.0)
    if total > 0:
        print(f"\ncycle: {total:.1f} s for {n} sections = {total / n:.2f} s per section, "
              f"{60.0 * n / total:.1f} sections per minute")  # fmt: skip
    if args.bench:
        bench_cmd = [*cmd[:-4], "--dry-run", "--json", "--data", str(out / "data-dry-run")]
        dry = subprocess.run(bench_cmd, cwd=REPO, capture_output=True, text=True, timeout=1800)
        if dry.returncode == 0:
            pure = float(json.loads(dry.stdout)["timing"]["total_s"])
            print(f"bench: the same path with motion and settle only (dry run) takes {pure:.1f} s; "
                  f"the inspection takes {total / pure:.2f} x that")  # fmt: skip
        else:
            print(f"bench: the dry run failed ({dry.stderr.strip()[-300:]})")
    verdict = "NOK" if code == 1 else "OK"
    print(f"\npart verdict: {verdict}   ({elapsed:.1f} s including the cell's start and stop)")
    print(f"report: {report / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

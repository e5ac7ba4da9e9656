"""Replay of a committed recording: two sections of the demo seam, good bead at 60 mm and the gap at 80 mm.

The recording (tests/replay/recordings/gap-at-80mm) was made on the simulated cell with

    station run recipes/demo-replay.yaml --config configs/sim-cell/cell.yaml --sim \\
        --record tests/replay/recordings/gap-at-80mm

The replay camera serves its frames, the shipped models measure them again, and every value and verdict
must equal what the run recorded.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from station.run.replay import REPRODUCED_TOL, replay

REPO = Path(__file__).resolve().parents[2]
RECORDING = Path(__file__).resolve().parent / "recordings" / "gap-at-80mm"


def test_replay_reproduces_the_recorded_measurements_exactly() -> None:
    result = replay(RECORDING)
    assert not result.models_changed, (
        "the shipped models changed since the recording was made: regenerate it (command above)"
    )
    assert [r["section_id"] for r in result.sections] == ["flange:000", "flange:001"]
    assert [r["verdict"] for r in result.sections] == ["OK", "NOK"]
    assert result.verdicts_match
    assert result.max_abs_diff <= REPRODUCED_TOL and result.reproduced
    good = result.sections[0]
    assert 7.0 < good["width_mm"] < 9.0
    assert abs(good["width_mm"] - good["recorded_width_mm"]) <= REPRODUCED_TOL


def test_station_replay_cli_reports_reproduction() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "station.cli", "replay", str(RECORDING), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout)
    assert doc["reproduced"] is True and doc["max_abs_diff"] <= REPRODUCED_TOL

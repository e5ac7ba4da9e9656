"""The station command: verbs listed, one-line errors, JSON output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from station.calibration.files import StereoCalibration, save_stereo
from station.cli import main, verb_modules
from station.geometry import StereoRig


def test_help_lists_every_verb() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "station.cli", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    for module in verb_modules():
        assert module.rsplit(".", 1)[1] in out


def test_calibrate_check_reports_a_stereo_file(
    tmp_path: Path, rig: StereoRig, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_stereo(tmp_path / "stereo.yaml", StereoCalibration(rig, 0.2))
    assert main(["calibrate", "check", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["kind"] == "stereo"
    assert doc["baseline_mm"] == pytest.approx(120.0)
    assert doc["convergence_deg"] == pytest.approx(30.0)


def test_bad_file_gives_one_line_reason_and_non_zero_exit(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("left: {K: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], dist: [0, 0, 0, 0, 0]}\n")
    proc = subprocess.run(
        [sys.executable, "-m", "station.cli", "calibrate", "check", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.yaml" in lines[0] and "'image_size'" in lines[0]

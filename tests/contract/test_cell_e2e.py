"""End to end on the simulated cell: `station run --sim` with the real drivers and the shipped models.

The station starts the simulated cell as its child process, drives the UR simulator over RTDE through the
real ur_rtde client, fires the emulated serial board, fetches rendered pairs from the virtual camera over
TCP, measures them with the MTCNN pipeline and judges them. The demo world has a gap from 67 to 93 mm: the
four sections at 50..80 mm must come out OK, OK, NOK (gap), NOK (gap), with the OK widths near the truth.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "sim-cell" / "cell.yaml"

pytestmark = pytest.mark.timeout(240)


def _recipe(tmp_path: Path) -> Path:
    doc = yaml.safe_load((REPO / "recipes" / "demo-panel.yaml").read_text())
    doc["name"] = "e2e-gap"
    path = {"points": [[0.0, 0.0, 0.0], [80.0, 0.0, 0.0]], "pitch_mm": 10, "start_offset_mm": 50}
    doc["seams"][0]["path"] = path
    doc["motion"].update({"approach_mm": 10, "settle_s": 0.02})
    path = tmp_path / "e2e.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_station_run_sim_finds_the_gap_and_judges_the_part_nok(tmp_path: Path) -> None:
    cmd = [
        sys.executable, "-m", "station.cli", "run", str(_recipe(tmp_path)), "--config", str(CONFIG), "--sim",
        "--json", "--data", str(tmp_path / "data"), "--report", str(tmp_path / "report"),
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=220)
    assert proc.returncode == 1, proc.stderr[-2000:]
    doc = json.loads(proc.stdout)
    assert doc["outcome"] == "completed" and doc["verdict"] == "NOK"
    verdicts = [s["verdict"] for s in doc["sections"]]
    assert verdicts == ["OK", "OK", "NOK", "NOK"]
    assert [(d["kind"], d["s_start_mm"], d["s_end_mm"]) for d in doc["defects"]] == [("gap", 70.0, 80.0)]
    for s in doc["sections"][:2]:
        assert s["width_mm"] == pytest.approx(8.0, abs=0.4)
        assert s["height_mm"] == pytest.approx(3.0, abs=0.3)
        assert abs(s["offset_mm"]) < 0.5
    assert Path(doc["report"]["html"]).is_file()


def test_sigusr1_pauses_a_sim_run_between_sections_and_sigusr2_resumes_it(tmp_path: Path) -> None:
    """A cell PLC pauses and resumes by signal: nothing is measured while paused, and the run then ends
    exactly as an uninterrupted one."""
    import queue
    import signal
    import threading
    import time

    cmd = [
        sys.executable, "-m", "station.cli", "run", str(_recipe(tmp_path)), "--config", str(CONFIG), "--sim",
        "--json", "--data", str(tmp_path / "data"),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    stderr = proc.stderr
    assert stderr is not None

    def pump() -> None:
        for line in stderr:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    seen: list[str] = []

    def wait_for(text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                seen.append(lines.get(timeout=0.1))
            except queue.Empty:
                assert proc.poll() is None, f"station run exited: {''.join(seen)[-2000:]}"
                continue
            if text in seen[-1]:
                return
        raise AssertionError(f"no {text!r} on stderr within {timeout_s} s; got: {''.join(seen)[-2000:]}")

    try:
        wait_for("sections, path", 150.0)  # the run has started: signal handlers are in place
        proc.send_signal(signal.SIGUSR1)
        wait_for("run paused", 60.0)
        time.sleep(1.0)  # sections captured before the pause finish measuring
        while not lines.empty():
            seen.append(lines.get())
        sections_at_pause = sum("/4]" in line for line in seen)
        time.sleep(1.5)
        while not lines.empty():
            seen.append(lines.get())
        assert sum("/4]" in line for line in seen) == sections_at_pause < 4  # nothing new while paused
        proc.send_signal(signal.SIGUSR2)
        out, _ = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 1
    doc = json.loads(out)
    assert doc["outcome"] == "completed"
    assert [s["verdict"] for s in doc["sections"]] == ["OK", "OK", "NOK", "NOK"]

"""Results: the store survives its writer's death, the report shows what a quality engineer needs, and
the exports carry every section."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from station.results.report import build_report, capability
from station.results.store import Store
from tests.unit.test_run_engine import Harness


def test_a_run_left_running_by_a_killed_process_is_marked_interrupted(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    code = (
        "import sys, time\n"
        "from station.results.store import Store\n"
        f"s = Store({str(db)!r})\n"
        "rid = s.create_run(recipe_name='r', recipe_sha256='x', recipe_text='t', recipe_source='f',"
        " part_id='p',"
        " config={}, calibration={}, versions={}, estimate={}, sections_planned=3)\n"
        "s.put_section(rid, {'section_id': 'a:000', 'seq': 0, 'seam_id': 'a', 'idx': 0, 's_mm': 0.0,"
        " 'status': 'measured', 'verdict': 'OK', 'width_mm': 8.0})\n"
        "print(rid, flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        run_id = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    store = Store(db)
    run = store.run(run_id)
    assert run.state == "interrupted"
    assert run.cause is not None and run.cause["code"] == "INTERRUPTED"
    assert [s["width_mm"] for s in store.sections(run_id)] == [8.0]


def test_report_and_exports_of_a_part_with_defects(tmp_path: Path) -> None:
    h = Harness(tmp_path)
    h.world.gaps.append((58.0, 82.0))
    h.world.offsets.append((158.0, 172.0, 2.0))
    summary = h.run()
    out = build_report(h.store, summary.run_id, tmp_path / "report")
    html = Path(out["files"]["html"]).read_text()
    assert ">NOK<" in html and "data:image/png;base64," in html
    assert html.count("class='thumb'") >= 2
    assert "gap" in html and "offset" in html and "Cpk" in html
    with Path(out["files"]["csv"]).open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 21 and rows[6]["verdict"] == "NOK" and rows[6]["status"] == "no_bead"
    doc = json.loads(Path(out["files"]["json"]).read_text())
    assert [d["kind"] for d in doc["defects"]] == ["gap", "offset"]
    ply = Path(out["files"]["ply"]).read_text().splitlines()
    n_vertex = int(next(line for line in ply if line.startswith("element vertex")).split()[-1])
    assert n_vertex == 18 * 5 + 21  # five key points per measured section plus the nominal path


def test_capability_indices() -> None:
    c = capability([7.9, 8.0, 8.1, 8.0], 7.0, 9.0)
    assert c["mean"] == pytest.approx(8.0)
    assert c["cp"] == pytest.approx(2.0 / (6 * c["std"]))
    assert c["cpk"] == pytest.approx(c["cp"])


def test_safety_latch_needs_an_acknowledge(tmp_path: Path) -> None:
    store = Store(tmp_path / "r.sqlite")
    assert store.active_latch() is None
    store.latch({"code": "SAFETY", "message": "emergency stop"})
    assert store.active_latch()["message"] == "emergency stop"  # type: ignore[index]
    assert store.acknowledge("reset e-stop") == 1
    assert store.active_latch() is None


def test_volume_integrates_area_along_the_seam() -> None:
    from station.results.report import volume_mm3

    rows = [
        {"s_mm": 0.0, "status": "measured", "area_mm2": 10.0},
        {"s_mm": 10.0, "status": "measured", "area_mm2": 20.0},
        {"s_mm": 20.0, "status": "no_bead", "area_mm2": None},
        {"s_mm": 30.0, "status": "not_measured", "area_mm2": None},
    ]
    assert volume_mm3(rows) == pytest.approx(150.0 + 100.0)

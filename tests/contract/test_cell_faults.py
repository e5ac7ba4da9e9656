"""Faults during a run on the simulated cell, with the real drivers over loopback (DESIGN.md 7).

Each test starts the whole cell (UR controller simulator, IO board emulator, virtual camera, the demo
world) in this process, builds the real drivers through the registry from configs/sim-cell/cell.yaml,
runs a short recipe and injects one fault at a chosen capture. Every case must end with the laser off, the
arm standing, the run marked with its cause in the store and every measured section kept; resume is checked
where it makes sense. The measurement here reads the renderer's ground truth from the frame meta, since
these tests are about the devices and the engine (tests/contract/test_cell_e2e.py uses the real pipeline).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulators.cell import SimulatedCell, cell_from_config
from station.cli.ack import _acknowledge_cell
from station.config import LoadedConfig, load_config
from station.interfaces import FramePair
from station.recipe import parse_recipe_document
from station.results.store import Store
from station.run.engine import RunContext, RunEngine, RunSummary
from station.run.measure import MeasureOutcome
from station.run.plan import validate
from station.run.session import Devices, open_devices
from station.run.states import Outcome

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "sim-cell" / "cell.yaml"
DEMO = (REPO / "recipes" / "demo-panel.yaml").read_text()
# Four sections at 50..80 mm of the demo seam (the world's gap spans 67..93 mm).
SHORT = DEMO.replace(
    "points: [[0.0, 0.0, 0.0], [290.0, 0.0, 0.0]]", "points: [[0.0, 0.0, 0.0], [80.0, 0.0, 0.0]]"
)
SHORT = SHORT.replace("start_offset_mm: 10", "start_offset_mm: 50").replace("settle_s: 0.05", "settle_s: 0.0")
SHORT = SHORT.replace("fetch: deferred", "fetch: at_waypoint")  # a lost pair is re-triggered in place
SHORT = SHORT.replace("speed_mm_s: 150", "speed_mm_s: 250").replace("accel_mm_s2: 1000", "accel_mm_s2: 1500")
SHORT = SHORT.replace(
    "approach_mm: 40", "approach_mm: 10\n  joint_speed_rad_s: 2.0\n  joint_accel_rad_s2: 6.0"
)

pytestmark = pytest.mark.timeout(120)


def truth_measurer(pair: FramePair) -> MeasureOutcome:
    t = pair.meta["truth"]
    if not t["bead_present"]:
        return MeasureOutcome(detected=False, confidence=0.9)
    return MeasureOutcome(
        True, np.asarray(t["keypoints_cam_mm"]), None, t["width_mm"], t["height_mm"], t["area_mm2"], 0.9
    )


@dataclass
class Session:
    cell: SimulatedCell
    loaded: LoadedConfig
    devices: Devices | None
    store: Store
    tmp: Path
    text: str

    def engine(self, on_capture: Callable[[int], None] | None = None, **ctx_kw: Any) -> RunEngine:
        parsed = parse_recipe_document(self.text, "short.yaml")
        _, he = self.loaded.load_calibration()
        report = validate(parsed, self.loaded.config, he.cam2tcp)
        report.raise_if_invalid()
        ctx = RunContext(parsed, self.loaded, report.plan, he.cam2tcp, **ctx_kw)
        captures = {"n": 0}

        def on_event(kind: str, payload: dict[str, Any]) -> None:
            if kind == "capture":
                captures["n"] += 1
                if on_capture is not None:
                    on_capture(captures["n"])

        d = self.devices
        assert d is not None
        return RunEngine(d.robot, d.board, d.camera, truth_measurer, self.store, ctx, on_event=on_event)

    def assert_safe(self, summary: RunSummary) -> None:
        """Laser off and the arm standing, whatever happened."""
        assert not self.cell.board.laser_on
        deadline = time.monotonic() + 5.0
        while self.cell.ur.state_summary()["moving"]:
            assert time.monotonic() < deadline, "the arm is still moving"
            time.sleep(0.05)
        run = self.store.run(summary.run_id)
        assert run.state == summary.outcome.value


@contextmanager
def session(tmp_path: Path, text: str = SHORT, *, open_now: bool = True) -> Iterator[Session]:
    cell = cell_from_config(CONFIG)
    ready = cell.start()
    s: Session | None = None
    try:
        loaded = load_config(CONFIG).with_device_params(ready["devices"])
        devices = open_devices(loaded.config) if open_now else None
        s = Session(cell, loaded, devices, Store(tmp_path / "results.sqlite"), tmp_path, text)
        yield s
    finally:
        if s is not None and s.devices is not None:
            s.devices.close()
        cell.stop()


def test_protective_stop_faults_latches_and_resume_after_acknowledge(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        first = s.engine(lambda n: n == 2 and s.cell.inject("protective_stop")).run()
        assert first.outcome == Outcome.FAULTED
        assert first.cause is not None and first.cause["code"] == "SAFETY"
        assert "protective_stop" in first.cause["message"]
        s.assert_safe(first)
        kept = [r for r in first.sections if r["status"] in ("measured", "no_bead")]
        assert len(kept) == 2
        assert s.store.active_latch() is not None
        # the operator clears the cause and acknowledges; then the run resumes from its next section
        assert s.devices is not None
        s.devices.robot.acknowledge_stop()  # type: ignore[attr-defined]
        s.store.acknowledge("test")
        second = s.engine(resume_run=first.run_id).run()
        assert second.outcome == Outcome.COMPLETED
        assert [r["verdict"] for r in second.sections] == ["OK", "OK", "NOK", "NOK"]
        assert [r["copied_from"] for r in second.sections] == [first.run_id, first.run_id, None, None]


def test_emergency_stop_is_the_reported_cause(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        summary = s.engine(lambda n: n == 1 and s.cell.inject("emergency_stop")).run()
        assert summary.outcome == Outcome.FAULTED
        assert summary.cause is not None and summary.cause["code"] == "SAFETY"
        assert "emergency" in summary.cause["message"]
        s.assert_safe(summary)
        assert len([r for r in summary.sections if r["status"] == "measured"]) == 1


def test_rtde_connection_drop_faults_the_run(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        summary = s.engine(lambda n: n == 2 and s.cell.inject("rtde_drop", target="all")).run()
        assert summary.outcome == Outcome.FAULTED
        assert summary.cause is not None and summary.cause["code"] in ("COMM", "DEVICE")
        s.assert_safe(summary)
        assert len([r for r in summary.sections if r["status"] == "measured"]) == 2


def test_a_crash_of_the_ur_client_process_faults_the_run(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        assert s.devices is not None
        robot: Any = s.devices.robot

        def crash(n: int) -> None:
            if n == 2:
                os.kill(robot.child_pid, signal.SIGKILL)

        summary = s.engine(crash).run()
        assert summary.outcome == Outcome.FAULTED
        assert summary.cause is not None and summary.cause["code"] == "COMM"
        s.assert_safe(summary)
        assert len([r for r in summary.sections if r["status"] == "measured"]) == 2


def test_serial_cable_pulled_faults_and_the_laser_stays_off(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        summary = s.engine(lambda n: n == 3 and s.cell.inject("serial_unplug")).run()
        assert summary.outcome == Outcome.FAULTED
        assert summary.cause is not None and summary.cause["code"] == "COMM"
        assert summary.cause["device"] == "io_board"
        s.assert_safe(summary)
        assert len([r for r in summary.sections if r["status"] in ("measured", "no_bead")]) == 3


def test_interlock_opened_is_a_latched_safety_stop(tmp_path: Path) -> None:
    with session(tmp_path) as s:
        summary = s.engine(lambda n: n == 1 and s.cell.inject("interlock_open")).run()
        assert summary.outcome == Outcome.FAULTED
        assert summary.cause is not None and summary.cause["code"] == "SAFETY"
        assert summary.cause["device"] == "io_board"
        s.assert_safe(summary)
        assert s.store.active_latch() is not None


def test_camera_timeouts_retry_once_then_the_lost_section_is_revisited(tmp_path: Path) -> None:
    with session(tmp_path) as s:

        def drop(n: int) -> None:
            if n == 1:
                s.cell.camera.drop_next(1)  # the 2nd section's first pair: the retry gets it
            if n == 2:
                s.cell.camera.drop_next(2)  # the 3rd section: both attempts lost

        text = SHORT.replace("frame_timeout_s: 3.0", "frame_timeout_s: 1.0")
        s.text = text
        summary = s.engine(drop).run()
        assert summary.outcome == Outcome.COMPLETED
        by_id = {r["section_id"]: r for r in summary.sections}
        assert "recaptured" in by_id["flange:001"]["flags"] and by_id["flange:001"]["verdict"] == "OK"
        assert by_id["flange:002"]["status"] == "no_bead"  # both attempts lost, then the revisit: the gap
        assert "revisited" in by_id["flange:002"]["flags"]
        assert by_id["flange:003"]["status"] == "no_bead"  # the gap
        assert summary.verdict == "NOK"
        s.assert_safe(summary)


SLOW = SHORT.replace("settle_s: 0.0", "settle_s: 0.5")  # time to kill the station between sections
KILL_SCRIPT = """
import sys
from pathlib import Path
from station.config import load_config
from station.recipe import parse_recipe_document
from station.results.store import Store
from station.run.engine import RunContext, RunEngine
from station.run.plan import validate
from station.run.session import open_devices
from tests.contract.test_cell_faults import CONFIG, SLOW, truth_measurer
import json
devices = json.loads(sys.argv[1])
loaded = load_config(CONFIG).with_device_params(devices)
parsed = parse_recipe_document(SLOW, "short.yaml")
_, he = loaded.load_calibration()
report = validate(parsed, loaded.config, he.cam2tcp)
d = open_devices(loaded.config)
ctx = RunContext(parsed, loaded, report.plan, he.cam2tcp)
RunEngine(d.robot, d.board, d.camera, truth_measurer, Store(sys.argv[2]), ctx).run()
"""


def test_kill_9_of_the_station_marks_the_run_interrupted_and_it_resumes(tmp_path: Path) -> None:
    import json

    with session(tmp_path, SLOW, open_now=False) as s:
        db = tmp_path / "results.sqlite"
        proc = subprocess.Popen(
            [sys.executable, "-c", KILL_SCRIPT, json.dumps(_addresses(s)), str(db)], cwd=REPO
        )
        try:
            deadline = time.monotonic() + 60.0
            while True:
                assert time.monotonic() < deadline, "the station never measured two sections"
                runs = s.store.runs()
                if runs and sum(1 for r in s.store.sections(runs[0].id) if r["status"] == "measured") >= 2:
                    break
                assert proc.poll() is None, "the station exited on its own"
                time.sleep(0.05)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        time.sleep(0.8)  # the board's watchdog period: heartbeats have stopped
        assert not s.cell.board.laser_on
        reopened = Store(db)
        run = reopened.runs()[0]
        assert run.state == "interrupted"
        measured = [r for r in reopened.sections(run.id) if r["status"] == "measured"]
        assert len(measured) >= 2
        s.store = reopened
        s.devices = open_devices(s.loaded.config)
        _acknowledge_cell(s.devices)  # the board latched its watchdog when the heartbeats stopped
        resumed = s.engine(resume_run=run.id).run()
        assert resumed.outcome == Outcome.COMPLETED and len(resumed.sections) == 4
        assert sum(1 for r in resumed.sections if r["copied_from"] == run.id) >= 2


def _addresses(s: Session) -> dict[str, dict[str, Any]]:
    return {k: dict(getattr(s.loaded.config.devices, k).params) for k in ("robot", "io_board", "camera")}

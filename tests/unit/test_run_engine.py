"""The run engine in process, with plain fakes of the three device Protocols and a truth-reading measurer.

The fake camera looks at a fake world through the fake robot's current pose: it puts the true key points of
the bead under the laser (in the left camera frame) into the frame pair's meta, and the fake measurer
returns them. So mapping into the base, verdicts, gaps and the fault handling are checked against a world
with planted defects, without images.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from station.config import LoadedConfig, load_config
from station.errors import CommError, DeviceError, ErrorCode, SafetyStop
from station.geometry import FloatArray, invert, make_transform, transform_points
from station.interfaces import BoardStatus, FramePair, SafetyState, TimedPose, TriggerEvent
from station.measure.bead import bead_height_mm, bead_width_mm
from station.recipe import ParsedRecipe, parse_recipe_document
from station.results.store import Store
from station.run.engine import RunContext, RunEngine, RunSummary
from station.run.measure import MeasureOutcome
from station.run.plan import plan_run
from station.run.states import Outcome, RunState

CAM2TCP = make_transform(np.array([0.0, 0.0, 0.0]), [0.0, -40.0, 60.0])

RECIPE = """
schema_version: 1
name: unit-demo
part: {id: panel-7, part2base: [450, -100, 20, 0, 0, 0.3]}
motion: {speed_mm_s: 200, accel_mm_s2: 1000, approach_mm: 30, retract_mm: 30, settle_s: 0.0}
beads:
  std:
    nominal: {width_mm: 8.0, height_mm: 3.0}
    tolerances:
      width_mm: {min: 7.0, max: 9.0}
      height_mm: {min: 2.4, max: 3.6}
      offset_mm: {min: -1.0, max: 1.0}
seams:
  - id: s1
    bead: std
    path: {points: [[0, 0, 0], [200, 0, 0]], pitch_mm: 10}
"""

CONFIG = """
schema_version: 1
name: unit-cell
devices:
  robot: {backend: "tests.unit.test_run_engine:FakeRobot"}
  io_board: {backend: "tests.unit.test_run_engine:FakeBoard"}
  camera: {backend: "tests.unit.test_run_engine:FakeCamera"}
calibration: {stereo: stereo.yaml, hand_eye: hand_eye.yaml}
limits:
  workspace_min_mm: [-1000, -1000, -200]
  workspace_max_mm: [1000, 1000, 1200]
  max_speed_mm_s: 500
  max_accel_mm_s2: 3000
view:
  point_cam_mm: [0, 0, 200]
  seam_direction_cam: [0, 1, 0]
  surface_normal_cam: [0, 0, -1]
measure: {queue_size: 2}
"""


# ------------------------------------------------------------------------------------------------- world


class World:
    """A straight bead along the seam with planted defects, as functions of the seam position s (mm)."""

    def __init__(self, part2base: FloatArray) -> None:
        self.part2base = part2base
        self.gaps: list[tuple[float, float]] = []
        self.thin: list[tuple[float, float]] = []
        self.offsets: list[tuple[float, float, float]] = []

    def bead_keypoints_base(self, point_base: FloatArray) -> FloatArray | None:
        p_part = transform_points(invert(self.part2base), point_base)[0]
        s = float(p_part[0])
        if any(a <= s <= b for a, b in self.gaps):
            return None
        w, h = 8.0, 3.0
        if any(a <= s <= b for a, b in self.thin):
            w, h = 5.5, 1.8
        off = sum(o for a, b, o in self.offsets if a <= s <= b)
        lateral = np.array([0.0, 1.0, 0.0])
        c = np.array([s, off, 0.0])
        kp_part = np.array(
            [
                c + np.array([0.0, 0.0, h]),
                c - w / 2 * lateral,
                c + w / 2 * lateral,
                c - w / 2 * lateral,
                c + w / 2 * lateral,
            ]
        )
        return transform_points(self.part2base, kp_part)


class Cell:
    """Shared state of the fake devices built by the registry (they are built as Class(**params))."""

    world: World | None = None
    view_point_cam = np.array([0.0, 0.0, 200.0])
    robot: FakeRobot | None = None
    board: FakeBoard | None = None
    camera: FakeCamera | None = None


class FakeRobot:
    def __init__(self) -> None:
        self._pose = make_transform(np.zeros(3), [300.0, 0.0, 400.0])
        self.history: list[TimedPose] = [TimedPose(time.monotonic(), self._pose)]
        self.moves: list[FloatArray] = []
        self.state = SafetyState.NORMAL
        self.stopped = 0
        self.move_s = 0.0
        self.fail_on_move: dict[int, Callable[[], None]] = {}
        self.closed = False
        Cell.robot = self

    def pose(self) -> TimedPose:
        return self.history[-1]

    def pose_at(self, t_s: float) -> FloatArray:
        best = self.history[0]
        for p in self.history:
            if p.t_s <= t_s:
                best = p
        return best.tcp2base

    def move_linear(self, tcp2base: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> None:
        n = len(self.moves)
        self.moves.append(np.array(tcp2base))
        if n in self.fail_on_move:
            self.fail_on_move.pop(n)()
        if self.state.is_stopped:
            raise DeviceError(f"robot is in {self.state.value}", device="robot")
        if self.move_s:
            time.sleep(self.move_s)
        self._pose = np.array(tcp2base)
        self.history.append(TimedPose(time.monotonic(), self._pose))

    def move_joint(self, q_rad: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self.stopped += 1

    def safety_state(self) -> SafetyState:
        return self.state

    def acknowledge_stop(self) -> None:
        self.state = SafetyState.NORMAL

    def set_tcp(self, tcp2flange: FloatArray) -> None:
        self.tcp2flange = np.array(tcp2flange)

    def close(self) -> None:
        self.closed = True


class FakeBoard:
    def __init__(self) -> None:
        self.laser_on = False
        self.laser_log: list[bool] = []
        self.triggers: list[TriggerEvent] = []
        self.laser_during_trigger: list[bool] = []
        self.interlock_closed = True
        self.faults: set[str] = set()
        self.outputs: dict[str, bool] = {}
        self.broken = False
        self.closed = False
        Cell.board = self

    def _check(self) -> None:
        if self.broken:
            raise CommError("serial port vanished", device="io_board")

    def set_laser(self, on: bool, power_pct: float = 100.0) -> None:
        self._check()
        self.laser_on = on
        self.laser_log.append(on)

    def trigger(self, pulse_width_us: int, strobe_us: int) -> TriggerEvent:
        self._check()
        ev = TriggerEvent(
            len(self.triggers) + 1, 1000 * len(self.triggers), time.monotonic(), 80.0, pulse_width_us
        )
        self.triggers.append(ev)
        self.laser_during_trigger.append(self.laser_on)
        assert Cell.camera is not None
        Cell.camera.on_trigger(ev)
        return ev

    def status(self) -> BoardStatus:
        self._check()
        return BoardStatus(
            self.interlock_closed, self.laser_on, 80.0 if self.laser_on else 0.0, 30.0, frozenset(self.faults)
        )

    def set_outputs(self, outputs: dict[str, bool]) -> None:
        self._check()
        self.outputs.update(outputs)

    def clear_faults(self, names: set[str] | frozenset[str] | None = None) -> frozenset[str]:
        self._check()
        self.faults = {f for f in self.faults if names is not None and f not in names}
        return frozenset(self.faults)

    def close(self) -> None:
        self.laser_on = False
        self.closed = True


class FakeCamera:
    def __init__(self) -> None:
        self.pairs: dict[int, FramePair] = {}
        self.drop: set[int] = set()  # trigger ids whose frames never arrive
        self.dead = False
        self.closed = False
        Cell.camera = self

    def on_trigger(self, ev: TriggerEvent) -> None:
        if self.dead or ev.trigger_id in self.drop:
            return
        assert Cell.robot is not None and Cell.world is not None
        cam2base = Cell.robot.pose_at(ev.t_host_s) @ CAM2TCP
        view_base = transform_points(cam2base, Cell.view_point_cam)[0]
        kp_base = Cell.world.bead_keypoints_base(view_base)
        kp_cam = None if kp_base is None else transform_points(invert(cam2base), kp_base)
        img = np.zeros((48, 64), np.uint8)
        img[20:28, :] = 200
        self.pairs[ev.trigger_id] = FramePair(
            ev.trigger_id, img, img.copy(), ev.t_host_s, 400, {"kp_cam": kp_cam}
        )

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        if trigger_id not in self.pairs:
            raise CommError(f"no frame pair for trigger {trigger_id} within {timeout_s} s", device="camera")
        return self.pairs.pop(trigger_id)

    def close(self) -> None:
        self.closed = True


def truth_measurer(pair: FramePair) -> MeasureOutcome:
    kp = pair.meta["kp_cam"]
    if kp is None:
        return MeasureOutcome(detected=False, confidence=0.95)
    return MeasureOutcome(
        detected=True,
        keypoints_cam_mm=kp,
        width_mm=bead_width_mm(kp),
        height_mm=bead_height_mm(kp),
        confidence=0.95,
        keypoints_left_px=np.array([[30.0, 20], [20, 24], [40, 24], [20, 24], [40, 24]]),
        bbox_left_px=(10.0, 10.0, 50.0, 40.0),
    )


# ----------------------------------------------------------------------------------------------- harness


class Harness:
    def __init__(self, tmp_path: Path, recipe_text: str = RECIPE) -> None:
        from station.config import build_device

        (tmp_path / "cell.yaml").write_text(CONFIG)
        self.tmp = tmp_path
        self.config: LoadedConfig = load_config(tmp_path / "cell.yaml")
        self.parsed: ParsedRecipe = parse_recipe_document(recipe_text, "unit.yaml")
        self.plan = plan_run(self.parsed.recipe, self.config.config, CAM2TCP)
        Cell.world = World(self.parsed.recipe.part2base)
        self.robot: FakeRobot = build_device("robot", self.config.config.devices.robot)
        self.board: FakeBoard = build_device("io_board", self.config.config.devices.io_board)
        self.camera: FakeCamera = build_device("camera", self.config.config.devices.camera)
        self.store = Store(tmp_path / "results.sqlite")
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.measurer: Callable[[FramePair], MeasureOutcome] = truth_measurer

    @property
    def world(self) -> World:
        assert Cell.world is not None
        return Cell.world

    def engine(self, **ctx_kw: Any) -> RunEngine:
        ctx = RunContext(self.parsed, self.config, self.plan, CAM2TCP, versions={"station": "test"}, **ctx_kw)
        return RunEngine(
            self.robot,
            self.board,
            self.camera,
            self.measurer,
            self.store,
            ctx,
            on_event=lambda k, p: self.events.append((k, p)),
        )

    def run(self, **ctx_kw: Any) -> RunSummary:
        return self.engine(**ctx_kw).run()


@pytest.fixture
def h(tmp_path: Path) -> Harness:
    return Harness(tmp_path)


def _laser_off_at_end(h: Harness) -> None:
    assert h.board.laser_on is False
    assert h.board.laser_log[-1] is False


# --------------------------------------------------------------------------------------------------- tests


def test_good_part_passes_every_section_and_sets_part_ok(h: Harness) -> None:
    summary = h.run()
    assert summary.outcome == Outcome.COMPLETED
    assert summary.verdict == "OK"
    assert len(summary.sections) == 21
    assert {r["verdict"] for r in summary.sections} == {"OK"}
    assert summary.defects == []
    assert h.board.outputs == {"part_ok": True, "part_nok": False, "busy": False}
    assert all(h.board.laser_during_trigger)
    _laser_off_at_end(h)
    # mapping with cam2tcp and the pose at exposure puts the bead centre on the nominal path
    for r in summary.sections:
        assert r["width_mm"] == pytest.approx(8.0, abs=1e-9)
        assert r["offset_mm"] == pytest.approx(0.0, abs=1e-9)
        assert np.allclose(r["data"]["centre_base_mm"], r["data"]["nominal_base_mm"], atol=1e-9)
    # approach, 21 sections, retract
    assert len(h.robot.moves) == 23
    assert h.store.run(summary.run_id).state == "completed"


def test_planted_gap_thin_and_offset_are_found_at_their_seam_positions(h: Harness) -> None:
    h.world.gaps.append((58.0, 82.0))
    h.world.thin.append((118.0, 132.0))
    h.world.offsets.append((158.0, 172.0, 2.0))
    summary = h.run()
    assert summary.verdict == "NOK"
    kinds = {(d["kind"], d["s_start_mm"], d["s_end_mm"]) for d in summary.defects}
    assert kinds == {("gap", 60.0, 80.0), ("thin", 120.0, 130.0), ("offset", 160.0, 170.0)}
    offsets = [r["offset_mm"] for r in summary.sections if 160 <= r["s_mm"] <= 170]
    assert offsets == pytest.approx([2.0, 2.0])
    assert h.board.outputs == {"part_ok": False, "part_nok": True, "busy": False}
    thumbs = h.store.artefacts(summary.run_id, "thumbnail")
    assert len(thumbs) == 3 + 2 + 2 and thumbs[0]["data"][:4] == b"\x89PNG"


def test_protective_stop_faults_latches_keeps_sections_and_resume_finishes(h: Harness) -> None:
    def protective_stop() -> None:
        h.robot.state = SafetyState.PROTECTIVE_STOP

    h.robot.fail_on_move[8] = protective_stop  # moving to the 8th section
    first = h.run()
    assert first.outcome == Outcome.FAULTED
    assert first.cause is not None and first.cause["code"] == "SAFETY"
    assert "protective_stop" in first.cause["message"]
    assert h.robot.stopped >= 1
    _laser_off_at_end(h)
    kept = [r for r in first.sections if r["status"] == "measured"]
    assert len(kept) == 7
    assert h.store.run(first.run_id).state == "faulted"
    assert h.store.active_latch() is not None
    # latched: nothing moves until the operator acknowledges
    h.robot.state = SafetyState.NORMAL
    moves_before = len(h.robot.moves)
    with pytest.raises(SafetyStop):
        h.run(resume_run=first.run_id)
    assert len(h.robot.moves) == moves_before
    assert h.store.acknowledge("cleared by test") == 1
    second = h.run(resume_run=first.run_id)
    assert second.outcome == Outcome.COMPLETED and second.verdict == "OK"
    assert len(second.sections) == 21
    assert sum(1 for r in second.sections if r["copied_from"] == first.run_id) == 7


def test_a_missing_pair_is_retried_once_then_the_section_is_not_measured(tmp_path: Path) -> None:
    h = Harness(tmp_path, RECIPE.replace("beads:", "measure: {revisit_not_measured: false}\nbeads:"))
    h.camera.drop = {3, 5, 6}  # trigger 3: retry succeeds (4); triggers 5 and 6: section lost
    summary = h.run()
    by_id = {r["section_id"]: r for r in summary.sections}
    assert "recaptured" in by_id["s1:002"]["flags"] and by_id["s1:002"]["verdict"] == "OK"
    assert by_id["s1:003"]["status"] == "not_measured"
    assert summary.outcome == Outcome.COMPLETED
    assert summary.verdict == "NOK"
    assert [d["kind"] for d in summary.defects] == ["not_measured"]


def test_a_dead_camera_faults_the_run_after_three_sections(h: Harness) -> None:
    h.camera.dead = True
    summary = h.run()
    assert summary.outcome == Outcome.FAULTED
    assert summary.cause is not None and summary.cause["code"] == "COMM"
    assert len(summary.sections) == 3
    _laser_off_at_end(h)


def test_interlock_open_is_a_latched_safety_stop(h: Harness) -> None:
    def open_interlock() -> None:
        h.board.interlock_closed = False

    h.robot.fail_on_move[4] = open_interlock
    summary = h.run()
    assert summary.outcome == Outcome.FAULTED
    assert summary.cause is not None and summary.cause["code"] == "SAFETY"
    assert summary.cause["device"] == "io_board"
    assert h.store.active_latch() is not None


def test_serial_cable_pulled_faults_with_comm_and_marks_the_run(h: Harness) -> None:
    def pull() -> None:
        h.board.broken = True

    h.robot.fail_on_move[5] = pull
    summary = h.run()
    assert summary.outcome == Outcome.FAULTED
    assert summary.cause is not None and summary.cause["code"] == "COMM"
    assert any("laser off" in e for e in summary.cause["cleanup_errors"])
    assert h.store.run(summary.run_id).state == "faulted"
    assert h.store.active_latch() is None  # a comm fault is not a safety latch


def test_stop_finishes_the_section_retracts_and_is_resumable(h: Harness) -> None:
    engine = h.engine()
    seen: list[str] = []

    def on_event(kind: str, payload: dict[str, Any]) -> None:
        if kind == "capture":
            seen.append(payload["section_id"])
            if len(seen) == 5:
                engine.request_stop()

    engine._on_event = on_event
    summary = engine.run()
    assert summary.outcome == Outcome.STOPPED
    assert engine.sm.state == RunState.DONE
    assert len(summary.sections) == 5 and all(r["status"] == "measured" for r in summary.sections)
    last_section = h.plan.sections[4]
    retract = h.robot.moves[-1][:3, 3]
    assert np.allclose(retract, last_section.tcp2base[:3, 3] + 30 * last_section.normal_base)
    assert h.robot.stopped == 0
    resumed = h.run(resume_run=summary.run_id)
    assert resumed.verdict == "OK" and len(resumed.sections) == 21


def test_abort_halts_the_arm_and_keeps_measured_sections(h: Harness) -> None:
    engine = h.engine()

    def on_event(kind: str, payload: dict[str, Any]) -> None:
        if kind == "capture" and payload["section_id"] == "s1:006":
            engine.request_abort()

    engine._on_event = on_event
    summary = engine.run()
    assert summary.outcome == Outcome.ABORTED
    assert h.robot.stopped >= 1
    assert h.store.run(summary.run_id).state == "aborted"
    assert summary.verdict is None
    _laser_off_at_end(h)


def test_pause_holds_between_sections_until_resumed(h: Harness) -> None:
    h.robot.move_s = 0.005
    engine = h.engine()
    paused = threading.Event()

    def on_event(kind: str, payload: dict[str, Any]) -> None:
        if kind == "capture" and payload["section_id"] == "s1:003":
            engine.request_pause()
        if kind == "state" and payload["to"] == "paused":
            paused.set()

    engine._on_event = on_event
    result: list[RunSummary] = []
    t = threading.Thread(target=lambda: result.append(engine.run()))
    t.start()
    assert paused.wait(10.0)
    moves = len(h.robot.moves)
    time.sleep(0.1)
    assert len(h.robot.moves) == moves  # nothing moves while paused
    assert not h.board.laser_on
    engine.request_resume()
    t.join(20.0)
    assert result and result[0].verdict == "OK"


def test_measurement_overlaps_motion_through_the_bounded_queue(h: Harness) -> None:
    h.robot.move_s = 0.01

    def slow(pair: FramePair) -> MeasureOutcome:
        time.sleep(0.008)
        return truth_measurer(pair)

    h.measurer = slow
    summary = h.run()
    assert summary.verdict == "OK"
    # measurement happened in the worker while the arm moved: the engine seldom had to wait
    assert summary.timing["measure_busy_s"] > 0
    assert summary.timing["pipeline_wait_s"] < summary.timing["measure_busy_s"]


def test_measure_errors_become_not_measured_sections_then_the_revisit_measures_them(h: Harness) -> None:
    def flaky(pair: FramePair) -> MeasureOutcome:
        if pair.trigger_id == 4:
            raise ValueError("bad image")
        return truth_measurer(pair)

    h.measurer = flaky
    first: list[dict[str, Any]] = []
    engine = h.engine()
    engine._on_event = lambda k, p: first.append(p) if k == "section" and p["status"] != "measured" else None
    summary = engine.run()
    assert [(r["section_id"], "measure_error" in r["flags"]) for r in first] == [("s1:003", True)]
    again = next(r for r in summary.sections if r["section_id"] == "s1:003")
    assert again["status"] == "measured" and "revisited" in again["flags"] and again["trigger_id"] == 22
    assert summary.verdict == "OK" and len(h.board.triggers) == 22
    # the revisit is one approach, the section and a retract after the seam's retract
    assert len(h.robot.moves) == 23 + 3


def test_dry_run_moves_without_laser_or_capture(h: Harness) -> None:
    summary = h.run(dry_run=True)
    assert summary.outcome == Outcome.COMPLETED
    assert h.board.triggers == [] and True not in h.board.laser_log
    assert len(h.robot.moves) == 23


def test_recording_folder_has_manifest_events_and_frames(h: Harness) -> None:
    (h.tmp / "stereo.yaml").write_text("x: 1\n")
    (h.tmp / "hand_eye.yaml").write_text("y: 1\n")
    summary = h.run(record_dir=h.tmp / "rec")
    from station.run.recording import load_recording

    rec = load_recording(h.tmp / "rec")
    assert rec.manifest["recipe"]["sha256"] == h.parsed.sha256
    assert len(rec.events) == len(summary.sections) == 21
    assert (h.tmp / "rec" / rec.events[0]["left"]).exists()
    assert rec.measurements[0]["width_mm"] == pytest.approx(8.0)
    assert np.asarray(rec.events[0]["tcp2base"]).shape == (4, 4)


def test_device_errors_on_start_leave_the_run_idle(h: Harness) -> None:
    h.board.interlock_closed = False
    engine = h.engine()
    with pytest.raises(SafetyStop) as info:
        engine.run()
    assert info.value.code == ErrorCode.SAFETY
    assert engine.sm.state == RunState.IDLE
    assert h.robot.moves == []


def test_deferred_fetch_moves_on_after_the_exposure_and_loses_only_the_missing_pair(tmp_path: Path) -> None:
    text = RECIPE.replace(
        "motion:", "capture: {fetch: deferred}\nmeasure: {revisit_not_measured: false}\nmotion:"
    )
    h = Harness(tmp_path, text)
    h.camera.drop = {4}
    summary = h.run()
    assert summary.outcome == Outcome.COMPLETED
    by_id = {r["section_id"]: r for r in summary.sections}
    assert by_id["s1:003"]["status"] == "not_measured" and "frame_timeout" in by_id["s1:003"]["flags"]
    assert sum(1 for r in summary.sections if r["verdict"] == "OK") == 20
    assert len(h.board.triggers) == 21  # no re-trigger: the arm had already left
    assert np.allclose(by_id["s1:010"]["data"]["centre_base_mm"], by_id["s1:010"]["data"]["nominal_base_mm"])


def test_a_refused_low_confidence_measurement_is_not_a_gap_and_is_revisited(h: Harness) -> None:
    """The pipeline refuses a bead it saw but could not measure reliably (``low_confidence``): an
    unknown, revisited at the end, never reported as a missing bead."""

    def doubtful_once(pair: FramePair) -> MeasureOutcome:
        if pair.trigger_id == 4:
            return MeasureOutcome(
                detected=False, confidence=0.01, flags=("low_confidence", "lr_disagreement")
            )
        return truth_measurer(pair)

    h.measurer = doubtful_once
    first: list[dict[str, Any]] = []
    engine = h.engine()
    engine._on_event = lambda k, p: first.append(p) if k == "section" and p["status"] != "measured" else None
    summary = engine.run()
    assert [(r["section_id"], r["status"]) for r in first] == [("s1:003", "not_measured")]
    again = next(r for r in summary.sections if r["section_id"] == "s1:003")
    assert again["status"] == "measured" and "revisited" in again["flags"]
    assert summary.verdict == "OK" and not [d for d in summary.defects if d["kind"] == "gap"]


def test_no_detection_at_all_is_still_a_gap(h: Harness) -> None:
    def nothing_once(pair: FramePair) -> MeasureOutcome:
        if pair.trigger_id == 4:
            return MeasureOutcome(
                detected=False, confidence=0.0, flags=("no_detection_left", "no_detection_right")
            )
        return truth_measurer(pair)

    h.measurer = nothing_once
    summary = h.run()
    assert summary.verdict == "NOK"
    assert [d["kind"] for d in summary.defects] == ["gap"]

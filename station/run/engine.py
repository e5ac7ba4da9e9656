"""The run engine: drives the arm through a plan, captures every section and hands it to the worker.

Stop-and-go: move to a section, settle, laser on, one trigger for both cameras, laser off, fetch the pair,
read the robot pose at the exposure, commit the capture and queue it; the worker measures it while the arm
moves to the next section. Before every move and every capture the safety state is checked (robot safety
mode, board interlock and faults); a safety stop is latched in the store and needs ``station ack``.

Recovery policy (DESIGN.md 7): a missing frame pair is retried once (``max_capture_attempts``), then the
section is recorded as not measured and the run goes on; three sections in a row without frames, any device
error and any safety stop fault the run. Cleanup runs in ``finally`` on every device, laser first, each
failure logged on its own; the run is marked with its outcome and cause, and all measured sections stay.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.config import LoadedConfig, resolved_devices
from station.errors import CommError, DeviceError, ErrorCode, SafetyStop, StationError
from station.geometry import FloatArray, invert
from station.interfaces import FramePair, IOBoard, Robot, StereoCamera, TriggerEvent
from station.recipe import ParsedRecipe
from station.results.store import SECTION_DONE, Store
from station.run.judge import OK, SectionResult, find_defects, part_verdict
from station.run.measure import MeasureOutcome, Measurer
from station.run.plan import Move, Plan
from station.run.recording import Recorder
from station.run.states import Outcome, RunState, StateMachine
from station.run.worker import CaptureJob, MeasureWorker

log = logging.getLogger(__name__)

MAX_SECTIONS_WITHOUT_FRAMES = 3
EventSink = Callable[[str, dict[str, Any]], None]


@dataclass
class RunContext:
    parsed: ParsedRecipe
    config: LoadedConfig
    plan: Plan
    cam2tcp: FloatArray
    calibration: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, Any] = field(default_factory=dict)
    record_dir: Path | None = None
    resume_run: int | None = None
    dry_run: bool = False  # motion only: no laser, no capture (checks path and timing on the cell)


@dataclass
class RunSummary:
    run_id: int
    outcome: Outcome
    verdict: str | None
    reason: str
    cause: dict[str, Any] | None
    sections: list[dict[str, Any]]
    defects: list[dict[str, Any]]
    timing: dict[str, float]
    estimate: dict[str, float]


class _AbortRequestedError(Exception):
    """Raised inside the loop when the operator aborts."""


class RunEngine:
    def __init__(
        self,
        robot: Robot,
        board: IOBoard,
        camera: StereoCamera,
        measurer: Measurer,
        store: Store,
        ctx: RunContext,
        on_event: EventSink | None = None,
    ) -> None:
        self.robot, self.board, self.camera = robot, board, camera
        self.measurer = measurer
        self.store = store
        self.ctx = ctx
        self.sm = StateMachine()
        self.sm.listeners.append(lambda old, new: self._emit("state", {"from": old.value, "to": new.value}))
        self._on_event = on_event
        self._stop = threading.Event()
        self._abort = threading.Event()
        self._pause = threading.Event()
        self._resume = threading.Event()
        self.run_id: int | None = None
        self.recorder: Recorder | None = None
        self.timing: dict[str, float] = {
            "motion_s": 0.0,
            "settle_s": 0.0,
            "capture_s": 0.0,
            "safety_s": 0.0,
            "pipeline_wait_s": 0.0,
            "drain_s": 0.0,
            "measure_busy_s": 0.0,
        }
        self._sections_done = 0
        self._sections_todo = 0
        self._revisiting = False

    # ------------------------------------------------------------------------------------ operator side

    def request_stop(self) -> None:
        """Finish the current section, measure what was captured, retract; outcome ``stopped``."""
        self._stop.set()
        self._resume.set()

    def request_abort(self) -> None:
        """Halt the arm now; outcome ``aborted``."""
        self._abort.set()
        self._resume.set()
        try:
            self.robot.stop()
        except Exception as exc:
            log.error("abort: robot stop failed: %s", exc)

    def request_pause(self) -> None:
        self._resume.clear()
        self._pause.set()

    def request_resume(self) -> None:
        self._pause.clear()
        self._resume.set()

    # --------------------------------------------------------------------------------------------- run

    def run(self) -> RunSummary:
        self.sm.to(RunState.VALIDATING)
        try:
            done_rows, todo = self._validate()
        except BaseException:
            self.sm.to(RunState.IDLE)
            raise
        run_id = self._create_run(done_rows, todo)
        worker = MeasureWorker(
            self.measurer,
            self.ctx.cam2tcp,
            self._sink,
            self.ctx.config.config.measure.queue_size,
            fetch=self.camera.wait_pair,
        )
        worker.start()
        self.sm.to(RunState.RUNNING)
        outcome, cause_exc = Outcome.COMPLETED, None
        t0 = time.monotonic()
        try:
            self._loop(self.ctx.plan.moves_for(todo), worker)
            self._revisit(todo, worker)
            if self._abort.is_set():
                outcome = Outcome.ABORTED
            elif self._stop.is_set():
                outcome = Outcome.STOPPED
        except _AbortRequestedError:
            outcome = Outcome.ABORTED
        except BaseException as exc:
            if self._abort.is_set() and not isinstance(exc, SafetyStop | KeyboardInterrupt):
                outcome = Outcome.ABORTED
            else:
                outcome, cause_exc = Outcome.FAULTED, self._attribute(exc)
                self.sm.try_to(RunState.FAULTED)
                log.error("run %d faulted: %s", run_id, cause_exc)
        finally:
            summary = self._cleanup(run_id, worker, outcome, cause_exc, time.monotonic() - t0)
        return summary

    def _validate(self) -> tuple[list[dict[str, Any]], set[int]]:
        latch = self.store.active_latch()
        if latch is not None:
            raise SafetyStop(
                f"a safety stop is latched since {latch['set_at']} ({latch.get('message')}); "
                "clear the cause, then acknowledge with `station ack`",
                detail=latch,
            )
        self._check_safety()
        all_idx = set(range(len(self.ctx.plan.sections)))
        if self.ctx.resume_run is None:
            return [], all_idx
        old = self.store.run(self.ctx.resume_run)
        if old.recipe_sha256 != self.ctx.parsed.sha256:
            raise StationError(
                f"run {old.id} used a different recipe (sha256 {old.recipe_sha256[:12]}); cannot resume it",
                code=ErrorCode.INPUT,
            )
        if old.state in ("running", "completed"):
            raise StationError(f"run {old.id} is {old.state}; only an unfinished run can be resumed")
        done = [r for r in self.store.sections(old.id) if r["status"] in SECTION_DONE]
        done_ids = {r["section_id"] for r in done}
        todo = {i for i, p in enumerate(self.ctx.plan.sections) if p.spec.section_id not in done_ids}
        return done, todo

    def _create_run(self, done_rows: list[dict[str, Any]], todo: set[int]) -> int:
        ctx = self.ctx
        cfg = ctx.config
        config_doc = {"file": str(cfg.path), "config": cfg.raw, "devices": resolved_devices(cfg.config)}
        log.info("run devices: %s", config_doc["devices"])
        run_id = self.store.create_run(
            recipe_name=ctx.parsed.recipe.name,
            recipe_sha256=ctx.parsed.sha256,
            recipe_text=ctx.parsed.text,
            recipe_source=ctx.parsed.source,
            part_id=ctx.parsed.recipe.part.id,
            config=config_doc,
            calibration=ctx.calibration,
            versions=ctx.versions,
            estimate=ctx.plan.estimate,
            sections_planned=len(ctx.plan.sections),
            resumed_from=ctx.resume_run,
            recording_dir=None if ctx.record_dir is None else str(ctx.record_dir),
        )
        self.run_id = run_id
        for row in done_rows:
            self.store.put_section(run_id, {**row, "copied_from": row.get("copied_from") or ctx.resume_run})
        self._sections_done = len(done_rows)
        self._sections_todo = len(todo)
        if ctx.record_dir is not None:
            self.recorder = Recorder(ctx.record_dir)
            self.recorder.write_manifest(
                recipe_text=ctx.parsed.text,
                recipe_sha256=ctx.parsed.sha256,
                recipe_source=ctx.parsed.source,
                config=config_doc,
                calibration_files={
                    "stereo": cfg.resolve(cfg.config.calibration.stereo),
                    "hand_eye": cfg.resolve(cfg.config.calibration.hand_eye),
                },
                versions=ctx.versions,
                run_id=run_id,
            )
        self._emit(
            "start",
            {
                "run_id": run_id,
                "sections": len(ctx.plan.sections),
                "todo": len(todo),
                "estimate": ctx.plan.estimate,
            },
        )
        return run_id

    def _loop(self, moves: list[Move], worker: MeasureWorker) -> None:
        m = self.ctx.plan.recipe.motion
        outs = self.ctx.config.config.outputs
        start_outputs = {outs.part_ok: False, outs.part_nok: False}
        if outs.busy:
            start_outputs[outs.busy] = True
        self.board.set_outputs(start_outputs)  # the PLC sees the inspection running, no verdict yet
        without_frames = 0
        last: tuple[FloatArray, int, int | None] | None = None
        for move in moves:
            self._control_point(worker)
            if self._stop.is_set():
                if last is not None:  # stopping mid-seam: back off the part from where the arm is
                    self._move(self._retract_from(last, m.retract_mm))
                return
            self._move(move)
            last = None if move.kind == "retract" else (move.tcp2base, move.seam_index, move.section)
            if move.kind != "section":
                continue
            assert move.section is not None
            t = time.monotonic()
            time.sleep(m.settle_s)
            self.timing["settle_s"] += time.monotonic() - t
            if self.ctx.dry_run:
                continue
            self._check_safety()
            t = time.monotonic()
            job = self._capture(move.section)
            self.timing["capture_s"] += time.monotonic() - t
            without_frames = 0 if job.pair is not None or job.deferred else without_frames + 1
            self._commit_capture(job)
            worker.submit(job, timeout_s=60.0)
            without_frames = max(without_frames, worker.missing_in_a_row)
            if without_frames >= MAX_SECTIONS_WITHOUT_FRAMES:
                raise CommError(
                    f"the camera delivered no frames for {without_frames} sections in a row",
                    device="camera",
                )

    def _joint_target(self, tcp2base: FloatArray) -> FloatArray | None:
        """Joint move to a seam's approach (the nearest IK solution): a linear move from wherever the arm
        stands could cross a singularity; from the approach on, every move is linear along the seam."""
        q_now = self.robot.pose().q_rad
        if q_now is None:
            return None
        from station.kinematics import get_model, inverse

        cfg = self.ctx.config.config
        flange2base = tcp2base @ invert(cfg.tcp2flange)
        solutions = inverse(get_model(cfg.robot.model), flange2base, q_near_rad=np.asarray(q_now))
        return None if len(solutions) == 0 else np.asarray(solutions[0], dtype=float)

    def _retract_from(self, last: tuple[FloatArray, int, int | None], distance_mm: float) -> Move:
        tcp2base, seam_index, section = last
        plan = self.ctx.plan
        if section is not None:
            normal = plan.sections[section].normal_base
        else:
            normal = next(p.normal_base for p in plan.sections if p.spec.seam_index == seam_index)
        target = np.array(tcp2base)
        target[:3, 3] += distance_mm * normal
        return Move("retract", target, None, seam_index)

    def _revisit(self, todo: set[int], worker: MeasureWorker) -> None:
        """Sections left not measured (a lost pair, a low-confidence measurement) get one more visit: a
        fresh exposure often succeeds where speckle, a glint or a dropped frame spoiled the first."""
        if self._stop.is_set() or self._abort.is_set() or self.ctx.dry_run:
            return
        if not worker.drain(timeout_s=30.0 + 5.0 * self.ctx.config.config.measure.queue_size):
            return
        assert self.run_id is not None
        plan = self.ctx.plan
        index = {p.spec.section_id: i for i, p in enumerate(plan.sections)}
        redo = {
            index[r["section_id"]]
            for r in self.store.sections(self.run_id)
            if r["status"] == "not_measured"
            and index.get(r["section_id"]) in todo
            and plan.sections[index[r["section_id"]]].spec.measure.revisit_not_measured
        }
        if not redo:
            return
        log.info("revisiting %d section(s) not measured", len(redo))
        self._emit("revisit", {"sections": sorted(plan.sections[i].spec.section_id for i in redo)})
        self._revisiting = True
        self._loop(plan.moves_for(redo), worker)

    def _move(self, move: Move) -> None:
        m = self.ctx.plan.recipe.motion
        t = time.monotonic()
        q = self._joint_target(move.tcp2base) if move.kind == "approach" else None
        if q is not None:
            self.robot.move_joint(q, m.joint_speed_rad_s, m.joint_accel_rad_s2)
        else:
            self.robot.move_linear(move.tcp2base, m.speed_mm_s, m.accel_mm_s2)
        self.timing["motion_s"] += time.monotonic() - t
        if self._abort.is_set():
            raise _AbortRequestedError()

    def _control_point(self, worker: MeasureWorker) -> None:
        """Between moves: the worker's health, abort, pause, and the safety state."""
        if worker.error is not None:
            raise StationError(f"results could not be stored: {worker.error}", code=ErrorCode.DEVICE)
        if self._abort.is_set():
            raise _AbortRequestedError()
        if self._stop.is_set():
            self.sm.try_to(RunState.STOPPING)
        elif self._pause.is_set():
            self.sm.to(RunState.PAUSED)
            while not self._resume.wait(timeout=0.1):
                self._check_safety()
            if self._abort.is_set():
                raise _AbortRequestedError()
            if self._stop.is_set():
                self.sm.to(RunState.STOPPING)
            else:
                self.sm.to(RunState.RUNNING)
        self._check_safety()

    def _check_safety(self) -> None:
        t = time.monotonic()
        state = self.robot.safety_state()
        if state.is_stopped:
            raise SafetyStop(
                f"robot safety state: {state.value}", device="robot", detail={"safety_state": state.value}
            )
        status = self.board.status()
        if not status.interlock_closed:
            raise SafetyStop("the cell interlock is open", device="io_board", detail={"interlock": "open"})
        if status.faults:
            raise DeviceError(
                f"laser/IO board faults: {', '.join(sorted(status.faults))} "
                "(clear the cause, then `station ack --config CELL`)",
                device="io_board",
                detail={"faults": sorted(status.faults)},
            )
        self.timing["safety_s"] += time.monotonic() - t

    def _capture(self, index: int) -> CaptureJob:
        section = self.ctx.plan.sections[index]
        cap = self.ctx.plan.recipe.capture
        params = section.spec.measure
        flags: list[str] = []
        event: TriggerEvent | None = None
        for attempt in range(1, params.max_capture_attempts + 1):
            self.board.set_laser(True, cap.laser_power_pct)
            try:
                event = self.board.trigger(cap.pulse_width_us, cap.strobe_us)
            finally:
                self.board.set_laser(False)
            if cap.fetch == "deferred":
                # stop-and-go: the arm stands still through the exposure, so the pose at the trigger is the
                # pose at the exposure; the worker fetches the pair while the arm moves on
                t_exposure_s = event.t_host_s + 0.5e-6 * cap.pulse_width_us
                if self._revisiting:
                    flags.append("revisited")
                job = CaptureJob(index, section, event, None, self.robot.pose_at(t_exposure_s), flags)
                job.deferred = True
                job.frame_timeout_s = params.frame_timeout_s
                return job
            try:
                pair = self.camera.wait_pair(event.trigger_id, timeout_s=params.frame_timeout_s)
            except CommError as exc:
                log.warning(
                    "section %s: attempt %d: no frame pair (%s)", section.spec.section_id, attempt, exc
                )
                flags.append(f"frame_timeout_attempt_{attempt}")
                continue
            if attempt > 1:
                flags.append("recaptured")
            if self._revisiting:
                flags.append("revisited")
            tcp2base = self.robot.pose_at(pair.t_exposure_s)
            return CaptureJob(index, section, event, pair, tcp2base, flags)
        return CaptureJob(index, section, event, None, None, flags)

    def _commit_capture(self, job: CaptureJob) -> None:
        """The capture is on disk before the next move starts (its measurement follows from the worker)."""
        assert self.run_id is not None
        spec = job.section.spec
        self.store.put_section(
            self.run_id,
            {
                **self._section_base(job),
                "status": "captured",
                "verdict": None,
                "flags": job.capture_flags,
            },
        )
        self._emit("capture", {"seq": job.seq, "section_id": spec.section_id})

    def _section_base(self, job: CaptureJob) -> dict[str, Any]:
        spec = job.section.spec
        return {
            "section_id": spec.section_id,
            "seq": job.seq,
            "seam_id": spec.seam_id,
            "idx": spec.index,
            "s_mm": spec.s_mm,
            "bead_expected": spec.bead_expected,
            "trigger_id": None if job.event is None else job.event.trigger_id,
            "t_exposure_s": None if job.pair is None else job.pair.t_exposure_s,
        }

    # ---------------------------------------------------------------------------------- worker's sink

    def _sink(
        self, job: CaptureJob, outcome: MeasureOutcome | None, result: SectionResult, measure_s: float
    ) -> None:
        assert self.run_id is not None
        section = job.section
        data: dict[str, Any] = {
            "bead": section.spec.bead_name,
            "nominal_base_mm": section.point_base_mm,
            "tangent_base": section.tangent_base,
            "lateral_base": section.lateral_base,
            "centre_base_mm": result.centre_base_mm,
            "keypoints_base_mm": result.keypoints_base_mm,
            "profile_base_mm": result.profile_base_mm,
            "tcp2base": job.tcp2base,
            "measure_s": measure_s,
            "timing_ms": {} if outcome is None else outcome.timing_ms,
            "keypoints_left_px": None if outcome is None else outcome.keypoints_left_px,
            "keypoints_right_px": None if outcome is None else outcome.keypoints_right_px,
            "bbox_left_px": None if outcome is None else outcome.bbox_left_px,
        }
        row = {
            **self._section_base(job),
            "status": result.status,
            "verdict": result.verdict,
            "width_mm": result.width_mm,
            "height_mm": result.height_mm,
            "area_mm2": result.area_mm2,
            "offset_mm": result.offset_mm,
            "confidence": result.confidence,
            "failures": result.failures,
            "flags": [*job.capture_flags, *result.flags],
            "data": data,
        }
        self.store.put_section(self.run_id, row)
        if result.verdict != OK and job.pair is not None:
            self.store.put_artefact(
                self.run_id, section.spec.section_id, "thumbnail", "image/png", thumbnail(job.pair, outcome)
            )
        if self.recorder is not None and job.pair is not None and job.event is not None:
            assert job.tcp2base is not None
            self.recorder.write_capture(
                seq=job.seq,
                section_id=section.spec.section_id,
                event=job.event,
                pair=job.pair,
                tcp2base=job.tcp2base,
                measurement={
                    "outcome": None if outcome is None else outcome.as_dict(),
                    "status": result.status,
                    "verdict": result.verdict,
                    "width_mm": result.width_mm,
                    "height_mm": result.height_mm,
                    "area_mm2": result.area_mm2,
                    "offset_mm": result.offset_mm,
                },
            )
        if not self._revisiting:
            self._sections_done += 1
        self._emit("section", {**row, "done": self._sections_done, "planned": len(self.ctx.plan.sections)})

    # --------------------------------------------------------------------------------------- cleanup

    def _cleanup(
        self,
        run_id: int,
        worker: MeasureWorker,
        outcome: Outcome,
        cause_exc: BaseException | None,
        elapsed_s: float,
    ) -> RunSummary:
        cleanup_errors: list[str] = []

        def guard(name: str, fn: Callable[[], Any]) -> None:
            try:
                fn()
            except Exception as exc:
                log.error("cleanup: %s failed: %s", name, exc)
                cleanup_errors.append(f"{name}: {type(exc).__name__}: {exc}")

        if outcome == Outcome.ABORTED:
            self.sm.try_to(RunState.ABORTING)
        guard("laser off", lambda: self.board.set_laser(False))
        if outcome in (Outcome.ABORTED, Outcome.FAULTED):
            guard("robot stop", self.robot.stop)
        t = time.monotonic()
        if outcome == Outcome.ABORTED:
            dropped = worker.discard_pending()
            if dropped:
                log.warning("abort: %d captured section(s) not measured", dropped)
        drained = worker.drain(timeout_s=10.0 + 5.0 * self.ctx.config.config.measure.queue_size)
        if not drained:
            cleanup_errors.append("measurement worker did not finish in time")
        worker.close()
        self.timing["drain_s"] = time.monotonic() - t
        self.timing["pipeline_wait_s"] = worker.wait_s
        self.timing["measure_busy_s"] = worker.busy_s
        self.timing["total_s"] = elapsed_s + self.timing["drain_s"]
        measured = max(1, self._sections_todo)
        self.timing["s_per_section"] = self.timing["total_s"] / measured
        est = self.ctx.plan.estimate.get("motion_and_settle_s", 0.0)
        if outcome == Outcome.COMPLETED and self.ctx.resume_run is None and est > 0:
            self.timing["overhead_ratio"] = self.timing["total_s"] / est
        if worker.error is not None and cause_exc is None:
            outcome, cause_exc = Outcome.FAULTED, worker.error
        sections = self.store.sections(run_id)
        defects = find_defects(sections, self.ctx.plan.pitch_by_seam())
        guard("store defects", lambda: self.store.replace_defects(run_id, defects))
        verdict, reason = None, outcome.value
        outs = self.ctx.config.config.outputs
        end_outputs = {outs.busy: False} if outs.busy else {}
        if outcome == Outcome.COMPLETED and not self.ctx.dry_run:
            verdict, reason = part_verdict(sections, len(self.ctx.plan.sections))
            end_outputs |= {outs.part_ok: verdict == OK, outs.part_nok: verdict != OK}
        guard("PLC outputs", lambda: self.board.set_outputs(end_outputs))
        cause: dict[str, Any] | None = None
        if cause_exc is not None:
            cause = (
                cause_exc.to_dict()
                if isinstance(cause_exc, StationError)
                else {"code": "INTERNAL", "message": f"{type(cause_exc).__name__}: {cause_exc}"}
            )
            reason = f"fault: {cause['message']}"
            if cleanup_errors:
                cause["cleanup_errors"] = cleanup_errors
        if isinstance(cause_exc, SafetyStop):
            guard("latch", lambda: self.store.latch(cause or {}, run_id))
        state = outcome.value
        self.store.finish_run(run_id, state=state, verdict=verdict, cause=cause, timing=self.timing)
        if outcome == Outcome.FAULTED:
            self.sm.try_to(RunState.FAULTED)
        else:
            self.sm.try_to(RunState.DONE)
        summary = RunSummary(
            run_id,
            outcome,
            verdict,
            reason,
            cause,
            sections,
            defects,
            dict(self.timing),
            self.ctx.plan.estimate,
        )
        self._emit("end", {"run_id": run_id, "outcome": outcome.value, "verdict": verdict, "reason": reason})
        return summary

    def _attribute(self, exc: BaseException) -> BaseException:
        """When several errors arrive together, a safety stop is the cause."""
        if isinstance(exc, SafetyStop):
            return exc
        try:
            state = self.robot.safety_state()
            if state.is_stopped:
                stop = SafetyStop(
                    f"robot safety state: {state.value} (then: {exc})",
                    device="robot",
                    detail={"safety_state": state.value, "secondary": str(exc)},
                )
                stop.__cause__ = exc
                return stop
        except Exception as probe:
            log.info("safety probe of the robot failed: %s", probe)
        try:
            status = self.board.status()
            if not status.interlock_closed:
                stop = SafetyStop(
                    f"the cell interlock is open (then: {exc})",
                    device="io_board",
                    detail={"interlock": "open", "secondary": str(exc)},
                )
                stop.__cause__ = exc
                return stop
        except Exception as probe:
            log.info("safety probe of the board failed: %s", probe)
        return exc

    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(kind, payload)
        except Exception as exc:
            log.warning("progress display failed: %s", exc)


def thumbnail(pair: FramePair, outcome: MeasureOutcome | None, width_px: int = 320) -> bytes:
    """The left stripe image (cropped to the bead when found), key points marked; PNG bytes."""
    img = cv2.cvtColor(pair.left, cv2.COLOR_GRAY2BGR) if pair.left.ndim == 2 else pair.left.copy()
    if outcome is not None and outcome.keypoints_left_px is not None:
        for x, y in np.asarray(outcome.keypoints_left_px).reshape(-1, 2):
            cv2.circle(img, (round(x), round(y)), 6, (0, 0, 255), 2)
    if outcome is not None and outcome.bbox_left_px is not None:
        x1, y1, x2, y2 = (int(v) for v in outcome.bbox_left_px)
        pad = 60
        h, w = img.shape[:2]
        img = img[max(0, y1 - pad) : min(h, y2 + pad), max(0, x1 - pad) : min(w, x2 + pad)]
    scale = width_px / img.shape[1]
    small = cv2.resize(img, (width_px, max(1, round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", small)
    if not ok:
        raise StationError("could not encode a thumbnail", code=ErrorCode.INPUT)
    return bytes(buf.tobytes())

"""The section pipeline's second half: measure captured pairs in a worker while the arm moves on.

A bounded queue sits between capture and measurement. The engine only waits when the queue is full (the
pipeline fell behind), and how long it waited is counted, so a run shows whether measuring overlapped
moving. A failing measurement becomes a "not measured" section, never a dead worker; a failing store (the
one thing that must not fail silently) is handed back to the engine, which faults the run.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from station.errors import CommError
from station.geometry import FloatArray
from station.interfaces import FramePair, TriggerEvent
from station.run.judge import NOT_MEASURED, SectionResult, judge_section
from station.run.measure import MeasureOutcome, Measurer
from station.run.plan import PlannedSection

log = logging.getLogger(__name__)


@dataclass
class CaptureJob:
    seq: int
    section: PlannedSection
    event: TriggerEvent | None
    pair: FramePair | None
    tcp2base: FloatArray | None  # robot pose at the exposure
    capture_flags: list[str] = field(default_factory=list)
    deferred: bool = False  # the pair is still to be fetched (capture.fetch: deferred)
    frame_timeout_s: float = 2.0


Sink = Callable[[CaptureJob, MeasureOutcome | None, SectionResult, float], None]


class MeasureWorker:
    def __init__(
        self,
        measurer: Measurer,
        cam2tcp: FloatArray,
        sink: Sink,
        queue_size: int = 4,
        fetch: Callable[[int, float], FramePair] | None = None,
    ) -> None:
        self._measurer = measurer
        self._fetch = fetch
        self.missing_in_a_row = 0
        self._cam2tcp = cam2tcp
        self._sink = sink
        self._queue: queue.Queue[CaptureJob | None] = queue.Queue(maxsize=queue_size)
        self._thread = threading.Thread(target=self._loop, name="measure-worker", daemon=True)
        self.error: BaseException | None = None
        self.wait_s = 0.0  # total time the engine waited on a full queue
        self.busy_s = 0.0  # total time spent measuring
        self.measured = 0

    def start(self) -> None:
        self._thread.start()

    def submit(self, job: CaptureJob, timeout_s: float) -> None:
        """Queue a capture; blocks (with a deadline) only while the queue is full."""
        t0 = time.monotonic()
        try:
            self._queue.put(job, timeout=timeout_s)
        finally:
            self.wait_s += time.monotonic() - t0

    def drain(self, timeout_s: float) -> bool:
        """Wait until every queued capture is measured; False when the deadline passed first."""
        deadline = time.monotonic() + timeout_s
        while self._queue.unfinished_tasks:
            if time.monotonic() > deadline or not self._thread.is_alive():
                return False
            time.sleep(0.005)
        return True

    def discard_pending(self) -> int:
        """Drop captures not yet started (abort); returns how many were dropped."""
        dropped = 0
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                return dropped
            self._queue.task_done()
            if job is not None:
                dropped += 1

    def close(self, timeout_s: float = 5.0) -> None:
        if not self._thread.is_alive():
            return
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            return
        self._thread.join(timeout_s)

    def _loop(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                self._process(job)
            except BaseException as exc:  # the store failed: the engine must fault the run
                log.exception("measurement worker: section %s could not be stored", job and job.seq)
                self.error = exc
            finally:
                self._queue.task_done()

    def _process(self, job: CaptureJob) -> None:
        t0 = time.monotonic()
        outcome: MeasureOutcome | None = None
        if job.deferred and job.event is not None and self._fetch is not None:
            try:
                job.pair = self._fetch(job.event.trigger_id, job.frame_timeout_s)
            except CommError as exc:
                log.warning("section %s: no frame pair (%s)", job.section.spec.section_id, exc)
                job.capture_flags.append("frame_timeout")
            self.missing_in_a_row = 0 if job.pair is not None else self.missing_in_a_row + 1
        if job.pair is None or job.tcp2base is None:
            result = judge_section(job.section, None, None)
        else:
            try:
                outcome = self._measurer(job.pair)
            except Exception as exc:
                log.warning("section %s: measurement failed: %s", job.section.spec.section_id, exc)
                result = SectionResult(
                    "not_measured",
                    NOT_MEASURED,
                    failures=[{"metric": "measure", "kind": "not_measured", "reason": str(exc)}],
                    flags=["measure_error"],
                )
            else:
                result = judge_section(job.section, outcome, job.tcp2base @ self._cam2tcp)
        measure_s = time.monotonic() - t0
        self.busy_s += measure_s
        self.measured += 1
        self._sink(job, outcome, result, measure_s)

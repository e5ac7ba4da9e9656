"""Speed benchmarks behind the README's figures: renderer, cascade, measurement, IO board, camera, run.

Each bench returns one JSON-able document with the machine it ran on, medians and the spread, so a figure
in the README can always be re-measured with the command next to it. Per-item costs are reported as wall
time and as CPU time of this process (CPU time is what a loaded CI machine distorts least). Devices are
built through the cell config registry, exactly as a run builds them; the simulators stand in for them.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from station.bench.host import host_speed, reference_ms

REPO = Path(__file__).resolve().parents[2]


def machine() -> dict[str, Any]:
    """What the figures were measured on (the README quotes it)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (0.0, 0.0, 0.0)
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_average_1min": round(load[0], 2),
    }


def summary_ms(values_s: list[float]) -> dict[str, float]:
    """Median, p95, min and max in milliseconds."""
    if not values_s:
        return {"n": 0}
    ms = sorted(1000.0 * v for v in values_s)
    p95 = ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))]
    return {
        "n": len(ms),
        "median_ms": round(statistics.median(ms), 2),
        "p95_ms": round(p95, 2),
        "min_ms": round(ms[0], 2),
        "max_ms": round(ms[-1], 2),
    }


def _one_core() -> None:
    """One OpenCV thread: the figures are per core, as the issues state their targets."""
    import cv2

    cv2.setNumThreads(1)


# ---------------------------------------------------------------------------------------------- renderer
def bench_render(count: int, seed: int) -> dict[str, Any]:
    """Milliseconds per rendered stereo pair with every optical effect (random sections, mixed glue)."""
    from simulators.optics.cli import time_renders

    _one_core()
    wall, cpu = time_renders(count, seed)
    return {
        "bench": "render",
        "machine": machine(),
        "pairs": count,
        "wall": summary_ms(wall),
        "cpu": summary_ms(cpu),
    }


# ---------------------------------------------------------------------------------------------- cascade
def bench_cascade(
    count: int, seed: int, model_dir: str | None = None, stripe_keypoints: bool | None = None
) -> dict[str, Any]:
    """The MTCNN cascade on both images of ``count`` rendered pairs: per image and per stage, one thread.

    ``wall`` / ``cpu``: ``Cascade.detect`` with the folder's settings, L-Net passes included (the
    measurement pipeline runs without them and without the stripe's points: ``measurement_cascade``). The
    stages are timed as ``detect`` runs them (one integral image shared by the P-Net band levels and the
    R-Net / O-Net crops):
    ``prep`` = stripe band + integral image, ``pnet`` = stage 1 (pyramid, P-Net, NMS), ``rnet``, ``onet``,
    ``keypoints`` = the detections' final key points and boxes (``Cascade.keypoints``): with
    ``stripe_keypoints`` (the folder's default unless given) the stripe's, L-Net only where the stripe does
    not read whole from O-Net's points; off, the L-Net passes over O-Net's points (framing alone, 0.06 ms,
    without L-Net).
    ``detect_in``: the right image searched only where the left detection can appear (pipeline.py's
    epipolar region of the left box), as the pipeline does for every pair with a left detection.
    ``detect_near``: R-Net / O-Net alone on squares of the left box's size there (``stereo_near``).
    """
    import cv2

    from simulators.optics import render_random_section
    from station.measure.mtcnn import Cascade

    _one_core()
    cascade = Cascade(model_dir, stripe_keypoints=stripe_keypoints)
    pairs = [render_random_section(seed + i) for i in range(count)]
    images = [im for pair in pairs for im in (pair.left, pair.right)]
    cascade.detect(images[0])  # warm the sessions
    references_ms = [reference_ms()]  # the host's speed before and after the timed loop
    wall, cpu = [], []
    stages: dict[str, list[float]] = {"pnet": [], "rnet": [], "onet": [], "keypoints": []}
    stages_cpu: dict[str, list[float]] = {k: [] for k in ("prep", "pnet", "rnet", "onet", "keypoints")}
    candidates: dict[str, list[int]] = {"pnet": [], "rnet": []}
    for image in images:
        c0, t0 = time.process_time(), time.perf_counter()
        cascade.detect(image)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        prepared = cascade.prepare(image)
        c0 = time.process_time()
        band = cascade.find_band(prepared)
        integral = cv2.integral(prepared)
        c1, t1 = time.process_time(), time.perf_counter()
        b1 = cascade.stage1(prepared, band, integral)
        c2, t2 = time.process_time(), time.perf_counter()
        b2 = cascade.stage2(prepared, b1, integral)
        c3, t3 = time.process_time(), time.perf_counter()
        b3, points = cascade.stage3(prepared, b2, integral)
        c4, t4 = time.process_time(), time.perf_counter()
        cascade.keypoints(prepared, b3, points, integral)
        c5, t5 = time.process_time(), time.perf_counter()
        for name, c_s, t_s in (
            ("pnet", c2 - c1, t2 - t1),
            ("rnet", c3 - c2, t3 - t2),
            ("onet", c4 - c3, t4 - t3),
            ("keypoints", c5 - c4, t5 - t4),
        ):
            stages[name].append(t_s)
            stages_cpu[name].append(c_s)
        stages_cpu["prep"].append(c1 - c0)
        candidates["pnet"].append(len(b1))
        candidates["rnet"].append(len(b2))
    # detect_in on each right image, in the region the pipeline derives from the left detection
    from station.measure.pipeline import BeadMeasurer

    detect_in_cpu: list[float] = []
    detect_near_cpu: list[float] = []
    for pair in pairs:
        found = cascade.detect(pair.left)
        region = BeadMeasurer(pair.stereo, cascade).transfer_box(found[0].box_px, "left") if found else None
        if region is not None:
            c0 = time.process_time()
            cascade.detect_in(pair.right, region)
            detect_in_cpu.append(time.process_time() - c0)
            x1, y1, x2, y2 = found[0].box_px
            c0 = time.process_time()
            cascade.detect_near(pair.right, region, max(x2 - x1, y2 - y1) + 1.0)
            detect_near_cpu.append(time.process_time() - c0)
    references_ms.append(reference_ms())
    settings = {
        "min_size_px": cascade.min_size_px,
        "thresholds": list(cascade.thresholds),
        "factor": cascade.factor,
        "stripe_band": bool(getattr(cascade, "stripe_band", False)),
        "band_margin": getattr(cascade, "band_margin", None),
        "max_size_px": getattr(cascade, "max_size_px", None),
        "keypoint_passes": list(getattr(cascade, "keypoint_passes", ())),
        "wide_levels": list(getattr(cascade, "wide_levels", ())),
        "fallback_min_size_px": getattr(cascade, "fallback_min_size_px", None),
        "skip_plain_stripe": bool(getattr(cascade, "skip_plain_stripe", False)),
        "stripe_keypoints": bool(getattr(cascade, "stripe_keypoints", False)),
    }
    return {
        "bench": "cascade",
        "machine": {**machine(), **host_speed(references_ms)},
        "images": len(images),
        "image_size_px": list(images[0].shape[::-1]),
        "models": str(cascade.model_dir),
        "settings": settings,
        "wall": summary_ms(wall),
        "cpu": summary_ms(cpu),
        "stages_wall": {k: summary_ms(v) for k, v in stages.items()},
        "stages_cpu": {k: summary_ms(v) for k, v in stages_cpu.items()},
        "candidates_median": {k: float(np.median(v)) for k, v in candidates.items()},
        "detect_in_cpu": summary_ms(detect_in_cpu),
        "detect_near_cpu": summary_ms(detect_near_cpu),
    }


# -------------------------------------------------------------------------------------------- IO board
@contextmanager
def _emulator(listen_url: str) -> Iterator[Any]:
    from simulators.io_board import IOBoardEmulator

    emulator = IOBoardEmulator(listen_url)
    emulator.start()
    try:
        yield emulator
    finally:
        emulator.stop()


def _board(url: str, heartbeat_ms: int = 0) -> Any:
    from station.config import DeviceConfig, build_device

    params: dict[str, Any] = {"url": url, "timeout_s": 0.5, "max_attempts": 3, "watchdog_ms": 2000}
    if heartbeat_ms:
        params["heartbeat_ms"] = heartbeat_ms
    return build_device("io_board", DeviceConfig(backend="serial", params=params))


def bench_serial(count: int) -> dict[str, Any]:
    """HEARTBEAT round trips through the real driver to the firmware emulator on a pty and on socket://."""
    rows: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-io-") as tmp:
        for name, listen in (("pty", f"pty:{Path(tmp) / 'ioboard'}"), ("socket", "socket://127.0.0.1:0")):
            with _emulator(listen) as emulator:
                board = _board(emulator.url, heartbeat_ms=1000)
                try:
                    for _ in range(20):
                        board.ping()
                    rts = [board.ping() for _ in range(count)]
                finally:
                    board.close()
            rows[name] = summary_ms(rts)
            rts_sorted = sorted(rts)
            rows[name]["p99_ms"] = round(
                1000.0 * rts_sorted[min(len(rts) - 1, int(0.99 * (len(rts) - 1)))], 3
            )
    return {"bench": "serial", "machine": machine(), "round_trip": rows}


RENDER_THREADS = 2  # the virtual camera renders its two cameras concurrently (simulators.optics.concurrent)


def _constant(pose: Any) -> Callable[[], Any]:
    return lambda: pose


# None: the interpreter's own 5 ms. A 1 ms interval made the laser-off exchange a few ms faster but cost
# the two render threads 12-15 ms per pair in GIL hand-overs (77 against 60-64 ms median, 2026-12-13).
GIL_SWITCH_INTERVAL_S: float | None = None


@contextmanager
def _switch_interval(seconds: float | None) -> Iterator[None]:
    """The interpreter's thread switch interval for a while (None: leave it)."""
    before = sys.getswitchinterval()
    if seconds is not None:
        sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def bench_trigger_to_pair(
    count: int, seed: int, switch_interval_s: float | None = GIL_SWITCH_INTERVAL_S
) -> dict[str, Any]:
    """Laser on, trigger, laser off through the board; the frame pair through the virtual camera and the
    ``net`` camera driver, rendering included: what a section's capture costs in the simulated cell.

    Each trigger sees a different random section (scenes differ in cost by a factor of two), and the same
    scene is then rendered alone, so the wire's share of the latency is the difference. The camera server
    renders as a camera does, its two cameras at once: two threads (the server's render thread and one
    worker, ``simulators.optics.concurrent``), one OpenCV thread each; so this figure uses two cores,
    unlike the per-core figures of the other benches (``render_threads`` in the result says so).

    The board emulator, the driver and the camera server are three devices in a cell but share one
    interpreter here, so the laser-off exchange after the trigger waits for the render threads to hand
    over the GIL (``board_exchanges`` shows what the exchanges took, about 6 ms). ``switch_interval_s``
    (None, the interpreter's 5 ms, by default) trades that against the render threads' hand-overs: 1 ms
    shortens the exchanges but lengthens the pair by more.
    """
    from simulators.camera import VirtualStereoCameraServer
    from simulators.optics import random_section_scene
    from station.config import DeviceConfig, build_device

    _one_core()
    trigger_to_pair, render_only, board_part = [], [], []
    render_cpu, render_lane_cpu = [], []
    with _switch_interval(switch_interval_s), _emulator("socket://127.0.0.1:0") as emulator:
        board = _board(emulator.url, heartbeat_ms=100)
        try:
            for i in range(count + 1):
                world, cam2base, rig, _, _ = random_section_scene(seed + i)
                server = VirtualStereoCameraServer(
                    _constant(cam2base),
                    world=world,
                    rig=rig,
                    seed=seed + i,
                    laser_source=lambda: emulator.last_trigger_power_pct > 0,
                )
                server.attach(emulator)
                server.start()
                camera = build_device(
                    "camera", DeviceConfig(backend="net", params={"url": server.url, "timeout_s": 5.0})
                )
                try:
                    t0 = time.perf_counter()
                    board.set_laser(True, 100.0)
                    event = board.trigger(300, 0)
                    board.set_laser(False)
                    board_s = time.perf_counter() - t0
                    camera.wait_pair(event.trigger_id, timeout_s=30.0)
                    elapsed_s = time.perf_counter() - t0
                    cpu0, own0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
                    server.render(cam2base, laser_on=True)
                    alone_s = time.perf_counter() - t0
                    cpu_s, own_s = time.process_time() - cpu0, time.thread_time() - own0
                finally:
                    camera.close()
                    server.stop()
                if i:  # the first pair warms the renderer's caches
                    trigger_to_pair.append(elapsed_s)
                    render_only.append(alone_s)
                    board_part.append(board_s)
                    render_cpu.append(cpu_s)
                    # the busier of the two threads (this one, and the worker: the rest of the CPU time)
                    render_lane_cpu.append(max(own_s, cpu_s - own_s))
        finally:
            board.close()
    return {
        "bench": "trigger",
        "machine": machine(),
        "render_threads": RENDER_THREADS,
        "switch_interval_s": switch_interval_s,
        # in the figures themselves too: ``station bench io`` prints only these two
        "trigger_to_pair": {**summary_ms(trigger_to_pair), "render_threads": RENDER_THREADS},
        "render_only": {**summary_ms(render_only), "render_threads": RENDER_THREADS},
        # laser on, trigger, laser off (part of trigger_to_pair)
        "board_exchanges": summary_ms(board_part),
        # CPU per rendered pair, both threads; and of the busier thread: what the render takes on two free
        # cores (less on a loaded machine than the wall times above, which count waiting for a core)
        "render_cpu": summary_ms(render_cpu),
        "render_busier_thread_cpu": summary_ms(render_lane_cpu),
    }


# -------------------------------------------------------------------------------------------- the run
def bench_run(
    recipe: Path, config: Path, out: Path, runner: Callable[..., Any] = subprocess.run
) -> dict[str, Any]:
    """The recipe in the simulated cell, then the same path as a dry run (motion and settle only).

    The ratio is the issue's figure: at most 1.10 means measuring overlaps moving.
    """
    import json

    def station(*args: str) -> dict[str, Any]:
        cmd = [
            sys.executable,
            "-m",
            "station.cli",
            "run",
            str(recipe),
            "--config",
            str(config),
            "--sim",
            *args,
        ]
        done = runner(cmd, cwd=REPO, capture_output=True, text=True, timeout=1800)
        if done.returncode not in (0, 1):
            raise RuntimeError(f"station run exited {done.returncode}: {done.stderr.strip()[-500:]}")
        doc: dict[str, Any] = json.loads(done.stdout)
        return doc

    full = station("--json", "--data", str(out / "data"))
    dry = station("--dry-run", "--json", "--data", str(out / "data-dry-run"))
    total_s = float(full["timing"]["total_s"])
    pure_s = float(dry["timing"]["total_s"])
    return {
        "bench": "run",
        "machine": machine(),
        "recipe": str(recipe),
        "sections": len(full.get("sections", [])),
        "verdict": full.get("verdict"),
        "outcome": full.get("outcome"),
        "inspection_s": round(total_s, 2),
        "motion_and_settle_s": round(pure_s, 2),
        "ratio": round(total_s / pure_s, 3),
        "timing_s": {k: round(float(v), 3) for k, v in full["timing"].items()},
    }

"""A fixed one-core workload timed beside every bench: how fast the host is right now.

Why: the shared VM's speed moves by 10-20 % from hour to hour (the full-stripe baseline, which no change of
ours touched, read 30.7 and 37.4 ms per pair on the same code). A bench figure is only comparable across
runs together with the speed of the host it ran on; ``reference_ms`` is that speed, as the median CPU time
of a fixed mix of what the measurement does (OpenCV filtering and resampling of a 1280 x 1024 frame, NumPy
sorting and arithmetic), on one thread.
"""

from __future__ import annotations

import time

import numpy as np

REFERENCE_REPEATS = 15


def _workload(image: np.ndarray, values: np.ndarray) -> float:
    import cv2

    blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 2.0)
    table = cv2.integral(image)
    small = cv2.resize(image, (427, 342), interpolation=cv2.INTER_AREA)
    ordered = np.sort(values)
    return float(blurred[::64, ::64].sum() + table[-1, -1] + small.sum() + ordered[len(ordered) // 2])


def reference_ms(repeats: int = REFERENCE_REPEATS) -> float:
    """Median thread CPU time of the fixed workload (ms; lower is a faster host)."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        rng = np.random.default_rng(20261213)
        image = rng.integers(0, 256, size=(1024, 1280), dtype=np.uint8)
        values = rng.random(200_000)
        for _ in range(3):  # warm: first-call allocations and page faults
            _workload(image, values)
        times = []
        for _ in range(repeats):
            t0 = time.thread_time()
            _workload(image, values)
            times.append(time.thread_time() - t0)
    finally:
        cv2.setNumThreads(threads)
    return round(float(np.median(times)) * 1e3, 3)


REFERENCE_EVERY = 50  # sections between two samples of the host's speed in the accuracy bench
REFERENCE_SAMPLE_REPEATS = 5  # repeats per sample there (about 50 ms)


def host_speed(samples_ms: list[float]) -> dict[str, float | list[float]]:
    """The JSON fields of the host's speed over a run: the median sample and the range."""
    return {
        "reference_ms": round(float(np.median(samples_ms)), 3),
        "reference_ms_range": [round(min(samples_ms), 3), round(max(samples_ms), 3)],
    }

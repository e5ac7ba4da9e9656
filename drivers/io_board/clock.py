"""Offset (and drift) between the board's microsecond clock and the host's monotonic clock.

Each request/reply pair is a sample: the board read its clock somewhere between the host's send time
``t0`` and receive time ``t1``, so ``offset = (t0 + t1) / 2 - t_board`` with error at most ``(t1 - t0) / 2``.
Short round trips bound the error best, so the estimate uses the faster half of a sliding window, with a
linear drift term once the window spans long enough for the drift to be seen above the jitter.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from station.errors import CommError

MIN_DRIFT_SPAN_S = 2.0  # below this the round-trip jitter dominates a ppm-level drift


@dataclass(frozen=True)
class ClockSample:
    t_board_s: float
    offset_s: float
    round_trip_s: float


class BoardClock:
    def __init__(self, window: int = 256) -> None:
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._lock = threading.Lock()
        self._fit: tuple[float, float, float] | None = None  # offset at t_ref, drift (s/s), t_ref

    def reset(self) -> None:
        with self._lock:
            self._samples.clear()
            self._fit = None

    def add(self, t_sent_s: float, t_recv_s: float, t_board_us: int) -> None:
        t_board_s = t_board_us * 1e-6
        sample = ClockSample(t_board_s, 0.5 * (t_sent_s + t_recv_s) - t_board_s, t_recv_s - t_sent_s)
        with self._lock:
            self._samples.append(sample)
            self._fit = None

    @property
    def sample_count(self) -> int:
        return len(self._samples)

    def _fitted(self) -> tuple[float, float, float]:
        with self._lock:
            if self._fit is not None:
                return self._fit
            if not self._samples:
                raise CommError("no clock sample from the board yet", device="io_board")
            samples = sorted(self._samples, key=lambda s: s.round_trip_s)
            best = samples[: max(3, len(samples) // 2)]
            t = np.array([s.t_board_s for s in best])
            off = np.array([s.offset_s for s in best])
            t_ref = float(t.mean())
            if t.max() - t.min() >= MIN_DRIFT_SPAN_S and len(best) >= 8:
                drift, offset = np.polyfit(t - t_ref, off, 1)
                self._fit = (float(offset), float(drift), t_ref)
            else:
                self._fit = (float(np.median(off)), 0.0, t_ref)
            return self._fit

    def to_host_s(self, t_board_us: int) -> float:
        """Host monotonic time of a board timestamp."""
        offset, drift, t_ref = self._fitted()
        t_board_s = t_board_us * 1e-6
        return t_board_s + offset + drift * (t_board_s - t_ref)

    @property
    def offset_s(self) -> float:
        return self._fitted()[0]

    @property
    def drift_ppm(self) -> float:
        return self._fitted()[1] * 1e6

    @property
    def uncertainty_s(self) -> float:
        """Half the shortest round trip in the window: a bound on the error of the best sample."""
        with self._lock:
            if not self._samples:
                return float("inf")
            return 0.5 * min(s.round_trip_s for s in self._samples)

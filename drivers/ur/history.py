"""Timestamped pose history from the RTDE stream, on the host's monotonic clock.

The controller stamps each state with its own clock (``timestamp``, s since boot). The driver sees each new
state at some host time after it was made; the smallest observed ``t_host - t_controller`` over a sliding
window is the best estimate of the clock offset (the latency of the fastest samples, a few 0.1 ms on a
LAN), and it follows a slow drift between the two clocks. ``pose_at(t_s)`` maps a host time (a trigger, an
exposure) onto the controller clock and interpolates between the two bracketing states.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from station.geometry import interpolate_transform

FloatArray = NDArray[np.float64]


class SlidingMinimum:
    """Minimum of the values added in the last ``window_s`` seconds (monotonic deque, O(1) amortised)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._items: deque[tuple[float, float]] = deque()

    def add(self, t_s: float, value: float) -> None:
        while self._items and self._items[-1][1] >= value:
            self._items.pop()
        self._items.append((t_s, value))
        while self._items and self._items[0][0] < t_s - self.window_s:
            self._items.popleft()

    @property
    def value(self) -> float | None:
        return self._items[0][1] if self._items else None


@dataclass(frozen=True)
class Sample:
    t_controller_s: float
    tcp2base: FloatArray
    q_rad: FloatArray


class PoseHistory:
    """Thread-safe ring of controller states plus the controller-to-host clock offset."""

    def __init__(self, retention_s: float = 30.0, offset_window_s: float = 5.0) -> None:
        self.retention_s = retention_s
        self._times: deque[float] = deque()
        self._samples: deque[Sample] = deque()
        self._offset = SlidingMinimum(offset_window_s)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.last_host_s = -np.inf

    def add(self, t_host_s: float, t_controller_s: float, tcp2base: FloatArray, q_rad: FloatArray) -> None:
        with self._cond:
            if self._times and t_controller_s <= self._times[-1]:
                return  # the same state seen twice, or a controller restart: keep the history monotonic
            self._times.append(t_controller_s)
            self._samples.append(Sample(t_controller_s, tcp2base, q_rad))
            self._offset.add(t_host_s, t_host_s - t_controller_s)
            self.last_host_s = t_host_s
            while self._times and self._times[0] < t_controller_s - self.retention_s:
                self._times.popleft()
                self._samples.popleft()
            self._cond.notify_all()

    def clear(self) -> None:
        with self._cond:
            self._times.clear()
            self._samples.clear()
            self._offset = SlidingMinimum(self._offset.window_s)
            self.last_host_s = -np.inf

    @property
    def offset_s(self) -> float | None:
        """host time - controller time (None before the first sample)."""
        with self._lock:
            return self._offset.value

    def __len__(self) -> int:
        with self._lock:
            return len(self._samples)

    def latest(self) -> tuple[float, Sample] | None:
        """(host time of the newest state, the state), or None when empty."""
        with self._lock:
            off = self._offset.value
            if not self._samples or off is None:
                return None
            s = self._samples[-1]
            return s.t_controller_s + off, s

    def span_host_s(self) -> tuple[float, float] | None:
        with self._lock:
            off = self._offset.value
            if not self._times or off is None:
                return None
            return self._times[0] + off, self._times[-1] + off

    def wait_covering(self, t_host_s: float, timeout_s: float) -> bool:
        """Wait until a state at or after host time ``t_host_s`` has arrived; False at the deadline."""
        with self._cond:
            return self._cond.wait_for(lambda: self._covers(t_host_s), timeout=timeout_s)

    def _covers(self, t_host_s: float) -> bool:
        off = self._offset.value
        return bool(self._times) and off is not None and self._times[-1] + off >= t_host_s

    def pose_at(self, t_host_s: float) -> FloatArray | None:
        """``tcp2base`` interpolated at host time ``t_host_s``; None outside the stored span."""
        with self._lock:
            off = self._offset.value
            if off is None or not self._times:
                return None
            t_c = t_host_s - off
            if t_c < self._times[0] or t_c > self._times[-1]:
                return None
            i = bisect.bisect_left(self._times, t_c)
            if self._times[i] == t_c or i == 0:
                return self._samples[i].tcp2base.copy()
            a, b = self._samples[i - 1], self._samples[i]
        frac = (t_c - a.t_controller_s) / (b.t_controller_s - a.t_controller_s)
        return interpolate_transform(a.tcp2base, b.tcp2base, frac)

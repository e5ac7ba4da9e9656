"""Fault-injection state of the simulated controller and validation of inject requests.

The same kinds are offered in process (``URControllerSim.inject``) and as JSON lines on the control port
(``{"inject": KIND, ...}``). Faults that model the outside world (a pressed e-stop button, an open safeguard,
a network outage) are lifted by ``clear``; states the controller latches (a protective stop, power off after
an e-stop) stay until the client recovers them the way it would on a real cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

FAULT_KINDS = (
    "protective_stop",
    "emergency_stop",
    "safeguard_stop",
    "script_crash",
    "never_playing",
    "never_ready",
    "freeze_stream",
    "slow_stream",
    "drop_connection",
    "refuse_connections",
    "remote_control_off",
    "not_found",
    "clear",
)
DROP_TARGETS = ("control", "receive", "io", "dashboard", "script", "all")


class FaultError(ValueError):
    """An inject request that names an unknown kind or carries bad parameters."""


@dataclass
class FaultState:
    never_playing: bool = False
    never_ready: bool = False
    freeze_until_s: float = 0.0
    slow_rate_hz: float | None = None
    slow_until_s: float = 0.0
    refuse_until_s: float = 0.0
    remote_control: bool = True
    not_found: set[str] = field(default_factory=set)
    estop_pressed: bool = False
    safeguard_open: bool = False

    def frozen(self, now_s: float) -> bool:
        return now_s < self.freeze_until_s

    def refusing(self, now_s: float) -> bool:
        return now_s < self.refuse_until_s

    def slow_divider(self, now_s: float, base_hz: float) -> int:
        if self.slow_rate_hz is None or now_s >= self.slow_until_s:
            return 1
        return max(1, round(base_hz / self.slow_rate_hz))

    def clear(self) -> None:
        self.never_playing = False
        self.never_ready = False
        self.freeze_until_s = 0.0
        self.slow_rate_hz = None
        self.slow_until_s = 0.0
        self.refuse_until_s = 0.0
        self.remote_control = True
        self.not_found.clear()
        self.estop_pressed = False
        self.safeguard_open = False


def duration_param(params: dict[str, Any], name: str = "duration_s", default: float = math.inf) -> float:
    """A non-negative duration from the request (infinite when absent: until ``clear``)."""
    value = params.get(name, default)
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise FaultError(f"{name} must be a number of seconds, got {value!r}") from exc
    if out < 0 or math.isnan(out):
        raise FaultError(f"{name} must be >= 0, got {value!r}")
    return out


def check_kind(kind: object) -> str:
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        raise FaultError(f"unknown fault kind {kind!r}; expected one of {', '.join(FAULT_KINDS)}")
    return kind

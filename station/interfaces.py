"""The device Protocols the station consumes, and the values that cross them.

Drivers (real devices) implement these; the station never imports a driver, it gets objects that satisfy
these Protocols from the config registry. Units: mm, rad, s; transforms are 4 x 4 ``a2b`` arrays
(DESIGN.md 5). Timestamps named ``t_s`` are the host's ``time.monotonic()`` clock, so a trigger, an exposure
and a robot pose can be compared directly.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]


class SafetyState(enum.StrEnum):
    """Robot safety state as the station acts on it (mapped from the controller's safety mode)."""

    NORMAL = "normal"
    REDUCED = "reduced"
    PROTECTIVE_STOP = "protective_stop"
    SAFEGUARD_STOP = "safeguard_stop"
    EMERGENCY_STOP = "emergency_stop"
    FAULT = "fault"
    UNKNOWN = "unknown"

    @property
    def is_stopped(self) -> bool:
        return self in (
            SafetyState.PROTECTIVE_STOP,
            SafetyState.SAFEGUARD_STOP,
            SafetyState.EMERGENCY_STOP,
            SafetyState.FAULT,
        )


@dataclass(frozen=True)
class TimedPose:
    """``tcp2base`` (4 x 4, mm) sampled at host monotonic time ``t_s``."""

    t_s: float
    tcp2base: FloatArray
    q_rad: FloatArray | None = None


@dataclass(frozen=True)
class TriggerEvent:
    """One hardware trigger pulse: the board's id and clock, and the same instant on the host clock."""

    trigger_id: int
    t_board_us: int
    t_host_s: float
    laser_power_pct: float = 0.0
    pulse_width_us: int = 0


@dataclass(frozen=True)
class FramePair:
    """Both images exposed by one trigger. ``t_exposure_s`` is the middle of the exposure, host clock."""

    trigger_id: int
    left: Image
    right: Image
    t_exposure_s: float
    exposure_us: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BoardStatus:
    """Laser/IO board status. ``faults`` holds latched fault names (e.g. ``watchdog``, ``interlock``)."""

    interlock_closed: bool
    laser_on: bool
    laser_power_pct: float
    temperature_c: float
    faults: frozenset[str] = frozenset()
    inputs: dict[str, bool] = field(default_factory=dict)
    outputs: dict[str, bool] = field(default_factory=dict)


@runtime_checkable
class Robot(Protocol):
    """A robot arm moved in Cartesian space; blocking moves raise ``DeviceError``/``CommError`` on failure."""

    def pose(self) -> TimedPose: ...

    def pose_at(self, t_s: float) -> FloatArray:
        """``tcp2base`` at host time ``t_s``, interpolated from the streamed pose history."""
        ...

    def move_linear(self, tcp2base: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> None: ...

    def move_joint(self, q_rad: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> None: ...

    def stop(self) -> None:
        """Decelerate to standstill; never resumes motion on its own."""
        ...

    def safety_state(self) -> SafetyState: ...

    def acknowledge_stop(self) -> None:
        """Unlock a latched protective or emergency stop once its cause is cleared (the arm stays put)."""
        ...

    def set_tcp(self, tcp2flange: FloatArray) -> None:
        """Make the controller's tool offset the cell config's, so poses and moves mean the same TCP."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class IOBoard(Protocol):
    """The laser/IO board: laser switching, the camera trigger, PLC outputs and the status word."""

    def set_laser(self, on: bool, power_pct: float = 100.0) -> None: ...

    def trigger(self, pulse_width_us: int, strobe_us: int) -> TriggerEvent: ...

    def status(self) -> BoardStatus: ...

    def set_outputs(self, outputs: dict[str, bool]) -> None: ...

    def clear_faults(self, names: set[str] | frozenset[str] | None = None) -> frozenset[str]:
        """Acknowledge latched faults (all by default); returns those still latched (cause present)."""
        ...

    def close(self) -> None:
        """Switch the laser off, stop the heartbeat and release the port."""
        ...


@runtime_checkable
class StereoCamera(Protocol):
    """A hardware-triggered stereo pair: frames are fetched by the trigger id that exposed them."""

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair: ...

    def close(self) -> None: ...

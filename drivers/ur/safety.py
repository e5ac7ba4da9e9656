"""Mapping of the controller's safety mode and status bits to the station's SafetyState."""

from __future__ import annotations

from station.interfaces import SafetyState

# UR safety_mode values (RTDE guide)
_SAFETY_MODES: dict[int, SafetyState] = {
    1: SafetyState.NORMAL,
    2: SafetyState.REDUCED,
    3: SafetyState.PROTECTIVE_STOP,
    4: SafetyState.FAULT,  # RECOVERY: joint limits violated, needs operator recovery
    5: SafetyState.SAFEGUARD_STOP,
    6: SafetyState.EMERGENCY_STOP,  # SYSTEM_EMERGENCY_STOP
    7: SafetyState.EMERGENCY_STOP,  # ROBOT_EMERGENCY_STOP
    8: SafetyState.FAULT,  # VIOLATION
    9: SafetyState.FAULT,
    12: SafetyState.SAFEGUARD_STOP,  # AUTOMATIC_MODE_SAFEGUARD_STOP
    13: SafetyState.SAFEGUARD_STOP,  # SYSTEM_THREE_POSITION_ENABLING_STOP
}
PROTECTIVE_STOP_BIT = 1 << 2
SAFEGUARD_STOP_BIT = 1 << 4
EMERGENCY_STOP_BITS = (1 << 5) | (1 << 6) | (1 << 7)
FAULT_BITS = (1 << 8) | (1 << 9)


def safety_state(safety_mode: int, safety_status_bits: int = 0) -> SafetyState:
    """The station's view of one controller state; the status bits win when they report a stop."""
    if safety_status_bits & EMERGENCY_STOP_BITS:
        return SafetyState.EMERGENCY_STOP
    if safety_status_bits & PROTECTIVE_STOP_BIT:
        return SafetyState.PROTECTIVE_STOP
    if safety_status_bits & FAULT_BITS:
        return SafetyState.FAULT
    if safety_status_bits & SAFEGUARD_STOP_BIT:
        return SafetyState.SAFEGUARD_STOP
    return _SAFETY_MODES.get(int(safety_mode), SafetyState.UNKNOWN)


def is_latching(state: SafetyState) -> bool:
    """Stops the driver keeps latched until an operator acknowledges them (every kind of stop: the
    driver never lets motion resume by itself, even when the controller's own stop clears)."""
    return state.is_stopped

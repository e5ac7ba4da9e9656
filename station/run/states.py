"""The run state machine: explicit states and the only transitions allowed between them.

Stop and abort differ as in Bluesky: ``stopping`` finishes the current section, measures what was captured,
retracts and ends ``done`` with outcome ``stopped`` (a success, resumable); ``aborting`` halts the arm at
once, keeps what was measured and ends ``done`` with outcome ``aborted``. ``faulted`` is entered on a device
or safety error; a latched safety stop leaves it only through an operator acknowledge.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable

from station.errors import StationError


class RunState(enum.StrEnum):
    IDLE = "idle"
    VALIDATING = "validating"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPING = "stopping"
    ABORTING = "aborting"
    FAULTED = "faulted"
    DONE = "done"


class Outcome(enum.StrEnum):
    COMPLETED = "completed"
    STOPPED = "stopped"
    ABORTED = "aborted"
    FAULTED = "faulted"


S = RunState
TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    S.IDLE: frozenset({S.VALIDATING}),
    S.VALIDATING: frozenset({S.RUNNING, S.IDLE, S.FAULTED}),
    S.RUNNING: frozenset({S.PAUSED, S.STOPPING, S.ABORTING, S.FAULTED, S.DONE}),
    S.PAUSED: frozenset({S.RUNNING, S.STOPPING, S.ABORTING, S.FAULTED}),
    S.STOPPING: frozenset({S.DONE, S.ABORTING, S.FAULTED}),
    S.ABORTING: frozenset({S.DONE, S.FAULTED}),
    S.FAULTED: frozenset({S.IDLE}),
    S.DONE: frozenset({S.IDLE}),
}


class IllegalTransitionError(StationError):
    pass


class StateMachine:
    """Thread-safe current state; listeners hear every transition (old, new)."""

    def __init__(self) -> None:
        self._state = RunState.IDLE
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self.listeners: list[Callable[[RunState, RunState], None]] = []

    @property
    def state(self) -> RunState:
        with self._lock:
            return self._state

    def to(self, new: RunState) -> None:
        with self._lock:
            old = self._state
            if new not in TRANSITIONS[old]:
                raise IllegalTransitionError(
                    f"run state {old} cannot go to {new}", detail={"from": old, "to": new}
                )
            self._state = new
            self._changed.notify_all()
        for listener in list(self.listeners):
            listener(old, new)

    def try_to(self, new: RunState) -> bool:
        """Transition if allowed from the current state; False (and no change) otherwise."""
        with self._lock:
            if new not in TRANSITIONS[self._state]:
                return False
        try:
            self.to(new)
        except IllegalTransitionError:
            return False
        return True

    def wait_for(self, states: set[RunState], timeout_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: self._state in states, timeout=timeout_s)

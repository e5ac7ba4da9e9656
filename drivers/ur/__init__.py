"""UR e-Series arm through the ur_rtde client, run in a supervised child process (drivers.ur.worker).

``URRobot`` is imported lazily so that starting the worker process (``python -m drivers.ur.worker``) loads
neither numpy nor scipy: it only needs the standard library and ur_rtde, and starts in a fraction of a second.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.ur.robot import URRobot

__all__ = ["URRobot"]


def __getattr__(name: str) -> Any:
    if name == "URRobot":
        from drivers.ur.robot import URRobot

        return URRobot
    raise AttributeError(f"module 'drivers.ur' has no attribute {name!r}")

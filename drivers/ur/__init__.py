"""UR e-Series arm through the ur_rtde client, run in a supervised child process (drivers.ur.worker)."""

from drivers.ur.robot import URRobot

__all__ = ["URRobot"]

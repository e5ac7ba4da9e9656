"""Opening a cell for a run: devices from the registry, calibration facts, and closing it all again.

What the CLI verbs share: the results folder, building the three devices (closing those already built when
a later one fails), the calibration and model facts stored with every run, and a close that turns the
laser off first and logs each failure on its own.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from station.config import CellConfig, LoadedConfig, build_device
from station.interfaces import IOBoard, Robot, StereoCamera

log = logging.getLogger(__name__)

DATA_ENV = "STATION_DATA"
DB_NAME = "results.sqlite"


def data_dir(explicit: str | None = None) -> Path:
    """Where runs are stored: --data, else $STATION_DATA, else ./station-data."""
    return Path(explicit or os.environ.get(DATA_ENV) or "station-data")


@dataclass
class Devices:
    robot: Robot
    board: IOBoard
    camera: StereoCamera

    def close(self) -> list[str]:
        """Board first (its close switches the laser off), then camera and robot; returns failures."""
        failures = []
        for name, dev in (("io_board", self.board), ("camera", self.camera), ("robot", self.robot)):
            try:
                dev.close()
            except Exception as exc:
                log.error("closing %s failed: %s", name, exc)
                failures.append(f"{name}: {exc}")
        return failures


def open_devices(config: CellConfig) -> Devices:
    built: list[Any] = []
    try:
        board = build_device("io_board", config.devices.io_board)
        built.append(board)
        camera = build_device("camera", config.devices.camera)
        built.append(camera)
        robot = build_device("robot", config.devices.robot)
        built.append(robot)
        apply_tool_offset(robot, config)
    except BaseException:
        for dev in reversed(built):
            try:
                dev.close()
            except Exception as exc:
                log.error("closing a device after a failed start: %s", exc)
        raise
    return Devices(robot, board, camera)


def apply_tool_offset(robot: Robot, config: CellConfig) -> None:
    """Push ``robot.tcp2flange`` to the controller: every pose the station reads and every move it sends
    is of that TCP, and a tool offset left on the pendant would shift all of them without an error."""
    robot.set_tcp(config.tcp2flange)
    log.info("robot TCP set to the config's tcp2flange %s", list(config.robot.tcp2flange))


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def calibration_facts(loaded: LoadedConfig, stereo: Any, hand_eye: Any) -> dict[str, Any]:
    """What the report shows about the calibration a run used (files, hashes, quality, provenance)."""
    cal = loaded.config.calibration
    s_path, h_path = loaded.resolve(cal.stereo), loaded.resolve(cal.hand_eye)
    return {
        "stereo": {
            "file": str(s_path),
            "sha256": file_sha256(s_path),
            "rms_px": stereo.rms_px,
            "baseline_mm": stereo.rig.baseline_mm,
            "provenance": stereo.provenance,
        },
        "hand_eye": {
            "file": str(h_path),
            "sha256": file_sha256(h_path),
            "method": hand_eye.method,
            "residuals": hand_eye.residuals,
            "provenance": hand_eye.provenance,
        },
    }


def model_facts(model_dir: Path | None) -> dict[str, Any]:
    if model_dir is None or not model_dir.is_dir():
        return {"dir": None if model_dir is None else str(model_dir)}
    return {
        "dir": str(model_dir),
        "sha256": {p.name: file_sha256(p)[:16] for p in sorted(model_dir.glob("*.onnx"))},
    }

"""One error taxonomy for the whole station.

Every error carries a code the recovery policy can decide on, the device it concerns, structured detail and
(through ``raise ... from``) the wrapped cause. Drivers wrap vendor exceptions at their boundary so nothing
from ur_rtde, pyserial or onnxruntime leaks upward.
"""

from __future__ import annotations

import enum
from typing import Any


class ErrorCode(enum.StrEnum):
    COMM = "COMM"  # timeouts, disconnects, garbled frames
    DEVICE = "DEVICE"  # protective/emergency stop, interlock, laser fault
    MEASURE = "MEASURE"  # no usable measurement from an image pair
    RECIPE = "RECIPE"  # invalid seam recipe
    CALIB = "CALIB"  # invalid or unacceptable calibration
    CONFIG = "CONFIG"  # invalid cell config
    INPUT = "INPUT"  # bad user input: image, recording, command-line argument
    SAFETY = "SAFETY"  # latched safety stop that needs an operator acknowledge


class StationError(Exception):
    """Base of every error the station raises on purpose."""

    code: ErrorCode = ErrorCode.INPUT

    def __init__(
        self,
        message: str,
        *,
        code: ErrorCode | None = None,
        device: str | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.device = device
        self.detail: dict[str, Any] = dict(detail or {})

    def __str__(self) -> str:
        where = f" [{self.device}]" if self.device else ""
        return f"{self.code.value}{where}: {self.message}"

    def to_dict(self) -> dict[str, Any]:
        cause = self.__cause__
        return {
            "code": self.code.value,
            "device": self.device,
            "message": self.message,
            "detail": self.detail,
            "cause": None if cause is None else f"{type(cause).__name__}: {cause}",
        }


class CommError(StationError):
    code = ErrorCode.COMM


class DeviceError(StationError):
    code = ErrorCode.DEVICE


class MeasureError(StationError):
    code = ErrorCode.MEASURE


class RecipeError(StationError):
    code = ErrorCode.RECIPE


class CalibrationError(StationError):
    code = ErrorCode.CALIB


class ConfigError(StationError):
    code = ErrorCode.CONFIG


class InputError(StationError):
    code = ErrorCode.INPUT


class SafetyStop(StationError):
    code = ErrorCode.SAFETY


class FileFieldError(StationError):
    """Bad content in a file: names the file, the field and what was expected."""

    def __init__(self, path: str, field: str, expected: str, *, code: ErrorCode = ErrorCode.INPUT) -> None:
        super().__init__(
            f"{path}: field '{field}': expected {expected}",
            code=code,
            detail={"file": path, "field": field, "expected": expected},
        )
        self.path = path
        self.field = field
        self.expected = expected

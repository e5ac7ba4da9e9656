"""The cell config (DESIGN.md 6) and the registry that builds devices from it.

The station never imports a driver: a config names a backend (``ur``, ``serial``, ``net``, ``replay``,
``opencv``, or any ``module:Class`` string), the registry imports it lazily and builds it as
``Class(**params)``, and checks it satisfies the device Protocol. The resolved set (backend, class, params)
is what a run logs and stores. Relative paths in the config resolve against the config file's folder.
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from station.errors import ConfigError, ErrorCode, StationError
from station.geometry import FloatArray, pose_to_matrix
from station.interfaces import IOBoard, Robot, StereoCamera
from station.recipe import field_name, nearest_line, yaml_line_map

log = logging.getLogger(__name__)

CONFIG_SCHEMA_VERSION = 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pose6 = Annotated[list[FiniteFloat], Field(min_length=6, max_length=6)]

DeviceKind = Literal["robot", "io_board", "camera"]

# Backend names -> lazily imported "module:Class" (contract 4 of the team brief).
BACKENDS: dict[str, dict[str, str]] = {
    "robot": {"ur": "drivers.ur:URRobot"},
    "io_board": {"serial": "drivers.io_board:SerialIOBoard"},
    "camera": {
        "net": "drivers.camera.net:NetStereoCamera",
        "replay": "drivers.camera.replay:ReplayStereoCamera",
        "opencv": "drivers.camera.opencv:OpenCVStereoCamera",
    },
}
PROTOCOLS: dict[str, type] = {"robot": Robot, "io_board": IOBoard, "camera": StereoCamera}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DeviceConfig(_Model):
    backend: str = Field(min_length=1, description="registry name or 'module:Class'")
    params: dict[str, Any] = Field(default_factory=dict)


class Devices(_Model):
    robot: DeviceConfig
    io_board: DeviceConfig
    camera: DeviceConfig


class RobotModel(_Model):
    model: Literal["ur5e", "ur10e"] = "ur5e"
    tcp2flange: Pose6 = Field(default=[0.0] * 6, description="TCP in the flange frame [mm, rotvec]")


class CalibrationFiles(_Model):
    stereo: str
    hand_eye: str


class Limits(_Model):
    workspace_min_mm: Vec3
    workspace_max_mm: Vec3
    max_speed_mm_s: PositiveFloat
    max_accel_mm_s2: PositiveFloat

    @model_validator(mode="after")
    def _box(self) -> Limits:
        if any(lo >= hi for lo, hi in zip(self.workspace_min_mm, self.workspace_max_mm, strict=True)):
            raise ValueError("workspace_min_mm must be below workspace_max_mm on every axis")
        return self


class View(_Model):
    """Where the seam sits in the left camera frame when a section is measured (from the rig design).

    ``point_cam_mm`` is the stand-off point on the laser plane; ``seam_direction_cam`` the direction the
    seam runs (the laser plane's normal); ``surface_normal_cam`` the part's surface normal, pointing from
    the part towards the camera.
    """

    point_cam_mm: Vec3
    seam_direction_cam: Vec3 = [0.0, 1.0, 0.0]
    surface_normal_cam: Vec3 = [0.0, 0.0, -1.0]


class MeasureConfig(_Model):
    queue_size: Annotated[int, Field(ge=1, le=64)] = 4
    model_dir: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    capture_overhead_s: Annotated[float, Field(ge=0)] = 0.03


class Outputs(_Model):
    """PLC output names set at the end of a run (part OK / not OK)."""

    part_ok: str = "part_ok"
    part_nok: str = "part_nok"
    busy: str | None = "busy"


class Simulator(_Model):
    """How ``station run --sim`` starts the simulated cell: a module run as a supervised child process."""

    module: str = "simulators.cell"
    args: list[str] = Field(default_factory=list)
    start_timeout_s: PositiveFloat = 60.0


class CellConfig(_Model):
    schema_version: Literal[1]
    name: str
    devices: Devices
    robot: RobotModel = Field(default_factory=RobotModel)
    calibration: CalibrationFiles
    limits: Limits
    view: View
    measure: MeasureConfig = Field(default_factory=MeasureConfig)
    outputs: Outputs = Field(default_factory=Outputs)
    simulator: Simulator | None = None

    @property
    def tcp2flange(self) -> FloatArray:
        return pose_to_matrix(self.robot.tcp2flange)


class LoadedConfig:
    """A validated cell config and the folder its relative paths resolve against."""

    def __init__(self, config: CellConfig, path: Path, raw: dict[str, Any]) -> None:
        self.config = config
        self.path = path
        self.folder = path.parent
        self.raw = raw

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else (self.folder / p)

    def with_device_params(self, overrides: dict[str, dict[str, Any]]) -> LoadedConfig:
        """A copy with device params replaced (e.g. the addresses a simulated cell reported)."""
        devices = self.config.devices.model_dump()
        for kind, params in overrides.items():
            if kind in devices:
                devices[kind]["params"] = {**devices[kind]["params"], **params}
        cfg = self.config.model_copy(update={"devices": Devices.model_validate(devices)})
        raw = dict(self.raw)
        raw["devices"] = devices
        return LoadedConfig(cfg, self.path, raw)

    def load_calibration(self) -> tuple[Any, Any]:
        """(StereoCalibration, HandEyeCalibration) from the files the config names."""
        from station.calibration.files import load_hand_eye, load_stereo

        return (
            load_stereo(self.resolve(self.config.calibration.stereo)),
            load_hand_eye(self.resolve(self.config.calibration.hand_eye)),
        )


def load_config(path: str | Path) -> LoadedConfig:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the cell config ({exc})", detail={"file": str(p)}) from exc
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}{line}: malformed YAML", detail={"file": str(p)}) from exc
    if node is None or not isinstance(doc, dict):
        raise ConfigError(f"{p}: expected a mapping of config fields", detail={"file": str(p)})
    lines: dict[tuple[Any, ...], int] = {}
    yaml_line_map(node, (), lines)
    try:
        cfg = CellConfig.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = tuple(err["loc"])
        line_no = nearest_line(lines, loc)
        where = f"{p}:{line_no}" if line_no else str(p)
        msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"]
        raise ConfigError(
            f"{where}: {field_name(loc)}: {msg}",
            detail={"file": str(p), "line": line_no, "field": field_name(loc), "errors": len(exc.errors())},
        ) from exc
    return LoadedConfig(cfg, p, doc)


# ------------------------------------------------------------------------------------------------ registry


def resolve_backend(kind: str, backend: str) -> str:
    """Backend name (or explicit 'module:Class') -> 'module:Class'."""
    if ":" in backend:
        return backend
    known = BACKENDS.get(kind, {})
    if backend not in known:
        raise ConfigError(
            f"devices.{kind}.backend: unknown backend {backend!r}; known: {sorted(known)} "
            "or an explicit 'module:Class'",
            detail={"field": f"devices.{kind}.backend"},
        )
    return known[backend]


def load_class(spec: str) -> type:
    module_name, _, class_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"backend {spec}: cannot import {module_name} ({exc})") from exc
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise ConfigError(f"backend {spec}: {module_name} has no class {class_name}")
    return cls


def build_device(kind: DeviceKind, device: DeviceConfig) -> Any:
    """Import the backend lazily, build ``Class(**params)`` and check it implements the Protocol."""
    spec = resolve_backend(kind, device.backend)
    cls = load_class(spec)
    try:
        obj = cls(**device.params)
    except StationError:
        raise
    except TypeError as exc:
        raise ConfigError(
            f"devices.{kind}.params: {spec} does not accept these params ({exc})",
            detail={"field": f"devices.{kind}.params"},
        ) from exc
    except Exception as exc:  # a backend constructor failing is a device problem, not a traceback
        raise StationError(
            f"{kind}: {spec} failed to start: {type(exc).__name__}: {exc}", code=ErrorCode.COMM, device=kind
        ) from exc
    protocol = PROTOCOLS[kind]
    if not isinstance(obj, protocol):
        raise ConfigError(f"devices.{kind}: {spec} does not implement {protocol.__name__}")
    return obj


def resolved_devices(config: CellConfig) -> dict[str, dict[str, Any]]:
    """What is logged and stored with every run: backend, class and params per device."""
    out = {}
    for kind in ("robot", "io_board", "camera"):
        dev: DeviceConfig = getattr(config.devices, kind)
        out[kind] = {
            "backend": dev.backend,
            "class": resolve_backend(kind, dev.backend),
            "params": dev.params,
        }
    return out


def workspace_contains(limits: Limits, points_base_mm: FloatArray) -> np.ndarray:
    lo = np.asarray(limits.workspace_min_mm)
    hi = np.asarray(limits.workspace_max_mm)
    pts = np.asarray(points_base_mm, dtype=float).reshape(-1, 3)
    return np.all((pts >= lo) & (pts <= hi), axis=1)

"""Reading and writing the stereo and hand-eye calibration files (DESIGN.md 6), validated.

Every millimetre the station reports passes through these files, so a bad one is refused with an error that
names the file, the field and what was expected, before anything moves.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from station.errors import ErrorCode, FileFieldError
from station.geometry import FloatArray, PinholeCamera, StereoRig, is_rotation
from station.plain import to_plain

ORTHONORMAL_TOL = 1e-6


def _fail(path: Path, field_name: str, expected: str) -> FileFieldError:
    return FileFieldError(str(path), field_name, expected, code=ErrorCode.CALIB)


def read_yaml_mapping(path: str | Path, *, code: ErrorCode = ErrorCode.CALIB) -> dict[str, Any]:
    """Load a YAML file whose top level must be a mapping; parse errors name the line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise FileFieldError(str(p), "<file>", "an existing file", code=code) from exc
    except OSError as exc:
        raise FileFieldError(str(p), "<file>", f"a readable file ({exc.strerror})", code=code) from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"<yaml line {mark.line + 1}>" if mark is not None else "<yaml>"
        raise FileFieldError(
            str(p), where, f"valid YAML ({getattr(exc, 'problem', exc)})", code=code
        ) from exc
    if not isinstance(doc, dict):
        raise FileFieldError(str(p), "<top level>", "a mapping of keys to values", code=code)
    return doc


def _get(doc: dict[str, Any], key: str, path: Path, prefix: str = "") -> Any:
    if key not in doc:
        raise _fail(path, prefix + key, "this key to be present")
    return doc[key]


def _array(value: Any, shape: tuple[int, ...], path: Path, field_name: str) -> FloatArray:
    shape_text = " x ".join(str(s) for s in shape)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _fail(path, field_name, f"a {shape_text} array of numbers") from exc
    if arr.shape != shape:
        raise _fail(path, field_name, f"a {shape_text} array of numbers, got shape {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise _fail(path, field_name, "finite numbers (no NaN or infinity)")
    return arr


def _number(value: Any, path: Path, field_name: str, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, field_name, "a number")
    v = float(value)
    if not np.isfinite(v):
        raise _fail(path, field_name, "a finite number")
    if minimum is not None and v < minimum:
        raise _fail(path, field_name, f"a number >= {minimum}")
    return v


def _rotation(value: Any, path: Path, field_name: str) -> FloatArray:
    r = _array(value, (3, 3), path, field_name)
    if not is_rotation(r, ORTHONORMAL_TOL):
        dev = float(np.max(np.abs(r.T @ r - np.eye(3))))
        raise _fail(
            path,
            field_name,
            f"an orthonormal rotation matrix with determinant +1 (|R^T R - I| max {dev:.3g}, "
            f"det {np.linalg.det(r):.6f})",
        )
    return r


def _camera_matrix(value: Any, path: Path, field_name: str) -> FloatArray:
    k = _array(value, (3, 3), path, field_name)
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
        raise _fail(
            path, field_name, "an upper-triangular camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
        )
    return k


def _provenance(doc: dict[str, Any]) -> dict[str, Any]:
    prov = doc.get("provenance") or {}
    return dict(prov) if isinstance(prov, dict) else {"note": str(prov)}


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _write_yaml(path: str | Path, doc: dict[str, Any]) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(yaml.safe_dump(to_plain(doc), sort_keys=False, default_flow_style=None), encoding="utf-8")
    tmp.replace(p)
    return p


# ------------------------------------------------------------------------------------------------- stereo


@dataclass(frozen=True)
class StereoCalibration:
    rig: StereoRig
    rms_px: float
    provenance: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def image_size_px(self) -> tuple[int, int]:
        return self.rig.left.image_size_px


def load_stereo(path: str | Path) -> StereoCalibration:
    p = Path(path)
    doc = read_yaml_mapping(p)
    size = _get(doc, "image_size", p)
    if (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        raise _fail(p, "image_size", "[width, height] as two positive integers")
    cams = []
    for side in ("left", "right"):
        cam_doc = _get(doc, side, p)
        if not isinstance(cam_doc, dict):
            raise _fail(p, side, "a mapping with K and dist")
        k = _camera_matrix(_get(cam_doc, "K", p, f"{side}."), p, f"{side}.K")
        d = _array(_get(cam_doc, "dist", p, f"{side}."), (5,), p, f"{side}.dist")
        cams.append(PinholeCamera(k, d, (size[0], size[1])))
    r = _rotation(_get(doc, "R", p), p, "R")
    t = _array(_get(doc, "T", p), (3,), p, "T")
    if np.linalg.norm(t) <= 0:
        raise _fail(p, "T", "a non-zero baseline translation (mm)")
    rms = _number(_get(doc, "rms_px", p), p, "rms_px", minimum=0.0)
    known = {"image_size", "left", "right", "R", "T", "rms_px", "provenance"}
    extra = {k: v for k, v in doc.items() if k not in known}
    return StereoCalibration(StereoRig(cams[0], cams[1], r, t), rms, _provenance(doc), extra)


def save_stereo(path: str | Path, calib: StereoCalibration) -> Path:
    rig = calib.rig
    prov = {"created": _now(), **calib.provenance}
    doc: dict[str, Any] = {
        "image_size": list(rig.left.image_size_px),
        "left": {"K": rig.left.K, "dist": rig.left.dist},
        "right": {"K": rig.right.K, "dist": rig.right.dist},
        "R": rig.R,
        "T": rig.T,
        "rms_px": float(calib.rms_px),
        **calib.extra,
        "provenance": prov,
    }
    return _write_yaml(path, doc)


# ----------------------------------------------------------------------------------------------- hand-eye


@dataclass(frozen=True)
class HandEyeCalibration:
    cam2tcp: FloatArray
    method: str
    residuals: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def load_hand_eye(path: str | Path) -> HandEyeCalibration:
    p = Path(path)
    doc = read_yaml_mapping(p)
    m = _array(_get(doc, "cam2tcp", p), (4, 4), p, "cam2tcp")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise _fail(p, "cam2tcp", "a rigid 4 x 4 transform whose last row is [0, 0, 0, 1]")
    _rotation(m[:3, :3], p, "cam2tcp[:3, :3]")
    method = _get(doc, "method", p)
    if not isinstance(method, str) or not method:
        raise _fail(p, "method", "the name of the solver as a non-empty string")
    residuals = doc.get("residuals") or {}
    if not isinstance(residuals, dict):
        raise _fail(p, "residuals", "a mapping of residual names to numbers")
    for key, value in residuals.items():
        if isinstance(value, int | float) and not isinstance(value, bool):
            _number(value, p, f"residuals.{key}")
    return HandEyeCalibration(m, method, dict(residuals), _provenance(doc))


def save_hand_eye(path: str | Path, calib: HandEyeCalibration) -> Path:
    doc = {
        "cam2tcp": calib.cam2tcp,
        "method": calib.method,
        "residuals": calib.residuals,
        "provenance": {"created": _now(), **calib.provenance},
    }
    return _write_yaml(path, doc)

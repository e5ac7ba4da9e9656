"""What the run engine needs from the measurement: one call per frame pair, one outcome.

The engine depends on this small seam, not on the pipeline's internals, so it can be tested with a plain
fake and so a replay can run the same measurement over recorded frames. ``PipelineMeasurer`` adapts the
real pipeline (``station.measure.pipeline``) to it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from station.geometry import FloatArray
from station.interfaces import FramePair


@dataclass(frozen=True)
class MeasureOutcome:
    """One stereo pair measured; points are in the left camera frame (mm)."""

    detected: bool
    keypoints_cam_mm: FloatArray | None = None
    profile_cam_mm: FloatArray | None = None
    width_mm: float | None = None
    height_mm: float | None = None
    area_mm2: float | None = None
    confidence: float = 0.0
    flags: tuple[str, ...] = ()
    keypoints_left_px: FloatArray | None = None
    keypoints_right_px: FloatArray | None = None
    bbox_left_px: tuple[float, float, float, float] | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        def arr(a: FloatArray | None) -> Any:
            return None if a is None else np.asarray(a, dtype=float).tolist()

        return {
            "detected": self.detected,
            "keypoints_cam_mm": arr(self.keypoints_cam_mm),
            "profile_cam_mm": arr(self.profile_cam_mm),
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
            "area_mm2": self.area_mm2,
            "confidence": self.confidence,
            "flags": list(self.flags),
            "keypoints_left_px": arr(self.keypoints_left_px),
            "keypoints_right_px": arr(self.keypoints_right_px),
            "bbox_left_px": None if self.bbox_left_px is None else list(self.bbox_left_px),
            "timing_ms": dict(self.timing_ms),
        }


Measurer = Callable[[FramePair], MeasureOutcome]


def _get(obj: Any, *names: str, default: Any = None) -> Any:
    for name in names:
        if isinstance(obj, dict) and name in obj:
            return obj[name]
        if hasattr(obj, name):
            return getattr(obj, name)
    return default


def _array_or_none(value: Any, cols: int) -> FloatArray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.size == 0:
        return None
    return arr.reshape(-1, cols)


def outcome_from_result(result: Any) -> MeasureOutcome:
    """Map a pipeline result (object or dict with the `station measure --json` field names) to an outcome."""
    kp = _array_or_none(_get(result, "keypoints_cam_mm"), 3)
    detected = bool(_get(result, "detected", default=kp is not None)) and kp is not None
    bbox = _get(result, "bbox_left_px")
    flags = _get(result, "flags", default=()) or ()
    timing = _get(result, "timing_ms", default={}) or {}

    def num(*names: str) -> float | None:
        v = _get(result, *names)
        return None if v is None or not np.isfinite(float(v)) else float(v)

    return MeasureOutcome(
        detected=detected,
        keypoints_cam_mm=kp if detected else None,
        profile_cam_mm=_array_or_none(_get(result, "profile_cam_mm", "profile_mm"), 3) if detected else None,
        width_mm=num("width_mm") if detected else None,
        height_mm=num("height_mm") if detected else None,
        area_mm2=num("area_mm2") if detected else None,
        confidence=float(_get(result, "confidence", default=0.0) or 0.0),
        flags=tuple(str(f) for f in flags),
        keypoints_left_px=_array_or_none(_get(result, "keypoints_left_px"), 2),
        keypoints_right_px=_array_or_none(_get(result, "keypoints_right_px"), 2),
        bbox_left_px=None if bbox is None else tuple(float(v) for v in bbox),  # type: ignore[arg-type]
        timing_ms={str(k): float(v) for k, v in dict(timing).items()},
    )


def build_measurer(loaded: Any, stereo: Any) -> tuple[Measurer, Path]:
    """The real pipeline for a cell: the MTCNN cascade from the config's model folder (default: the
    shipped models) and ``measure.params`` as pipeline settings (``method``, ``min_score``, ...)."""
    from station.errors import ConfigError
    from station.measure.mtcnn import default_model_dir, measurement_cascade
    from station.measure.pipeline import BeadMeasurer, PipelineSettings

    cfg = loaded.config.measure
    model_dir = loaded.resolve(cfg.model_dir) if cfg.model_dir else default_model_dir()
    params = dict(cfg.params)
    cascade_params = dict(params.pop("cascade", {}) or {})
    try:
        settings = PipelineSettings(**params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{loaded.path}: field 'measure.params': {exc}") from exc
    try:
        cascade = measurement_cascade(model_dir, **cascade_params)
    except TypeError as exc:  # an unknown key: name the field, not a traceback
        raise ConfigError(f"{loaded.path}: field 'measure.params.cascade': {exc}") from exc
    pipeline = BeadMeasurer(stereo, cascade, settings)

    def measure(pair: FramePair) -> MeasureOutcome:
        result = pipeline.measure(pair.left, pair.right)
        outcome = outcome_from_result(result)
        box = (getattr(result, "detections", None) or {}).get("left")
        if outcome.bbox_left_px is None and isinstance(box, dict) and box.get("box_px") is not None:
            x1, y1, x2, y2 = (float(v) for v in box["box_px"])
            outcome = replace(outcome, bbox_left_px=(x1, y1, x2, y2))
        return outcome

    return measure, Path(model_dir)

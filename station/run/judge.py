"""Verdicts: one section against its tolerance bands, defects along the seam, and the part.

A section fails on a missing bead where one is expected (a gap), on a band it leaves (width, height, area:
below is ``thin``, above ``excess``), on its centre leaving the path band (``offset``) and on a bead where
none is expected. Consecutive failing sections of one seam and one kind form one defect with its seam
position, so a report says "gap from 120 to 140 mm", as path-based bead tools do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.geometry import FloatArray, transform_points
from station.measure.bead import bead_centre_mm
from station.recipe import Band
from station.run.measure import MeasureOutcome
from station.run.plan import PlannedSection

OK, NOK, NOT_MEASURED = "OK", "NOK", "NOT_MEASURED"
# Pipeline flags meaning "a bead was seen but not measured reliably" (station.measure.pipeline).
UNCERTAIN_FLAGS = frozenset({"low_confidence", "measurement_failed"})
DEFECT_KINDS = ("gap", "thin", "excess", "offset", "unexpected_bead", "not_measured")


@dataclass(frozen=True)
class SectionResult:
    status: str  # measured | no_bead | not_measured
    verdict: str  # OK | NOK | NOT_MEASURED
    width_mm: float | None = None
    height_mm: float | None = None
    area_mm2: float | None = None
    offset_mm: float | None = None
    confidence: float | None = None
    failures: list[dict[str, Any]] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    centre_base_mm: FloatArray | None = None
    keypoints_base_mm: FloatArray | None = None
    profile_base_mm: FloatArray | None = None


def _band_failure(metric: str, value: float, band: Band) -> dict[str, Any] | None:
    if band.contains(value):
        return None
    low = band.min is not None and value < band.min
    kind = "offset" if metric == "offset_mm" else ("thin" if low else "excess")
    return {"metric": metric, "value": value, "min": band.min, "max": band.max, "kind": kind}


def judge_section(
    section: PlannedSection, outcome: MeasureOutcome | None, cam2base: FloatArray | None
) -> SectionResult:
    """``outcome`` None means no frames were captured; ``cam2base`` is the camera at the exposure."""
    spec = section.spec
    fail: dict[str, Any]
    if outcome is None:
        fail = {"metric": "capture", "kind": "not_measured", "reason": "no frame pair"}
        return SectionResult("not_measured", NOT_MEASURED, failures=[fail], flags=["no_frames"])
    flags = list(outcome.flags)
    confident = outcome.confidence >= spec.measure.min_confidence
    if not outcome.detected and UNCERTAIN_FLAGS & set(flags):
        # A bead was found but its measurement was refused (too little agreed) or failed: that is an
        # unknown, not a gap. It is revisited at the end of the run and never reported as a defect.
        fail = {
            "metric": "measure",
            "kind": "not_measured",
            "reason": ", ".join(sorted(UNCERTAIN_FLAGS & set(flags))),
        }
        return SectionResult(
            "not_measured", NOT_MEASURED, confidence=outcome.confidence, failures=[fail], flags=flags
        )
    if not outcome.detected or outcome.keypoints_cam_mm is None:
        if spec.bead_expected:
            fail = {"metric": "bead", "kind": "gap", "reason": "no bead where the recipe expects one"}
            return SectionResult("no_bead", NOK, confidence=outcome.confidence, failures=[fail], flags=flags)
        return SectionResult("no_bead", OK, confidence=outcome.confidence, flags=flags)
    if not confident:
        fail = {
            "metric": "confidence",
            "kind": "not_measured",
            "value": outcome.confidence,
            "min": spec.measure.min_confidence,
        }
        return SectionResult(
            "not_measured", NOT_MEASURED, confidence=outcome.confidence, failures=[fail], flags=flags
        )
    assert cam2base is not None
    kp_base = transform_points(cam2base, outcome.keypoints_cam_mm)
    centre = bead_centre_mm(kp_base)
    offset = float(np.dot(centre - section.point_base_mm, section.lateral_base))
    profile = None if outcome.profile_cam_mm is None else transform_points(cam2base, outcome.profile_cam_mm)
    common: dict[str, Any] = {
        "width_mm": outcome.width_mm,
        "height_mm": outcome.height_mm,
        "area_mm2": outcome.area_mm2,
        "offset_mm": offset,
        "confidence": outcome.confidence,
        "flags": flags,
        "centre_base_mm": centre,
        "keypoints_base_mm": kp_base,
        "profile_base_mm": profile,
    }
    if not spec.bead_expected:
        fail = {"metric": "bead", "kind": "unexpected_bead", "reason": "bead where the recipe expects none"}
        return SectionResult("measured", NOK, failures=[fail], **common)
    tol = spec.bead.tolerances
    failures = []
    checks: list[tuple[str, float | None, Band | None]] = [
        ("width_mm", outcome.width_mm, tol.width_mm),
        ("height_mm", outcome.height_mm, tol.height_mm),
        ("area_mm2", outcome.area_mm2, tol.area_mm2),
        ("offset_mm", offset, tol.offset_mm),
    ]
    for metric, value, band in checks:
        if band is None:
            continue
        if value is None:
            if metric in ("width_mm", "height_mm"):
                failures.append({"metric": metric, "kind": "not_measured", "reason": "no value"})
            continue
        f = _band_failure(metric, float(value), band)
        if f is not None:
            failures.append(f)
    if any(f["kind"] == "not_measured" for f in failures):
        return SectionResult("not_measured", NOT_MEASURED, failures=failures, **common)
    return SectionResult("measured", NOK if failures else OK, failures=failures, **common)


def find_defects(sections: list[dict[str, Any]], pitch_by_seam: dict[str, float]) -> list[dict[str, Any]]:
    """Group consecutive failing sections (store rows, in run order) by seam and kind into defects."""
    defects: list[dict[str, Any]] = []
    by_seam: dict[str, list[dict[str, Any]]] = {}
    for row in sections:
        by_seam.setdefault(row["seam_id"], []).append(row)
    for seam_id, rows in by_seam.items():
        rows = sorted(rows, key=lambda r: r["s_mm"])
        pitch = pitch_by_seam.get(seam_id, 0.0)
        for kind in DEFECT_KINDS:
            current: list[dict[str, Any]] = []
            for item in [*rows, None]:
                if item is not None and any(f.get("kind") == kind for f in item["failures"]):
                    current.append(item)
                    continue
                if current:
                    defects.append(_defect(seam_id, kind, current, pitch))
                    current = []
    defects.sort(key=lambda d: (d["seam_id"], d["s_start_mm"], d["kind"]))
    return defects


def _defect(seam_id: str, kind: str, rows: list[dict[str, Any]], pitch_mm: float) -> dict[str, Any]:
    worst: dict[str, Any] = {}
    for row in rows:
        for f in row["failures"]:
            if f.get("kind") != kind or "value" not in f:
                continue
            metric = f["metric"]
            ref = f["min"] if f.get("min") is not None and f["value"] < f["min"] else f.get("max")
            excess = abs(f["value"] - ref) if ref is not None else 0.0
            if metric not in worst or excess > worst[metric]["beyond_band"]:
                worst[metric] = {"value": f["value"], "section": row["section_id"], "beyond_band": excess}
    s0, s1 = rows[0]["s_mm"], rows[-1]["s_mm"]
    return {
        "seam_id": seam_id,
        "kind": kind,
        "s_start_mm": s0,
        "s_end_mm": s1,
        "sections": [r["section_id"] for r in rows],
        "detail": {
            "extent_mm": [max(0.0, s0 - pitch_mm / 2), s1 + pitch_mm / 2],
            "length_mm": (s1 - s0) + pitch_mm,
            "worst": worst,
        },
    }


def part_verdict(sections: list[dict[str, Any]], planned_count: int) -> tuple[str, str]:
    """OK only when every planned section was judged OK; the reason says why not."""
    nok = sum(1 for r in sections if r["verdict"] == NOK)
    unmeasured = sum(1 for r in sections if r["verdict"] in (NOT_MEASURED, None))
    missing = planned_count - len(sections)
    if nok:
        return NOK, f"{nok} section(s) out of tolerance"
    if unmeasured or missing > 0:
        return NOK, f"{unmeasured + max(missing, 0)} section(s) not measured"
    return OK, f"all {planned_count} sections within tolerance"

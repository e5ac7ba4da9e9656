"""Replaying a recording: the recorded frames through the replay camera, measured and judged again.

The recording carries everything a measurement depends on (recipe text, config, copies of the calibration
files, the robot pose at each exposure), so a replay needs no cell. It compares every section with what the
run measured; on the same software and models they agree to rounding: a refactor that reorders floating-point
arithmetic may move a value by 1e-12 mm, a real change moves it by far more than ``REPRODUCED_TOL``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from station.calibration.files import load_hand_eye, load_stereo
from station.config import CellConfig, DeviceConfig, LoadedConfig, build_device
from station.errors import InputError
from station.recipe import parse_recipe_document
from station.run.judge import judge_section
from station.run.measure import Measurer
from station.run.plan import plan_run
from station.run.recording import load_recording

COMPARED = ("width_mm", "height_mm", "area_mm2", "offset_mm")
REPRODUCED_TOL = 1e-6  # mm (mm^2 for the area): a thousandth of a micrometre, rounding only


@dataclass
class ReplayResult:
    sections: list[dict[str, Any]]
    max_abs_diff: float
    verdicts_match: bool
    models_changed: list[str]  # model files whose hash differs from the recording's (explains a mismatch)

    @property
    def reproduced(self) -> bool:
        return self.verdicts_match and self.max_abs_diff <= REPRODUCED_TOL


def replay(folder: str | Path, measurer: Measurer | None = None, timeout_s: float = 5.0) -> ReplayResult:
    """Measure every recorded capture again; ``measurer`` defaults to the config's pipeline."""
    rec = load_recording(folder)
    cfg_doc = rec.manifest.get("config", {})
    raw = cfg_doc.get("config")
    if not isinstance(raw, dict):
        raise InputError(f"{rec.folder}/manifest.yaml: field 'config.config': expected the cell config")
    config = CellConfig.model_validate(raw)
    loaded = LoadedConfig(config, Path(cfg_doc.get("file") or rec.folder / "manifest.yaml"), raw)
    stereo = load_stereo(rec.calibration_path("stereo"))
    hand_eye = load_hand_eye(rec.calibration_path("hand_eye"))
    parsed = parse_recipe_document(rec.manifest["recipe"]["text"], f"{rec.folder}/manifest.yaml#recipe")
    plan = plan_run(parsed.recipe, config, hand_eye.cam2tcp)
    by_id = {p.spec.section_id: p for p in plan.sections}
    models_changed: list[str] = []
    if measurer is None:
        from station.run.measure import build_measurer
        from station.run.session import model_facts

        measurer, model_dir = build_measurer(loaded, stereo)
        then = ((rec.manifest.get("versions") or {}).get("models") or {}).get("sha256") or {}
        now = model_facts(model_dir).get("sha256") or {}
        models_changed = sorted(k for k in set(then) | set(now) if then.get(k) != now.get(k))
    camera = build_device("camera", DeviceConfig(backend="replay", params={"recording_dir": str(rec.folder)}))
    recorded = {(m["seq"], m.get("trigger_id")): m for m in rec.measurements}
    rows: list[dict[str, Any]] = []
    max_diff = 0.0
    verdicts_match = True
    try:
        for event in rec.events:
            section = by_id.get(event["section_id"])
            if section is None:
                raise InputError(
                    f"{rec.folder}/events.jsonl: section {event['section_id']} is not in the recipe"
                )
            pair = camera.wait_pair(int(event["trigger_id"]), timeout_s)
            outcome = measurer(pair)
            tcp2base = np.asarray(event["tcp2base"], dtype=float)
            result = judge_section(section, outcome, tcp2base @ hand_eye.cam2tcp)
            before = recorded.get((event["seq"], event["trigger_id"])) or recorded.get(
                (event["seq"], None), {}
            )
            row: dict[str, Any] = {
                "section_id": event["section_id"],
                "verdict": result.verdict,
                "recorded_verdict": before.get("verdict"),
            }
            for key in COMPARED:
                now, then = getattr(result, key), before.get(key)
                row[key], row[f"recorded_{key}"] = now, then
                if (now is None) != (then is None):
                    max_diff = float("inf")
                elif now is not None and then is not None:
                    max_diff = max(max_diff, abs(float(now) - float(then)))
            verdicts_match &= row["verdict"] == row["recorded_verdict"]
            rows.append(row)
    finally:
        camera.close()
    return ReplayResult(rows, max_diff, verdicts_match, models_changed)

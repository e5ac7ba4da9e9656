"""Recording a run (DESIGN.md 6) so that a replay reproduces its measurements.

A recording folder holds ``manifest.yaml`` (recipe text and hash, resolved config, calibration, versions,
start time), ``calibration/`` (copies of the stereo and hand-eye files used), ``events.jsonl`` (one line
per capture: section, trigger id, timestamps, ``tcp2base`` at the exposure, laser power, exposure, frame
file names), ``frames/`` (lossless PNG) and ``measurements.jsonl`` (what the run measured from each pair,
for the replay to compare against).
"""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from station.errors import InputError
from station.interfaces import FramePair, TriggerEvent
from station.results.store import dumps, now_iso

MANIFEST = "manifest.yaml"
EVENTS = "events.jsonl"
MEASUREMENTS = "measurements.jsonl"
FRAMES = "frames"
CALIBRATION = "calibration"


class Recorder:
    """Writes one recording folder; called from the measurement worker, off the motion path."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if (self.folder / MANIFEST).exists():
            raise InputError(f"{self.folder}: already holds a recording; choose an empty folder")
        (self.folder / FRAMES).mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._written: set[int] = set()

    def write_manifest(
        self,
        *,
        recipe_text: str,
        recipe_sha256: str,
        recipe_source: str,
        config: dict[str, Any],
        calibration_files: dict[str, Path],
        versions: dict[str, Any],
        run_id: int,
    ) -> None:
        cal_dir = self.folder / CALIBRATION
        cal_dir.mkdir(exist_ok=True)
        copied = {}
        for name, src in calibration_files.items():
            dst = cal_dir / f"{name}.yaml"
            shutil.copyfile(src, dst)
            copied[name] = f"{CALIBRATION}/{dst.name}"
        manifest = {
            "format": "glue-station-recording",
            "format_version": 1,
            "started_at": now_iso(),
            "run_id": run_id,
            "recipe": {"source": recipe_source, "sha256": recipe_sha256, "text": recipe_text},
            "config": json.loads(dumps(config)),
            "calibration": copied,
            "versions": versions,
        }
        (self.folder / MANIFEST).write_text(yaml.safe_dump(manifest, sort_keys=False), encoding="utf-8")

    def write_capture(
        self,
        *,
        seq: int,
        section_id: str,
        event: TriggerEvent,
        pair: FramePair,
        tcp2base: np.ndarray,
        measurement: dict[str, Any],
    ) -> None:
        stem = f"{seq:06d}" if seq not in self._written else f"{seq:06d}-t{event.trigger_id}"
        self._written.add(seq)
        left, right = f"{FRAMES}/{stem}_left.png", f"{FRAMES}/{stem}_right.png"
        for rel, img in ((left, pair.left), (right, pair.right)):
            if not cv2.imwrite(str(self.folder / rel), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise InputError(f"{self.folder / rel}: could not write the frame")
        line = {
            "seq": seq,
            "section_id": section_id,
            "trigger_id": pair.trigger_id,
            "t_board_us": event.t_board_us,
            "t_host_s": event.t_host_s,
            "t_exposure_s": pair.t_exposure_s,
            "exposure_us": pair.exposure_us,
            "laser_power_pct": event.laser_power_pct,
            "pulse_width_us": event.pulse_width_us,
            "tcp2base": np.asarray(tcp2base, dtype=float).tolist(),
            "left": left,
            "right": right,
        }
        with self._lock:
            with (self.folder / EVENTS).open("a", encoding="utf-8") as fh:
                fh.write(dumps(line) + "\n")
            with (self.folder / MEASUREMENTS).open("a", encoding="utf-8") as fh:
                fh.write(
                    dumps(
                        {"seq": seq, "section_id": section_id, "trigger_id": pair.trigger_id, **measurement}
                    )
                    + "\n"
                )


@dataclass(frozen=True)
class Recording:
    folder: Path
    manifest: dict[str, Any]
    events: list[dict[str, Any]]
    measurements: list[dict[str, Any]]

    def calibration_path(self, name: str) -> Path:
        rel = self.manifest.get("calibration", {}).get(name)
        if not rel:
            raise InputError(f"{self.folder / MANIFEST}: field 'calibration.{name}': expected a file name")
        return self.folder / rel


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}:{n}: expected one JSON object per line ({exc.msg})") from exc
    return out


def load_recording(folder: str | Path) -> Recording:
    p = Path(folder)
    manifest_path = p / MANIFEST
    if not manifest_path.exists():
        raise InputError(f"{p}: not a recording (no {MANIFEST})", detail={"file": str(manifest_path)})
    try:
        manifest = yaml.safe_load(manifest_path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise InputError(f"{manifest_path}: malformed YAML") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != "glue-station-recording":
        raise InputError(f"{manifest_path}: field 'format': expected 'glue-station-recording'")
    return Recording(p, manifest, _jsonl(p / EVENTS), _jsonl(p / MEASUREMENTS))

"""Per-section data out, for SPC/MES and 3D viewers: CSV, JSON and PLY (docs/file-formats.md).

CSV and JSON carry one record per section (seam, position along the seam, status, verdict, width, height,
area, path offset, confidence, bead centre in the base frame, failed checks). PLY holds the measured bead
points in the base frame as vertices coloured by verdict, each section's profile as a polyline (edges), and
the nominal seam path as a second polyline.
"""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from station.results.store import dumps

CSV_COLUMNS = (
    "run_id",
    "section_id",
    "seam_id",
    "index",
    "s_mm",
    "bead_expected",
    "status",
    "verdict",
    "width_mm",
    "height_mm",
    "area_mm2",
    "offset_mm",
    "confidence",
    "centre_x_mm",
    "centre_y_mm",
    "centre_z_mm",
    "failures",
    "flags",
)

VERDICT_RGB = {
    "OK": (40, 170, 60),
    "NOK": (220, 40, 40),
    "NOT_MEASURED": (230, 160, 20),
    None: (128, 128, 128),
}


def section_record(run_id: int, row: dict[str, Any]) -> dict[str, Any]:
    centre = row["data"].get("centre_base_mm") or [None, None, None]
    return {
        "run_id": run_id,
        "section_id": row["section_id"],
        "seam_id": row["seam_id"],
        "index": row["idx"],
        "s_mm": row["s_mm"],
        "bead_expected": row["bead_expected"],
        "status": row["status"],
        "verdict": row["verdict"],
        "width_mm": row["width_mm"],
        "height_mm": row["height_mm"],
        "area_mm2": row["area_mm2"],
        "offset_mm": row["offset_mm"],
        "confidence": row["confidence"],
        "centre_x_mm": centre[0],
        "centre_y_mm": centre[1],
        "centre_z_mm": centre[2],
        "failures": ";".join(
            sorted({f.get("kind", "?") + ":" + f.get("metric", "?") for f in row["failures"]})
        ),
        "flags": ";".join(row["flags"]),
    }


def write_csv(path: Path, run_id: int, sections: list[dict[str, Any]]) -> Path:
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in sections:
            rec = section_record(run_id, row)
            writer.writerow({k: ("" if v is None else v) for k, v in rec.items()})
    return path


def write_json(
    path: Path, run: dict[str, Any], sections: list[dict[str, Any]], defects: list[dict[str, Any]]
) -> Path:
    doc = {
        "run": {k: v for k, v in run.items() if k != "recipe_text"},
        "sections": [
            {**section_record(run["id"], r), "detail": r["data"], "failure_list": r["failures"]}
            for r in sections
        ],
        "defects": defects,
    }
    path.write_text(json.dumps(json.loads(dumps(doc)), indent=1), encoding="utf-8")
    return path


def write_ply(path: Path, sections: list[dict[str, Any]]) -> Path:
    """ASCII PLY: bead points and section polylines in the base frame (mm), plus the nominal path."""
    vertices: list[tuple[float, float, float, int, int, int]] = []
    edges: list[tuple[int, int]] = []
    nominal: list[int] = []
    for row in sections:
        data = row["data"]
        rgb = VERDICT_RGB.get(row["verdict"], VERDICT_RGB[None])
        profile = data.get("profile_base_mm")
        kp = data.get("keypoints_base_mm")
        line = profile if profile else None
        if line is None and kp:
            k = np.asarray(kp)
            line = [k[3], k[1], k[0], k[2], k[4]]  # D, B, A, C, E: the stripe left to right
        if line is not None:
            start = len(vertices)
            for p in line:
                vertices.append((float(p[0]), float(p[1]), float(p[2]), *rgb))
            edges.extend((start + i, start + i + 1) for i in range(len(line) - 1))
        if data.get("nominal_base_mm") is not None:
            p = data["nominal_base_mm"]
            nominal.append(len(vertices))
            vertices.append((float(p[0]), float(p[1]), float(p[2]), 60, 90, 220))
    edges.extend(itertools.pairwise(nominal))
    with path.open("w", encoding="ascii") as fh:
        fh.write("ply\nformat ascii 1.0\ncomment glue-station bead points, base frame, mm\n")
        fh.write(f"element vertex {len(vertices)}\n")
        fh.write("property float x\nproperty float y\nproperty float z\n")
        fh.write("property uchar red\nproperty uchar green\nproperty uchar blue\n")
        fh.write(f"element edge {len(edges)}\nproperty int vertex1\nproperty int vertex2\nend_header\n")
        for x, y, z, r, g, b in vertices:
            fh.write(f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b}\n")
        for a, b in edges:
            fh.write(f"{a} {b}\n")
    return path

"""Speed benches: each times real work on real parts (tiny counts here; the figures come from the CLI)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from station.bench import speed


def test_summary_orders_and_converts_to_ms() -> None:
    doc = speed.summary_ms([0.003, 0.001, 0.002])
    assert doc == {"n": 3, "median_ms": 2.0, "p95_ms": 3.0, "min_ms": 1.0, "max_ms": 3.0}
    assert speed.summary_ms([]) == {"n": 0}


def test_render_and_cascade_benches_time_real_work() -> None:
    render = speed.bench_render(1, 31)
    assert render["pairs"] == 1 and render["cpu"]["median_ms"] > 1.0
    cascade = speed.bench_cascade(1, 32)
    assert cascade["images"] == 2 and cascade["image_size_px"] == [1280, 1024]
    assert set(cascade["stages_wall"]) == {"pnet", "rnet", "onet", "keypoints"}
    assert cascade["wall"]["median_ms"] >= cascade["stages_wall"]["onet"]["median_ms"]
    assert cascade["machine"]["reference_ms"] > 0.0  # the host's speed beside the figures
    assert cascade["settings"]["wide_levels"] and cascade["settings"]["fallback_min_size_px"]
    assert cascade["settings"]["skip_plain_stripe"] is True
    assert cascade["settings"]["stripe_keypoints"] is True  # the shipped default
    assert cascade["stages_cpu"]["keypoints"]["median_ms"] > 0.0
    networks = speed.bench_cascade(1, 32, stripe_keypoints=False)
    assert networks["settings"]["stripe_keypoints"] is False


@pytest.mark.slow
def test_io_benches_go_through_the_real_driver_and_the_virtual_camera() -> None:
    serial = speed.bench_serial(30)
    for transport in ("pty", "socket"):
        row = serial["round_trip"][transport]
        assert row["n"] == 30 and 0.0 < row["median_ms"] < 200.0
    trigger = speed.bench_trigger_to_pair(1, 7)
    assert trigger["trigger_to_pair"]["n"] == 1
    # the pair cannot arrive before it has been rendered
    assert trigger["trigger_to_pair"]["median_ms"] > 0.5 * trigger["render_only"]["min_ms"]


def test_run_bench_reports_the_ratio_of_inspection_to_pure_motion(tmp_path: Path) -> None:
    calls: list[list[str]] = []

    def runner(cmd: list[str], **_: Any) -> subprocess.CompletedProcess[str]:
        calls.append(cmd)
        dry = "--dry-run" in cmd
        doc = {
            "verdict": None if dry else "NOK",
            "outcome": "done",
            "sections": [] if dry else [{"section_id": "s1"}, {"section_id": "s2"}],
            "timing": {"total_s": 8.0 if dry else 10.0, "motion_s": 7.0},
        }
        return subprocess.CompletedProcess(cmd, 1 if not dry else 0, json.dumps(doc), "")

    doc = speed.bench_run(Path("r.yaml"), Path("c.yaml"), tmp_path, runner=runner)
    assert doc["ratio"] == 1.25 and doc["sections"] == 2 and doc["verdict"] == "NOK"
    assert all("--sim" in c and "--json" in c for c in calls) and sum("--dry-run" in c for c in calls) == 1

    def failing(cmd: list[str], **_: Any) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess(cmd, 3, "", "a fault stopped the run")

    with pytest.raises(RuntimeError, match="exited 3"):
        speed.bench_run(Path("r.yaml"), Path("c.yaml"), tmp_path, runner=failing)

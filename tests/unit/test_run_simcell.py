"""The --sim supervisor: a cell that never reports ready is a clear COMM error, and its process is gone."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import load_config
from station.errors import CommError
from station.run.simcell import SimCellProcess
from tests.unit.test_run_engine import CONFIG


def test_a_simulator_that_exits_without_ready_is_reported_with_its_log(tmp_path: Path) -> None:
    (tmp_path / "cell.yaml").write_text(CONFIG + "simulator: {module: json.tool, start_timeout_s: 20}\n")
    sim = SimCellProcess(load_config(tmp_path / "cell.yaml"), tmp_path / "sim.log")
    with pytest.raises(CommError) as info:
        sim.start()
    assert "did not report ready" in str(info.value) and "exited with code" in str(info.value)
    assert str(tmp_path / "sim.log") in str(info.value)
    assert sim.proc is not None and sim.proc.poll() is not None
    assert (tmp_path / "sim.log").read_text().strip()  # the child's stderr went to the log


def test_a_config_without_a_simulator_section_cannot_run_sim(tmp_path: Path) -> None:
    from station.errors import ConfigError

    (tmp_path / "cell.yaml").write_text(CONFIG)
    with pytest.raises(ConfigError, match="simulator"):
        SimCellProcess(load_config(tmp_path / "cell.yaml"))

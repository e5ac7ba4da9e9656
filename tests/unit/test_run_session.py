"""Opening a cell pushes the config's TCP to the robot, so a pendant tool offset cannot shift the poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from station.config import load_config
from station.geometry import pose_to_matrix
from station.run.session import open_devices
from tests.unit.test_run_engine import CONFIG, FakeRobot

TCP = [0.0, 0.0, 150.0, 0.0, 0.0, 0.3]


def test_open_devices_sets_the_config_tcp_on_the_robot(tmp_path: Path) -> None:
    (tmp_path / "cell.yaml").write_text(CONFIG + f"robot: {{model: ur5e, tcp2flange: {TCP}}}\n")
    devices = open_devices(load_config(tmp_path / "cell.yaml").config)
    try:
        assert isinstance(devices.robot, FakeRobot)
        np.testing.assert_allclose(devices.robot.tcp2flange, pose_to_matrix(TCP), atol=1e-12)
    finally:
        devices.close()


def test_a_robot_refusing_the_tcp_closes_what_was_opened(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "cell.yaml").write_text(CONFIG)
    opened: list[FakeRobot] = []
    init = FakeRobot.__init__

    def remember(self: FakeRobot) -> None:
        init(self)
        opened.append(self)

    def refuse(self: FakeRobot, tcp2flange: object) -> None:
        raise RuntimeError("setTcp failed")

    monkeypatch.setattr(FakeRobot, "__init__", remember)
    monkeypatch.setattr(FakeRobot, "set_tcp", refuse)
    with pytest.raises(RuntimeError, match="setTcp"):
        open_devices(load_config(tmp_path / "cell.yaml").config)
    assert len(opened) == 1 and opened[0].closed

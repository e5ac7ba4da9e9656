"""Cell config: validation errors with file, line and field; the registry builds devices lazily by name."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import (
    BACKENDS,
    DeviceConfig,
    build_device,
    load_config,
    resolve_backend,
    resolved_devices,
)
from station.errors import ConfigError
from tests.unit.test_run_engine import CONFIG, FakeRobot

REPO = Path(__file__).resolve().parents[2]


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cell.yaml"
    p.write_text(text)
    return p


def test_a_valid_config_resolves_relative_paths_against_its_folder(tmp_path: Path) -> None:
    loaded = load_config(_write(tmp_path, CONFIG))
    assert loaded.resolve(loaded.config.calibration.stereo) == tmp_path / "stereo.yaml"
    assert loaded.config.measure.queue_size == 2
    devices = resolved_devices(loaded.config)
    assert devices["robot"]["class"] == "tests.unit.test_run_engine:FakeRobot"


def test_unknown_field_names_file_line_and_field(tmp_path: Path) -> None:
    path = _write(tmp_path, CONFIG.replace("measure: {queue_size: 2}", "measure: {queue_size: 2, queue: 3}"))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.detail["field"] == "measure.queue"
    assert info.value.detail["line"] == 18
    assert str(path) in str(info.value)


def test_an_inverted_workspace_box_is_refused(tmp_path: Path) -> None:
    text = CONFIG.replace("workspace_max_mm: [1000, 1000, 1200]", "workspace_max_mm: [1000, -2000, 1200]")
    with pytest.raises(ConfigError, match="workspace_min_mm must be below"):
        load_config(_write(tmp_path, text))


def test_registry_maps_names_to_lazy_module_class_strings() -> None:
    assert resolve_backend("robot", "ur") == "drivers.ur:URRobot"
    assert resolve_backend("camera", "replay") == "drivers.camera.replay:ReplayStereoCamera"
    assert set(BACKENDS) == {"robot", "io_board", "camera"}
    with pytest.raises(ConfigError, match="unknown backend"):
        resolve_backend("camera", "firewire")


def test_build_device_checks_params_and_the_protocol() -> None:
    robot = build_device("robot", DeviceConfig(backend="tests.unit.test_run_engine:FakeRobot"))
    assert isinstance(robot, FakeRobot)
    with pytest.raises(ConfigError, match="does not accept these params"):
        build_device(
            "robot", DeviceConfig(backend="tests.unit.test_run_engine:FakeRobot", params={"hots": "x"})
        )
    with pytest.raises(ConfigError, match="does not implement IOBoard"):
        build_device("io_board", DeviceConfig(backend="tests.unit.test_run_engine:FakeRobot"))
    with pytest.raises(ConfigError, match="cannot import"):
        build_device("camera", DeviceConfig(backend="nowhere.module:Camera"))


def test_the_shipped_cell_configs_load() -> None:
    paths = sorted((REPO / "configs").glob("*/cell.yaml"))
    for path in paths:
        loaded = load_config(path)
        assert loaded.resolve(loaded.config.calibration.stereo).name.endswith(".yaml")


def test_an_unknown_cascade_setting_in_measure_params_is_a_config_error_naming_the_field(
    tmp_path: Path,
) -> None:
    import yaml

    from station.bench.synthetic import synthetic_rig
    from station.calibration.files import StereoCalibration
    from station.run.measure import build_measurer

    repo = Path(__file__).resolve().parents[2]
    doc = yaml.safe_load((repo / "configs/sim-cell/cell.yaml").read_text())
    doc["measure"]["params"] = {"method": "ours", "cascade": {"keypoint_passes": [], "bogus": 1}}
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"cell\.yaml: field 'measure\.params\.cascade'.*bogus"):
        build_measurer(load_config(path), stereo=None)
    doc["measure"]["params"] = {"method": "ours", "cascade": {"keypoint_passes": [0.5]}}
    path.write_text(yaml.safe_dump(doc))
    measure, _ = build_measurer(load_config(path), stereo=StereoCalibration(synthetic_rig()[0], 0.0))
    assert callable(measure)

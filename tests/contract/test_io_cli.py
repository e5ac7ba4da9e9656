"""``station io`` against the firmware emulator: the commissioning commands a technician types."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from station.cli import main
from tests.contract.io_fixtures import running_emulator, wait_until


def test_status_reports_the_board_as_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with running_emulator("socket", tmp_path) as emulator:
        assert main(["io", "--port", emulator.url, "--json", "status"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["laser_on"] is False
    assert doc["interlock_closed"] is True
    assert doc["faults"] == []
    assert {"inputs", "outputs", "temperature_c", "laser_power_pct"} <= doc.keys()


def test_trigger_fires_one_pulse(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with running_emulator("socket", tmp_path) as emulator:
        before = emulator.trigger_count
        assert main(["io", "--port", emulator.url, "--json", "trigger", "--pulse-us", "50"]) == 0
        assert emulator.trigger_count == before + 1
        assert not emulator.laser_on
    doc = json.loads(capsys.readouterr().out)
    assert doc["trigger_id"] >= 1 and doc["pulse_width_us"] == 50


def test_laser_on_stays_on_only_until_the_board_watchdog_trips(tmp_path: Path) -> None:
    with running_emulator("socket", tmp_path, watchdog_ms=300) as emulator:
        assert main(["io", "--port", emulator.url, "laser", "on", "--power", "40"]) == 0
        assert emulator.laser_on
        assert wait_until(lambda: not emulator.laser_on, timeout_s=5.0)


def test_laser_off_switches_it_off(tmp_path: Path) -> None:
    with running_emulator("socket", tmp_path) as emulator:
        assert main(["io", "--port", emulator.url, "laser", "on"]) == 0
        assert main(["io", "--port", emulator.url, "laser", "off"]) == 0
        assert not emulator.laser_on


def test_no_board_given_is_a_one_line_input_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["io", "status"]) == 2
    assert "--port" in capsys.readouterr().err

"""The real SerialIOBoard against the firmware emulator, over socket:// and a pty."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.io_board import SerialIOBoard
from simulators.io_board import IOBoardEmulator
from station.errors import CommError, ConfigError
from station.interfaces import IOBoard
from tests.contract.io_fixtures import TRANSPORTS, connected_board, running_emulator, wait_until


@pytest.fixture(params=TRANSPORTS)
def emulator(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[IOBoardEmulator]:
    with running_emulator(request.param, tmp_path, drift_ppm=50.0) as emu:
        yield emu


@pytest.fixture
def board(emulator: IOBoardEmulator) -> Iterator[SerialIOBoard]:
    with connected_board(emulator) as b:
        yield b


def test_implements_the_protocol_and_identifies(board: SerialIOBoard) -> None:
    assert isinstance(board, IOBoard)
    assert board.protocol_version == 1
    assert board.identity is not None and board.identity.serial == "SIM-0001"


def test_laser_on_off_and_status(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.set_laser(True, 62.5)
    st = board.status()
    assert st.laser_on and st.laser_power_pct == pytest.approx(62.5) and st.interlock_closed
    assert emulator.laser_on
    board.set_laser(False)
    assert not board.status().laser_on and not emulator.laser_on


def test_trigger_ids_wire_and_host_time(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    seen: list[tuple[int, int]] = []
    unsubscribe = emulator.subscribe_triggers(lambda tid, t_us: seen.append((tid, t_us)))
    board.set_laser(True, 80.0)
    events = []
    for _ in range(3):
        events.append(board.trigger(pulse_width_us=150, strobe_us=0))
        time.sleep(0.001)  # beyond the pulse: the board would answer BUSY otherwise
    unsubscribe()
    assert [e.trigger_id for e in events] == [1, 2, 3]
    assert seen == [(e.trigger_id, e.t_board_us) for e in events]
    assert all(e.laser_power_pct == pytest.approx(80.0) and e.pulse_width_us == 150 for e in events)
    errors_s = [e.t_host_s - emulator.board_to_host_s(e.t_board_us) for e in events]
    assert max(abs(x) for x in errors_s) < 5e-3  # accuracy of the clock mapping, not a speed


def test_outputs_and_inputs(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.set_outputs({"part_ok": True, "part_nok": False})
    board.set_outputs({"busy": True})
    assert board.status().outputs == {"part_ok": True, "part_nok": False, "busy": True}
    emulator.set_input("part_present", True)
    assert board.read_inputs() == {"part_present": True, "start": False}
    assert wait_until(lambda: any(e.kind == "inputs" for e in board.events()), timeout_s=1.0)


def test_close_switches_the_laser_off(emulator: IOBoardEmulator) -> None:
    board = SerialIOBoard(emulator.url, heartbeat_ms=50)
    try:
        board.set_laser(True, 100.0)
        assert emulator.laser_on
    finally:
        board.close()
    assert not emulator.laser_on
    with pytest.raises(CommError):
        board.status()


def test_detach_leaves_the_laser_to_the_watchdog(emulator: IOBoardEmulator) -> None:
    # A 1 s watchdog: "still on right after detach" must not depend on the test process being scheduled
    # within the watchdog period on a loaded CI machine.
    board = SerialIOBoard(emulator.url, heartbeat_ms=50, watchdog_ms=1000)
    board.set_laser(True, 100.0)
    board.detach()  # what `station io laser on` does before the process exits
    assert emulator.laser_on
    assert wait_until(lambda: not emulator.laser_on, timeout_s=5.0)
    assert emulator.watchdog_trips and "watchdog" in emulator.faults


def test_the_laser_state_is_read_in_one_step_with_the_watchdog_trip(emulator: IOBoardEmulator) -> None:
    """A reader must never see the laser off by the watchdog before the trip is latched and recorded (the
    test above failed that way once in about ten runs). A trip is held open half-way here; the reader
    waits for it and then sees all of it."""
    import threading
    import time

    board = SerialIOBoard(emulator.url, heartbeat_ms=50, watchdog_ms=1000)
    board.set_laser(True, 100.0)
    board.detach()
    lock = emulator._lock  # the board's own lock, as its watchdog thread holds it while tripping
    halfway = threading.Event()

    def slow_trip() -> None:
        with lock:
            emulator.firmware._laser_off()  # the laser is off ...
            halfway.set()
            time.sleep(0.2)
            emulator._trip(time.monotonic())  # ... and only now latched and recorded

    tripper = threading.Thread(target=slow_trip)
    tripper.start()
    assert halfway.wait(2.0)
    seen_on = emulator.laser_on
    trips = len(emulator.watchdog_trips)
    tripper.join(2.0)
    assert not seen_on and trips >= 1 and "watchdog" in emulator.faults


def test_heartbeats_keep_the_watchdog_quiet(emulator: IOBoardEmulator) -> None:
    with connected_board(emulator, heartbeat_ms=30, watchdog_ms=400) as board:
        board.set_laser(True, 50.0)
        frames_before = emulator.frames_in
        assert wait_until(lambda: emulator.frames_in >= frames_before + 10, timeout_s=3.0)
        assert emulator.laser_on and not emulator.watchdog_trips
        assert board.clock.sample_count > 8


def test_round_trip_figures(board: SerialIOBoard) -> None:
    """Measures the serial round trip (figure for the README); asserts only that it was measured."""
    rts = [board.ping() for _ in range(50)]
    median_ms = statistics.median(rts) * 1e3
    print(f"\nround trip {board.url}: median {median_ms:.3f} ms, max {max(rts) * 1e3:.3f} ms")
    assert median_ms > 0.0


def test_inconsistent_parameters_are_config_errors(emulator: IOBoardEmulator) -> None:
    with pytest.raises(ConfigError, match="heartbeat_ms"):
        SerialIOBoard(emulator.url, heartbeat_ms=300, watchdog_ms=500)
    with pytest.raises(ConfigError, match="max_attempts"):
        SerialIOBoard(emulator.url, max_attempts=0)


def test_unreachable_port_is_a_comm_error(tmp_path: Path) -> None:
    with pytest.raises(CommError, match="cannot open"):
        SerialIOBoard(str(tmp_path / "no-such-tty"))
    with pytest.raises(CommError):
        SerialIOBoard("socket://127.0.0.1:1", timeout_s=0.1)


@pytest.mark.parametrize("listen", ["socket://127.0.0.1:0", "pty"])
def test_emulator_as_a_process(listen: str) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "simulators.io_board", "--listen", listen, "--watchdog-ms", "300"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        assert (
            url.startswith("socket://127.0.0.1:") if listen.startswith("socket") else url.startswith("/dev/")
        )
        board = SerialIOBoard(url, heartbeat_ms=0, watchdog_ms=300)
        try:
            board.set_laser(True, 40.0)
            assert board.status().laser_on
            # no heartbeats (and no other command: any command feeds the watchdog) for twice the period
            time.sleep(0.8)
            status = board.status()
            assert "watchdog" in status.faults and not status.laser_on
            assert any(e.kind == "watchdog" for e in board.events())
        finally:
            board.close()
    finally:
        proc.terminate()
        proc.wait(timeout=5)


@pytest.mark.hardware
def test_real_board_identifies_and_keeps_the_laser_off() -> None:
    """On the cell: ``STATION_IO_URL=/dev/ttyACM0 pytest -m hardware`` runs this against the real board."""
    import os

    board = SerialIOBoard(os.environ["STATION_IO_URL"])
    try:
        assert board.identity is not None and board.protocol_version == 1
        board.set_laser(False)
        assert not board.status().laser_on
        median_s = statistics.median(board.ping() for _ in range(20))
        print(f"\nreal board round trip: {median_s * 1e3:.3f} ms")
    finally:
        board.close()

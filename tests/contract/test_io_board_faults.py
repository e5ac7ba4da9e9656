"""Fault injection: the real driver against the emulator when bytes, replies, the cable or the laser fail."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.io_board import SerialIOBoard
from drivers.io_board.codec import Msg
from simulators.io_board import IOBoardEmulator
from station.errors import CommError, DeviceError, ErrorCode
from tests.contract.io_fixtures import TRANSPORTS, connected_board, running_emulator, wait_until


@pytest.fixture(params=TRANSPORTS)
def emulator(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[IOBoardEmulator]:
    with running_emulator(request.param, tmp_path) as emu:
        yield emu


@pytest.fixture
def board(emulator: IOBoardEmulator) -> Iterator[SerialIOBoard]:
    # no heartbeat thread (exchanges stay countable) and no watchdog (a slow CI machine must not trip it)
    with connected_board(emulator, heartbeat_ms=0, watchdog_ms=0, timeout_s=0.1) as b:
        yield b


def test_garbled_reply_is_retried_for_idempotent_commands(
    board: SerialIOBoard, emulator: IOBoardEmulator
) -> None:
    bad_before = board.link.bad_frames
    emulator.garble_replies(2, msg_type=Msg.GET_STATUS)
    assert board.status().interlock_closed  # third attempt succeeds
    assert board.link.bad_frames == bad_before + 2


def test_retries_are_bounded_by_max_attempts(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    emulator.drop_replies(3, msg_type=Msg.GET_STATUS)
    with pytest.raises(CommError) as info:
        board.status()
    assert info.value.code is ErrorCode.COMM and info.value.detail["attempts"] == 3
    assert board.status().interlock_closed  # the link itself is fine


def test_noise_on_the_line_does_not_break_the_next_exchange(
    board: SerialIOBoard, emulator: IOBoardEmulator
) -> None:
    emulator.inject_noise(b"\xde\xad\xbe\xef" * 20 + b"\x00" + b"boot log: ok\r\n")
    assert board.status().interlock_closed
    assert board.link.bad_frames >= 1


def test_late_reply_is_discarded_as_stale(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    emulator.delay_replies(0.15, count=1, msg_type=Msg.GET_STATUS)
    assert board.status().interlock_closed  # attempt 2 answers; attempt 1's reply arrives later
    assert wait_until(lambda: board.link.stale_replies >= 1, timeout_s=1.0)
    assert board.status().laser_on is False


def test_lost_fire_reply_is_recovered_without_a_second_pulse(
    board: SerialIOBoard, emulator: IOBoardEmulator
) -> None:
    first = board.trigger(100, 0)
    time.sleep(0.001)
    emulator.drop_replies(1, msg_type=Msg.FIRE)
    recovered = board.trigger(100, 0)
    assert recovered.trigger_id == first.trigger_id + 1
    assert emulator.trigger_count == 2  # never re-fired


def test_lost_fire_request_fails_without_firing(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.trigger(100, 0)
    emulator.lose_requests(1, msg_type=Msg.FIRE)
    with pytest.raises(CommError, match="fired no pulse"):
        board.trigger(100, 0)
    assert emulator.trigger_count == 1
    time.sleep(0.001)
    assert board.trigger(100, 0).trigger_id == 2


def test_interlock_open_during_capture(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.set_laser(True, 90.0)
    emulator.set_interlock(False)
    assert not emulator.laser_on
    assert wait_until(
        lambda: any(e.kind == "interlock" and e.value == 0 for e in board.events()), timeout_s=1.0
    )
    with pytest.raises(DeviceError, match="interlock"):
        board.trigger(100, 500)  # strobed trigger would emit
    with pytest.raises(DeviceError, match="interlock"):
        board.set_laser(True, 90.0)
    status = board.status()
    assert not status.interlock_closed and "interlock" in status.faults and not status.laser_on
    emulator.set_interlock(True)
    with pytest.raises(DeviceError, match="latched") as info:
        board.set_laser(True, 90.0)
    assert info.value.detail["faults"] == ["interlock"]
    assert board.clear_faults() == frozenset()  # the operator's acknowledge
    board.set_laser(True, 90.0)
    assert emulator.laser_on


def test_watchdog_turns_laser_off_and_driver_reports_latched_fault(emulator: IOBoardEmulator) -> None:
    with connected_board(emulator, heartbeat_ms=0, watchdog_ms=100) as board:
        board.set_laser(True, 100.0)
        assert wait_until(lambda: bool(emulator.watchdog_trips), timeout_s=2.0)  # only the emulator is polled
        trip = emulator.watchdog_trips[-1]
        print(f"\nwatchdog {trip.watchdog_ms} ms: laser off {trip.late_s * 1e3:.2f} ms after the period")
        assert not emulator.laser_on
        assert trip.t_trip_s - trip.t_last_feed_s >= 0.1
        assert wait_until(lambda: any(e.kind == "watchdog" for e in board.events()), timeout_s=1.0)
        with pytest.raises(DeviceError, match="watchdog"):
            board.set_laser(True, 100.0)
        assert "watchdog" in board.status().faults


def test_forced_watchdog_trip(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.set_laser(True, 30.0)
    emulator.trip_watchdog()
    assert not emulator.laser_on
    assert "watchdog" in board.status().faults


def test_unplug_and_replug(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.trigger(100, 0)
    emulator.disconnect()
    with pytest.raises(CommError):
        board.status()
    emulator.reconnect()
    assert board.status().interlock_closed  # reconnects, renegotiates, re-arms
    time.sleep(0.001)
    assert board.trigger(100, 0).trigger_id == 2
    assert board.link.disconnects >= 1


def test_replug_after_board_reboot_resyncs(board: SerialIOBoard, emulator: IOBoardEmulator) -> None:
    board.set_laser(True, 50.0)
    board.trigger(100, 0)
    emulator.disconnect(reboot=True)
    emulator.reconnect()
    assert wait_until(lambda: _status_ok(board), timeout_s=2.0)
    assert not board.status().laser_on  # a rebooted board starts dark
    event = board.trigger(100, 0)
    assert event.trigger_id == 1  # counter restarted: the driver re-armed the fresh board
    assert abs(event.t_host_s - emulator.board_to_host_s(event.t_board_us)) < 5e-3


def test_heartbeat_thread_survives_an_outage(emulator: IOBoardEmulator) -> None:
    with connected_board(emulator, heartbeat_ms=20, watchdog_ms=100) as board:
        emulator.disconnect()
        assert wait_until(lambda: board.heartbeat_error is not None, timeout_s=2.0)
        emulator.reconnect()
        assert wait_until(lambda: board.heartbeat_error is None and board.link.connected, timeout_s=3.0)


def _status_ok(board: SerialIOBoard) -> bool:
    try:
        board.status()
    except CommError:
        return False
    return True


def test_busy_board_is_waited_out_and_error_replies_are_not_repeated(
    board: SerialIOBoard, emulator: IOBoardEmulator
) -> None:
    first = board.trigger(20_000, 0)  # a 20 ms pulse: the next FIRE arrives while it runs
    second = board.trigger(20_000, 0)
    assert second.trigger_id == first.trigger_id + 1
    assert second.t_board_us - first.t_board_us >= 20_000
    emulator.set_interlock(False)
    frames_before = emulator.frames_in
    with pytest.raises(DeviceError) as info:
        board.set_laser(True, 50.0)
    assert info.value.detail["error"] == "INTERLOCK_OPEN"
    assert emulator.frames_in == frames_before + 1  # refused once, not repeated max_attempts times

"""Helpers shared by the IO board and camera contract tests: emulators started and stopped in finally."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from drivers.io_board import SerialIOBoard
from simulators.io_board import IOBoardEmulator

TRANSPORTS = ("socket", "pty")


def listen_url(transport: str, tmp_path: Path) -> str:
    return "socket://127.0.0.1:0" if transport == "socket" else f"pty:{tmp_path / 'ioboard'}"


@contextmanager
def running_emulator(transport: str, tmp_path: Path, **kwargs: object) -> Iterator[IOBoardEmulator]:
    emulator = IOBoardEmulator(listen_url(transport, tmp_path), **kwargs)  # type: ignore[arg-type]
    emulator.start()
    try:
        yield emulator
    finally:
        emulator.stop()


@contextmanager
def connected_board(emulator: IOBoardEmulator, **kwargs: object) -> Iterator[SerialIOBoard]:
    params: dict[str, object] = {"timeout_s": 0.2, "max_attempts": 3, "heartbeat_ms": 50, "watchdog_ms": 500}
    params.update(kwargs)
    board = SerialIOBoard(emulator.url, **params)  # type: ignore[arg-type]
    try:
        yield board
    finally:
        board.close()


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()

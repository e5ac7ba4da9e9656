"""Firmware emulator of the laser/IO board, written from docs/io-board-protocol.md (not from the driver)."""

from simulators.io_board.server import IOBoardEmulator, WatchdogTrip

__all__ = ["IOBoardEmulator", "WatchdogTrip"]

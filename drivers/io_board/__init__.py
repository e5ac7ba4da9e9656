"""Serial laser/IO board: protocol codec (docs/io-board-protocol.md), pyserial transport, driver."""

from drivers.io_board.board import SerialIOBoard

__all__ = ["SerialIOBoard"]

"""``python -m simulators.io_board --listen URL [--watchdog-ms N]``: serve the emulated board until killed.

Prints the URL a driver opens (the pty device path, or ``socket://127.0.0.1:PORT``) as the first line of
stdout, so a parent process can read it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from simulators.io_board.server import IOBoardEmulator


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.io_board", description=__doc__)
    parser.add_argument(
        "--listen",
        default="pty",
        help="socket://HOST:PORT (port 0 = free port), pty, or pty:/path/of/symlink (default: pty)",
    )
    parser.add_argument("--watchdog-ms", type=int, default=500, help="watchdog period after power-up")
    parser.add_argument("--serial", default="SIM-0001", help="serial number the board reports")
    parser.add_argument("--drift-ppm", type=float, default=0.0, help="board crystal error against the host")
    args = parser.parse_args(argv)
    try:
        emulator = IOBoardEmulator(
            args.listen, watchdog_ms=args.watchdog_ms, serial_number=args.serial, drift_ppm=args.drift_ppm
        )
        url = emulator.start()
    except (ValueError, OSError) as exc:
        print(f"io board emulator: {exc}", file=sys.stderr)
        return 2
    print(url, flush=True)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            pass
    finally:
        emulator.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

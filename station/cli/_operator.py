"""Operator commands during ``station run``: typed lines on the terminal, signals from a PLC or a script.

Ctrl-C stops and aborts; pausing needs its own way in. On a terminal the operator types ``p`` (pause
after the current section, the arm standing still with the laser off), ``r`` (resume), ``s`` (stop) or
``a`` (abort) and Enter. A cell controller without a terminal sends SIGUSR1 to pause and SIGUSR2 to resume.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Any, Protocol, TextIO

HINT = "type p + Enter to pause, r to resume, s to stop, a to abort (SIGUSR1 pauses, SIGUSR2 resumes)"


class Controllable(Protocol):
    def request_pause(self) -> None: ...

    def request_resume(self) -> None: ...

    def request_stop(self) -> None: ...

    def request_abort(self) -> None: ...


COMMANDS: dict[str, str] = {
    "p": "pause",
    "pause": "pause",
    "r": "resume",
    "resume": "resume",
    "s": "stop",
    "stop": "stop",
    "a": "abort",
    "abort": "abort",
}


def dispatch(line: str, engine: Controllable, out: TextIO) -> str | None:
    """Apply one typed line; returns the command applied, None for a blank or unknown line."""
    word = line.strip().lower()
    if not word:
        return None
    command = COMMANDS.get(word)
    if command is None:
        print(f"unknown command {word!r}: {HINT}", file=out)
        return None
    getattr(engine, f"request_{command}")()
    print(
        {
            "pause": "pausing after this section (r + Enter resumes)",
            "resume": "resuming",
            "stop": "stopping after this section",
            "abort": "aborting",
        }[command],
        file=out,
    )
    return command


def start_reader(stream: TextIO, engine: Controllable, out: TextIO) -> threading.Thread:
    """Read commands until end of input on a daemon thread (it must not keep the process alive)."""

    def loop() -> None:
        for line in stream:
            dispatch(line, engine, out)

    thread = threading.Thread(target=loop, name="operator-keys", daemon=True)
    thread.start()
    return thread


def install_signals(engine: Controllable) -> Callable[[], None]:
    """SIGUSR1 pauses, SIGUSR2 resumes (POSIX; main thread only); returns what restores the old handlers."""
    wanted: dict[str, Callable[[], None]] = {
        "SIGUSR1": engine.request_pause,
        "SIGUSR2": engine.request_resume,
    }
    previous: dict[int, Any] = {}
    for name, action in wanted.items():
        number = getattr(signal, name, None)
        if number is None:
            continue

        def handler(signum: int, frame: Any, action: Callable[[], None] = action) -> None:
            action()

        previous[number] = signal.signal(number, handler)

    def restore() -> None:
        for number, handler in previous.items():
            signal.signal(number, handler)

    return restore

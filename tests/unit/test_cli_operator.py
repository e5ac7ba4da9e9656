"""Operator commands during a run: typed lines and SIGUSR1/SIGUSR2 reach the engine's pause/resume/stop."""

from __future__ import annotations

import io
import os
import signal
import time

from station.cli._operator import dispatch, install_signals, start_reader


class Engine:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def request_pause(self) -> None:
        self.calls.append("pause")

    def request_resume(self) -> None:
        self.calls.append("resume")

    def request_stop(self) -> None:
        self.calls.append("stop")

    def request_abort(self) -> None:
        self.calls.append("abort")


def test_typed_lines_map_to_engine_requests_and_unknown_words_are_explained() -> None:
    engine, out = Engine(), io.StringIO()
    assert [dispatch(x, engine, out) for x in ["p\n", "  R ", "", "jump", "stop", "a"]] == [
        "pause", "resume", None, None, "stop", "abort",
    ]  # fmt: skip
    assert engine.calls == ["pause", "resume", "stop", "abort"]
    assert "unknown command 'jump'" in out.getvalue() and "p + Enter" in out.getvalue()


def test_the_reader_thread_applies_lines_until_end_of_input() -> None:
    engine, out = Engine(), io.StringIO()
    start_reader(io.StringIO("p\nr\n"), engine, out).join(5.0)
    assert engine.calls == ["pause", "resume"]


def test_sigusr1_pauses_sigusr2_resumes_and_the_old_handlers_come_back() -> None:
    engine = Engine()
    before = signal.getsignal(signal.SIGUSR1)
    restore = install_signals(engine)
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
        os.kill(os.getpid(), signal.SIGUSR2)
        deadline = time.monotonic() + 5.0
        while len(engine.calls) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        restore()
    assert engine.calls == ["pause", "resume"]
    assert signal.getsignal(signal.SIGUSR1) == before

"""``station run --sim``: the simulated cell as a supervised child process.

The station starts the module the config names (``simulator.module``, by default ``simulators.cell``) with
``python -m``, reads one JSON line from its stdout announcing where its devices listen, and overrides the
device params with those addresses. Nothing else in the station knows the cell is simulated: the same
drivers talk to it over loopback. The child's stdin is a pipe from the station; when the station dies (even
``kill -9``) the pipe closes and the cell exits. ``stop`` terminates it by pid, with a deadline, then kills.
"""

from __future__ import annotations

import json
import logging
import os
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from station.config import LoadedConfig
from station.errors import CommError, ConfigError

log = logging.getLogger(__name__)


class SimCellProcess:
    def __init__(self, loaded: LoadedConfig, log_path: Path | None = None) -> None:
        sim = loaded.config.simulator
        if sim is None:
            raise ConfigError(f"{loaded.path}: field 'simulator': expected a section to use --sim")
        self.loaded = loaded
        self.module = sim.module
        self.args = list(sim.args)
        self.start_timeout_s = sim.start_timeout_s
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready: dict[str, Any] = {}

    def start(self) -> dict[str, dict[str, Any]]:
        """Start the cell and return device param overrides ({kind: {param: value}})."""
        cmd = [sys.executable, "-m", self.module, "--config", str(self.loaded.path), *self.args]
        stderr: Any = subprocess.DEVNULL
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            stderr = self.log_path.open("ab")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        log.info("starting the simulated cell: %s", " ".join(cmd))
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, env=env
        )
        if stderr is not subprocess.DEVNULL:
            stderr.close()
        try:
            self.ready = self._read_ready()
        except BaseException:
            self.stop()
            raise
        devices = self.ready.get("devices")
        if not isinstance(devices, dict):
            self.stop()
            raise CommError("the simulated cell announced no devices", device="sim-cell")
        return {str(k): dict(v) for k, v in devices.items()}

    def _read_ready(self) -> dict[str, Any]:
        assert self.proc is not None and self.proc.stdout is not None
        deadline = time.monotonic() + self.start_timeout_s
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        buf = b""
        try:
            while time.monotonic() < deadline:
                if not sel.select(timeout=max(0.0, min(0.2, deadline - time.monotonic()))):
                    if self.proc.poll() is not None:
                        break
                    continue
                chunk = os.read(self.proc.stdout.fileno(), 65536)
                if not chunk:
                    break
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    try:
                        doc = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    if isinstance(doc, dict) and doc.get("event") == "ready":
                        return doc
        finally:
            sel.close()
        try:  # its stdout closed: give it a moment to exit, so the error can say how
            code: int | None = self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            code = None
        hint = f" (see {self.log_path})" if self.log_path else ""
        raise CommError(
            f"the simulated cell did not report ready within {self.start_timeout_s:.0f} s"
            + (f"; it exited with code {code}" if code is not None else "")
            + hint,
            device="sim-cell",
        )

    def stop(self, timeout_s: float = 10.0) -> int | None:
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                if proc.stdin is not None:
                    proc.stdin.close()  # the cell's orderly shutdown signal
                proc.wait(timeout=timeout_s / 2)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=timeout_s / 2)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=timeout_s)
        if proc.stdout is not None:
            proc.stdout.close()
        return proc.returncode

    def __enter__(self) -> SimCellProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

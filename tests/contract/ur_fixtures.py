"""Fixtures for the UR contract tests: a simulated controller per test on its own 127.0.6.x address.

The ur_rtde client cannot change ports, so every simulator gets a loopback address of its own. The real
client only ever runs in a child process (the driver's worker, or a plain script started here), so a client
crash fails one test, never the test run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from drivers.ur import URRobot
from simulators.ur_controller import SimConfig, URControllerSim, free_loopback_host

PROJECT_ROOT = Path(__file__).resolve().parents[2]
TEST_FREQUENCY_HZ = 125.0  # client streams at 125 Hz in tests: the CI machine has 2 shared cores


@contextmanager
def running_sim(**config: Any) -> Iterator[URControllerSim]:
    """A started simulator on a free 127.0.6.x address (retries when a parallel worker took it)."""
    last: OSError | None = None
    for _ in range(8):
        host = free_loopback_host()
        sim = URControllerSim(SimConfig(host=host, **config))
        try:
            sim.start()
        except OSError as exc:
            last = exc
            continue
        try:
            yield sim
        finally:
            sim.stop()
        return
    raise RuntimeError(f"no free loopback address for the UR simulator: {last}")


@pytest.fixture
def ur_sim() -> Iterator[URControllerSim]:
    with running_sim(control_port=0) as sim:
        yield sim


@contextmanager
def connected_robot(sim: URControllerSim, **kwargs: Any) -> Iterator[URRobot]:
    params: dict[str, Any] = {"frequency_hz": TEST_FREQUENCY_HZ, "timeout_s": 3.0, "connect_timeout_s": 15.0}
    params.update(kwargs)
    robot = URRobot(sim.config.host, sim.config.model, **params)
    try:
        yield robot
    finally:
        robot.close()


@pytest.fixture
def robot(ur_sim: URControllerSim) -> Iterator[URRobot]:
    with connected_robot(ur_sim) as r:
        yield r


def run_client_script(
    code: str, host: str, timeout_s: float = 60.0, *args: str
) -> tuple[int, list[dict[str, Any]]]:
    """Run a plain ur_rtde script in a child process; returns its exit code and its JSON lines."""
    proc = subprocess.run(
        [sys.executable, "-c", code, host, *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=str(PROJECT_ROOT),
    )
    docs = []
    for line in proc.stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            docs.append(json.loads(line))
    if proc.returncode != 0:
        print(proc.stdout, proc.stderr, file=sys.stderr)
    return proc.returncode, docs

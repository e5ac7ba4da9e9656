"""``python -m simulators.ur_controller.bench``: the simulator's CPU cost and stream timing, as JSON.

Starts the simulator as its own process and one plain ur_rtde client process (a receive and a control
interface at 500 Hz), then measures the simulator's CPU share from /proc while idle and while an async moveL
runs (analytic IK every cycle), and the receive stream's distinct states per second and gaps.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from simulators.ur_controller.controller import free_loopback_host

_CLIENT = r"""
import json, sys, time, os
import rtde_control, rtde_receive
host, seconds = sys.argv[1], float(sys.argv[2])
r = rtde_receive.RTDEReceiveInterface(host, 500.0)
c = rtde_control.RTDEControlInterface(host, 500.0)
def phase(name):
    print(json.dumps({"phase": name, "t": time.monotonic()}), flush=True)
    stamps, last = [], None
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        t = r.getTimestamp()
        if t != last:
            stamps.append(t); last = t
        time.sleep(0.0002)
    print(json.dumps({"phase_end": name, "t": time.monotonic(), "stamps": stamps}), flush=True)
phase("idle")
p = r.getActualTCPPose(); p[0] += 0.1 * (seconds + 1.0)
c.moveL(p, 0.1, 1.0, True)
phase("moveL")
c.stopL(2.0)
os._exit(0)
"""


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _gaps_ms(stamps: list[float]) -> dict[str, float]:
    gaps = sorted((b - a) * 1000.0 for a, b in itertools.pairwise(stamps))
    if not gaps:
        return {}
    return {
        "median_ms": gaps[len(gaps) // 2],
        "p99_ms": gaps[min(len(gaps) - 1, int(len(gaps) * 0.99))],
        "max_ms": gaps[-1],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.ur_controller.bench")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each measured phase")
    args = parser.parse_args(argv)
    root = Path(__file__).resolve().parents[2]
    host = free_loopback_host()
    sim = subprocess.Popen(
        [sys.executable, "-m", "simulators.ur_controller", "--host", host],
        stdout=subprocess.PIPE,
        text=True,
        cwd=str(root),
    )
    report: dict[str, object] = {"host": host, "cpu_count": os.cpu_count(), "load_avg": os.getloadavg()}
    try:
        assert sim.stdout is not None
        if "ready" not in sim.stdout.readline():
            print("simulator did not start", file=sys.stderr)
            return 3
        client = subprocess.Popen(
            [sys.executable, "-c", _CLIENT, host, str(args.seconds)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=str(root),
        )
        assert client.stdout is not None
        marks: dict[str, tuple[float, float]] = {}
        for line in client.stdout:
            doc = json.loads(line)
            if "phase" in doc:
                marks[doc["phase"]] = (time.monotonic(), _cpu_s(sim.pid))
            elif "phase_end" in doc:
                t0, c0 = marks[doc["phase_end"]]
                elapsed = time.monotonic() - t0
                stamps = doc["stamps"]
                report[doc["phase_end"]] = {
                    "sim_cpu_pct_of_one_core": round(100.0 * (_cpu_s(sim.pid) - c0) / elapsed, 1),
                    "states_per_s": round(len(stamps) / elapsed, 1),
                    **{k: round(v, 2) for k, v in _gaps_ms(stamps).items()},
                }
        client.wait(timeout=30.0)
    finally:
        sim.terminate()
        try:
            sim.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(timeout=5.0)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

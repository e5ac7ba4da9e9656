"""``python -m simulators.ur_controller --host 127.0.0.X``: one simulated controller until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from simulators.ur_controller.controller import SimConfig, URControllerSim


def _version(text: str) -> tuple[int, int, int, int]:
    parts = [int(p) for p in text.split(".")]
    if not 1 <= len(parts) <= 4:
        raise argparse.ArgumentTypeError(f"version must look like 5.15.0, got {text!r}")
    parts += [0] * (4 - len(parts))
    return (parts[0], parts[1], parts[2], parts[3])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.ur_controller", description=__doc__)
    parser.add_argument("--host", default="127.0.0.1", help="loopback address to listen on")
    parser.add_argument("--model", default="ur5e", choices=["ur5e", "ur10e"])
    parser.add_argument("--version", type=_version, default=(5, 15, 0, 0), help="reported PolyScope version")
    parser.add_argument("--control-port", type=int, default=None, help="JSON-lines fault-injection port")
    parser.add_argument("--rtde-port", type=int, default=30004)
    parser.add_argument("--dashboard-port", type=int, default=29999)
    parser.add_argument("--script-port", type=int, default=30003)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    config = SimConfig(
        host=args.host,
        model=args.model,
        version=args.version,
        rtde_port=args.rtde_port,
        dashboard_port=args.dashboard_port,
        script_port=args.script_port,
        control_port=args.control_port,
    )
    done = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        done.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    sim = URControllerSim(config)
    try:
        sim.start()
    except OSError as exc:
        print(f"ur_controller: cannot listen on {args.host}: {exc}", file=sys.stderr)
        return 3
    ports = f"rtde={sim.port('rtde')} dashboard={sim.port('dashboard')} script={sim.port('script')}"
    if args.control_port is not None:
        ports += f" control={sim.port('control')}"
    v = ".".join(str(p) for p in args.version)
    print(f"ur_controller {args.model} {v} on {args.host} ({ports}) ready", flush=True)
    while not done.wait(0.5):
        pass
    sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``station io``: commissioning the laser/IO board by hand (status, laser, one trigger).

Used when a cell is set up or a fault is chased: it talks to the board through the same driver the run
uses. ``laser on`` detaches without switching the laser off, so the laser stays on only until the
board's own heartbeat watchdog trips (the board guarantees the laser cannot be left on).
"""

from __future__ import annotations

import argparse
from typing import Any

from station.cli._output import emit_json


def _open_board(args: argparse.Namespace) -> Any:
    from station.config import DeviceConfig, build_device, load_config
    from station.errors import InputError

    if args.port:
        return build_device("io_board", DeviceConfig(backend="serial", params={"url": args.port}))
    if args.config:
        return build_device("io_board", load_config(args.config).config.devices.io_board)
    raise InputError("give --port URL (a serial port, a pty path or socket://HOST:PORT) or --config CELL")


def _status_doc(board: Any) -> dict[str, Any]:
    status = board.status()
    return {
        "laser_on": status.laser_on,
        "laser_power_pct": status.laser_power_pct,
        "interlock_closed": status.interlock_closed,
        "temperature_c": status.temperature_c,
        "faults": sorted(status.faults),
        "inputs": dict(status.inputs),
        "outputs": dict(getattr(status, "outputs", {})),
    }


def _run(args: argparse.Namespace) -> int:
    board = _open_board(args)
    keep_laser = False
    try:
        if args.action == "status":
            doc = _status_doc(board)
        elif args.action == "laser":
            on = args.state == "on"
            board.set_laser(on, args.power)
            keep_laser = on
            doc = _status_doc(board)
        else:  # trigger
            event = board.trigger(args.pulse_us, args.strobe_us)
            doc = {
                "trigger_id": event.trigger_id,
                "t_board_us": event.t_board_us,
                "t_host_s": event.t_host_s,
                "pulse_width_us": event.pulse_width_us,
            }
    finally:
        if keep_laser and hasattr(board, "detach"):
            board.detach()  # the board's watchdog switches the laser off when heartbeats stop
        else:
            board.close()  # switches the laser off
    if args.json:
        emit_json(doc)
    else:
        for key, value in doc.items():
            print(f"{key:18s} {value}")
        if keep_laser:
            print("laser left on until the board watchdog trips (no heartbeat from this command)")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("io", help="laser/IO board by hand: status, laser on/off, one trigger")
    p.add_argument("--port", help="serial URL: /dev/ttyACM0, a pty path or socket://HOST:PORT")
    p.add_argument("--config", help="cell config; uses its io_board device")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    actions.add_parser("status", help="laser, interlock, temperature, faults, inputs, outputs")
    laser = actions.add_parser("laser", help="switch the laser")
    laser.add_argument("state", choices=["on", "off"])
    laser.add_argument("--power", type=float, default=100.0, help="laser power %% (default 100)")
    trig = actions.add_parser("trigger", help="fire one camera trigger pulse")
    trig.add_argument("--pulse-us", type=int, default=100, help="trigger pulse width (us)")
    trig.add_argument("--strobe-us", type=int, default=2000, help="laser strobe window (us)")
    p.set_defaults(handler=_run)

"""``station ack --config CELL``: the operator's acknowledge of a latched safety stop, its cause cleared.

The cell is checked and acknowledged device by device: the robot's stop is unlocked on the controller (the
arm does not move), latched board faults are cleared; the latch in the results store is released only when
afterwards the robot reports normal, the interlock is closed and no board fault remains. ``--offline``
releases the store's latch without reaching the cell (the note says so).
"""

from __future__ import annotations

import argparse
from typing import Any


def _acknowledge_cell(devices: Any) -> None:
    from station.errors import SafetyStop

    robot, board = devices.robot, devices.board
    if robot.safety_state().is_stopped:
        robot.acknowledge_stop()
    if board.status().faults:
        board.clear_faults()
    state, status = robot.safety_state(), board.status()
    if state.is_stopped or not status.interlock_closed or status.faults:
        raise SafetyStop(
            f"the cause is not cleared: robot {state.value}, interlock "
            f"{'closed' if status.interlock_closed else 'open'}, board faults {sorted(status.faults)}"
        )


def _run(args: argparse.Namespace) -> int:
    from station.config import load_config
    from station.errors import InputError
    from station.results.store import Store
    from station.run.session import DB_NAME, data_dir, open_devices

    if not args.offline and not args.config:
        raise InputError("give --config CELL (to check the cell) or --offline")
    store = Store(data_dir(args.data) / DB_NAME)
    try:
        latch = store.active_latch()
        if latch is None and not args.config:
            print("no safety stop is latched")
            return 0
        note = args.note
        if args.offline:
            note = f"acknowledged offline (cell not checked). {note}"
        else:
            devices = open_devices(load_config(args.config).config)
            try:
                _acknowledge_cell(devices)
            finally:
                devices.close()
        if latch is None:
            print("no safety stop is latched; the cell reports normal")
            return 0
        store.acknowledge(note)
        print(f"acknowledged the safety stop of {latch['set_at']} ({latch.get('message')})")
        return 0
    finally:
        store.close()


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("ack", help="acknowledge a latched safety stop after clearing its cause")
    p.add_argument("--config", help="cell config (YAML), to check and acknowledge on the cell")
    p.add_argument("--offline", action="store_true", help="release the latch without checking the cell")
    p.add_argument("--note", default="", help="operator note stored with the acknowledge")
    p.add_argument("--data", metavar="DIR", help="results folder (default $STATION_DATA or ./station-data)")
    p.set_defaults(handler=_run)

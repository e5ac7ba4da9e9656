"""The whole simulated cell in one process: UR controller, laser/IO board, virtual stereo camera, the world.

``python -m simulators.cell --config configs/sim-cell/cell.yaml`` reads the cell config's ``simulator``
section for the world file (``--world``, default ``world.yaml`` beside the config: ``parts``, calibration
``boards``, and under ``cell`` the start pose, an optional fixed ``ambient_fullwell`` and ``robot_error``)
and starts:

- the UR controller simulator on a free 127.0.x.y address (its RTDE, dashboard and script ports are fixed,
  so each cell gets its own loopback address);
- the IO board emulator on ``socket://127.0.0.1:PORT``;
- the virtual stereo camera on ``tcp://127.0.0.1:PORT``, wired to the board's trigger line, rendering with
  the optical simulator what the rig sees from the arm's pose at each trigger (true ``cam2tcp`` from the
  rig, never the station's calibration);
- a fault-injection port (JSON lines on ``tcp://127.0.0.1:PORT``): ``{"inject": KIND, ...}`` with KIND one
  of ``protective_stop``, ``emergency_stop``, ``safeguard_stop``, ``rtde_drop``, ``script_crash``,
  ``interlock_open``, ``interlock_close``, ``serial_unplug``, ``serial_replug``, ``watchdog_trip``,
  ``camera_drop`` (``count``), ``camera_delay`` (``delay_s``), ``clear``; ``{"query": "state"}``.

It prints one JSON line, ``{"event": "ready", "devices": {"robot": {"host": ...}, "io_board": {"url": ...},
"camera": {"url": ...}}, "control": URL, "pid": PID}``, then serves until stdin closes (the supervising
station went away) or SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from simulators.control_port import serve_json_lines
from simulators.world import (
    ArcSegment,
    Bead,
    CalibrationBoard,
    Defect,
    LineSegment,
    Part,
    Seam,
    Substrate,
    World,
)
from station.errors import ConfigError
from station.geometry import FloatArray, pose_to_matrix

log = logging.getLogger("simulators.cell")


# --------------------------------------------------------------------------------------------- the world


def _segment(doc: dict[str, Any]) -> LineSegment | ArcSegment:
    if "line" in doc:
        (x0, y0), (x1, y1) = doc["line"]
        return LineSegment((float(x0), float(y0)), (float(x1), float(y1)))
    if "arc" in doc:
        a = doc["arc"]
        return ArcSegment(
            (float(a["center"][0]), float(a["center"][1])),
            float(a["radius_mm"]),
            float(a["start_angle_rad"]),
            float(a["sweep_rad"]),
        )
    raise ConfigError(f"seam segment {doc!r}: expected 'line' or 'arc'")


def _terms(value: Any) -> tuple[tuple[float, float, float], ...]:
    return tuple((float(a), float(w), float(p)) for a, w, p in (value or []))


def build_part(doc: dict[str, Any]) -> Part:
    bead_doc = dict(doc.get("bead") or {})
    defects = tuple(
        Defect(str(d["kind"]), float(d["s_mm"]), float(d["length_mm"]), float(d.get("magnitude", 0.5)))  # type: ignore[arg-type]
        for d in bead_doc.pop("defects", []) or []
    )
    for key in ("width_variation", "height_variation"):
        if key in bead_doc:
            bead_doc[key] = _terms(bead_doc[key])
    bead = Bead(**bead_doc, defects=defects) if doc.get("bead") is not None else None
    return Part(
        substrate=Substrate(**(doc.get("substrate") or {})),
        seam=Seam(tuple(_segment(s) for s in doc["seam"])),
        bead=bead,
        part2base=pose_to_matrix(doc["part2base"]),
        name=str(doc.get("name", "part")),
    )


def build_board(doc: dict[str, Any]) -> CalibrationBoard:
    """A calibration board from a world file's ``boards:`` entry (``board2base``: UR pose, mm + rotvec)."""
    fields = {k: v for k, v in doc.items() if k != "board2base"}
    return CalibrationBoard(**fields, board2base=pose_to_matrix(doc["board2base"]))


def load_world(path: Path) -> tuple[World, dict[str, Any]]:
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read the world ({exc})") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping")
    try:
        parts = tuple(build_part(p) for p in doc.get("parts", []))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: field 'parts': {type(exc).__name__}: {exc}") from exc
    try:
        boards = tuple(build_board(b) for b in doc.get("boards") or [])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: field 'boards': {type(exc).__name__}: {exc}") from exc
    return World(parts=parts, boards=boards), doc


def cell_renderer(world: World, rig: Any, seed: int, ambient_fullwell: float | None = None) -> Any:
    """The optics renderer; with ``ambient_fullwell`` the scene light is fixed at that level (a calibration
    lamp: boards imaged with the laser off need steady light, not the random ambient of the glue scenes)."""
    from simulators.camera.renderers import optics_renderer

    if ambient_fullwell is None:
        return optics_renderer(world, rig, seed)
    from simulators.optics import render_pair_at

    rng = np.random.default_rng(seed)
    level = float(ambient_fullwell)

    def render(cam2base: FloatArray, laser_on: bool = True) -> Any:
        return render_pair_at(world, cam2base, rig, rng, laser_on=laser_on, ambient_fullwell=level)

    return render


class PoseError:
    """The arm's absolute-accuracy error: where the tool really is, given where the controller says it is.

    A smooth, deterministic function of the reported TCP position (sinusoids of wavelength ``wavelength_mm``
    with random directions and phases, RMS about ``translation_mm`` / ``rotation_deg`` per axis), so the error
    holds still while the arm rests and differs from pose to pose, as a real arm's kinematic error does.
    """

    def __init__(
        self, translation_mm: float, rotation_deg: float, wavelength_mm: float = 150.0, seed: int = 0
    ) -> None:
        rng = np.random.default_rng(seed)
        self.translation_mm = float(translation_mm)
        self.rotation_rad = float(np.radians(rotation_deg))
        self.k_per_mm = rng.normal(size=(6, 3))
        self.k_per_mm *= (2.0 * np.pi / float(wavelength_mm)) / np.linalg.norm(self.k_per_mm, axis=1)[:, None]
        self.phase_rad = rng.uniform(0.0, 2.0 * np.pi, 6)

    def true_tcp2base(self, reported_tcp2base: FloatArray) -> FloatArray:
        from station.geometry import make_transform

        p = np.asarray(reported_tcp2base, dtype=np.float64)[:3, 3]
        wave = np.sqrt(2.0) * np.sin(self.k_per_mm @ p + self.phase_rad)  # RMS 1 over positions
        err = make_transform(wave[3:] * self.rotation_rad, wave[:3] * self.translation_mm)
        out: FloatArray = np.asarray(reported_tcp2base, dtype=np.float64) @ err
        return out


# ---------------------------------------------------------------------------------------------- the cell


class SimulatedCell:
    """The three device simulators wired together around one world."""

    def __init__(
        self,
        world: World,
        *,
        rig_path: Path | None = None,
        robot_model: str = "ur5e",
        q0_rad: list[float] | None = None,
        watchdog_ms: int = 500,
        seed: int = 0,
        ur_host: str | None = None,
        render_delay_s: float = 0.0,
        ambient_fullwell: float | None = None,
        pose_error: PoseError | None = None,
    ) -> None:
        from simulators.camera.server import VirtualStereoCameraServer
        from simulators.io_board import IOBoardEmulator
        from simulators.optics import build_rig, load_rig_spec
        from simulators.ur_controller.controller import SimConfig, URControllerSim, free_loopback_host

        self.world = world
        self.rig = build_rig(load_rig_spec(rig_path) if rig_path is not None else None)
        host = ur_host or free_loopback_host()
        self.ur = URControllerSim(
            SimConfig(host=host, model=robot_model, q0_rad=None if q0_rad is None else tuple(q0_rad))
        )
        self.board = IOBoardEmulator("socket://127.0.0.1:0", watchdog_ms=watchdog_ms)
        self.ambient_fullwell = ambient_fullwell
        self.pose_error = pose_error
        self.camera = VirtualStereoCameraServer(
            self._true_tcp2base,
            cell_renderer(world, self.rig, seed, ambient_fullwell),
            cam2tcp=self.rig.cam2tcp,
            laser_source=lambda: self.board.last_trigger_power_pct > 0,
            host="127.0.0.1",
            port=0,
        )
        self.camera.render_delay_s = render_delay_s
        self.camera.attach(self.board)
        self._control: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()

    def _true_tcp2base(self) -> FloatArray:
        """Where the camera really is: the controller's pose, plus the arm's error when the world sets one."""
        reported = self.ur.tcp2base_now()
        return reported if self.pose_error is None else self.pose_error.true_tcp2base(reported)

    def start(self) -> dict[str, Any]:
        self.ur.start()
        try:
            io_url = self.board.start()
            cam_url = self.camera.start()
            control_url = self._start_control()
        except BaseException:
            self.stop()
            raise
        return {
            "event": "ready",
            "devices": {
                "robot": {"host": self.ur.config.host},
                "io_board": {"url": io_url},
                "camera": {"url": cam_url},
            },
            "control": control_url,
        }

    def stop(self) -> None:
        self._stopping.set()
        if self._control is not None:
            self._control.close()
        for stop in (self.camera.stop, self.board.stop, self.ur.stop):
            try:
                stop()
            except Exception as exc:
                log.warning("stopping the cell: %s", exc)
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> SimulatedCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------------------- fault injection

    def inject(self, kind: str, **params: Any) -> dict[str, Any]:
        ur_kinds = {
            "protective_stop": "protective_stop",
            "emergency_stop": "emergency_stop",
            "safeguard_stop": "safeguard_stop",
            "script_crash": "script_crash",
        }
        if kind in ur_kinds:
            return self.ur.inject(ur_kinds[kind])
        if kind == "rtde_drop":
            return self.ur.inject(
                "drop_connection",
                target=params.get("target", "all"),
                **{k: v for k, v in params.items() if k == "refuse_s"},
            )
        if kind == "interlock_open":
            self.board.set_interlock(False)
        elif kind == "interlock_close":
            self.board.set_interlock(True)
        elif kind == "serial_unplug":
            self.board.disconnect(reboot=bool(params.get("reboot", False)))
        elif kind == "serial_replug":
            self.board.reconnect()
        elif kind == "watchdog_trip":
            self.board.trip_watchdog()
        elif kind == "camera_drop":
            self.camera.drop_next(int(params.get("count", 1)))
        elif kind == "camera_delay":
            self.camera.render_delay_s = float(params.get("delay_s", 0.0))
        elif kind == "clear":
            self.ur.inject("clear")
            self.board.set_interlock(True)
            self.camera.render_delay_s = 0.0
        else:
            return {"ok": False, "error": f"unknown fault {kind!r}"}
        return {"ok": True}

    def state(self) -> dict[str, Any]:
        return {
            "robot": self.ur.state_summary(),
            "io_board": {"laser_on": self.board.laser_on, "faults": sorted(self.board.faults)},
            "camera": dict(self.camera.counters),
        }

    def control_request(self, line: str) -> dict[str, Any]:
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as exc:
            return {"ok": False, "error": f"not JSON: {exc.msg}"}
        if not isinstance(doc, dict):
            return {"ok": False, "error": "expected a JSON object"}
        if doc.get("query") == "state":
            return {"ok": True, "state": self.state()}
        if "inject" in doc:
            params = {k: v for k, v in doc.items() if k != "inject"}
            try:
                return self.inject(str(doc["inject"]), **params)
            except Exception as exc:
                return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        return {"ok": False, "error": "expected 'inject' or 'query'"}

    def _start_control(self) -> str:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", 0))
        srv.listen(4)
        srv.settimeout(0.2)
        self._control = srv
        t = threading.Thread(target=self._accept, name="cell-control", daemon=True)
        t.start()
        self._threads.append(t)
        return f"tcp://127.0.0.1:{srv.getsockname()[1]}"

    def _accept(self) -> None:
        assert self._control is not None
        while not self._stopping.is_set():
            try:
                conn, _ = self._control.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(
                target=self._serve, args=(conn,), name="cell-control-client", daemon=True
            ).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            serve_json_lines(conn, self.control_request, self._stopping.is_set, poll_s=0.5)


def control(url: str, request: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one fault-injection request to a running cell and return its reply."""
    host, _, port = url.removeprefix("tcp://").partition(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        sock.sendall((json.dumps(request) + "\n").encode("utf-8"))
        buf = b""
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk
    reply: dict[str, Any] = json.loads(buf.split(b"\n", 1)[0])
    return reply


# ------------------------------------------------------------------------------------------------ wiring


def cell_from_config(config_path: Path, world_path: Path | None = None, **overrides: Any) -> SimulatedCell:
    """Build the cell a station config points at: its world file, rig and robot model."""
    try:
        cfg = yaml.safe_load(config_path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{config_path}: cannot read the cell config ({exc})") from exc
    folder = config_path.parent
    world_file = world_path or Path("world.yaml")
    if not world_file.is_absolute():
        world_file = folder / world_file
    world, doc = load_world(world_file)
    rig = doc.get("rig")
    rig_path = None if rig is None else (Path(rig) if Path(rig).is_absolute() else world_file.parent / rig)
    robot_model = str(((cfg or {}).get("robot") or {}).get("model", "ur5e"))
    sim = doc.get("cell") or {}
    try:
        pose_error = PoseError(**sim["robot_error"]) if sim.get("robot_error") else None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{world_file}: field 'cell.robot_error': {exc}") from exc
    return SimulatedCell(
        world,
        rig_path=rig_path,
        robot_model=robot_model,
        q0_rad=sim.get("q0_rad"),
        watchdog_ms=int(sim.get("watchdog_ms", 500)),
        seed=int(doc.get("seed", 0)),
        ambient_fullwell=None if sim.get("ambient_fullwell") is None else float(sim["ambient_fullwell"]),
        pose_error=pose_error,
        **overrides,
    )


def truth_along_seam(part: Part, s_mm: FloatArray) -> dict[str, FloatArray]:
    """True width, height and lateral offset of a part's bead along its seam (for demo checks)."""
    assert part.bead is not None
    w, h, off = part.bead.profile_at(np.asarray(s_mm, dtype=float), part.seam.length_mm)
    return {"width_mm": w, "height_mm": h, "offset_mm": off}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.cell", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--config", required=True, help="the station's cell config (configs/sim-cell/cell.yaml)"
    )
    parser.add_argument("--world", help="world file (default: world.yaml beside the config)")
    parser.add_argument("--ur-host", help="loopback address for the UR simulator (default: a free 127.0.6.x)")
    parser.add_argument("--seed", type=int, help="override the world's render seed")
    parser.add_argument("--no-stdin", action="store_true", help="do not exit when stdin closes")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    overrides: dict[str, Any] = {"ur_host": args.ur_host}
    try:
        cell = cell_from_config(Path(args.config), Path(args.world) if args.world else None, **overrides)
        if args.seed is not None:
            cell.camera.render = cell_renderer(cell.world, cell.rig, args.seed, cell.ambient_fullwell)
        ready = cell.start()
    except (ConfigError, OSError, ValueError) as exc:
        print(f"simulated cell: {exc}", file=sys.stderr)
        return 2
    ready["pid"] = os.getpid()
    print(json.dumps(ready), flush=True)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    if not args.no_stdin:

        def watch_stdin() -> None:
            try:
                while os.read(sys.stdin.fileno(), 4096):
                    pass
            except (OSError, ValueError):
                pass
            done.set()

        threading.Thread(target=watch_stdin, name="cell-stdin", daemon=True).start()
    try:
        while not done.wait(0.25):
            pass
    finally:
        cell.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

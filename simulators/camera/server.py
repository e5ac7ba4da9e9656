"""Virtual stereo camera: a frame pair per trigger of the (emulated) IO board, served over TCP.

On each trigger (``on_trigger(trigger_id, t_board_us)``, the virtual trigger wire) the server reads the
pose source at once, so the pose belongs to the trigger instant, and queues a render; a worker renders the
pair for the left camera's ``cam2base`` and keeps it in a ring buffer by trigger id; clients of the camera
protocol (docs/camera-protocol.md) fetch pairs by trigger id.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import queue
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from simulators.camera import wire

log = logging.getLogger(__name__)
PROTOCOL_VERSION = 1

PoseSource = Callable[[], NDArray[np.float64]]
RenderFn = Callable[..., Any]  # render(cam2base[, laser_on=bool]) -> (left, right) or .left/.right


class TriggerWire(Protocol):
    def subscribe_triggers(self, callback: Callable[[int, int], None]) -> Callable[[], None]: ...


@dataclass
class _Pair:
    trigger_id: int
    t_board_us: int
    t_exposure_s: float
    left: NDArray[np.uint8] | None = None
    right: NDArray[np.uint8] | None = None
    error: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Job:
    trigger_id: int
    t_board_us: int
    t_host_s: float
    cam2base: NDArray[np.float64]
    laser_on: bool | None


def _images_of(result: Any) -> tuple[NDArray[np.uint8], NDArray[np.uint8], dict[str, Any]]:
    if isinstance(result, tuple):
        left, right = result[0], result[1]
        meta: dict[str, Any] = {}
    else:
        left, right = result.left, result.right
        meta = {"truth": result.truth} if getattr(result, "truth", None) is not None else {}
    left, right = np.ascontiguousarray(left, np.uint8), np.ascontiguousarray(right, np.uint8)
    if left.ndim != 2 or left.shape != right.shape:
        raise ValueError(
            f"render returned {left.shape} and {right.shape}; expected two equal H x W mono images"
        )
    return left, right, meta


class VirtualStereoCameraServer:
    """``VirtualStereoCameraServer(pose_source, render=None, cam2tcp=...)``; ``attach(board)``; ``start()``.

    ``pose_source()`` returns ``cam2base``, or ``tcp2base`` when ``cam2tcp`` is given. ``render`` defaults
    to the optical cell simulator rendering ``world`` (``simulators.optics.render_pair_at`` with ``rig``
    and an RNG seeded by ``seed``). With a ``laser_source()`` (was the laser lit during this pulse?) the
    render is called with ``laser_on=``.
    """

    def __init__(
        self,
        pose_source: PoseSource,
        render: RenderFn | None = None,
        *,
        world: Any = None,
        rig: Any = None,
        seed: int = 0,
        cam2tcp: NDArray[np.float64] | None = None,
        laser_source: Callable[[], bool] | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        exposure_us: int = 500,
        buffer_pairs: int = 32,
        name: str = "virtual-stereo",
    ) -> None:
        if render is None:
            from simulators.camera.renderers import optics_renderer

            render = optics_renderer(world, rig, seed)
        self.render = render
        self.pose_source = pose_source
        self.cam2tcp = None if cam2tcp is None else np.asarray(cam2tcp, dtype=np.float64)
        self.laser_source = laser_source
        self.exposure_us = exposure_us
        self.buffer_pairs = buffer_pairs
        self.name = name
        self._host, self._port = host, port
        self._pairs: OrderedDict[int, _Pair] = OrderedDict()
        self._evicted: OrderedDict[int, None] = OrderedDict()
        self._cond = threading.Condition()
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._clients: list[socket.socket] = []
        self._stopping = threading.Event()
        self._unsubscribe: list[Callable[[], None]] = []
        self._drop_next = 0
        self._mislabel_next = 0
        self.render_delay_s = 0.0
        self.image_size: tuple[int, int] | None = None
        self.counters = {"triggers": 0, "rendered": 0, "dropped": 0, "failed": 0}

    # --- life cycle -------------------------------------------------------------------------------

    def start(self) -> str:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self._host, self._port))
        srv.listen(8)
        srv.settimeout(0.1)
        self._port = srv.getsockname()[1]
        self._listener = srv
        for target, name in ((self._accept_loop, "cam-accept"), (self._render_loop, "cam-render")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self.url

    def stop(self) -> None:
        self._stopping.set()
        for unsubscribe in self._unsubscribe:
            unsubscribe()
        self._jobs.put(None)
        with self._cond:
            self._cond.notify_all()
        for client in list(self._clients):
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
        for thread in self._threads:
            thread.join(timeout=5.0)
        if self._listener is not None:
            self._listener.close()

    def __enter__(self) -> VirtualStereoCameraServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"tcp://{self._host}:{self._port}"

    def attach(self, board: TriggerWire) -> None:
        """Listen to a board's trigger wire (the IO board emulator's ``subscribe_triggers``)."""
        self._unsubscribe.append(board.subscribe_triggers(self.on_trigger))

    # --- fault injection ---------------------------------------------------------------------------

    def drop_next(self, count: int = 1) -> None:
        """The next ``count`` triggers produce no pair (a frame lost in the camera or on the cable)."""
        with self._cond:
            self._drop_next += count

    def mislabel_next(self, count: int = 1) -> None:
        """The next ``count`` replies carry a trigger id one higher than the pair asked for."""
        with self._cond:
            self._mislabel_next += count

    # --- the trigger wire --------------------------------------------------------------------------

    def on_trigger(self, trigger_id: int, t_board_us: int) -> None:
        t_host_s = time.monotonic()
        pose = np.asarray(self.pose_source(), dtype=np.float64)
        cam2base = pose @ self.cam2tcp if self.cam2tcp is not None else pose
        laser_on = None if self.laser_source is None else bool(self.laser_source())
        with self._cond:
            self.counters["triggers"] += 1
            self._pairs.pop(trigger_id, None)  # a rebooted board counts from 1 again
            self._evicted.pop(trigger_id, None)
            if self._drop_next > 0:
                self._drop_next -= 1
                self.counters["dropped"] += 1
                return
        self._jobs.put(_Job(trigger_id, t_board_us, t_host_s, cam2base, laser_on))

    def _render_loop(self) -> None:
        takes_laser = "laser_on" in inspect.signature(self.render).parameters
        while True:
            job = self._jobs.get()
            if job is None or self._stopping.is_set():
                return
            if self.render_delay_s:
                time.sleep(self.render_delay_s)
            pair = _Pair(job.trigger_id, job.t_board_us, job.t_host_s + 0.5 * self.exposure_us * 1e-6)
            t0 = time.monotonic()
            try:
                if takes_laser and job.laser_on is not None:
                    result = self.render(job.cam2base, laser_on=job.laser_on)
                else:
                    result = self.render(job.cam2base)
                pair.left, pair.right, pair.meta = _images_of(result)
                pair.meta["render_s"] = time.monotonic() - t0
                pair.meta["cam2base"] = job.cam2base.tolist()
            except Exception as exc:  # a renderer bug must reach the client as render_failed
                log.exception("render of trigger %d failed", job.trigger_id)
                pair.error = f"{type(exc).__name__}: {exc}"
            with self._cond:
                self._store(pair)
                self._cond.notify_all()

    def _store(self, pair: _Pair) -> None:
        if pair.error is None:
            self.counters["rendered"] += 1
            assert pair.left is not None
            self.image_size = (pair.left.shape[1], pair.left.shape[0])
        else:
            self.counters["failed"] += 1
        self._pairs[pair.trigger_id] = pair
        while len(self._pairs) > self.buffer_pairs:
            old, _ = self._pairs.popitem(last=False)
            self._evicted[old] = None
        while len(self._evicted) > 4096:
            self._evicted.popitem(last=False)

    # --- clients ------------------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._stopping.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(None)
            self._clients.append(conn)
            thread = threading.Thread(target=self._serve_client, args=(conn,), name="cam-client", daemon=True)
            thread.start()

    def _serve_client(self, conn: socket.socket) -> None:
        try:
            while not self._stopping.is_set():
                message = wire.read_message(conn)
                if message is None:
                    return
                self._answer(conn, message[0])
        except (OSError, ValueError) as exc:
            log.debug("camera client dropped: %s", exc)
        finally:
            with contextlib.suppress(ValueError):
                self._clients.remove(conn)
            conn.close()

    def _answer(self, conn: socket.socket, request: dict[str, Any]) -> None:
        op = request.get("op")
        if op == "hello":
            if request.get("version") != PROTOCOL_VERSION:
                self._error(conn, "unsupported_version", f"server speaks version {PROTOCOL_VERSION}")
                return
            info = {"op": "hello", "version": PROTOCOL_VERSION, "server": self.name, "encoding": "mono8"}
            wire.write_message(conn, {**info, "image_size": self.image_size})
        elif op == "status":
            with self._cond:
                doc = {"op": "status", **self.counters, "buffered": list(self._pairs)}
            wire.write_message(conn, doc)
        elif op == "get_pair":
            self._send_pair(conn, request)
        else:
            self._error(conn, "bad_request", f"unknown op {op!r}")

    def _send_pair(self, conn: socket.socket, request: dict[str, Any]) -> None:
        try:
            trigger_id = int(request["trigger_id"])
            timeout_s = max(0.0, float(request.get("timeout_ms", 1000)) / 1000.0)
        except (KeyError, TypeError, ValueError):
            self._error(conn, "bad_request", "get_pair needs an integer trigger_id and timeout_ms")
            return
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while trigger_id not in self._pairs and trigger_id not in self._evicted:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stopping.is_set():
                    break
                self._cond.wait(remaining)
            pair = self._pairs.get(trigger_id)
            evicted = trigger_id in self._evicted
            mislabel = pair is not None and self._mislabel_next > 0
            if mislabel:
                self._mislabel_next -= 1
        if pair is None:
            if evicted:
                self._error(conn, "evicted", f"pair of trigger {trigger_id} left the ring buffer")
            else:
                self._error(conn, "timeout", f"no pair for trigger {trigger_id} within {timeout_s:.3f} s")
            return
        if pair.error is not None or pair.left is None or pair.right is None:
            self._error(conn, "render_failed", pair.error or "no images")
            return
        h, w = pair.left.shape
        header = {
            "op": "pair",
            "trigger_id": trigger_id + 1 if mislabel else trigger_id,
            "t_board_us": pair.t_board_us,
            "t_exposure_s": pair.t_exposure_s,
            "exposure_us": self.exposure_us,
            "width": w,
            "height": h,
            "encoding": "mono8",
            "left_bytes": w * h,
            "right_bytes": w * h,
            "meta": pair.meta,
        }
        wire.write_message(conn, header, wire.image_bytes(pair.left), wire.image_bytes(pair.right))

    def _error(self, conn: socket.socket, code: str, message: str) -> None:
        wire.write_message(conn, {"op": "error", "code": code, "message": message})

"""The emulated board behind a pty or a TCP socket, with its clock, watchdog, trigger wire and faults.

``IOBoardEmulator`` runs one I/O thread (frames in, replies out) and one watchdog thread. Other simulators
in the same process listen to the trigger lines with ``subscribe_triggers(callback(trigger_id,
t_board_us))`` (the virtual trigger wire to the cameras). Fault injection works at the byte level, where
a real cable or firmware would fail: replies garbled, dropped or late, requests lost, noise on the line,
the cable pulled and plugged back, the interlock opened, the watchdog tripped.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import socket
import struct
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from simulators.io_board import firmware as fw
from simulators.io_board import wire

log = logging.getLogger(__name__)
POLL_S = 0.05
TriggerCallback = Callable[[int, int], None]


@dataclass
class _Rule:
    kind: str  # drop | garble | delay | lose_request
    remaining: int
    msg_type: int | None
    delay_s: float = 0.0


@dataclass(frozen=True)
class WatchdogTrip:
    """Host monotonic times of the last valid frame and of the trip, and the period then configured."""

    t_last_feed_s: float
    t_trip_s: float
    watchdog_ms: int

    @property
    def late_s(self) -> float:
        """How long after the watchdog period the laser went off."""
        return self.t_trip_s - self.t_last_feed_s - self.watchdog_ms / 1000.0


class _SocketPort:
    """A TCP port that accepts one host at a time (a newer connection replaces the older)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None
        self.rebinds = 0

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def up(self, rebind_timeout_s: float = 3.0) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        deadline = time.monotonic() + rebind_timeout_s
        while True:
            try:
                srv.bind((self.host, self.port))
                break
            except OSError as exc:  # the kernel may hold a just-closed port briefly (re-plug takes a moment)
                if exc.errno != errno.EADDRINUSE or self.port == 0 or time.monotonic() > deadline:
                    srv.close()
                    raise
                time.sleep(0.01)
        self.rebinds += 1
        srv.listen(1)
        self.port = srv.getsockname()[1]
        self.listener = srv

    def down(self) -> None:
        if self.client is not None:
            # a pulled cable is abrupt: reset instead of a FIN handshake, so no half-closed socket keeps
            # the port bound and the re-plugged board can listen on the same port at once
            self.client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.drop_client()
        if self.listener is not None:
            self.listener.close()
            self.listener = None

    def drop_client(self) -> None:
        if self.client is not None:
            with contextlib.suppress(OSError):
                self.client.shutdown(socket.SHUT_RDWR)
            self.client.close()
            self.client = None

    def fds(self) -> list[int]:
        out = [] if self.listener is None else [self.listener.fileno()]
        return out + ([] if self.client is None else [self.client.fileno()])

    def on_readable(self, fd: int) -> tuple[bytes, bool]:
        """Returns (data, new_host_connected)."""
        if self.listener is not None and fd == self.listener.fileno():
            conn, _ = self.listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.drop_client()
            self.client = conn
            return b"", True
        if self.client is None:
            return b"", False
        try:
            data = self.client.recv(4096)
        except OSError:
            data = b""
        if not data:
            self.drop_client()  # the host closed its end; the board keeps running
        return data, False

    def write(self, data: bytes) -> None:
        if self.client is None:
            return  # nobody listening: bytes are lost, as on a UART
        try:
            self.client.sendall(data)
        except OSError:
            self.drop_client()


class _PtyPort:
    """A pseudo terminal; the host opens the slave path (or a stable symlink to it) as a serial port."""

    def __init__(self, link_path: str | None) -> None:
        self.link_path = link_path
        self.master = -1
        self.slave = -1
        self.device = ""

    @property
    def url(self) -> str:
        return self.link_path or self.device

    def up(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        if self.link_path:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link_path)
            os.symlink(self.device, self.link_path)

    def down(self) -> None:
        for fd in (self.master, self.slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = -1
        if self.link_path:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link_path)

    def drop_client(self) -> None:
        """A pty has no connection to drop."""

    def fds(self) -> list[int]:
        return [] if self.master < 0 else [self.master]

    def on_readable(self, fd: int) -> tuple[bytes, bool]:
        try:
            return os.read(self.master, 4096), False
        except (BlockingIOError, InterruptedError):
            return b"", False
        except OSError:
            return b"", False

    def write(self, data: bytes) -> None:
        if self.master < 0:
            return
        with contextlib.suppress(BlockingIOError, OSError):  # full buffer, nobody reading: bytes lost
            os.write(self.master, data)


def parse_listen(url: str) -> _SocketPort | _PtyPort:
    """``socket://HOST:PORT`` (PORT 0 picks a free one), ``pty`` or ``pty:/path/of/a/symlink``."""
    if url.startswith("socket://"):
        host, _, port = url[len("socket://") :].rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"expected socket://HOST:PORT, got {url!r}")
        return _SocketPort(host, int(port))
    if url == "pty" or url.startswith("pty:"):
        return _PtyPort(url[4:] or None)
    raise ValueError(f"unsupported listen URL {url!r}: use socket://HOST:PORT or pty[:/link/path]")


class IOBoardEmulator:
    def __init__(
        self,
        listen: str = "socket://127.0.0.1:0",
        *,
        watchdog_ms: int = 500,
        serial_number: str = "SIM-0001",
        drift_ppm: float = 0.0,
        clock_start_us: int = 3_600_000_000,
    ) -> None:
        self._port = parse_listen(listen)
        self.drift_ppm = drift_ppm
        self._clock_start_us = clock_start_us
        self._t0_host_s = time.monotonic()
        self._lock = threading.Condition(threading.RLock())
        self._write_lock = threading.Lock()
        self._subscribers: list[TriggerCallback] = []
        self._rules: list[_Rule] = []
        self._splitter = wire.Splitter()
        self._event_seq = 0
        self._to_notify: list[tuple[int, int]] = []
        self._last_feed_s: float | None = None  # the watchdog runs from the first command on
        self._tripped = False
        self._stopping = False
        self._port_up = False
        self._threads: list[threading.Thread] = []
        self.watchdog_trips: list[WatchdogTrip] = []
        self.laser_log: list[tuple[float, bool]] = []  # (host monotonic s, laser on)
        self.frames_in = 0
        self.firmware = fw.Firmware(
            watchdog_ms=watchdog_ms,
            serial_number=serial_number,
            emit=self._send_event,
            fired=lambda tid, t_us: self._to_notify.append((tid, t_us)),
            laser_changed=lambda on: self.laser_log.append((time.monotonic(), on)),
        )

    # --- life cycle ------------------------------------------------------------------------------

    def start(self) -> str:
        with self._lock:
            self.firmware.power_up(self.board_time_us())
            self._port.up()
            self._port_up = True
        for target, name in ((self._io_loop, "io-emu"), (self._watchdog_loop, "io-emu-watchdog")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self.url

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._port.down()
        self._port_up = False

    def __enter__(self) -> IOBoardEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """What a driver opens: ``socket://127.0.0.1:PORT`` or the pty device (or its symlink)."""
        return self._port.url

    # --- clock -------------------------------------------------------------------------------------

    def board_time_us(self, t_host_s: float | None = None) -> int:
        t = time.monotonic() if t_host_s is None else t_host_s
        return self._clock_start_us + int((t - self._t0_host_s) * 1e6 * (1.0 + self.drift_ppm * 1e-6))

    def board_to_host_s(self, t_board_us: int) -> float:
        """Ground truth of the clock mapping the driver estimates."""
        return self._t0_host_s + (t_board_us - self._clock_start_us) * 1e-6 / (1.0 + self.drift_ppm * 1e-6)

    # --- the trigger wire -------------------------------------------------------------------------

    def subscribe_triggers(self, callback: TriggerCallback) -> Callable[[], None]:
        """``callback(trigger_id, t_board_us)`` on every pulse, from the I/O thread: keep it short."""
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock, contextlib.suppress(ValueError):
                self._subscribers.remove(callback)

        return unsubscribe

    # --- observation -------------------------------------------------------------------------------

    # Read under the board's lock: a watchdog trip switches the laser off, latches the fault and records
    # itself in one step, and a reader between those saw the laser off with no trip yet (a flaky contract
    # test, 1 run in about 10 on 2 cores).
    @property
    def laser_on(self) -> bool:
        with self._lock:
            return self.firmware.state.laser_on

    @property
    def faults(self) -> frozenset[str]:
        with self._lock:
            bits = self.firmware.state.faults
        names = {"watchdog": fw.F_WATCHDOG, "interlock": fw.F_INTERLOCK, "overtemp": fw.F_OVERTEMP}
        names["laser"] = fw.F_LASER
        return frozenset(n for n, b in names.items() if bits & b)

    @property
    def trigger_count(self) -> int:
        return self.firmware.state.trigger_count

    @property
    def last_trigger_power_pct(self) -> float:
        """Laser power during the last pulse (0 when it fired with the laser dark): for the camera render."""
        return int.from_bytes(self.firmware.state.last_trigger[16:18], "little") / 10.0

    @property
    def garbled_frames_in(self) -> int:
        return self._splitter.garbled

    # --- fault injection ------------------------------------------------------------------------------

    def drop_replies(self, count: int = 1, msg_type: int | None = None) -> None:
        self._add_rule(_Rule("drop", count, msg_type))

    def garble_replies(self, count: int = 1, msg_type: int | None = None) -> None:
        self._add_rule(_Rule("garble", count, msg_type))

    def delay_replies(self, delay_s: float, count: int = 1, msg_type: int | None = None) -> None:
        self._add_rule(_Rule("delay", count, msg_type, delay_s))

    def lose_requests(self, count: int = 1, msg_type: int | None = None) -> None:
        """The next matching command frames never reach the firmware (corrupted on the way in)."""
        self._add_rule(_Rule("lose_request", count, msg_type))

    def inject_noise(self, data: bytes) -> None:
        """Raw bytes on the line towards the host (EMI, a firmware debug print)."""
        self._write(data)

    def disconnect(self, *, reboot: bool = False) -> None:
        """Pull the cable: the host's port fails. ``reboot`` also power-cycles the board (USB-powered)."""
        with self._lock:
            self._port.down()
            self._port_up = False
            if reboot:
                self.firmware.power_up(self.board_time_us())
                self._last_feed_s = None
                self._tripped = False

    def reconnect(self) -> None:
        """Plug the cable back in (same URL)."""
        with self._lock:
            if not self._port_up:
                self._port.up()
                self._port_up = True
                self._splitter = wire.Splitter()

    def set_interlock(self, closed: bool) -> None:
        with self._lock:
            self.firmware.set_interlock(closed, self.board_time_us())

    def trip_watchdog(self) -> None:
        with self._lock:
            self._trip(time.monotonic())

    def set_input(self, name: str, value: bool) -> None:
        with self._lock:
            self.firmware.set_input(name, value, self.board_time_us())

    def set_temperature(self, temperature_c: float) -> None:
        with self._lock:
            self.firmware.set_temperature(temperature_c, self.board_time_us())

    def _add_rule(self, rule: _Rule) -> None:
        with self._lock:
            self._rules.append(rule)

    def _take_rule(self, kinds: tuple[str, ...], msg_type: int) -> _Rule | None:
        for rule in self._rules:
            if rule.kind in kinds and rule.remaining > 0 and rule.msg_type in (None, msg_type):
                rule.remaining -= 1
                if rule.remaining == 0:
                    self._rules.remove(rule)
                return rule
        return None

    # --- threads -------------------------------------------------------------------------------------

    def _io_loop(self) -> None:
        while True:
            with self._lock:
                if self._stopping:
                    return
                fds = self._port.fds() if self._port_up else []
            if not fds:
                time.sleep(POLL_S)
                continue
            try:
                ready, _, _ = select.select(fds, [], [], POLL_S)
            except (OSError, ValueError):
                continue  # a port closed under us by disconnect(); pick up the new fds
            for fd in ready:
                with self._lock:
                    if not self._port_up or fd not in self._port.fds():
                        continue
                    data, connected = self._port.on_readable(fd)
                    if connected:
                        self._send_event(fw.EVT_BOOT, bytes([fw.PROTO_MIN, fw.PROTO_MAX]) + self._u64_now())
                    frames = self._splitter.push(data) if data else []
                for seq, msg_type, payload in frames:
                    self._handle(seq, msg_type, payload)

    def _u64_now(self) -> bytes:
        return self.board_time_us().to_bytes(8, "little")

    def _handle(self, seq: int, msg_type: int, payload: bytes) -> None:
        with self._lock:
            if self._take_rule(("lose_request",), msg_type) is not None:
                return
            self.frames_in += 1
            self._last_feed_s = time.monotonic()
            self._tripped = False
            self._lock.notify_all()
            reply_type, reply = self.firmware.handle(msg_type, payload, self.board_time_us())
            fired, self._to_notify = self._to_notify, []
            subscribers = list(self._subscribers)
            rule = self._take_rule(("drop", "garble", "delay"), msg_type)
        for trigger_id, t_us in fired:  # the camera lines go high before the serial reply leaves
            for callback in subscribers:
                try:
                    callback(trigger_id, t_us)
                except Exception:
                    log.exception("trigger subscriber failed")
        data = wire.build(seq, reply_type, reply)
        if rule is None:
            self._write(data)
        elif rule.kind == "garble":
            self._write(data[:2] + bytes([data[2] ^ 0x5A]) + data[3:])
        elif rule.kind == "delay":
            timer = threading.Timer(rule.delay_s, self._write, args=(data,))
            timer.daemon = True
            timer.start()
        # "drop": the reply is never sent

    def _watchdog_loop(self) -> None:
        with self._lock:
            while not self._stopping:
                period_ms = self.firmware.state.watchdog_ms
                if period_ms == 0 or self._tripped or self._last_feed_s is None:
                    self._lock.wait(POLL_S)
                    continue
                now = time.monotonic()
                deadline = self._last_feed_s + period_ms / 1000.0
                if now >= deadline:
                    self._trip(now)
                else:
                    self._lock.wait(deadline - now)

    def _trip(self, now_s: float) -> None:
        self._tripped = True
        feed = self._last_feed_s if self._last_feed_s is not None else now_s
        self.firmware.trip_watchdog(self.board_time_us(now_s))
        self.watchdog_trips.append(WatchdogTrip(feed, now_s, self.firmware.state.watchdog_ms))

    def _send_event(self, msg_type: int, payload: bytes) -> None:
        seq = self._event_seq
        self._event_seq = (seq + 1) & 0xFF
        self._write(wire.build(seq, msg_type, payload))

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            if self._port_up:
                self._port.write(data)

"""``SerialIOBoard``: the laser/IO board driver (implements ``station.interfaces.IOBoard``).

Policy stays with the station: the driver reports faults (DeviceError) and lost links (CommError), it does
not clear a latched fault on its own during a session, and it never re-fires a trigger. It repeats only
idempotent commands, at most ``max_attempts`` times in total, each under its own ``timeout_s`` deadline.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

from drivers.io_board import codec
from drivers.io_board.clock import BoardClock
from drivers.io_board.transport import Exchange, SerialLink
from station.errors import CommError, ConfigError, DeviceError, StationError
from station.interfaces import BoardStatus, TriggerEvent

log = logging.getLogger(__name__)
DEVICE = "io_board"
CLOCK_BURST = 8  # heartbeats at connect for the first clock estimate
BOTH_LINES = codec.LINE_LEFT | codec.LINE_RIGHT


class SerialIOBoard:
    """Laser/IO board on a serial URL: a device path, a pty path or ``socket://host:port``."""

    def __init__(
        self,
        url: str,
        timeout_s: float = 0.2,
        max_attempts: int = 3,
        heartbeat_ms: int = 100,
        watchdog_ms: int = 500,
        baudrate: int = 115200,
        clear_stale_watchdog: bool = False,
        on_event: Callable[[codec.BoardEvent], None] | None = None,
    ) -> None:
        if max_attempts < 1:
            raise ConfigError(f"max_attempts must be >= 1, got {max_attempts}", device=DEVICE)
        if heartbeat_ms and watchdog_ms and heartbeat_ms * 2 > watchdog_ms:
            raise ConfigError(
                f"heartbeat_ms {heartbeat_ms} must be at most half of watchdog_ms {watchdog_ms}",
                device=DEVICE,
            )
        self.url = url
        self.timeout_s = timeout_s
        self.max_attempts = max_attempts
        self.heartbeat_ms = heartbeat_ms
        self.watchdog_ms = watchdog_ms
        self.clock = BoardClock()
        self.identity: codec.Identity | None = None
        self.protocol_version = 0
        self.faults_at_connect: frozenset[str] = frozenset()
        self.heartbeat_error: StationError | None = None
        self._on_event = on_event
        self._events: deque[codec.BoardEvent] = deque(maxlen=256)
        self._session = threading.RLock()
        self._armed: codec.ArmState | None = None
        self._last_trigger_id = 0
        self._laser_power_pct = 0.0
        self._closed = False
        self._link = SerialLink(url, baudrate=baudrate, on_event=self._event_frame, device=DEVICE)
        self._stop = threading.Event()
        with self._session:
            self._link.open()
            try:
                self._setup_session()
                if clear_stale_watchdog and "watchdog" in self.faults_at_connect:
                    self.clear_faults({"watchdog"})  # left by a host that died; not a fault of this session
            except BaseException:
                self._link.close()
                raise
        self._heartbeat: threading.Thread | None = None
        if heartbeat_ms > 0:
            self._heartbeat = threading.Thread(target=self._heartbeat_loop, name="io-heartbeat", daemon=True)
            self._heartbeat.start()

    # --- IOBoard ---------------------------------------------------------------------------------------

    def set_laser(self, on: bool, power_pct: float = 100.0) -> None:
        try:
            payload = codec.pack_set_laser(on, power_pct if on else 0.0)
        except codec.CodecError as exc:
            raise DeviceError(str(exc), device=DEVICE, detail={"power_pct": power_pct}) from exc
        reply = codec.parse_laser(self._call(codec.Msg.SET_LASER, payload).reply.payload)
        if reply.on != on:
            raise DeviceError(f"board reports laser on={reply.on} after set_laser({on})", device=DEVICE)
        if on:
            self._laser_power_pct = reply.power_pct

    def trigger(self, pulse_width_us: int, strobe_us: int) -> TriggerEvent:
        self._ensure_armed(pulse_width_us, strobe_us)
        fired = self._fire()
        self._last_trigger_id = fired.trigger_id
        if self.clock.sample_count == 0:
            self.ping()
        return TriggerEvent(
            trigger_id=fired.trigger_id,
            t_board_us=fired.t_board_us,
            t_host_s=self.clock.to_host_s(fired.t_board_us),
            laser_power_pct=fired.laser_power_pct,
            pulse_width_us=fired.pulse_width_us,
        )

    def status(self) -> BoardStatus:
        st = self.read_status()
        return BoardStatus(
            interlock_closed=st.interlock_closed,
            laser_on=st.laser_on,
            laser_power_pct=st.laser_power_pct,
            temperature_c=st.temperature_c,
            faults=st.faults,
            inputs=st.inputs,
            outputs=st.outputs,
        )

    def set_outputs(self, outputs: dict[str, bool]) -> None:
        try:
            payload = codec.pack_set_outputs(outputs)
        except codec.CodecError as exc:
            raise DeviceError(str(exc), device=DEVICE, detail={"outputs": outputs}) from exc
        bits = codec.parse_u8(self._call(codec.Msg.SET_OUTPUTS, payload).reply.payload, "SET_OUTPUTS")
        for name, value in outputs.items():
            if bool(bits & (1 << codec.OUTPUT_BITS[name])) != value:
                raise DeviceError(f"output {name} did not change to {value}", device=DEVICE)

    def close(self) -> None:
        """Laser off (best effort: the board's watchdog covers a failure), stop the heartbeat, release."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=2.0)
        try:
            self.set_laser(False)
        except StationError as exc:
            log.warning("laser off at close failed (the board watchdog will switch it off): %s", exc)
        self._link.close()

    def detach(self) -> None:
        """Stop the heartbeat and release the port, leaving the laser as it is.

        For commissioning (``station io ... laser on``): the board's watchdog then switches the laser off one
        period later, which is the point of the check. The run engine uses ``close``.
        """
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=2.0)
        self._link.close()

    # --- more of the board -------------------------------------------------------------------------

    def read_status(self) -> codec.Status:
        return codec.parse_status(self._call(codec.Msg.GET_STATUS, b"").reply.payload)

    def read_inputs(self) -> dict[str, bool]:
        bits = codec.parse_u8(self._call(codec.Msg.GET_INPUTS, b"").reply.payload, "GET_INPUTS")
        return {n: bool(bits & (1 << b)) for n, b in codec.INPUT_BITS.items()}

    def clear_faults(self, names: set[str] | frozenset[str] | None = None) -> frozenset[str]:
        """Acknowledge latched faults (all by default); returns those still latched (cause present)."""
        mask = set(codec.FAULT_BITS) if names is None else set(names)
        payload = codec.pack_clear_faults(mask)
        remaining = codec.parse_u16(self._call(codec.Msg.CLEAR_FAULTS, payload).reply.payload, "CLEAR")
        return codec.names_of(remaining, codec.FAULT_BITS)

    def set_watchdog(self, timeout_ms: int) -> None:
        self._call(codec.Msg.SET_WATCHDOG, codec.pack_set_watchdog(timeout_ms))
        self.watchdog_ms = timeout_ms

    def ping(self) -> float:
        """One HEARTBEAT; adds a clock sample and returns the round trip in seconds."""
        ex = self._call(codec.Msg.HEARTBEAT, b"")
        self.clock.add(ex.t_sent_s, ex.t_recv_s, codec.parse_heartbeat(ex.reply.payload))
        return ex.round_trip_s

    def events(self) -> list[codec.BoardEvent]:
        """Asynchronous events received since the last call (interlock, watchdog, faults, boot)."""
        out = list(self._events)
        self._events.clear()
        return out

    @property
    def link(self) -> SerialLink:
        return self._link

    # --- internals ------------------------------------------------------------------------------------

    def _call(self, msg: codec.Msg, payload: bytes, *, idempotent: bool | None = None) -> Exchange:
        if self._closed and msg is not codec.Msg.SET_LASER:
            raise CommError("board is closed", device=DEVICE)
        repeatable = msg in codec.IDEMPOTENT if idempotent is None else idempotent
        attempts = self.max_attempts if repeatable else 1
        last: CommError | None = None
        for _ in range(attempts):
            try:
                self._ensure_connected()
                return self._exchange_once(msg, payload)
            except CommError as exc:
                if "error" in exc.detail:
                    raise  # the board answered with an error reply: repeating changes nothing
                last = exc
        assert last is not None
        raise CommError(
            f"{msg.name}: no valid reply after {attempts} attempt(s): {last.message}",
            device=DEVICE,
            detail={"command": msg.name, "attempts": attempts, **last.detail},
        ) from last

    def _exchange_once(self, msg: codec.Msg, payload: bytes) -> Exchange:
        ex = self._link.exchange(msg, payload, self.timeout_s)
        if ex.reply.msg_type == codec.Msg.ERROR:
            raise self._error_from(msg, codec.parse_error(ex.reply.payload))
        if ex.reply.msg_type != msg | codec.REPLY_FLAG:
            raise CommError(f"{msg.name}: reply of type 0x{ex.reply.msg_type:02X}", device=DEVICE)
        return ex

    def _error_from(self, msg: codec.Msg, err: codec.ErrorReply) -> StationError:
        detail = {"command": msg.name, "error": err.name, "detail": err.detail}
        if err.code == codec.ErrorCode.FAULT_LATCHED:
            faults = codec.names_of(err.detail, codec.FAULT_BITS)
            detail["faults"] = sorted(faults)
            return DeviceError(
                f"{msg.name} refused: latched fault(s) {sorted(faults)}", device=DEVICE, detail=detail
            )
        if err.code == codec.ErrorCode.INTERLOCK_OPEN:
            return DeviceError(f"{msg.name} refused: interlock open", device=DEVICE, detail=detail)
        return CommError(f"{msg.name} refused by the board: {err.name}", device=DEVICE, detail=detail)

    def _ensure_connected(self) -> None:
        if self._link.connected:
            return
        with self._session:
            if self._link.connected:
                return
            log.info("reconnecting to %s", self.url)
            self._link.open()
            self._setup_session()

    def _exchange_retry(self, msg: codec.Msg, payload: bytes) -> Exchange:
        last: CommError | None = None
        for _ in range(self.max_attempts):
            try:
                return self._exchange_once(msg, payload)
            except CommError as exc:
                if "error" in exc.detail:
                    raise
                last = exc
        assert last is not None
        raise last

    def _setup_session(self) -> None:
        """HELLO, IDENTIFY, watchdog, clock burst and trigger counter: run on every (re)connection."""
        hello = codec.parse_hello(self._exchange_retry(codec.Msg.HELLO, codec.pack_hello()).reply.payload)
        lo, hi = codec.SUPPORTED_VERSIONS
        if not lo <= hello.version <= hi:
            self._link.close()
            raise CommError(
                f"board chose protocol {hello.version}, driver speaks {lo}..{hi}",
                device=DEVICE,
                detail={"board_min": hello.board_min, "board_max": hello.board_max},
            )
        self.protocol_version = hello.version
        self.identity = codec.parse_identity(self._exchange_retry(codec.Msg.IDENTIFY, b"").reply.payload)
        self._exchange_retry(codec.Msg.SET_WATCHDOG, codec.pack_set_watchdog(self.watchdog_ms))
        self._armed = None
        self.clock.reset()
        for _ in range(CLOCK_BURST):
            ex = self._exchange_retry(codec.Msg.HEARTBEAT, b"")
            self.clock.add(ex.t_sent_s, ex.t_recv_s, codec.parse_heartbeat(ex.reply.payload))
        last = codec.parse_trigger(self._exchange_retry(codec.Msg.LAST_TRIGGER, b"").reply.payload)
        self._last_trigger_id = last.trigger_id
        status = codec.parse_status(self._exchange_retry(codec.Msg.GET_STATUS, b"").reply.payload)
        self.faults_at_connect = status.faults
        self.heartbeat_error = None

    def _ensure_armed(self, pulse_width_us: int, strobe_us: int) -> None:
        wanted = codec.ArmState(pulse_width_us, strobe_us, BOTH_LINES)
        if self._armed == wanted and self._link.connected:
            return
        try:
            payload = codec.pack_arm(pulse_width_us, strobe_us, BOTH_LINES)
        except codec.CodecError as exc:
            raise DeviceError(str(exc), device=DEVICE) from exc
        self._armed = None
        armed = codec.parse_arm(self._call(codec.Msg.ARM, payload).reply.payload)
        if armed != wanted:
            raise DeviceError(f"board armed {armed}, asked for {wanted}", device=DEVICE)
        self._armed = armed

    def _fire(self) -> codec.TriggerReply:
        """FIRE once. BUSY (the board refused, nothing fired) waits out the pulse and asks once more."""
        previous_id = self._last_trigger_id
        for attempt in (1, 2):
            try:
                return codec.parse_trigger(self._call(codec.Msg.FIRE, b"", idempotent=False).reply.payload)
            except CommError as exc:
                refused = exc.detail.get("error")
                if refused == "BUSY" and attempt == 1:
                    time.sleep(min(int(exc.detail.get("detail", 0)), 65535) * 1e-6 + 1e-4)
                    continue
                if refused is not None:
                    raise  # an error reply: the board did not fire
                return self._recover_fire(previous_id, exc)
        raise AssertionError("unreachable")

    def _recover_fire(self, previous_id: int, exc: CommError) -> codec.TriggerReply:
        """A FIRE whose reply was lost: LAST_TRIGGER tells whether the pulse went out (never re-fire)."""
        try:
            last = codec.parse_trigger(self._call(codec.Msg.LAST_TRIGGER, b"").reply.payload)
        except CommError:
            raise exc from None
        if last.trigger_id != previous_id and last.trigger_id != 0:
            log.warning("FIRE reply lost; trigger %d recovered with LAST_TRIGGER", last.trigger_id)
            return last
        raise CommError(
            "FIRE: no reply and the board fired no pulse",
            device=DEVICE,
            detail={"previous_trigger_id": previous_id, **exc.detail},
        ) from exc

    def _heartbeat_loop(self) -> None:
        period_s = self.heartbeat_ms / 1000.0
        while not self._stop.wait(period_s):
            try:
                self.ping()
                self.heartbeat_error = None
            except StationError as exc:
                self.heartbeat_error = exc
                log.debug("heartbeat failed: %s", exc)

    def _event_frame(self, frame: codec.Frame) -> None:
        try:
            event = codec.parse_event(frame)
        except codec.CodecError as exc:
            log.warning("bad event frame: %s", exc)
            return
        self._events.append(event)
        if event.kind in ("watchdog", "interlock"):
            log.warning("board event %s (value %d)", event.kind, event.value)
        if self._on_event is not None:
            self._on_event(event)

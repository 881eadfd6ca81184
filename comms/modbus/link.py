"""Modbus TCP server and RTU slave: the unit as a SCADA outstation (register map: register_map.py,
docs/modbus.md).

pymodbus 3.16 runs in a background thread with its own asyncio loop. Both servers share one
register image, kept here: ``publish`` updates it from the daemon's thread, the SimDevice action
copies it into pymodbus' block on every read, so a master always reads the latest values.

Writes (FC06/FC16) go through the SimDevice action, which answers before pymodbus touches a
register: config registers become one ``services.set_config(changes, source)`` call (the same
validate -> apply -> persist -> audit path as every other source), so a write across several
registers is all-or-nothing. Exception codes:

    01 ILLEGAL_FUNCTION     function code not supported (only 03, 04, 06, 16 are); a config
                            write while locked (the spec's "server in the wrong state for this
                            request"); any unlock write while links.modbus.unlock_code = 0
    02 ILLEGAL_ADDRESS      outside the map, read-only register, half of a 32-bit value, or
                            unlock/acknowledge mixed with other registers in one write
    03 ILLEGAL_DATA_VALUE   rejected by the config validator (out of range, ordering), wrong
                            unlock code, acknowledging a sequence number not yet issued,
                            malformed request (count 0 or > 125, byte count mismatch)
    04 SERVER_DEVICE_FAILURE  an internal error (logged); nothing changed
    06 SERVER_DEVICE_BUSY   unlock refused for 60 s after 5 wrong codes in a row
    0B GATEWAY_TARGET_FAILED_TO_RESPOND   (TCP) a unit id other than links.modbus_tcp.unit_id

Write access (the unlock register) belongs to one master: a TCP client's IP address, or the RTU
line; five wrong codes lock the unlock register of that transport for a minute.

On RTU a request for another unit id (or broadcast, id 0) gets no answer at all: the line is
shared, another slave owns that address. pymodbus' own handling of an unknown id (a traceback,
then SERVER_DEVICE_FAILURE) is never reached: a catch-all device (id 0) refuses such requests, and
every request class checks its unit id before it touches the datastore.

Three pymodbus 3.16 behaviours are corrected here (each has a test): pipelined TCP requests were
dropped after the first (_TcpHandler), RTU line noise could leave the server deaf to retries
(_RtuHandler: silence resynchronises), and a vanished serial port left a dead server that
reported nothing (the link reopens it).
"""
from __future__ import annotations

import asyncio
import contextvars
import logging
import math
import re
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import (ReadHoldingRegistersRequest,
                                           ReadHoldingRegistersResponse,
                                           ReadInputRegistersRequest, ReadInputRegistersResponse,
                                           WriteMultipleRegistersRequest,
                                           WriteMultipleRegistersResponse,
                                           WriteSingleRegisterRequest,
                                           WriteSingleRegisterResponse)
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from pipeline.events import parse_level
from pipeline.finite import finite_or_none
from pipeline.schema import ConfigError
from pipeline.unit_config import ModbusRtuSection, ModbusSection, ModbusTcpSection

from .. import register_map as rm
from ..link import Link, UnitServices

log = logging.getLogger(__name__)

SOURCE_TCP = "modbus-tcp"
SOURCE_RTU = "modbus-rtu"
MAX_UNLOCK_FAILURES = 5
MAX_TRACKS = 1000
UNLOCK_LOCKOUT_S = 60.0


# -- small helpers -------------------------------------------------------------------------------
class _Every:
    """Rate limit for log lines a peer can provoke at will (scans, fuzzing): at most ``burst``
    lines per key in each ``period_s``."""

    def __init__(self, period_s: float = 60.0, burst: int = 5):
        self.period_s = period_s
        self.burst = burst
        self._window: dict[str, tuple[float, int]] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str) -> int | None:
        """None: stay quiet; else log now (the value = lines suppressed before this one)."""
        now = time.monotonic()
        with self._lock:
            start, n = self._window.get(key, (now, 0))
            if now - start >= self.period_s:
                start, n = now, 0
            if n >= self.burst:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                self._window[key] = (start, n)
                return None
            self._window[key] = (start, n + 1)
            return self._suppressed.pop(key, 0)


class _QuietPymodbus(logging.Filter):
    """pymodbus logs some peer errors at ERROR with a dump of recent frames (e.g. a non-zero
    MBAP protocol id); a peer can provoke those at wire speed. Keep the first line, drop the
    dump, and let each kind through at most once a minute."""

    def __init__(self) -> None:
        super().__init__("towerwatch-modbus")
        self._every = _Every(60.0, burst=3)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        msg = record.getMessage()
        cut = msg.find("\n>>>>>")
        if cut >= 0:
            record.msg, record.args = msg[:cut], None
            msg = record.msg
        suppressed = self._every(re.sub(r"\d+", "#", msg)[:32])
        if suppressed is None:
            return False
        if suppressed:
            record.msg, record.args = f"{msg} ({suppressed} similar suppressed)", None
        return True


_PYMODBUS_LOGGER = logging.getLogger("pymodbus.logging")


def _install_log_filter() -> None:
    if not any(isinstance(f, _QuietPymodbus) for f in _PYMODBUS_LOGGER.filters):
        _PYMODBUS_LOGGER.addFilter(_QuietPymodbus())


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


# -- pymodbus request handling: only FC 03/04/06/16, unit id checked first -----------------------
async def _refuse_foreign(context: Any, device_id: int, function_code: int) -> ModbusPDU | None:
    """An exception response when ``device_id`` is not this unit (the catch-all device id 0
    answers the probe with an exception code, or raises NoSuchIdException on RTU: no answer)."""
    probe = await context.async_getValues(device_id, 4, 0, 1)
    if isinstance(probe, ExcCodes):
        return ExceptionResponse(function_code, probe)
    return None


def _guarded(base: type[ModbusPDU]) -> type[ModbusPDU]:
    class Guarded(base):  # type: ignore[misc, valid-type]
        async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
            refused = await _refuse_foreign(context, device_id, self.function_code)
            return refused or await super().datastore_update(context, device_id)

    Guarded.__name__ = Guarded.__qualname__ = f"Guarded{base.__name__}"
    return Guarded


class _Refused(ModbusPDU):
    """A request this unit answers with an exception: unsupported function code or malformed."""

    def __init__(self, function_code: int, code: ExcCodes):
        super().__init__()
        self.function_code = function_code & 0x7F
        self.code = code

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        refused = await _refuse_foreign(context, device_id, self.function_code)
        return refused or ExceptionResponse(self.function_code, self.code)


class _RequestDecoder(DecodePDU):
    """The server's request decoder, narrowed to the four function codes of the map. A
    malformed request becomes ILLEGAL_DATA_VALUE and an unsupported function code
    ILLEGAL_FUNCTION, both after the unit-id check; on RTU an unsupported function code cannot be
    framed and is skipped (no answer)."""

    REQUESTS = ((ReadHoldingRegistersRequest, ReadHoldingRegistersResponse),
                (ReadInputRegistersRequest, ReadInputRegistersResponse),
                (WriteSingleRegisterRequest, WriteSingleRegisterResponse),
                (WriteMultipleRegistersRequest, WriteMultipleRegistersResponse))

    def __init__(self) -> None:
        super().__init__(True)
        self.pdu_table = {req.function_code: (_guarded(req), resp) for req, resp in self.REQUESTS}

    def lookupPduClass(self, data: bytes) -> type[ModbusPDU] | None:
        entry = self.pdu_table.get(int(data[1])) if len(data) > 1 else None
        return entry[0] if entry else None

    def decode(self, frame: bytes) -> ModbusPDU | None:
        if not frame:
            return None
        function_code = int(frame[0])
        entry = self.pdu_table.get(function_code)
        if entry is None:
            return _Refused(function_code, ExcCodes.ILLEGAL_FUNCTION)
        pdu = entry[0]()
        try:
            pdu.decode(frame[1:])
        except (ValueError, IndexError, struct.error):
            return _Refused(function_code, ExcCodes.ILLEGAL_VALUE)
        return pdu


class _RtuHandler(ServerRequestHandler):
    """pymodbus' RTU server keeps a partial frame in its buffer until more bytes complete it, so
    line noise that looks like the start of a long frame swallows the master's next requests.
    On a serial line silence ends a frame (t3.5, Modbus over Serial Line 2.5.1.1): after a gap
    of ``silence_s`` (50 ms) the buffer starts afresh. The gap is far above t3.5 because USB
    adapters deliver one frame in pieces up to ~16 ms apart; a master's retry after its response
    timeout always comes after such a gap."""

    silence_s = 0.05

    def datagram_received(self, data: bytes, addr: tuple | None) -> None:
        now = time.monotonic()
        if self.recv_buffer and now - getattr(self, "_last_rx", now) > self.silence_s:
            self.recv_buffer = b""
        self._last_rx = now
        super().datagram_received(data, addr)


# the TCP master whose request is being answered (its IP address): write access is per master
_PEER: contextvars.ContextVar[str | None] = contextvars.ContextVar("modbus_peer", default=None)


class _TcpHandler(ServerRequestHandler):
    """pymodbus decodes one frame per received chunk, keeps one request slot and empties its
    receive buffer whenever it sends: of several requests in one TCP segment only the first was
    answered. Modbus/TCP lets a client have several transactions outstanding (SCADA drivers
    with "max concurrent requests" > 1 do), so here requests wait in the receive buffer and are
    answered in order, one at a time."""

    _busy = False

    def send(self, data: bytes, addr: tuple | None = None) -> None:
        pending = self.recv_buffer
        super().send(data, addr)  # empties recv_buffer
        self.recv_buffer = pending + self.recv_buffer

    def callback_data(self, data: bytes, addr: tuple | None = None) -> int:
        if self._busy:
            return 0  # keep the bytes until the request in hand is answered
        used = super().callback_data(data, addr)
        if self.last_pdu:
            self._busy = True
        return used

    async def handle_request(self) -> None:
        token = _PEER.set(self._peer_ip())
        try:
            await super().handle_request()
        finally:
            _PEER.reset(token)
            self._busy = False
            if self.recv_buffer:
                self.datagram_received(b"", self.last_addr)


    def _peer_ip(self) -> str | None:
        try:
            peer = self.transport.get_extra_info("peername")
            return str(peer[0]) if peer else None
        except Exception:
            return None


class _TcpServer(ModbusTcpServer):
    def callback_new_connection(self) -> ServerRequestHandler:
        return _TcpHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


class _RtuServer(ModbusSerialServer):
    def callback_new_connection(self) -> ServerRequestHandler:
        return _RtuHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


# -- the link ------------------------------------------------------------------------------------
@dataclass
class _Transport:
    source: str           # "modbus-tcp" | "modbus-rtu"
    unit_id: int
    describe: str
    build: Callable[[list[SimDevice]], Any]
    server: Any = None
    listening: bool = False
    attempted: bool = False


class ModbusLink(Link):
    """The Modbus outstation: a TCP server and/or an RTU slave serving one register map.

    ``voltage_kv``: the site's line voltage (40015). ``stale_after_s``: without a "state"
    publication for this long the heartbeat stops and STATE_STALE is set (None: never stale).
    ``on_acknowledge(seq, source)``: called (from the Modbus thread; keep it short) when a master
    acknowledges events up to ``seq``.

    State keys read from ``publish("state", ...)`` (all optional; a missing one reads as n/a):
    ``faults`` (list of fault names: register_map.FAULT_BITS gives each its bit in 30002 or
    30025), ``unit_level`` (0..3 or a level name), ``nearest``
    ({distance_m, d_low_m, hazard_class, track_id} or None), ``track_count``,
    ``last_event_seq``, ``last_event_time``, ``fps``, ``latency_ms`` (a number, or the
    Health.snapshot() statistics: p90 is shown), ``temperatures`` ({cpu_c, camera_c}; or
    top-level ``cpu_temp_c``/``camera_temp_c``), ``thresholds_m`` ({alarm, warning, notice}:
    the thresholds in force), ``voltage_kv``; fps, latency and temperatures may also sit under
    ``health``. From the bus's ``comms`` entry: ``storage_ok`` false sets STORAGE_FULL, another
    link not connected sets LINK_DOWN. A fault name without a bit sets OTHER_FAULT.
    """

    name = "modbus"

    def __init__(self, tcp: ModbusTcpSection | None, rtu: ModbusRtuSection | None,
                 modbus: ModbusSection, *, voltage_kv: float | None = None,
                 stale_after_s: float | None = 5.0,
                 on_acknowledge: Callable[[int, str], None] | None = None,
                 start_timeout_s: float = 5.0, stop_timeout_s: float = 5.0,
                 retry_s: float = 5.0, heartbeat_s: float = 1.0):
        self.tcp = tcp if tcp is not None and tcp.enabled else None
        self.rtu = rtu if rtu is not None and rtu.enabled else None
        self.modbus = modbus
        self.stale_after_s = stale_after_s
        self.on_acknowledge = on_acknowledge
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.retry_s = retry_s
        self.heartbeat_s = heartbeat_s
        self._lock = threading.RLock()
        self._ir = rm.blank_table(rm.INPUT)
        self._hr = rm.blank_table(rm.HOLDING)
        self._voltage_kv = voltage_kv
        # what the input registers are computed from
        self._heartbeat = 0
        self._faults = 0            # 30002 as the unit's faults set it (link-set bits added on read)
        self._faults2 = 0           # 30025
        self._unit_level = 0
        self._tracks: dict[Any, tuple[str | None, int]] = {}
        self._snapshot: dict[str, Any] = {}
        self._last_seq = 0          # shown in 30013: the newest seq heard of (event or state)
        self._applied_seq = 0       # the newest alarm event applied to the registers
        self._last_time: float | None = None
        self._raise_seq = 0
        self._acked_seq = 0
        self._last_state: float | None = None
        # write access, per transport
        self._unlocked_until: dict[str, float] = {}
        self._unlock_failures: dict[str, int] = {}
        self._lockout_until: dict[str, float] = {}
        self._services: UnitServices | None = None
        self._transports: list[_Transport] = []
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._running = False
        self._stopped = False
        self._executor: ThreadPoolExecutor | None = None
        self._every = _Every(60.0)
        self._recompute()

    @classmethod
    def from_config(cls, config: Any, **kw: Any) -> "ModbusLink":
        """From a UnitConfig (links.modbus_tcp, links.modbus_rtu, links.modbus)."""
        links = config.links
        return cls(links.modbus_tcp, links.modbus_rtu, links.modbus, **kw)

    # -- Link ----------------------------------------------------------------------------------
    def start(self, services: UnitServices) -> None:
        """Start the enabled servers in a background thread; returns once each has tried to
        listen (at most start_timeout_s). A server that cannot listen (port in use, serial
        adapter missing) is logged and retried every retry_s; connected() is False meanwhile."""
        if self._thread is not None:
            raise RuntimeError("ModbusLink.start called twice")
        _install_log_filter()
        self._services = services
        self._refresh_config()
        self._transports = self._make_transports()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="modbus-config")
        self._loop = asyncio.new_event_loop()
        self._stop_event = asyncio.Event()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="modbus-link", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            log.warning("modbus: servers not up after %.1f s; still trying", self.start_timeout_s)

    def stop(self) -> None:
        """Shut the servers down and end the thread (bounded by stop_timeout_s); idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._running = False
        thread, loop, stop_event = self._thread, self._loop, self._stop_event
        if thread is not None:
            if loop is not None and stop_event is not None and not loop.is_closed():
                try:
                    loop.call_soon_threadsafe(stop_event.set)
                except RuntimeError:  # the loop closed meanwhile
                    pass
            thread.join(self.stop_timeout_s)
            if thread.is_alive():
                log.error("modbus: server thread did not stop within %.1f s", self.stop_timeout_s)
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)

    def connected(self) -> bool:
        """True while at least one transport serves the registers (a master can read them).
        One enabled transport down sets status bit LINK_DOWN; ``transports()`` tells which."""
        return self._running and any(t.listening for t in self._transports)

    def transports(self) -> dict[str, bool]:
        """Each enabled transport ("modbus-tcp", "modbus-rtu") and whether it serves now."""
        return {t.source: t.listening for t in self._transports}

    def publish(self, topic: str, payload: dict[str, Any] | bytes,
                attachment: dict[str, Any] | None = None) -> bool:
        """Update the register image. True while running (the registers now show it)."""
        if not self._running:
            return False
        try:
            if topic == "state" and isinstance(payload, dict):
                self._apply_state(payload)
            elif topic == "alarm" and isinstance(payload, dict):
                self._apply_alarm(payload)
            elif topic == "config":
                self._refresh_config()
        except Exception as exc:  # a bad payload must not take the link down
            if (n := self._every(f"publish {topic}")) is not None:
                log.warning("modbus: cannot show %s payload: %s%s", topic, exc,
                            f" ({n} similar suppressed)" if n else "")
        return True

    # -- the image -----------------------------------------------------------------------------
    def registers(self, table: str) -> list[int]:
        """A copy of the register image (``register_map.INPUT`` or ``HOLDING``)."""
        with self._lock:
            return list(self._ir if table == rm.INPUT else self._hr)

    def _apply_state(self, state: dict[str, Any]) -> None:
        with self._lock:
            names = state.get("faults") or ()
            words = rm.fault_words(names if isinstance(names, (list, tuple)) else (names,))
            faults = words["status"]
            comms = _dict(state.get("comms"))
            if comms.get("storage_ok") is False:
                faults |= 1 << rm.StatusBit.STORAGE_FULL
            if any(not _dict(v).get("connected", True) for k, v in _dict(comms.get("links")).items()
                   if k != self.name):
                faults |= 1 << rm.StatusBit.LINK_DOWN
            self._faults = faults
            self._faults2 = words["status2"]
            level = parse_level(state.get("unit_level"), clamp=True, default=None)
            if level is not None:
                self._unit_level = level
            if state.get("track_count") == 0:
                self._tracks.clear()  # nothing tracked: no category can be at a level
            seq = state.get("last_event_seq")
            if isinstance(seq, int) and not isinstance(seq, bool) and seq > self._last_seq:
                self._last_seq = seq
                self._last_time = finite_or_none(state.get("last_event_time"))
            if (kv := finite_or_none(state.get("voltage_kv"))) is not None:
                self._voltage_kv = kv
                rm.put(self._hr, rm.point(rm.HOLDING, "voltage_class_kv"), kv)
            self._snapshot = dict(state)
            self._last_state = time.monotonic()
            self._recompute()

    def _apply_alarm(self, event: dict[str, Any]) -> None:
        seq = event.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
            raise ValueError(f"alarm event without a valid seq: {seq!r}")
        level = parse_level(event.get("level"), clamp=True, default=None)
        if level is None:
            raise ValueError(f"alarm event {seq}: bad level {event.get('level')!r}")
        with self._lock:
            if seq <= self._applied_seq:
                return  # a replay of what the registers already show
            self._applied_seq = seq
            if seq >= self._last_seq:
                self._last_seq = seq
                self._last_time = finite_or_none(event.get("time"))
            if event.get("scope") == "unit":
                self._unit_level = level
                previous = parse_level(event.get("previous_level"), clamp=True, default=None)
                if previous is not None and level > previous:
                    self._raise_seq = seq
            elif event.get("scope") == "track":
                tid = event.get("track_id")
                self._tracks.pop(tid, None)
                if level > 0:
                    self._tracks[tid] = (event.get("hazard_class"), level)
                    while len(self._tracks) > MAX_TRACKS:  # a track whose clear never came
                        self._tracks.pop(next(iter(self._tracks)))
            self._recompute()

    def _status_bits(self, now: float) -> int:
        bits = self._faults
        if self._running and not all(t.listening for t in self._transports):
            bits |= 1 << rm.StatusBit.LINK_DOWN
        if self._stale(now):
            bits |= 1 << rm.StatusBit.STATE_STALE
        if any(until > now for until in self._unlocked_until.values()):
            bits |= 1 << rm.StatusBit.WRITES_UNLOCKED
        return bits

    def _stale(self, now: float) -> bool:
        if self.stale_after_s is None:
            return False
        return self._last_state is None or now - self._last_state > self.stale_after_s

    def _alarm_bits(self) -> int:
        bits = 0
        for lvl, bit in ((1, rm.AlarmBit.LEVEL_NOTICE), (2, rm.AlarmBit.LEVEL_WARNING),
                         (3, rm.AlarmBit.LEVEL_ALARM)):
            if self._unit_level >= lvl:
                bits |= 1 << bit
        if self._raise_seq > self._acked_seq:
            bits |= 1 << rm.AlarmBit.UNACKNOWLEDGED
        for hazard_class, lvl in self._tracks.values():
            if lvl >= 2:
                bits |= 1 << rm.class_category(hazard_class)
        return bits

    def _recompute(self) -> None:
        """All input registers from the current state (under self._lock)."""
        s = self._snapshot
        ir = self._ir
        P = partial(rm.point, rm.INPUT)
        now = time.monotonic()
        rm.put(ir, P("heartbeat"), self._heartbeat)
        rm.put(ir, P("status"), self._status_bits(now))
        rm.put(ir, P("unit_level"), self._unit_level)
        rm.put(ir, P("active_alarms"), self._alarm_bits())
        nearest = s.get("nearest") if isinstance(s.get("nearest"), dict) else None
        n = nearest or {}
        distance = finite_or_none(n.get("distance_m"))
        d_low = finite_or_none(n.get("d_low_m"))
        rm.put(ir, P("nearest_distance_m"), distance)
        rm.put(ir, P("nearest_distance_dm"), distance)
        rm.put(ir, P("nearest_d_low_dm"), d_low)
        rm.put(ir, P("nearest_class"), rm.class_code(n.get("hazard_class")) if nearest else None)
        tid = n.get("track_id")
        rm.put(ir, P("nearest_track_id"),
               tid if isinstance(tid, int) and not isinstance(tid, bool) and tid >= 0 else None)
        rm.put(ir, P("track_count"), finite_or_none(s.get("track_count")))
        rm.put(ir, P("last_event_seq"), self._last_seq or None)
        rm.put(ir, P("last_event_time"), self._last_time)
        health = _dict(s.get("health"))
        figure = lambda key: s.get(key, health.get(key))  # noqa: E731
        rm.put(ir, P("fps"), finite_or_none(figure("fps")))
        latency = figure("latency_ms")
        if isinstance(latency, dict):  # Health.snapshot() windowed statistics
            latency = next((latency[k] for k in ("p90", "p50", "max")
                            if finite_or_none(latency.get(k)) is not None), None)
        rm.put(ir, P("latency_ms"), finite_or_none(latency))
        temps = _dict(s.get("temperatures"))
        rm.put(ir, P("cpu_temp"), finite_or_none(temps.get("cpu_c", figure("cpu_temp_c"))))
        rm.put(ir, P("camera_temp"), finite_or_none(temps.get("camera_c", figure("camera_temp_c"))))
        thr = _dict(s.get("thresholds_m"))
        rm.put(ir, P("alarm_threshold_dm"), finite_or_none(thr.get("alarm")))
        rm.put(ir, P("warning_threshold_dm"), finite_or_none(thr.get("warning")))
        rm.put(ir, P("notice_threshold_dm"), finite_or_none(thr.get("notice")))
        rm.put(ir, P("map_version"), rm.MAP_VERSION)
        rm.put(ir, P("status2"), self._faults2)
        rm.put(self._hr, rm.point(rm.HOLDING, "acknowledge"), self._acked_seq)

    def _refresh_config(self) -> None:
        services = self._services
        if services is None:
            return
        config = services.get_config()
        with self._lock:
            rm.encode_config(self._hr, config, self._voltage_kv)

    def _tick(self) -> None:
        with self._lock:
            if not self._stale(time.monotonic()):
                self._heartbeat = (self._heartbeat + 1) & 0xFFFF
            self._recompute()

    # -- requests (on the server loop) ---------------------------------------------------------
    def _fill(self, function_code: int, start: int, registers: list[int], source: str) -> None:
        with self._lock:
            if function_code == 4:
                # the time-dependent bits (stale, unlocked, transport down) as of this read
                rm.put(self._ir, rm.point(rm.INPUT, "status"), self._status_bits(time.monotonic()))
                image = self._ir
            else:
                image = list(self._hr)
                rm.put(image, rm.point(rm.HOLDING, "unlock"), self._unlock_left(source))
            registers[:len(image)] = image  # both blocks start at address 0 (start == 0)

    @staticmethod
    def _who(source: str) -> str:
        """Whose write access: the RTU line, or one TCP master (by IP address)."""
        peer = _PEER.get()
        return f"{source} {peer}" if peer else source

    def _unlock_left(self, source: str) -> int:
        left = self._unlocked_until.get(self._who(source), 0.0) - time.monotonic()
        return max(0, math.ceil(left)) if left > 0 else 0

    async def _action(self, source: str, function_code: int, start: int, address: int,
                      count: int, registers: list[int], values: list[int] | list[bool] | None
                      ) -> ExcCodes | None:
        try:
            if values is None:
                self._fill(function_code, start, registers, source)
                return None
            if function_code not in (6, 16):
                return ExcCodes.ILLEGAL_FUNCTION
            code = await self._write(source, address, [int(v) for v in values])
            if code is None:
                with self._lock:  # what pymodbus stores now: the image, not the raw request
                    image = list(self._hr)
                    rm.put(image, rm.point(rm.HOLDING, "unlock"), self._unlock_left(source))
                    values[:] = image[address:address + len(values)]  # type: ignore[index]
            return code
        except Exception as exc:  # never a traceback per request; nothing was changed
            log.error("%s: request fc %d at %d failed: %s: %s", source, function_code, address,
                      type(exc).__name__, exc)
            return ExcCodes.DEVICE_FAILURE

    async def _foreign(self, source: str, function_code: int, start: int, address: int,
                       count: int, registers: list[int], values: Any) -> ExcCodes | None:
        """Catch-all device: any unit id that is not ours."""
        if (n := self._every(f"{source} foreign")) is not None:
            log.info("%s: refused a request for another unit id%s", source,
                     f" ({n} more since)" if n else "")
        if source == SOURCE_RTU:
            raise NoSuchIdException("not this unit")  # ignore_missing_devices: no answer
        return ExcCodes.GATEWAY_NO_RESPONSE

    async def _write(self, source: str, address: int, values: list[int]) -> ExcCodes | None:
        try:
            parts = rm.split_write(address, values)
        except rm.WriteRefused as exc:
            self._refused(source, exc.reason, ExcCodes(exc.code))
            return ExcCodes(exc.code)
        first = parts[0][0]
        if first.name == "unlock":
            return self._unlock(source, first.decode_raw(parts[0][1]))
        if first.name == "acknowledge":
            return self._acknowledge(source, first.decode_raw(parts[0][1]))
        now = time.monotonic()
        if self._unlocked_until.get(self._who(source), 0.0) <= now:
            self._refused(source, "write while locked", ExcCodes.ILLEGAL_FUNCTION)
            return ExcCodes.ILLEGAL_FUNCTION
        with self._lock:
            changes = rm.decode_changes(parts, self._hr)
        if not changes:
            return None
        services = self._services
        if services is None:
            return ExcCodes.DEVICE_FAILURE
        loop = asyncio.get_running_loop()
        try:
            new_config = await loop.run_in_executor(self._executor, services.set_config, changes, source)
        except ConfigError as exc:
            self._refused(source, f"config {changes}: {exc}", ExcCodes.ILLEGAL_VALUE)
            return ExcCodes.ILLEGAL_VALUE
        log.info("%s: config changed: %s", self._who(source), changes)
        if isinstance(new_config, dict):
            with self._lock:
                rm.encode_config(self._hr, new_config, self._voltage_kv)
        else:
            self._refresh_config()
        return None

    def _refused(self, source: str, reason: str, code: ExcCodes) -> None:
        if (n := self._every(f"{source} refused {int(code)}")) is not None:
            log.info("%s: write refused: %s%s", source, reason, f" ({n} more since)" if n else "")

    def _unlock(self, source: str, value: int) -> ExcCodes | None:
        now = time.monotonic()
        with self._lock:
            if value == 0:
                self._unlocked_until.pop(self._who(source), None)
                self._recompute()
                return None
            if self.modbus.unlock_code == 0:
                self._refused(source, "unlock: Modbus writes are disabled (unlock_code = 0)",
                              ExcCodes.ILLEGAL_FUNCTION)
                return ExcCodes.ILLEGAL_FUNCTION
            if self._lockout_until.get(source, 0.0) > now:
                self._refused(source, "unlock: too many wrong codes, locked out", ExcCodes.DEVICE_BUSY)
                return ExcCodes.DEVICE_BUSY
            if value != self.modbus.unlock_code:
                failures = self._unlock_failures.get(source, 0) + 1
                self._unlock_failures[source] = failures
                if failures >= MAX_UNLOCK_FAILURES:
                    self._unlock_failures[source] = 0
                    self._lockout_until[source] = now + UNLOCK_LOCKOUT_S
                    log.warning("%s: %d wrong unlock codes; unlock refused for %.0f s", source,
                                failures, UNLOCK_LOCKOUT_S)
                else:
                    self._refused(source, "unlock: wrong code", ExcCodes.ILLEGAL_VALUE)
                return ExcCodes.ILLEGAL_VALUE
            self._unlock_failures[source] = 0
            self._unlocked_until[self._who(source)] = now + self.modbus.unlock_timeout_s
            self._recompute()
        log.info("%s: writes unlocked for %.0f s", self._who(source), self.modbus.unlock_timeout_s)
        return None

    def _acknowledge(self, source: str, seq: int) -> ExcCodes | None:
        with self._lock:
            if seq > self._last_seq:
                self._refused(source, f"acknowledge {seq}: no such event yet (last {self._last_seq})",
                              ExcCodes.ILLEGAL_VALUE)
                return ExcCodes.ILLEGAL_VALUE
            if seq <= self._acked_seq:
                return None
            self._acked_seq = seq
            self._recompute()
        log.info("%s: events up to %d acknowledged", source, seq)
        if self.on_acknowledge is not None:
            try:
                self.on_acknowledge(seq, source)
            except Exception as exc:  # the daemon's problem; the ack itself stands
                log.error("%s: on_acknowledge failed: %s", source, exc)
        return None

    # -- the server thread ---------------------------------------------------------------------
    def _devices(self, transport: _Transport) -> list[SimDevice]:
        bits = [SimData(0, datatype=DataType.BITS)]
        holding = [SimData(p.address, values=[0] * p.width, datatype=DataType.REGISTERS,
                           readonly=not p.writable) for p in rm.HOLDING_POINTS]
        inputs = [SimData(0, values=[0] * rm.TABLE_SIZE[rm.INPUT], datatype=DataType.REGISTERS)]
        ours = SimDevice(id=transport.unit_id, simdata=(list(bits), list(bits), holding, inputs),
                         action=partial(self._action, transport.source))
        word = [SimData(0, values=[0], datatype=DataType.REGISTERS)]
        foreign = SimDevice(id=0, simdata=(list(bits), list(bits), list(word), list(word)),
                            action=partial(self._foreign, transport.source))
        return [ours, foreign]

    def _make_transports(self) -> list[_Transport]:
        out = []
        if self.tcp is not None:
            tcp = self.tcp
            out.append(_Transport(SOURCE_TCP, tcp.unit_id, f"TCP {tcp.host}:{tcp.port}",
                                  lambda devs: _TcpServer(
                                      devs, address=(tcp.host, tcp.port), framer=FramerType.SOCKET,
                                      ignore_missing_devices=False)))
        if self.rtu is not None:
            rtu = self.rtu
            out.append(_Transport(SOURCE_RTU, rtu.unit_id, f"RTU {rtu.port} {rtu.baudrate} "
                                  f"8{rtu.parity}{rtu.stopbits}",
                                  lambda devs: _RtuServer(
                                      devs, framer=FramerType.RTU, port=rtu.port,
                                      baudrate=rtu.baudrate, parity=rtu.parity,
                                      stopbits=rtu.stopbits, bytesize=8,
                                      ignore_missing_devices=True)))
        if not out:
            log.info("modbus: neither TCP nor RTU is enabled")
        return out

    def _run(self) -> None:
        loop = self._loop
        try:
            asyncio.set_event_loop(loop)
            loop.run_until_complete(self._main())
        except Exception as exc:
            log.error("modbus: server loop ended: %s: %s", type(exc).__name__, exc)
        finally:
            try:
                pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
                for task in pending:
                    task.cancel()
                if pending:
                    loop.run_until_complete(asyncio.wait(pending, timeout=1.0))
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()
                self._ready.set()

    async def _main(self) -> None:
        if self._stopped:
            return
        tasks = [asyncio.create_task(self._serve(t), name=f"modbus {t.source}")
                 for t in self._transports]
        tasks.append(asyncio.create_task(self._heartbeat_task(), name="modbus heartbeat"))
        if not self._transports:
            self._ready.set()
        await self._stop_event.wait()
        for t in self._transports:
            if t.server is not None:
                try:
                    await asyncio.wait_for(t.server.shutdown(), 2.0)
                except Exception as exc:
                    log.warning("modbus: %s shutdown: %s", t.describe, exc)
                t.server, t.listening = None, False
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def _serve(self, transport: _Transport) -> None:
        failures = 0
        while not self._stop_event.is_set():
            if transport.server is None:
                server = None
                try:
                    server = transport.build(self._devices(transport))
                    server.decoder = _RequestDecoder()
                    await server.serve_forever(background=True)
                    was_up = self.connected()
                    transport.server, transport.listening = server, True
                    if not was_up and self.on_reconnect is not None:
                        try:
                            self.on_reconnect()
                        except Exception as exc:
                            log.error("modbus: on_reconnect failed: %s", exc)
                    failures = 0
                    log.info("modbus: serving %s, unit id %d", transport.describe, transport.unit_id)
                except Exception as exc:
                    failures += 1
                    if failures == 1 or failures % 60 == 0:
                        log.error("modbus: cannot serve %s (attempt %d): %s; retrying every %.0f s",
                                  transport.describe, failures, exc, self.retry_s)
                    if server is not None:
                        try:
                            await server.shutdown()
                        except Exception:
                            pass
                finally:
                    transport.attempted = True
                    if all(t.attempted for t in self._transports):
                        self._ready.set()
            try:
                await asyncio.wait_for(self._stop_event.wait(), self.retry_s)
            except asyncio.TimeoutError:
                pass
            if self._stop_event.is_set():
                return
            if transport.server is not None and not self._alive(transport):
                # a USB serial adapter unplugged or reset: pymodbus only logs it at debug level
                # and keeps a dead server; drop it and open the port again
                log.error("modbus: %s lost; reopening every %.0f s", transport.describe, self.retry_s)
                server, transport.server, transport.listening = transport.server, None, False
                try:
                    await asyncio.wait_for(server.shutdown(), 2.0)
                except Exception:
                    pass

    @staticmethod
    def _alive(transport: _Transport) -> bool:
        server = transport.server
        if transport.source == SOURCE_RTU:
            return bool(getattr(server, "active_connections", None))  # the open serial port
        return getattr(server, "transport", None) is not None  # the listening socket

    async def _heartbeat_task(self) -> None:
        period = self.heartbeat_s
        next_at = time.monotonic() + period
        while not self._stop_event.is_set():
            delay = max(0.0, next_at - time.monotonic())
            try:
                await asyncio.wait_for(self._stop_event.wait(), delay)
                return
            except asyncio.TimeoutError:
                pass
            next_at += period
            if next_at < time.monotonic():  # the loop was held up: don't burst
                next_at = time.monotonic() + period
            try:
                self._tick()
                self._refresh_config()
            except Exception as exc:
                if (n := self._every("tick")) is not None:
                    log.error("modbus: heartbeat tick failed: %s", exc)

"""pymodbus 3.16 as the unit needs it: only FC 03/04/06/16, the unit id checked before the
datastore, and pymodbus behaviours corrected (each has a test in tests/test_modbus.py):

* pipelined TCP requests were dropped after the first (``_TcpHandler``);
* RTU line noise could leave the server deaf to retries (``_RtuHandler``: silence resynchronises);
* pymodbus' own handling of an unknown unit id (a traceback, then SERVER_DEVICE_FAILURE) is never
  reached: every request class checks its unit id before it touches the datastore (``_guarded``).

And the log hygiene a peer could otherwise defeat: ``QuietPymodbus`` keeps pymodbus' peer-error
lines short and rate-limited (``Every`` is the rate limit, link.py and access.py use it too).
``PEER`` is the TCP master whose request is being answered, for the write-access rules.
"""
from __future__ import annotations

import contextvars
import logging
import re
import struct
import threading
import time
from typing import Any

from pymodbus.constants import ExcCodes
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


# -- log hygiene ----------------------------------------------------------------------------------
class Every:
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


class QuietPymodbus(logging.Filter):
    """pymodbus logs some peer errors at ERROR with a dump of recent frames (e.g. a non-zero
    MBAP protocol id); a peer can provoke those at wire speed. Keep the first line, drop the
    dump, and let each kind through at most once a minute."""

    def __init__(self) -> None:
        super().__init__("towerwatch-modbus")
        self._every = Every(60.0, burst=3)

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


def install_log_filter() -> None:
    if not any(isinstance(f, QuietPymodbus) for f in _PYMODBUS_LOGGER.filters):
        _PYMODBUS_LOGGER.addFilter(QuietPymodbus())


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


class RequestDecoder(DecodePDU):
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
PEER: contextvars.ContextVar[str | None] = contextvars.ContextVar("modbus_peer", default=None)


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
        token = PEER.set(self._peer_ip())
        try:
            await super().handle_request()
        finally:
            PEER.reset(token)
            self._busy = False
            if self.recv_buffer:
                self.datagram_received(b"", self.last_addr)


    def _peer_ip(self) -> str | None:
        try:
            peer = self.transport.get_extra_info("peername")
            return str(peer[0]) if peer else None
        except Exception:
            return None


class TcpServer(ModbusTcpServer):
    def callback_new_connection(self) -> ServerRequestHandler:
        return _TcpHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


class RtuServer(ModbusSerialServer):
    def callback_new_connection(self) -> ServerRequestHandler:
        return _RtuHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)

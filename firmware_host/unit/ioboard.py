"""The serial IO board: siren, strobe and relay outputs that follow the alarm level, a heartbeat
for its external hardware watchdog, and the cabinet door / tamper inputs.

Wire protocol (docs/ioboard.md): COBS-framed packets delimited by 0x00, each
``type u8 | seq u8 | payload | CRC-16/CCITT-FALSE (big-endian) over type..payload``.

``IoBoard`` runs one background thread that owns the port: it reads and decodes board frames,
sends SET_OUTPUTS when the requested outputs change (resent until acknowledged) and a
HEARTBEAT every ``heartbeat_s`` carrying the outputs again, so a lost frame heals within a
second. A port that cannot be opened, fails (USB unplugged, pty closed: SerialException /
OSError) or a board that has been silent for ``lost_after_s`` gives ``fault="IO_BOARD_LOST"``;
the thread closes the port and reopens it with backoff, and on recovery the board gets the
current outputs at once. The daemon keeps alarming on Zenoh and Modbus meanwhile.
"""
from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from comms.messages import Fault
from pipeline.events import Level, parse_level

from .sources.backoff import Backoff

log = logging.getLogger(__name__)

IO_BOARD_LOST = Fault.IO_BOARD_LOST

# -- message types -----------------------------------------------------------------------------
SET_OUTPUTS = 0x01      # host → board: outputs u8, level u8                 → ACK
HEARTBEAT = 0x02        # host → board: counter u16, outputs u8              → STATUS
ACK = 0x81              # board → host: acked seq u8, result u8
STATUS = 0x82           # board → host: inputs u8, outputs u8, flags u8, uptime_s u32,
                        #               rx_errors u16   (reply to HEARTBEAT, or seq 0 on change)

ACK_OK, ACK_UNKNOWN_TYPE, ACK_BAD_LENGTH = 0, 1, 2

# output bits
SIREN, STROBE, RELAY = 0x01, 0x02, 0x04
# input bits
DOOR_OPEN, TAMPER = 0x01, 0x02
# board status flags
FLAG_WATCHDOG_TRIPPED, FLAG_OUTPUT_FAULT, FLAG_POWER_FAIL, FLAG_BOOTED = 0x01, 0x02, 0x04, 0x08

MAX_PAYLOAD = 32
MIN_BODY = 4                                   # type, seq, crc16
MAX_ENCODED = MAX_PAYLOAD + MIN_BODY + 2       # COBS adds at most 1 byte per 254, +1 code byte


# Alarm level → outputs (documented in docs/ioboard.md §4).
LEVEL_OUTPUTS = {
    Level.NONE: 0,
    Level.NOTICE: 0,
    Level.WARNING: STROBE,
    Level.ALARM: SIREN | STROBE | RELAY,
}


def outputs_for_level(level: Any) -> int:
    return LEVEL_OUTPUTS[parse_level(level)]


# -- CRC and COBS ------------------------------------------------------------------------------

def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0; check("123456789")
    = 0x29B1."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data: bytes) -> bytes:
    out = bytearray([0])
    code_at, code = 0, 1
    for b in data:
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError("zero byte inside a COBS frame")
        block = data[i + 1:i + code]
        if len(block) != code - 1:
            raise ValueError("truncated COBS block")
        if 0 in block:
            raise ValueError("zero byte inside a COBS frame")
        out += block
        i += code
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Message:
    type: int
    seq: int
    payload: bytes = b""


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One wire frame: COBS(type, seq, payload, crc16 BE) + 0x00."""
    if not 0 <= msg_type <= 0xFF or not 0 <= seq <= 0xFF:
        raise ValueError("type and seq are single bytes")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload is {len(payload)} bytes, at most {MAX_PAYLOAD}")
    body = bytes([msg_type, seq]) + bytes(payload)
    body += struct.pack(">H", crc16_ccitt(body))
    return cobs_encode(body) + b"\x00"


class FrameDecoder:
    """Feeds raw bytes, returns whole valid messages. Anything else — a bad CRC, bad COBS, a
    frame too short or too long — is dropped up to the next 0x00 and counted in ``errors``
    (``last_error`` says why)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self.errors = 0
        self.frames = 0
        self.last_error: str | None = None

    def _reject(self, why: str) -> None:
        self.errors += 1
        self.last_error = why

    def feed(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        for b in data:
            if b != 0:
                if len(self._buf) >= MAX_ENCODED:
                    self._overflow = True
                else:
                    self._buf.append(b)
                continue
            raw, overflow = bytes(self._buf), self._overflow
            self._buf.clear()
            self._overflow = False
            if not raw and not overflow:
                continue                       # idle delimiters are allowed between frames
            if overflow:
                self._reject("frame too long")
                continue
            try:
                body = cobs_decode(raw)
            except ValueError as e:
                self._reject(f"bad COBS: {e}")
                continue
            if len(body) < MIN_BODY:
                self._reject(f"frame too short ({len(body)} bytes)")
                continue
            if len(body) > MIN_BODY + MAX_PAYLOAD:
                self._reject(f"frame too long ({len(body)} bytes)")
                continue
            (crc,) = struct.unpack(">H", body[-2:])
            if crc16_ccitt(body[:-2]) != crc:
                self._reject("bad CRC")
                continue
            self.frames += 1
            out.append(Message(body[0], body[1], body[2:-2]))
        return out


# -- payloads ----------------------------------------------------------------------------------

_STATUS = struct.Struct(">BBBIH")
_HEARTBEAT = struct.Struct(">HB")


def set_outputs_payload(outputs: int, level: int) -> bytes:
    return bytes([outputs & 0x07, int(level) & 0xFF])


def heartbeat_payload(counter: int, outputs: int) -> bytes:
    return _HEARTBEAT.pack(counter & 0xFFFF, outputs & 0x07)


def status_payload(inputs: int, outputs: int, flags: int, uptime_s: int, rx_errors: int) -> bytes:
    return _STATUS.pack(inputs & 0xFF, outputs & 0xFF, flags & 0xFF, uptime_s & 0xFFFFFFFF,
                        rx_errors & 0xFFFF)


def parse_status(payload: bytes) -> tuple[int, int, int, int, int]:
    if len(payload) != _STATUS.size:
        raise ValueError(f"STATUS payload is {len(payload)} bytes, expected {_STATUS.size}")
    return _STATUS.unpack(payload)


def parse_heartbeat(payload: bytes) -> tuple[int, int]:
    return _HEARTBEAT.unpack(payload)


# -- the host side -----------------------------------------------------------------------------

@dataclass(frozen=True)
class IoInputs:
    """The board's inputs. ``valid`` is False while the board is lost (or before its first
    report); the flags then hold the last known values (False before the first)."""
    door_open: bool
    tamper: bool
    valid: bool
    updated: float | None        # monotonic time of the report


@dataclass(frozen=True)
class IoBoardStatus:
    connected: bool               # the board answered within lost_after_s
    fault: str | None             # "IO_BOARD_LOST" or None
    reconnects: int               # recoveries after a loss
    level: int                    # the alarm level last asked for
    outputs_requested: int        # SIREN|STROBE|RELAY bits the host wants
    outputs_confirmed: int | None  # bits the board last reported driving
    tx_frames: int
    rx_frames: int
    rx_errors: int                # board → host frames rejected (CRC, COBS, length)
    board_rx_errors: int | None   # host → board frames the board rejected (its counter)
    board_flags: int | None
    board_uptime_s: int | None
    last_rx: float | None         # monotonic
    error: str | None


def _default_serial_factory(port: str, **kwargs: Any) -> Any:
    """serial.serial_for_url; a device path is opened exclusively (a second daemon or a stray
    miniterm must not share the board)."""
    import serial
    if "://" not in port:
        kwargs.setdefault("exclusive", True)
    return serial.serial_for_url(port, **kwargs)


class IoBoard:
    """The host end of the IO board link. ``serial_factory(port, baudrate=, timeout=,
    write_timeout=)`` opens the port (default ``serial.serial_for_url``; tests use a pty)."""

    def __init__(self, port: str, baudrate: int = 115200,
                 serial_factory: Callable[..., Any] | None = None, *,
                 heartbeat_s: float = 1.0, lost_after_s: float = 3.0,
                 ack_timeout_s: float = 0.3, poll_s: float = 0.05,
                 backoff: Backoff | None = None, clock: Callable[[], float] = time.monotonic):
        self.port, self.baudrate = port, baudrate
        self._factory = serial_factory or _default_serial_factory
        self.heartbeat_s, self.lost_after_s = heartbeat_s, lost_after_s
        self.ack_timeout_s, self.poll_s = ack_timeout_s, poll_s
        self._backoff = backoff or Backoff(initial=0.5, maximum=10.0)
        self._clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._hb_counter = 0
        self._level = Level.NONE
        self._wanted = 0
        self._connected = False
        self._fault: str | None = None
        self._reconnects = 0
        self._ever_connected = False
        self._lost_since_connect = False
        self._confirmed: int | None = None
        self._tx = self._rx = self._rx_errors = 0
        self._board_rx_errors: int | None = None
        self._board_flags: int | None = None
        self._uptime: int | None = None
        self._last_rx: float | None = None
        self._error: str | None = None
        self._inputs = IoInputs(False, False, False, None)

    # -- the daemon side -------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ioboard", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 3.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "IoBoard":
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def set_level(self, level: Any) -> None:
        """Outputs follow the alarm level (Level, its int value or its name)."""
        lv = parse_level(level)
        with self._lock:
            self._level = lv
            self._wanted = LEVEL_OUTPUTS[lv]

    def set_outputs(self, outputs: int) -> None:
        """Direct output bits (lamp test, maintenance); the next set_level overrides them."""
        with self._lock:
            self._wanted = outputs & (SIREN | STROBE | RELAY)

    def inputs(self) -> IoInputs:
        with self._lock:
            return self._inputs

    def status(self) -> IoBoardStatus:
        with self._lock:
            return IoBoardStatus(
                connected=self._connected, fault=self._fault, reconnects=self._reconnects,
                level=int(self._level), outputs_requested=self._wanted,
                outputs_confirmed=self._confirmed, tx_frames=self._tx, rx_frames=self._rx,
                rx_errors=self._rx_errors, board_rx_errors=self._board_rx_errors,
                board_flags=self._board_flags, board_uptime_s=self._uptime,
                last_rx=self._last_rx, error=self._error)

    # -- the port thread -------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = self._seq % 255 + 1          # 1..255; 0 is the board's unsolicited seq
        return self._seq

    def _lost(self, why: str) -> None:
        with self._lock:
            was = self._connected or self._fault is None
            self._connected = False
            self._fault = IO_BOARD_LOST
            self._error = why
            self._lost_since_connect = True
            self._confirmed = None
            self._inputs = IoInputs(self._inputs.door_open, self._inputs.tamper, False,
                                    self._inputs.updated)
        if was:
            log.warning("IO board lost: %s", why)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ser = self._factory(self.port, baudrate=self.baudrate, timeout=self.poll_s,
                                    write_timeout=0.5)
            except Exception as e:  # noqa: BLE001 - SerialException, OSError, ValueError
                self._lost(f"cannot open {self.port}: {e}")
                self._stop.wait(self._backoff.next())
                continue
            try:
                self._serve(ser)
            except Exception as e:  # noqa: BLE001 - SerialException is an OSError subclass
                self._lost(f"{type(e).__name__}: {e}")
            finally:
                try:
                    ser.close()
                except Exception:  # noqa: BLE001
                    pass
            if not self._stop.is_set():
                self._stop.wait(self._backoff.next())

    def _send(self, ser: Any, msg_type: int, payload: bytes) -> int:
        seq = self._next_seq()
        ser.write(encode_frame(msg_type, seq, payload))
        with self._lock:
            self._tx += 1
        return seq

    def _serve(self, ser: Any) -> None:
        decoder = FrameDecoder()
        opened = self._clock()
        next_hb = opened                         # heartbeat (and current outputs) right away
        sent_outputs: int | None = None
        pending: tuple[int, int, float] | None = None   # (seq, outputs, sent at)
        last_rx = None
        while not self._stop.is_set():
            data = ser.read(max(1, getattr(ser, "in_waiting", 0) or 0))
            now = self._clock()
            if data:
                for msg in decoder.feed(data):
                    last_rx = now
                    pending = self._handle(msg, now, pending)
                with self._lock:
                    self._rx_errors += decoder.errors
                    if decoder.errors:
                        log.debug("IO board: dropped %d bad frame(s): %s", decoder.errors,
                                  decoder.last_error)
                    decoder.errors = 0
            with self._lock:
                wanted, level = self._wanted, self._level
            if wanted != sent_outputs or (pending is not None and
                                          now - pending[2] > self.ack_timeout_s):
                seq = self._send(ser, SET_OUTPUTS, set_outputs_payload(wanted, level))
                pending, sent_outputs = (seq, wanted, now), wanted
            if now >= next_hb:
                self._hb_counter = (self._hb_counter + 1) & 0xFFFF
                self._send(ser, HEARTBEAT, heartbeat_payload(self._hb_counter, wanted))
                next_hb = now + self.heartbeat_s
            silent_for = now - (last_rx if last_rx is not None else opened)
            if silent_for > self.lost_after_s:
                raise TimeoutError(f"no valid frame from the board for {silent_for:.1f} s")

    def _handle(self, msg: Message, now: float,
                pending: tuple[int, int, float] | None) -> tuple[int, int, float] | None:
        with self._lock:
            self._rx += 1
            self._last_rx = now
            if not self._connected:
                self._connected = True
                self._fault = None
                self._error = None
                if self._ever_connected and self._lost_since_connect:
                    self._reconnects += 1
                    log.info("IO board back")
                self._ever_connected = True
                self._lost_since_connect = False
                self._backoff.reset()
        if msg.type == ACK:
            if len(msg.payload) == 2 and pending is not None and msg.payload[0] == pending[0]:
                if msg.payload[1] == ACK_OK:
                    return None
                log.warning("IO board refused SET_OUTPUTS (result %d)", msg.payload[1])
            return pending
        if msg.type == STATUS:
            try:
                inputs, outputs, flags, uptime, board_errors = parse_status(msg.payload)
            except ValueError as e:
                with self._lock:
                    self._rx_errors += 1
                log.debug("IO board: %s", e)
                return pending
            with self._lock:
                self._inputs = IoInputs(bool(inputs & DOOR_OPEN), bool(inputs & TAMPER), True, now)
                self._confirmed = outputs & (SIREN | STROBE | RELAY)
                self._board_flags, self._uptime = flags, uptime
                self._board_rx_errors = board_errors
            return pending
        log.debug("IO board: ignoring message type 0x%02x", msg.type)
        return pending

"""Modbus TCP server and RTU slave: the unit as a SCADA outstation (register map:
comms/register_map.py, docs/modbus.md). This module is the link's life cycle and serving; the
register image is image.py, write access access.py, pymodbus' corrections pymodbus_fixes.py.

pymodbus 3.16 runs in a background thread with its own asyncio loop. Both servers share one
register image: ``publish`` updates it from the daemon's thread, the SimDevice action copies it
into pymodbus' block on every read, so a master always reads the latest values.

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
line; five wrong codes lock the unlock register of that transport for a minute (access.py).

On RTU a request for another unit id (or broadcast, id 0) gets no answer at all: the line is
shared, another slave owns that address. pymodbus' own handling of an unknown id (a traceback,
then SERVER_DEVICE_FAILURE) is never reached: a catch-all device (id 0) refuses such requests, and
every request class checks its unit id before it touches the datastore.

Three pymodbus 3.16 behaviours are corrected (each has a test): pipelined TCP requests were
dropped after the first and RTU line noise could leave the server deaf to retries (both in
pymodbus_fixes.py), and a vanished serial port left a dead server that reported nothing (the link
reopens it, here).
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.simulator import DataType, SimData, SimDevice

from pipeline.schema import ConfigError
from pipeline.unit_config import ModbusRtuSection, ModbusSection, ModbusTcpSection

from .. import register_map as rm
from ..link import Link, UnitServices
from .access import WriteAccess
from .image import RegisterImage
from .pymodbus_fixes import Every, RequestDecoder, RtuServer, TcpServer, install_log_filter

log = logging.getLogger(__name__)

SOURCE_TCP = "modbus-tcp"
SOURCE_RTU = "modbus-rtu"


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
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.retry_s = retry_s
        self.heartbeat_s = heartbeat_s
        self._services: UnitServices | None = None
        self._transports: list[_Transport] = []
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._running = False
        self._stopped = False
        self._executor: ThreadPoolExecutor | None = None
        self._every = Every(60.0)
        self.access: WriteAccess | None = None     # the image's first computation: nobody unlocked
        self.image = RegisterImage(voltage_kv=voltage_kv, stale_after_s=stale_after_s,
                                   link_bits=self._link_bits, link_name=self.name)
        self.access = WriteAccess(modbus, self.image, refused=self._refused, on_acknowledge=on_acknowledge)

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
        install_log_filter()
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
                self.image.apply_state(payload)
            elif topic == "alarm" and isinstance(payload, dict):
                self.image.apply_alarm(payload)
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
        return self.image.registers(table)

    def _link_bits(self, now: float) -> int:
        """The status bits only the link knows: a transport down, a master holding write access."""
        bits = 0
        if self._running and not all(t.listening for t in self._transports):
            bits |= 1 << rm.StatusBit.LINK_DOWN
        if self.access is not None and self.access.any_unlocked(now):
            bits |= 1 << rm.StatusBit.WRITES_UNLOCKED
        return bits

    def _refresh_config(self) -> None:
        services = self._services
        if services is None:
            return
        self.image.encode_config(services.get_config())

    # -- requests (on the server loop) ---------------------------------------------------------
    def _fill(self, function_code: int, start: int, registers: list[int], source: str) -> None:
        image = self.image
        with image.lock:
            if function_code == 4:
                # the time-dependent bits (stale, unlocked, transport down) as of this read
                rm.put(image.ir, rm.point(rm.INPUT, "status"), image.status_bits(time.monotonic()))
                table = image.ir
            else:
                table = list(image.hr)
                rm.put(table, rm.point(rm.HOLDING, "unlock"), self.access.unlock_left(source))
            registers[:len(table)] = table  # both blocks start at address 0 (start == 0)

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
                with self.image.lock:  # what pymodbus stores now: the image, not the raw request
                    table = list(self.image.hr)
                    rm.put(table, rm.point(rm.HOLDING, "unlock"), self.access.unlock_left(source))
                    values[:] = table[address:address + len(values)]  # type: ignore[index]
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
            return self.access.unlock(source, first.decode_raw(parts[0][1]))
        if first.name == "acknowledge":
            return self.access.acknowledge(source, first.decode_raw(parts[0][1]))
        now = time.monotonic()
        if not self.access.unlocked(source, now):
            self._refused(source, "write while locked", ExcCodes.ILLEGAL_FUNCTION)
            return ExcCodes.ILLEGAL_FUNCTION
        with self.image.lock:
            changes = rm.decode_changes(parts, self.image.hr)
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
        log.info("%s: config changed: %s", self.access.who(source), changes)
        if isinstance(new_config, dict):
            self.image.encode_config(new_config)
        else:
            self._refresh_config()
        return None

    def _refused(self, source: str, reason: str, code: ExcCodes) -> None:
        if (n := self._every(f"{source} refused {int(code)}")) is not None:
            log.info("%s: write refused: %s%s", source, reason, f" ({n} more since)" if n else "")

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
                                  lambda devs: TcpServer(
                                      devs, address=(tcp.host, tcp.port), framer=FramerType.SOCKET,
                                      ignore_missing_devices=False)))
        if self.rtu is not None:
            rtu = self.rtu
            out.append(_Transport(SOURCE_RTU, rtu.unit_id, f"RTU {rtu.port} {rtu.baudrate} "
                                  f"8{rtu.parity}{rtu.stopbits}",
                                  lambda devs: RtuServer(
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
                    server.decoder = RequestDecoder()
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
                self.image.tick()
                self._refresh_config()
            except Exception as exc:
                if (n := self._every("tick")) is not None:
                    log.error("modbus: heartbeat tick failed: %s", exc)

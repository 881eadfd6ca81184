"""Who may write, and the two registers that are not config: unlock (40001) and acknowledge.

Write access (the unlock register) belongs to one master: a TCP client's IP address, or the RTU
line; five wrong codes in a row lock the unlock register of that transport for a minute
(SERVER_DEVICE_BUSY). ``links.modbus.unlock_code = 0`` disables Modbus writes altogether.
Acknowledging a sequence number not yet issued is ILLEGAL_DATA_VALUE.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Callable

from pymodbus.constants import ExcCodes

from pipeline.unit_config import ModbusSection

from .image import RegisterImage
from .pymodbus_fixes import PEER

log = logging.getLogger(__name__)

MAX_UNLOCK_FAILURES = 5
UNLOCK_LOCKOUT_S = 60.0


class WriteAccess:
    """The unlock state of each master and the acknowledge register, over one register image.
    ``refused(source, reason, code)`` logs a refusal (rate-limited by the link);
    ``on_acknowledge(seq, source)`` is called (from the Modbus thread; keep it short) when a
    master acknowledges events up to ``seq``."""

    def __init__(self, modbus: ModbusSection, image: RegisterImage, *,
                 refused: Callable[[str, str, ExcCodes], None],
                 on_acknowledge: Callable[[int, str], None] | None = None):
        self.modbus = modbus
        self.image = image
        self.refused = refused
        self.on_acknowledge = on_acknowledge
        self.unlocked_until: dict[str, float] = {}
        self.unlock_failures: dict[str, int] = {}
        self.lockout_until: dict[str, float] = {}

    @staticmethod
    def who(source: str) -> str:
        """Whose write access: the RTU line, or one TCP master (by IP address)."""
        peer = PEER.get()
        return f"{source} {peer}" if peer else source

    def unlocked(self, source: str, now: float) -> bool:
        return self.unlocked_until.get(self.who(source), 0.0) > now

    def any_unlocked(self, now: float) -> bool:
        return any(until > now for until in self.unlocked_until.values())

    def unlock_left(self, source: str) -> int:
        """Seconds of write access this master has left (what it reads in 40001)."""
        left = self.unlocked_until.get(self.who(source), 0.0) - time.monotonic()
        return max(0, math.ceil(left)) if left > 0 else 0

    def unlock(self, source: str, value: int) -> ExcCodes | None:
        """A write of ``value`` to the unlock register: 0 locks again, the code unlocks."""
        now = time.monotonic()
        with self.image.lock:
            if value == 0:
                self.unlocked_until.pop(self.who(source), None)
                self.image.recompute()
                return None
            if self.modbus.unlock_code == 0:
                self.refused(source, "unlock: Modbus writes are disabled (unlock_code = 0)",
                             ExcCodes.ILLEGAL_FUNCTION)
                return ExcCodes.ILLEGAL_FUNCTION
            if self.lockout_until.get(source, 0.0) > now:
                self.refused(source, "unlock: too many wrong codes, locked out", ExcCodes.DEVICE_BUSY)
                return ExcCodes.DEVICE_BUSY
            if value != self.modbus.unlock_code:
                failures = self.unlock_failures.get(source, 0) + 1
                self.unlock_failures[source] = failures
                if failures >= MAX_UNLOCK_FAILURES:
                    self.unlock_failures[source] = 0
                    self.lockout_until[source] = now + UNLOCK_LOCKOUT_S
                    log.warning("%s: %d wrong unlock codes; unlock refused for %.0f s", source,
                                failures, UNLOCK_LOCKOUT_S)
                else:
                    self.refused(source, "unlock: wrong code", ExcCodes.ILLEGAL_VALUE)
                return ExcCodes.ILLEGAL_VALUE
            self.unlock_failures[source] = 0
            self.unlocked_until[self.who(source)] = now + self.modbus.unlock_timeout_s
            self.image.recompute()
        log.info("%s: writes unlocked for %.0f s", self.who(source), self.modbus.unlock_timeout_s)
        return None

    def acknowledge(self, source: str, seq: int) -> ExcCodes | None:
        """A write of ``seq`` to the acknowledge register: events up to it are acknowledged."""
        with self.image.lock:
            if seq > self.image.last_seq:
                self.refused(source, f"acknowledge {seq}: no such event yet (last {self.image.last_seq})",
                             ExcCodes.ILLEGAL_VALUE)
                return ExcCodes.ILLEGAL_VALUE
            if seq <= self.image.acked_seq:
                return None
            self.image.acked_seq = seq
            self.image.recompute()
        log.info("%s: events up to %d acknowledged", source, seq)
        if self.on_acknowledge is not None:
            try:
                self.on_acknowledge(seq, source)
            except Exception as exc:  # the daemon's problem; the ack itself stands
                log.error("%s: on_acknowledge failed: %s", source, exc)
        return None

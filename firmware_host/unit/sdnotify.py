"""sd_notify(3) without dependencies, and a watchdog that only the processing loop can feed.

``notify("READY=1", "STATUS=...")`` sends one AF_UNIX datagram to ``$NOTIFY_SOCKET`` (a leading
``@`` is the abstract namespace). Outside systemd (no NOTIFY_SOCKET) every call is a no-op
returning False; a send that fails is logged once and returns False — notification must never
take the daemon down.

``Watchdog`` has no thread on purpose. The daemon calls ``kick()`` from its processing loop, once
per iteration (per processed frame, and also per empty ``read()`` while the camera is lost, so a
lost camera is a reported fault, not a restart loop). ``kick()`` sends ``WATCHDOG=1`` at most
once per half of ``WatchdogSec``. If the loop hangs — a wedged model call, a deadlock — kicks
stop, systemd kills the process with SIGABRT after WatchdogSec and ``Restart=on-failure``
starts it again.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from typing import Callable, Mapping

log = logging.getLogger(__name__)

_warned: set[str] = set()


def notify_address(environ: Mapping[str, str] = os.environ) -> str | None:
    """The socket address to send to, or None when not under systemd (or an unsupported
    address such as vsock:)."""
    addr = environ.get("NOTIFY_SOCKET", "")
    if not addr:
        return None
    if addr[0] == "@":
        return "\0" + addr[1:]
    if addr[0] == "/":
        return addr
    return None


def notify(*states: str, environ: Mapping[str, str] = os.environ) -> bool:
    """Sends the ``KEY=VALUE`` assignments as one datagram. True if it was sent."""
    addr = notify_address(environ)
    if addr is None or not states:
        return False
    for s in states:
        if "\n" in s:
            raise ValueError(f"sd_notify assignment must be one line: {s!r}")
    payload = "\n".join(states).encode("utf-8")
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(addr)
            sock.sendall(payload)
        return True
    except OSError as e:
        key = f"{addr}:{e.errno}"
        if key not in _warned:
            _warned.add(key)
            log.warning("sd_notify to %r failed: %s", environ.get("NOTIFY_SOCKET"), e)
        return False


def ready(status: str | None = None, **kw) -> bool:
    return notify("READY=1", *( [f"STATUS={_one_line(status)}"] if status else []), **kw)


def status(text: str, **kw) -> bool:
    return notify(f"STATUS={_one_line(text)}", **kw)


def stopping(status: str | None = None, **kw) -> bool:
    return notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []), **kw)


def extend_timeout(seconds: float, **kw) -> bool:
    """Asks for more start-up (or stop) time, e.g. while a slow camera boots."""
    return notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}", **kw)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def watchdog_timeout(environ: Mapping[str, str] = os.environ,
                     pid: int | None = None) -> float | None:
    """WatchdogSec in seconds from WATCHDOG_USEC, or None if the watchdog is off or meant for
    another process (WATCHDOG_PID set and not ours)."""
    usec = environ.get("WATCHDOG_USEC", "")
    wpid = environ.get("WATCHDOG_PID", "")
    try:
        value = int(usec)
        if wpid and int(wpid) != (os.getpid() if pid is None else pid):
            return None
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


def watchdog_interval(environ: Mapping[str, str] = os.environ,
                      pid: int | None = None) -> float | None:
    """How often to send WATCHDOG=1: half of WatchdogSec, or None if the watchdog is off."""
    t = watchdog_timeout(environ, pid)
    return None if t is None else t / 2


class Watchdog:
    """Rate-limited WATCHDOG=1 from the caller's own thread. ``interval``: minimum seconds
    between pings (default: half WatchdogSec from the environment; None disables)."""

    def __init__(self, interval: float | None | str = "env", *,
                 send: Callable[..., bool] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 environ: Mapping[str, str] = os.environ):
        self.interval = watchdog_interval(environ) if interval == "env" else interval
        self._environ = environ
        self._send = send or (lambda *s: notify(*s, environ=self._environ))
        self._clock = clock
        self._last: float | None = None
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self.interval is not None

    def kick(self) -> bool:
        """Call once per loop iteration. Sends WATCHDOG=1 if ``interval`` has passed since the
        last ping; True when it sent one."""
        if self.interval is None:
            return False
        now = self._clock()
        if self._last is not None and now - self._last < self.interval:
            return False
        self._last = now
        if self._send("WATCHDOG=1"):
            self.sent += 1
            return True
        return False

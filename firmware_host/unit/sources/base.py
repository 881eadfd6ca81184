"""What every frame source of the unit daemon shares (docs/architecture.md §2): the status, the
bounded queue and the capture thread. The sources are replay.py (a recording), opencv.py
(RTSP / V4L2 / file) and depthai.py (the OAK camera); ``make_source`` (this package) picks one.

Every source captures in its own thread into a small bounded queue. The daemon's processing
loop takes frames with ``read(timeout)``; when it falls behind, the oldest queued frame is
dropped (and counted) so that perception always works on the newest picture. A source never
raises into the daemon: a camera that fails to open, stops delivering or disappears becomes the
state ``fault="CAMERA_LOST"`` while the capture thread reconnects with a bounded, jittered
exponential backoff; the fault clears by itself once frames flow again.

Replays that run faster than real time block instead of dropping (every recorded frame is
processed, as an evaluation or a soak test needs), and a replay that reaches its end without
``loop`` reports ``ended=True``, which is not a fault.
"""
from __future__ import annotations

import abc
import collections
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from comms.messages import Fault
from pipeline.frame import Frame

from .backoff import Backoff

log = logging.getLogger(__name__)

CAMERA_LOST = Fault.CAMERA_LOST


@dataclass(frozen=True)
class SourceStatus:
    """What the daemon publishes about its camera.

    ``connected``: frames are flowing (set by the first frame of each connection).
    ``fault``: ``"CAMERA_LOST"`` while the source is not delivering (open failed, link lost, no
    frame for ``stall_timeout``), else None. ``reconnects``: recoveries, i.e. frames flowing
    again after a loss. ``frames``: frames captured since start. ``drops``: frames discarded
    because the consumer was behind. ``last_frame_time``: capture time (epoch s) of the newest
    frame, None before the first. ``temperature_c``: camera chip temperature where the source
    knows it (None while lost). ``ended``: a replay (or file) without loop is done; not a
    fault. ``error``: the last failure, for logs and the operator. ``attempts``: failed open
    attempts since start. ``last_activity``: monotonic time the capture thread last made
    progress (a wedged driver call shows as a growing age)."""

    connected: bool
    fault: str | None
    reconnects: int
    frames: int
    last_frame_time: float | None
    temperature_c: float | None
    drops: int = 0
    ended: bool = False
    error: str | None = None
    attempts: int = 0
    last_activity: float | None = None


class SourceEnded(Exception):
    """Raised by a capture backend when a finite input is exhausted (no loop)."""


class Source(abc.ABC):
    """The interface the daemon uses. ``read`` returns None when nothing arrived within
    ``timeout`` seconds (camera lost, replay ended, or just between frames)."""

    name: str = "source"

    @abc.abstractmethod
    def start(self) -> None: ...

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> Frame | None: ...

    @abc.abstractmethod
    def stop(self) -> None: ...

    @abc.abstractmethod
    def status(self) -> SourceStatus: ...

    def __enter__(self) -> "Source":
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class FrameQueue:
    """A bounded FIFO between the capture thread and the processing loop. ``put`` with
    ``block=False`` drops the oldest frame when full and counts it; ``block=True`` waits for
    room (replay faster than real time), giving up when ``cancel`` is set."""

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError("queue size must be at least 1")
        self.maxsize = maxsize
        self._items: collections.deque[Frame] = collections.deque()
        self._cond = threading.Condition()
        self.drops = 0

    def put(self, frame: Frame, block: bool = False,
            cancel: threading.Event | None = None) -> bool:
        with self._cond:
            if block:
                while len(self._items) >= self.maxsize:
                    if cancel is not None and cancel.is_set():
                        return False
                    self._cond.wait(0.1)
            elif len(self._items) >= self.maxsize:
                self._items.popleft()
                self.drops += 1
            self._items.append(frame)
            self._cond.notify_all()
            return True

    def get(self, timeout: float | None) -> Frame | None:
        with self._cond:
            if not self._items:
                if timeout is not None and timeout <= 0:
                    return None
                self._cond.wait_for(lambda: bool(self._items), timeout)
            if not self._items:
                return None
            frame = self._items.popleft()
            self._cond.notify_all()
            return frame

    def clear(self) -> None:
        with self._cond:
            self._items.clear()
            self._cond.notify_all()

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class ThreadedSource(Source):
    """The capture thread, queue, fault state and reconnect loop shared by all sources.

    A backend implements ``_open() -> handle`` (raise on failure), ``_grab(handle) -> Frame |
    None`` (None: nothing within its poll time; raise on loss; raise ``SourceEnded`` at the end
    of a finite input) and ``_close(handle)``. ``stall_timeout``: an open source that delivers no
    frame for this long counts as lost and is reopened (None: never, for replays). ``sleep`` is
    used for backoff waits; the default waits on the stop event so ``stop()`` is prompt."""

    def __init__(self, name: str, *, queue_size: int = 4, block_when_full: bool = False,
                 backoff: Backoff | None = None, stall_timeout: float | None = 2.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Any] | None = None):
        self.name = name
        self._queue = FrameQueue(queue_size)
        self._block = block_when_full
        self._backoff = backoff or Backoff()
        self._stall_timeout = stall_timeout
        self._clock = clock
        self._sleep = sleep
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._connected = False
        self._fault: str | None = None
        self._reconnects = 0
        self._attempts = 0
        self._frames = 0
        self._last_frame_time: float | None = None
        self._temperature: float | None = None
        self._ended = False
        self._error: str | None = None
        self._last_activity: float | None = None

    # -- the daemon side ---------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.name}", daemon=True)
        self._thread.start()

    def read(self, timeout: float | None = None) -> Frame | None:
        return self._queue.get(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._queue.wake()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            if thread.is_alive():
                log.warning("%s: capture thread did not stop within %.1f s", self.name, timeout)
        self._thread = None
        with self._lock:
            self._connected = False

    def status(self) -> SourceStatus:
        with self._lock:
            return SourceStatus(
                connected=self._connected, fault=self._fault, reconnects=self._reconnects,
                frames=self._frames, last_frame_time=self._last_frame_time,
                temperature_c=self._temperature, drops=self._queue.drops, ended=self._ended,
                error=self._error, attempts=self._attempts, last_activity=self._last_activity)

    # -- the capture thread ------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _set_temperature(self, value: float | None) -> None:
        with self._lock:
            self._temperature = value

    def _touch(self) -> None:
        with self._lock:
            self._last_activity = self._clock()

    def _wait(self, seconds: float) -> None:
        """Backoff and pacing waits: on the stop event (so stop() is prompt) unless a test
        injected ``sleep``."""
        if self._sleep is not None:
            self._sleep(seconds)
        else:
            self._stop.wait(seconds)

    def _lost(self, error: str) -> None:
        with self._lock:
            was = self._connected
            self._connected = False
            self._fault = CAMERA_LOST
            self._error = error
        if was:
            log.warning("%s: camera lost: %s", self.name, error)

    def _run(self) -> None:
        delivered_before = False     # a connection delivered frames before (so: a reconnect)
        while not self._stop.is_set():
            self._touch()
            try:
                handle = self._open()
            except Exception as e:  # noqa: BLE001 - any open failure is a lost camera
                with self._lock:
                    self._attempts += 1
                self._lost(f"open failed: {type(e).__name__}: {e}")
                delay = self._backoff.next()
                log.info("%s: open failed (%s); retrying in %.2f s", self.name, e, delay)
                self._wait(delay)
                continue
            got_frame = False
            try:
                last = self._clock()
                while not self._stop.is_set():
                    self._touch()
                    frame = self._grab(handle)
                    now = self._clock()
                    if frame is None:
                        if self._stall_timeout is not None and now - last > self._stall_timeout:
                            raise TimeoutError(f"no frame for {now - last:.1f} s")
                        continue
                    last = now
                    if not got_frame:
                        # connected means frames flow: an open that never delivers stays lost
                        got_frame = True
                        self._backoff.reset()
                        with self._lock:
                            self._connected = True
                            if delivered_before and self._fault is not None:
                                self._reconnects += 1
                                log.info("%s: camera back", self.name)
                            self._fault = None
                            self._error = None
                        delivered_before = True
                    with self._lock:
                        self._frames += 1
                        self._last_frame_time = frame.t_capture
                    self._queue.put(frame, block=self._block, cancel=self._stop)
            except SourceEnded:
                with self._lock:
                    self._ended = True
                    self._connected = False
                    self._fault = None
                log.info("%s: input ended", self.name)
                self._safe_close(handle)
                return
            except Exception as e:  # noqa: BLE001 - QueueException, RuntimeError, OSError, ...
                self._lost(f"{type(e).__name__}: {e}")
            self._safe_close(handle)
            if self._stop.is_set():
                break
            delay = self._backoff.next()
            log.info("%s: reconnecting in %.2f s", self.name, delay)
            self._wait(delay)
        with self._lock:
            self._connected = False

    def _safe_close(self, handle: Any) -> None:
        try:
            self._close(handle)
        except Exception as e:  # noqa: BLE001
            log.debug("%s: close failed: %s", self.name, e)

    @abc.abstractmethod
    def _open(self) -> Any: ...

    @abc.abstractmethod
    def _grab(self, handle: Any) -> Frame | None: ...

    def _close(self, handle: Any) -> None:
        pass

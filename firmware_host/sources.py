"""Frame sources for the unit daemon (docs/architecture.md §2): replay of a recording, OpenCV (RTSP / V4L2 /
file) and, in depthai_source.py, the OAK camera.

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
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from comms.messages import Fault
from pipeline.frame import Frame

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


class Backoff:
    """Exponential backoff with full-range jitter: the n-th delay is drawn uniformly from
    ``[d·(1 − jitter), d]`` where ``d = min(maximum, initial · factor**n)``. Bounded, so a camera
    that comes back is picked up within ``maximum`` seconds; jittered, so units that lost power
    together do not hammer a shared RTSP server in lockstep."""

    def __init__(self, initial: float = 0.5, maximum: float = 30.0, factor: float = 2.0,
                 jitter: float = 0.25, rng: Callable[[], float] = random.random):
        if not (initial > 0 and maximum >= initial and factor >= 1 and 0 <= jitter < 1):
            raise ValueError("backoff needs initial > 0, maximum >= initial, factor >= 1, "
                             "0 <= jitter < 1")
        self.initial, self.maximum, self.factor, self.jitter = initial, maximum, factor, jitter
        self._rng = rng
        self.failures = 0

    def next(self) -> float:
        base = min(self.maximum, self.initial * self.factor ** min(self.failures, 64))
        self.failures += 1
        return base * (1.0 - self.jitter * self._rng())

    def reset(self) -> None:
        self.failures = 0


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


class ReplaySource(ThreadedSource):
    """Replays a recording folder (sim/recording.py). ``realtime``: frames are paced by their
    recorded times divided by ``speed`` and a slow consumer loses the oldest ones, like a live
    camera; otherwise frames come as fast as the consumer takes them and none is dropped.
    Frames keep their recorded ``seq`` and ``t_capture`` (truth and frame-time checks rely on
    them); with ``loop``, each pass adds a whole recording length to both so they keep
    increasing."""

    def __init__(self, recording_path: str | os.PathLike[str], realtime: bool = True,
                 speed: float = 1.0, loop: bool = False, *, queue_size: int = 4,
                 with_depth: bool = False, backoff: Backoff | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Any] | None = None):
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed!r}")
        super().__init__(f"replay:{recording_path}", queue_size=queue_size,
                         block_when_full=not realtime, backoff=backoff, stall_timeout=None,
                         clock=clock, sleep=sleep)
        self.path = recording_path
        self.realtime, self.speed, self.loop, self.with_depth = realtime, speed, loop, with_depth
        self._pass = 0

    def _open(self) -> Any:
        from sim.recording import Recording
        rec = Recording(self.path)
        if not rec.frame_index:
            raise RuntimeError(f"{self.path}: recording has no frames")
        entries = rec.frame_index
        span_t = entries[-1].t - entries[0].t
        if len(entries) > 1:
            span_t += span_t / (len(entries) - 1)
        elif rec.fps:
            span_t = 1.0 / rec.fps
        else:
            span_t = 1.0
        return {"rec": rec, "it": self._frames_iter(rec), "span_seq": entries[-1].seq,
                "span_t": span_t}

    def _frames_iter(self, rec: Any) -> Any:
        return iter(rec.frames(realtime=self.realtime, speed=self.speed, with_depth=self.with_depth,
                               clock=self._clock, sleep=self._wait))

    def _grab(self, handle: Any) -> Frame | None:
        while True:
            frame = next(handle["it"], None)
            if frame is not None:
                break
            if self._stop.is_set():
                return None
            if not self.loop:
                raise SourceEnded()
            self._pass += 1
            handle["it"] = self._frames_iter(handle["rec"])
        if self._pass:
            frame.seq += self._pass * handle["span_seq"]
            frame.t_capture += self._pass * handle["span_t"]
        return frame


def _opencv_target(uri: str) -> int | str:
    """"0" / "1" mean V4L2 device indexes; everything else goes to VideoCapture as is."""
    text = uri.strip()
    return int(text) if text.isdigit() else text


class OpenCVSource(ThreadedSource):
    """RTSP / HTTP streams, V4L2 devices (``/dev/video0`` or an index like ``"0"``) and video
    files through ``cv2.VideoCapture``. A failed open or a failed read of a stream or device is
    a lost camera (reconnect with backoff); the end of a regular file ends the source, or
    restarts it with ``loop``. ``fps`` paces files when ``realtime``; ``width``/``height`` are
    requested from devices and streams (a camera may ignore them) and files are resized to
    them only if ``resize``."""

    def __init__(self, uri: str, *, fps: float | None = None, width: int | None = None,
                 height: int | None = None, realtime: bool = True, loop: bool = False,
                 resize: bool = False, queue_size: int = 4, backoff: Backoff | None = None,
                 stall_timeout: float | None = 5.0, open_timeout_s: float = 10.0,
                 read_timeout_s: float = 5.0, cv2_module: Any = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Any] | None = None, wall: Callable[[], float] = time.time):
        super().__init__(f"opencv:{uri}", queue_size=queue_size,
                         block_when_full=False,
                         backoff=backoff, stall_timeout=stall_timeout, clock=clock, sleep=sleep)
        self.uri, self.fps, self.width, self.height = uri, fps, width, height
        self.realtime, self.loop, self.resize = realtime, loop, resize
        self._open_timeout_ms = int(open_timeout_s * 1000)
        self._read_timeout_ms = int(read_timeout_s * 1000)
        self._cv2 = cv2_module
        self._wall = wall
        self._next_due: float | None = None

    def _cv(self) -> Any:
        if self._cv2 is None:
            import cv2
            self._cv2 = cv2
        return self._cv2

    def _is_file(self) -> bool:
        return os.path.isfile(self.uri)

    def _open(self) -> Any:
        cv2 = self._cv()
        # a file read faster than real time waits for the consumer; live inputs drop oldest
        self._block = not self.realtime and self._is_file()
        target = _opencv_target(self.uri)
        is_stream = isinstance(target, str) and "://" in target
        if isinstance(target, str) and not is_stream and not os.path.exists(target):
            raise FileNotFoundError(f"{target}: no such file or device")
        if is_stream:
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, self._open_timeout_ms,
                      cv2.CAP_PROP_READ_TIMEOUT_MSEC, self._read_timeout_ms]
            cap = cv2.VideoCapture(target, cv2.CAP_FFMPEG, params)
        else:
            cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            cap.release()
            raise RuntimeError(f"cv2.VideoCapture could not open {self.uri!r}")
        if not self._is_file():
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._next_due = None
        return cap

    def _grab(self, cap: Any) -> Frame | None:
        is_file = self._is_file()
        if is_file and self.realtime:
            period = 1.0 / (self.fps or cap.get(self._cv().CAP_PROP_FPS) or 15.0)
            now = self._clock()
            if self._next_due is not None and self._next_due > now:
                self._wait(self._next_due - now)
            self._next_due = max(now, self._next_due or now) + period
        ok, image = cap.read()
        if not ok or image is None:
            if is_file:
                if not self.loop:
                    raise SourceEnded()
                cap.set(self._cv().CAP_PROP_POS_FRAMES, 0)
                ok, image = cap.read()
                if not ok or image is None:
                    raise RuntimeError(f"{self.uri}: cannot rewind")
            else:
                raise RuntimeError(f"{self.uri}: read failed")
        if image.ndim == 2:
            image = self._cv().cvtColor(image, self._cv().COLOR_GRAY2BGR)
        if self.resize and self.width and self.height and \
                (image.shape[1], image.shape[0]) != (self.width, self.height):
            image = self._cv().resize(image, (self.width, self.height))
        return Frame(seq=self._next_seq(), t_capture=self._wall(), image=image, source=self.uri)

    def _close(self, cap: Any) -> None:
        cap.release()


def make_source(section: Any, dai_factory: Callable[[], Any] | None = None,
                **kwargs: Any) -> Source:
    """The source a ``[source]`` config section (pipeline.unit_config.SourceSection) asks for.
    ``dai_factory`` supplies the depthai module (tests pass a fake); extra keyword arguments go
    to the source's constructor (backoff, clock, queue_size, ...)."""
    kind = section.kind
    if kind == "replay":
        if not section.uri:
            raise ValueError("[source] kind = \"replay\" needs uri = the recording folder")
        return ReplaySource(section.uri, realtime=section.realtime, loop=section.loop, **kwargs)
    if kind == "opencv":
        if not section.uri:
            raise ValueError("[source] kind = \"opencv\" needs uri = an RTSP URL, device or file")
        return OpenCVSource(section.uri, fps=section.fps, width=section.width,
                            height=section.height, realtime=section.realtime, loop=section.loop,
                            **kwargs)
    if kind == "depthai":
        from firmware_host.depthai_source import DepthAISource
        return DepthAISource(device=section.uri or None, size=(section.width, section.height),
                             fps=section.fps, dai_factory=dai_factory, **kwargs)
    raise ValueError(f"unknown source kind {kind!r}")

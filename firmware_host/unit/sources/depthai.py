"""The OAK camera through DepthAI v3 (libraries.md §3).

Pipeline: ``dai.Pipeline()`` (or ``dai.Pipeline(dai.Device(dai.DeviceInfo(id)))`` for a named
camera) → ``Camera`` node on a board socket → ``requestOutput(size, BGR888i, fps=)`` → a small
non-blocking output queue → ``pipeline.start()``. The capture thread polls the queue with a
short timeout. A closed queue (``dai.MessageQueue.QueueException``, which is not a
RuntimeError), an XLink/RuntimeError, a pipeline that stopped running, or no frame for
``stall_timeout`` seconds all mean CAMERA_LOST: the pipeline is stopped, the device closed, and
the whole thing rebuilt with exponential backoff (base.ThreadedSource). The chip
temperature is read every few seconds into ``status().temperature_c``.

The ``dai`` module comes from ``dai_factory`` (default: import depthai after switching its
telemetry and crash-report upload off), so tests pass a fake module.
"""
from __future__ import annotations

import datetime
import importlib
import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, MutableMapping

from pipeline.frame import Frame

from .backoff import Backoff
from .base import ThreadedSource

log = logging.getLogger(__name__)

# Read by libdepthaicore at start-up (names found in the 3.12 binary). A unit on a utility
# network must not phone home; the systemd unit sets the same values, and IPAddressDeny blocks
# egress regardless.
DEPTHAI_PRIVACY_ENV = {
    "DEPTHAI_TELEMETRY": "0",
    "DEPTHAI_DISABLE_FEEDBACK": "1",
    "DEPTHAI_DISABLE_CRASHDUMP_COLLECTION": "1",
    "DEPTHAI_DISABLE_STARTUP_NOTIFICATIONS": "1",
}


def set_privacy_env(environ: MutableMapping[str, str] = os.environ) -> None:
    """Telemetry, feedback and crash-dump upload off, unless the operator set them already."""
    for key, value in DEPTHAI_PRIVACY_ENV.items():
        environ.setdefault(key, value)


def default_dai_factory() -> Any:
    set_privacy_env()
    return importlib.import_module("depthai")


@dataclass
class _Handle:
    pipeline: Any
    queue: Any
    device: Any
    next_temperature: float = 0.0


class DepthAISource(ThreadedSource):
    """An OAK camera. ``device``: a device id, IP or USB path for ``dai.DeviceInfo``; None
    takes the first available one. ``size``: (width, height) of the requested output.
    ``poll_s``: how long one queue ``get`` waits (bounds stop and stall reaction times).
    ``stall_timeout``: no frame for this long → CAMERA_LOST and a rebuild."""

    def __init__(self, device: str | None = None, size: tuple[int, int] = (640, 360),
                 fps: float = 15.0, *, dai_factory: Callable[[], Any] | None = None,
                 socket: str = "CAM_A", frame_type: str = "BGR888i", queue_size: int = 4,
                 device_queue_size: int = 4, poll_s: float = 0.2, stall_timeout: float = 1.5,
                 temperature_every_s: float = 5.0, backoff: Backoff | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Any] | None = None,
                 wall: Callable[[], float] = time.time):
        super().__init__(f"depthai:{device or 'first'}", queue_size=queue_size,
                         backoff=backoff or Backoff(initial=1.0, maximum=30.0),
                         stall_timeout=stall_timeout, clock=clock, sleep=sleep)
        self.device = device
        self.size = (int(size[0]), int(size[1]))
        self.fps = float(fps)
        self.socket, self.frame_type = socket, frame_type
        self.device_queue_size = device_queue_size
        self.poll_s = poll_s
        self.temperature_every_s = temperature_every_s
        self._factory = dai_factory or default_dai_factory
        self._dai: Any = None
        self._wall = wall

    def _module(self) -> Any:
        if self._dai is None:
            self._dai = self._factory()
        return self._dai

    def _open(self) -> _Handle:
        dai = self._module()
        device = None
        if self.device:
            device = dai.Device(dai.DeviceInfo(self.device))
            pipeline = dai.Pipeline(device)
        else:
            pipeline = dai.Pipeline()    # finds the first device; RuntimeError if none
        try:
            cam = pipeline.create(dai.node.Camera).build(getattr(dai.CameraBoardSocket, self.socket))
            out = cam.requestOutput(self.size, getattr(dai.ImgFrame.Type, self.frame_type),
                                    fps=self.fps)
            queue = out.createOutputQueue(maxSize=self.device_queue_size, blocking=False)
            pipeline.start()
            if device is None:
                device = pipeline.getDefaultDevice()
        except BaseException:
            self._shutdown(pipeline, device)
            raise
        log.info("%s: pipeline started (%dx%d @ %.1f fps)", self.name, *self.size, self.fps)
        return _Handle(pipeline, queue, device)

    def _grab(self, h: _Handle) -> Frame | None:
        if not h.pipeline.isRunning():
            raise RuntimeError("pipeline is no longer running (device lost)")
        self._read_temperature(h)
        msg = h.queue.get(datetime.timedelta(seconds=self.poll_s))
        if msg is None:
            return None
        image = msg.getCvFrame()
        return Frame(seq=self._next_seq(), t_capture=self._capture_time(msg), image=image,
                     source=self.name)

    def _capture_time(self, msg: Any) -> float:
        """ImgFrame timestamps are host steady-clock (CLOCK_MONOTONIC) time; convert to epoch.
        A timestamp that is unavailable or implausible (> 5 s off) falls back to now."""
        now_wall, now_mono = self._wall(), time.monotonic()
        try:
            ts = msg.getTimestamp().total_seconds()
        except Exception:  # noqa: BLE001
            return now_wall
        age = now_mono - ts
        return now_wall - age if 0 <= age < 5.0 else now_wall

    def _read_temperature(self, h: _Handle) -> None:
        now = self._clock()
        if h.device is None or now < h.next_temperature:
            return
        h.next_temperature = now + self.temperature_every_s
        try:
            self._set_temperature(float(h.device.getChipTemperature().average))
        except Exception as e:  # noqa: BLE001 - a missing reading is not a lost camera
            log.debug("%s: chip temperature unavailable: %s", self.name, e)

    def _close(self, h: _Handle) -> None:
        self._set_temperature(None)      # no stale reading while the camera is gone
        self._shutdown(h.pipeline, h.device)

    @staticmethod
    def _shutdown(pipeline: Any, device: Any) -> None:
        for action in (lambda: pipeline.stop(), lambda: device is not None and device.close()):
            try:
                action()
            except Exception as e:  # noqa: BLE001
                log.debug("depthai shutdown step failed: %s", e)

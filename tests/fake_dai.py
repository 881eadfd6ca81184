"""A stand-in for the ``depthai`` module, just wide enough for firmware_host.unit.sources.depthai.

``FakeDai(images, fps)`` is passed where the module would be (``dai_factory=lambda: fake``).
Each ``Pipeline()`` is one "boot" of the camera; its output queue hands out the images in turn
at ``fps`` in real time, as ImgFrame-like messages with a host steady-clock timestamp. Cues:

* ``kill("closed")``: the running pipeline's queue raises ``MessageQueue.QueueException`` and
  ``isRunning()`` turns False (what DepthAI does when it gives up on a lost device);
  ``kill("error")``: ``get`` raises ``RuntimeError`` (an XLink error);
  ``kill("hang")``: ``get`` returns None forever, the pipeline still claims to run.
* ``unplug()`` / ``plug()``: while unplugged, ``Pipeline()`` raises
  ``RuntimeError("No available devices")``; ``kill`` also unplugs by default.
* ``fail_opens(n)``: the next n ``Pipeline()`` calls fail.

Counters (``opens``, ``stops``, ``closes``, ``requests``) let tests check the source's calls.
"""
from __future__ import annotations

import datetime
import threading
import time
import types
from typing import Sequence

import numpy as np


class QueueException(Exception):
    """Like dai.MessageQueue.QueueException: a plain Exception, not a RuntimeError."""


class FakeImgFrame:
    class Type:
        BGR888i = "BGR888i"
        BGR888p = "BGR888p"
        NV12 = "NV12"

    def __init__(self, image: np.ndarray, seq: int, ts: float):
        self._image, self._seq, self._ts = image, seq, ts

    def getCvFrame(self) -> np.ndarray:
        return self._image.copy()

    def getSequenceNum(self) -> int:
        return self._seq

    def getTimestamp(self) -> datetime.timedelta:
        return datetime.timedelta(seconds=self._ts)

    def getWidth(self) -> int:
        return self._image.shape[1]

    def getHeight(self) -> int:
        return self._image.shape[0]


class _Temperature:
    def __init__(self, average: float):
        self.average = self.css = self.mss = self.upa = self.dss = average


class FakeDevice:
    def __init__(self, fake: "FakeDai", info: object = None):
        self._fake, self.info, self.closed = fake, info, False

    def getChipTemperature(self) -> _Temperature:
        return _Temperature(self._fake.temperature)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            with self._fake._lock:
                self._fake.closes += 1

    def isClosed(self) -> bool:
        return self.closed


class FakeQueue:
    def __init__(self, pipeline: "FakePipeline", max_size: int):
        self._p, self.max_size = pipeline, max_size

    def get(self, timeout: datetime.timedelta | None = None) -> FakeImgFrame | None:
        fake = self._p.fake
        wait = timeout.total_seconds() if timeout is not None else 3600.0
        deadline = time.monotonic() + wait
        while True:
            state = self._p.state
            if state == "closed" or (state == "stopped"):
                raise QueueException("MessageQueue was closed")
            if state == "error":
                raise RuntimeError("Communication exception - possible device error/misconfiguration."
                                   " Original message 'Couldn't read data from stream' (X_LINK_ERROR)")
            now = time.monotonic()
            if state == "running" and now >= self._p.next_due:
                self._p.next_due = max(self._p.next_due + 1.0 / fake.fps, now - 1.0 / fake.fps)
                self._p.seq += 1
                image = fake.image(fake.delivered)
                with fake._lock:
                    fake.delivered += 1
                return FakeImgFrame(image, self._p.seq, now)
            if now >= deadline:
                return None
            if state == "running":
                time.sleep(max(0.001, min(self._p.next_due, deadline) - now))
            else:
                time.sleep(max(0.0, min(0.02, deadline - now)))

    def tryGet(self) -> FakeImgFrame | None:
        return self.get(datetime.timedelta(0))

    def close(self) -> None:
        self._p.state = "closed"


class FakeOutput:
    def __init__(self, pipeline: "FakePipeline"):
        self._p = pipeline

    def createOutputQueue(self, maxSize: int = 16, blocking: bool = False) -> FakeQueue:
        self._p.queue = FakeQueue(self._p, maxSize)
        return self._p.queue


class FakeCamera:
    def __init__(self, pipeline: "FakePipeline"):
        self._p = pipeline
        self.socket = None

    def build(self, boardSocket: object = None, *args: object, **kwargs: object) -> "FakeCamera":
        self.socket = boardSocket
        return self

    def requestOutput(self, size: tuple[int, int], type: object = None, resizeMode: object = None,
                      fps: float | None = None, **kwargs: object) -> FakeOutput:
        with self._p.fake._lock:
            self._p.fake.requests.append({"size": tuple(size), "type": type, "fps": fps,
                                          "socket": self.socket})
        return FakeOutput(self._p)


class FakePipeline:
    def __init__(self, fake: "FakeDai", device: FakeDevice | None):
        self.fake = fake
        self.device = device or FakeDevice(fake)
        self.state = "built"
        self.queue: FakeQueue | None = None
        self.seq = 0
        self.next_due = 0.0

    def create(self, node_cls: type) -> object:
        return node_cls(self)

    def start(self) -> None:
        self.state = "running"
        self.next_due = time.monotonic()

    def isRunning(self) -> bool:
        return self.state in ("running", "hang", "error")

    def stop(self) -> None:
        if self.state != "stopped":
            self.state = "stopped"
            with self.fake._lock:
                self.fake.stops += 1

    def getDefaultDevice(self) -> FakeDevice:
        return self.device

    def __enter__(self) -> "FakePipeline":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class FakeDai(types.SimpleNamespace):
    """The fake module. ``images``: frames to cycle through (default: 64x48 gradients whose
    mean encodes the frame number)."""

    def __init__(self, images: Sequence[np.ndarray] | None = None, fps: float = 30.0,
                 temperature: float = 47.5):
        super().__init__()
        self._lock = threading.Lock()
        self.images = list(images) if images is not None else None
        self.fps = fps
        self.temperature = temperature
        self.plugged = True
        self._fail_opens = 0
        self.opens = self.stops = self.closes = self.delivered = 0
        self.requests: list[dict] = []
        self.pipelines: list[FakePipeline] = []

        fake = self

        class MessageQueue:
            pass
        MessageQueue.QueueException = QueueException
        self.MessageQueue = MessageQueue
        self.ImgFrame = FakeImgFrame
        self.CameraBoardSocket = types.SimpleNamespace(AUTO="AUTO", CAM_A="CAM_A", CAM_B="CAM_B",
                                                       CAM_C="CAM_C")
        self.node = types.SimpleNamespace(Camera=FakeCamera)
        self.DeviceInfo = lambda name="": types.SimpleNamespace(deviceId=name, name=name)

        def Pipeline(arg: object = True) -> FakePipeline:
            with fake._lock:
                fake.opens += 1
                if not fake.plugged or fake._fail_opens > 0:
                    fake._fail_opens = max(0, fake._fail_opens - 1)
                    raise RuntimeError("No available devices")
            p = FakePipeline(fake, arg if isinstance(arg, FakeDevice) else None)
            fake.pipelines.append(p)
            return p

        def Device(info: object = None) -> FakeDevice:
            if not fake.plugged:
                raise RuntimeError("No available devices")
            return FakeDevice(fake, info)

        self.Pipeline = Pipeline
        self.Device = Device

    @classmethod
    def from_recording(cls, path: object, **kw: object) -> "FakeDai":
        """A fake camera that shows the frames of a recording folder (storage/recording.py)."""
        from storage.recording import Recording
        return cls([f.image for f in Recording(path).frames()], **kw)

    def image(self, n: int) -> np.ndarray:
        if self.images:
            return self.images[n % len(self.images)]
        img = np.zeros((48, 64, 3), np.uint8)
        img[:] = n % 256
        return img

    # -- cues ------------------------------------------------------------------------------

    def kill(self, mode: str = "closed", unplug: bool = True) -> None:
        if unplug:
            self.plugged = False
        for p in self.pipelines:
            if p.state == "running":
                p.state = mode

    def unplug(self) -> None:
        self.plugged = False

    def plug(self) -> None:
        self.plugged = True

    def fail_opens(self, n: int) -> None:
        with self._lock:
            self._fail_opens = n

    @property
    def running(self) -> list[FakePipeline]:
        return [p for p in self.pipelines if p.state == "running"]

"""RTSP / HTTP streams, V4L2 devices and video files through OpenCV as a frame source."""
from __future__ import annotations

import os
import time
from typing import Any, Callable

from pipeline.frame import Frame

from .backoff import Backoff
from .base import SourceEnded, ThreadedSource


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

"""Replay of a recording folder as a frame source (docs/recording.md)."""
from __future__ import annotations

import os
import time
from typing import Any, Callable

from pipeline.frame import Frame

from .backoff import Backoff
from .base import SourceEnded, ThreadedSource


class ReplaySource(ThreadedSource):
    """Replays a recording folder (storage/recording.py). ``realtime``: frames are paced by their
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
        from storage.recording import Recording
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

"""The per-frame step run as a two-stage pipeline (docs/architecture.md, "the loop's two stages").

Stage 1, the models of a frame (``UnitStep.infer``: detector and depth network, which read only
the image), runs on a worker thread; stage 2, everything after them (``UnitStep.finish``:
anchoring, the per-object stages, tracks, the alarm policy), runs on the caller's thread. While
the caller finishes frame N the worker already runs the models on frame N+1, so on two cores the
Python stages hide behind inference instead of adding to it. Inside stage 1 the depth network
runs on a second worker beside the detector (ONNX Runtime releases the GIL).

Frames come out in the order they went in, one for one, and the results are those of the serial
``UnitStep.step`` bit for bit: stage 1 touches no state stage 2 uses, and stage 2 runs in order
on one thread. A frame whose stage 1 or 2 raises comes out with its error (the daemon steps it
blind, replay re-raises it); no frame is dropped. Both workers are daemon threads that end on
``close`` within a bounded wait, so a model call that hangs cannot hold the process at exit.

The daemon (`towerwatch run`), `towerwatch replay` / `eval` and `towerwatch bench` all drive the
unit through this class; ``overlap=False`` is the serial loop, kept for the bench's comparison.
"""
from __future__ import annotations

import collections
import logging
import queue
import threading
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Callable

from pipeline.frame import Frame
from pipeline.unit import StepOutput, UnitStep

log = logging.getLogger("towerwatch.pipelined")

CLOSE_TIMEOUT_S = 5.0


class Lane:
    """One daemon thread that runs submitted calls one at a time, in order. ``close`` asks it
    to end after the calls already submitted and waits at most ``timeout`` seconds."""

    def __init__(self, name: str):
        self.name = name
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], Any]) -> Future:
        future: Future = Future()
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.name}: closed")
            self._queue.put((fn, future))
        return future

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, future = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting caller
                future.set_exception(exc)
            del fn, future, item   # a finished frame is not kept alive by the idle worker

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def close(self, timeout: float = CLOSE_TIMEOUT_S) -> bool:
        """True when the thread has ended within ``timeout``."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._queue.put(None)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("%s: worker did not end within %.1f s (a model call still running)",
                        self.name, timeout)
            return False
        return True


@dataclass
class Stepped:
    """One frame out of the pipeline: its step's output, or the error its step raised."""

    frame: Frame
    output: StepOutput | None
    error: BaseException | None = None
    tag: Any = None
    """The caller's value pushed with the frame (the daemon's read time), handed back with it."""

    def value(self) -> StepOutput:
        """The output; raises the step's error (replay and eval stop on a failing model)."""
        if self.error is not None:
            raise self.error
        return self.output


class PipelinedStep:
    """A UnitStep driven with the models of the next frame running while this one finishes.

    ``push(frame)`` starts the frame and returns the frames finished meanwhile (the one pushed
    before it, when overlapping); ``drain()`` finishes what is still in flight (call it when no
    next frame is at hand, so a frame never waits for its successor); ``close()`` ends the
    workers. ``overlap=False``: each push runs the whole step at once (the serial loop);
    ``models_side_by_side``: the depth network runs on its own worker beside the detector."""

    def __init__(self, unit: UnitStep, *, overlap: bool = True, models_side_by_side: bool | None = None):
        self.unit = unit
        self.overlap = overlap
        side = overlap if models_side_by_side is None else models_side_by_side
        self._infer_lane = Lane("towerwatch-infer") if overlap else None
        self._depth_lane = Lane("towerwatch-depth") if side else None
        self._pending: collections.deque[tuple[Frame, Any, Future]] = collections.deque()

    @property
    def pending(self) -> int:
        """Frames pushed and not yet handed back."""
        return len(self._pending)

    def _fork(self, fn: Callable[[], Any]) -> Callable[[], Any]:
        return self._depth_lane.submit(fn).result

    def _infer(self, frame: Frame):
        return self.unit.infer(frame, self._fork if self._depth_lane is not None else None)

    def push(self, frame: Frame, tag: Any = None) -> list[Stepped]:
        if self._infer_lane is None:
            try:
                inference = self._infer(frame)
            except Exception as exc:  # noqa: BLE001 - the caller decides (blind step, or re-raise)
                return [Stepped(frame, None, exc, tag)]
            return [self._finish(frame, tag, inference)]
        self._pending.append((frame, tag, self._infer_lane.submit(lambda: self._infer(frame))))
        done = []
        while len(self._pending) > 1:
            done.append(self._finish_oldest(None))
        return done

    def drain(self, timeout: float | None = None) -> list[Stepped]:
        """Finish every frame in flight, in order. ``timeout``: how long to wait for each one's
        models (None: as long as they take); a frame whose models do not end in time comes out
        with a TimeoutError."""
        done = []
        while self._pending:
            done.append(self._finish_oldest(timeout))
        return done

    def _finish_oldest(self, timeout: float | None) -> Stepped:
        frame, tag, future = self._pending.popleft()
        try:
            inference = future.result(timeout)
        except FutureTimeout:
            future.cancel()
            return Stepped(frame, None, TimeoutError(
                f"frame {frame.seq}: the models did not finish within {timeout:g} s"), tag)
        except Exception as exc:  # noqa: BLE001 - the caller decides (blind step, or re-raise)
            return Stepped(frame, None, exc, tag)
        return self._finish(frame, tag, inference)

    def _finish(self, frame: Frame, tag: Any, inference) -> Stepped:
        try:
            return Stepped(frame, self.unit.finish(inference), None, tag)
        except Exception as exc:  # noqa: BLE001 - the caller decides
            return Stepped(frame, None, exc, tag)

    def close(self, timeout: float = CLOSE_TIMEOUT_S) -> bool:
        """End the workers (after any call already running), waiting at most ``timeout`` seconds
        for each; frames still in flight are dropped (``drain`` first to keep them). True when
        every worker has ended."""
        self._pending.clear()
        ended = True
        for lane in (self._infer_lane, self._depth_lane):
            if lane is not None:
                ended = lane.close(timeout) and ended
        return ended

    def __enter__(self) -> "PipelinedStep":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""Health figures of the running unit: what Zenoh ``state``, the Modbus status registers and
``towerwatch status`` show.

The daemon feeds one ``Health``: ``stage("detect", seconds)`` (or ``with health.timed("detect")``)
per pipeline stage and frame, ``frame()`` per processed frame, ``latency(seconds)`` from
capture to publish, ``gauge("camera_temp_c", v)`` and ``counter("drops", n)`` for figures owned
elsewhere (the source's drop count, the IO board's error count). ``snapshot()`` returns a
strict-JSON dict (no NaN: None where a figure is unknown) with the windowed statistics plus
process RSS and open file descriptors (/proc/self) and the CPU temperature
(/sys/class/thermal), read at snapshot time. Thread-safe; O(window) per snapshot.
"""
from __future__ import annotations

import collections
import contextlib
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

_CPU_ZONE_HINTS = ("x86_pkg_temp", "cpu", "soc", "coretemp", "cpu-thermal", "package")


def percentile(values: list[float], q: float) -> float | None:
    """Linear-interpolated percentile (q in 0..100) of ``values``; None if empty."""
    if not values:
        return None
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def _status_bytes(status_path: str | os.PathLike[str], key: str) -> int | None:
    """The ``key`` line of /proc/self/status (a figure in kB), in bytes; None where unreadable."""
    try:
        for line in Path(status_path).read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def read_rss_bytes(status_path: str | os.PathLike[str] = "/proc/self/status") -> int | None:
    """Resident set size from the VmRSS line, in bytes."""
    return _status_bytes(status_path, "VmRSS:")


def read_peak_rss_bytes(status_path: str | os.PathLike[str] = "/proc/self/status") -> int | None:
    """The resident set's high-water mark (VmHWM) in bytes: since the process began, or since
    ``reset_peak_rss``."""
    return _status_bytes(status_path, "VmHWM:")


def reset_peak_rss(clear_refs: str | os.PathLike[str] = "/proc/self/clear_refs") -> bool:
    """Sets the high-water mark to the present RSS (Linux: "5" into clear_refs), so that a later
    ``read_peak_rss_bytes`` is the peak of what ran in between; False where it cannot."""
    try:
        Path(clear_refs).write_text("5")
        return True
    except OSError:
        return False


class PeakRss:
    """Peaks of parts of a run, and of the whole process across them. Resetting the kernel's
    high-water mark also resets what getrusage reports, so the process's peak is kept here:
    ``start`` notes the peak so far, then resets it; ``read`` is the peak since ``start``."""

    def __init__(self) -> None:
        self._process = 0
        self.resets = True

    def start(self) -> None:
        self._process = max(self._process, read_peak_rss_bytes() or 0)
        self.resets = reset_peak_rss() and self.resets

    def read(self) -> int | None:
        """The peak since the last ``start`` (None where the mark could not be reset)."""
        v = read_peak_rss_bytes()
        self._process = max(self._process, v or 0)
        return v if self.resets else None

    def process_bytes(self) -> int:
        import resource
        return max(self._process, read_peak_rss_bytes() or 0,
                   resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


PROCESS_PEAK = PeakRss()
"""This process's: the bench's loop passes each take their own peak, and the bench reports the
whole process's as well."""


def read_rss_split_bytes(status_path: str | os.PathLike[str] = "/proc/self/status") -> dict[str, int] | None:
    """The resident set split in bytes: ``anon`` (the process's own memory) and ``file`` (resident
    pages of mapped files: numba's LLVM, onnxruntime, OpenCV, the models). The file part is shared
    and reclaimable, and how much of a library is mapped in depends on the page cache."""
    out = {}
    try:
        for line in Path(status_path).read_text().splitlines():
            for key, name in (("RssAnon:", "anon"), ("RssFile:", "file")):
                if line.startswith(key):
                    out[name] = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return out if len(out) == 2 else None


def count_fds(fd_dir: str | os.PathLike[str] = "/proc/self/fd") -> int | None:
    try:
        return len(os.listdir(fd_dir))
    except OSError:
        return None


def read_cpu_temperature(root: str | os.PathLike[str] = "/sys/class/thermal") -> float | None:
    """°C of the zone whose type looks like the CPU package; else the hottest zone; None if
    the machine exposes none (containers, some VMs)."""
    zones: list[tuple[str, float]] = []
    try:
        entries = sorted(Path(root).glob("thermal_zone*"))
    except OSError:
        return None
    for zone in entries:
        try:
            milli = int((zone / "temp").read_text().strip())
        except (OSError, ValueError):
            continue
        try:
            kind = (zone / "type").read_text().strip().lower()
        except OSError:
            kind = ""
        zones.append((kind, milli / 1000.0))
    if not zones:
        return None
    for hint in _CPU_ZONE_HINTS:
        for kind, value in zones:
            if hint in kind:
                return value
    return max(v for _, v in zones)


def _stats_ms(values: list[float]) -> dict[str, Any]:
    def ms(v: float | None) -> float | None:
        return None if v is None else round(v * 1000.0, 3)
    return {"n": len(values), "median_ms": ms(percentile(values, 50)),
            "p90_ms": ms(percentile(values, 90)), "max_ms": ms(max(values) if values else None)}


class Health:
    """``window``: samples kept per stage and for latency. ``fps_window_s``: fps is counted
    over the frames of the last this-many seconds."""

    def __init__(self, window: int = 300, fps_window_s: float = 10.0, *,
                 clock: Callable[[], float] = time.monotonic,
                 proc_self: str | os.PathLike[str] = "/proc/self",
                 thermal_root: str | os.PathLike[str] = "/sys/class/thermal"):
        self.window = window
        self.fps_window_s = fps_window_s
        self._clock = clock
        self._proc = Path(proc_self)
        self._thermal = thermal_root
        self._lock = threading.Lock()
        self._stages: dict[str, collections.deque[float]] = {}
        self._latency: collections.deque[float] = collections.deque(maxlen=window)
        self._frame_times: collections.deque[float] = collections.deque()
        self._gauges: dict[str, Any] = {}
        self._counters: dict[str, int] = {}
        self.frames = 0
        self.started = clock()

    def stage(self, name: str, seconds: float) -> None:
        with self._lock:
            q = self._stages.get(name)
            if q is None:
                q = self._stages[name] = collections.deque(maxlen=self.window)
            q.append(float(seconds))

    @contextlib.contextmanager
    def timed(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.stage(name, time.perf_counter() - t)

    def frame(self) -> None:
        now = self._clock()
        with self._lock:
            self.frames += 1
            self._frame_times.append(now)
            self._trim(now)

    def latency(self, seconds: float) -> None:
        """Capture → publish time of one frame (the daemon measures it on one clock)."""
        with self._lock:
            self._latency.append(float(seconds))

    def gauge(self, name: str, value: Any) -> None:
        with self._lock:
            self._gauges[name] = _finite_or_none(value)

    def counter(self, name: str, value: int) -> None:
        with self._lock:
            self._counters[name] = int(value)

    def _trim(self, now: float) -> None:
        edge = now - self.fps_window_s
        while self._frame_times and self._frame_times[0] < edge:
            self._frame_times.popleft()

    def fps(self) -> float:
        with self._lock:
            self._trim(self._clock())
            times = list(self._frame_times)
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def snapshot(self) -> dict[str, Any]:
        fps = self.fps()
        with self._lock:
            stages = {name: _stats_ms(list(q)) for name, q in self._stages.items()}
            lat = list(self._latency)
            gauges = dict(self._gauges)
            counters = dict(self._counters)
            frames = self.frames
            uptime = self._clock() - self.started
        rss = read_rss_bytes(self._proc / "status")

        def ms(v: float | None) -> float | None:
            return None if v is None else round(v * 1000.0, 3)
        return {
            "uptime_s": round(uptime, 3),
            "frames": frames,
            "fps": round(fps, 3),
            "stages": stages,
            "latency_ms": {"n": len(lat), "p50": ms(percentile(lat, 50)),
                           "p90": ms(percentile(lat, 90)), "p99": ms(percentile(lat, 99)),
                           "max": ms(max(lat) if lat else None)},
            "rss_mb": None if rss is None else round(rss / 2**20, 2),
            "open_fds": count_fds(self._proc / "fd"),
            "cpu_temp_c": read_cpu_temperature(self._thermal),
            **{k: v for k, v in counters.items()},
            **{k: v for k, v in gauges.items()},
        }


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def status_line(snapshot: dict[str, Any], faults: tuple[str, ...] | list[str] = ()) -> str:
    """The one-line text for sd_notify ``STATUS=`` (shown by ``systemctl status``), e.g.
    ``OK fps 14.9 lat_p90 82ms rss 212MB fds 41`` or ``CAMERA_LOST,IO_BOARD_LOST fps 0.0 ...``."""
    parts = [",".join(faults) if faults else "OK", f"fps {snapshot.get('fps', 0.0):.1f}"]
    p90 = (snapshot.get("latency_ms") or {}).get("p90")
    if p90 is not None:
        parts.append(f"lat_p90 {p90:.0f}ms")
    if snapshot.get("rss_mb") is not None:
        parts.append(f"rss {snapshot['rss_mb']:.0f}MB")
    if snapshot.get("open_fds") is not None:
        parts.append(f"fds {snapshot['open_fds']}")
    if snapshot.get("cpu_temp_c") is not None:
        parts.append(f"cpu {snapshot['cpu_temp_c']:.0f}C")
    return " ".join(parts)

"""Pipeline figures of `towerwatch bench`: per-stage times, frames/s, the share of frame time
outside model inference, the naive full-frame pseudo-LiDAR baseline for the speed ratio, and the
capture-to-alarm latency through a real comms Bus."""
from __future__ import annotations

import gc
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from comms.bus import Bus
from comms.config_store import ConfigStore
from comms.link import Link
from comms.messages import ObjectsMessage
from comms.outbox import Outbox
from firmware_host.unit.processing import UnitProcessor, load_models
from pipeline.camera import Camera
from pipeline.site import Site, load_site_text
from pipeline.unit import nearest_distance
from storage.recording import Recording

from .config import DEFAULT_CONFIG

INFERENCE_STAGES = ("detect", "depth")
BASELINE_FRAMES = 20
BASELINE_MAX_RANGE_M = 600.0   # a pseudo-LiDAR keeps what a LiDAR would see; the anchored fit
                               # puts sky pixels kilometres away


def _stats(values: list[float]) -> dict[str, float]:
    v = sorted(values)
    if not v:
        return {"median": float("nan"), "p90": float("nan")}
    return {"median": statistics.median(v), "p90": v[min(len(v) - 1, int(0.9 * len(v)))]}


def _percentiles(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    v = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max()),
            "n": int(v.size)}


def _recording(path: str | None, tmp: Path) -> Path:
    """The given recording, or crane_breach rendered by the twin in a child process (so the
    renderer's memory does not count in the unit's peak RSS)."""
    if path:
        return Path(path)
    out = tmp / "crane_breach"
    subprocess.run([sys.executable, "-m", "firmware_host.cli", "sim", "crane_breach", "--out", str(out),
                    "--size", "640x360", "--with-depth", "--seed", "11"], check=True,
                   stdout=subprocess.DEVNULL)
    return out


class _Processors:
    """Builds UnitProcessors with the same models for the timed run and the latency run."""

    def __init__(self, rec: Recording, rec_path: Path, config: str | None, state_dir: Path):
        self.config_path = Path(config or DEFAULT_CONFIG).resolve()
        self.store = ConfigStore(self.config_path, state_dir=state_dir)
        self.site = load_site_text(rec.site_text, str(rec_path / "site.toml"))
        self.rec = rec
        try:
            models = load_models(self.store.config.models, self.store.resolve)
        except Exception as exc:  # noqa: BLE001 - reported, the bench goes on with oracle inputs
            models, self.why = None, str(exc)
        else:
            self.why = ""
        self.oracle = models is None or models.detector is None or models.depth is None
        if self.oracle:
            from firmware_host.unit.models_loader import Models

            models = Models()
        self.models = models
        # Oracle depth needs the recording's depth/; without it the oracle run ranges objects
        # from their boxes alone (and the baseline has no depth to lift).
        self.oracle_depth = self.oracle and rec.has_depth and rec.depth_unit_m is not None

    def make(self) -> UnitProcessor:
        return UnitProcessor(self.site, self.rec.size, self.store.config.alarm, self.models,
                             oracle_boxes=self.oracle, oracle_depth=self.oracle_depth)

    @property
    def inputs(self) -> str:
        if not self.oracle:
            m = self.store.config.models
            names = ", ".join(Path(p).name for p in (m.detector, m.depth, m.ppcdo) if p)
            whose = "bundled models" if self.config_path == Path(DEFAULT_CONFIG).resolve() else "the config's models"
            return f"{whose} ({names}; {self.config_path})"
        depth = "oracle depth" if self.oracle_depth else "no depth (recording has none)"
        return (f"oracle boxes + {depth} (no models: model stages not measured"
                + (f"; {self.why}" if self.why else "") + ")")


def pipeline_figures(recording: str | None, frames: int, config: str | None, *,
                     latency: bool = True) -> dict:
    with tempfile.TemporaryDirectory(prefix="towerwatch-bench-") as tmp:
        rec_path = _recording(recording, Path(tmp))
        rec = Recording(rec_path)
        procs = _Processors(rec, rec_path, config, Path(tmp) / "state")
        proc = procs.make()
        site = procs.site
        # the part of the recording with the hazard in view and working, where the work is
        seqs = [e.seq for e in rec.frame_index]
        busy = [q for q in seqs if any(o.get("visible") for o in rec.truth_by_seq.get(q, {}).get("objects", []))]
        picked = (busy or seqs)[-frames:]
        wanted = set(picked)
        stages: dict[str, list[float]] = {}
        wall = []
        baseline = _Baseline(site, rec.size)
        n_picked = 0
        # streamed: the bench must not hold frames in memory
        for f in rec.frames(with_depth=proc.oracle_depth):
            if f.seq not in wanted:
                continue
            n_picked += 1
            t0 = time.perf_counter()
            out = proc.step(f)
            wall.append((time.perf_counter() - t0) * 1e3)
            for k, v in out.result.stage_ms.items():
                stages.setdefault(k, []).append(v)
            if baseline.n < BASELINE_FRAMES:
                baseline.frame(f, out, proc.oracle_depth)
            del f, out
        stages["policy+glue"] = [w - t for w, t in zip(wall, stages.get("total", []))]
        total = statistics.median(wall) if wall else float("nan")
        inference = sum(statistics.median(stages[k]) for k in INFERENCE_STAGES if k in stages)
        fps = 1000.0 / total if wall else 0.0
        base = baseline.figures()
        result = {
            "recording": str(rec_path) if recording else "crane_breach (rendered, 640x360)",
            "frames": n_picked,
            "inputs": procs.inputs,
            "fps": fps,
            "frame_ms": _stats(wall),
            "stages_ms": {k: _stats(v) for k, v in stages.items()},
            "outside_inference_share": (total - inference) / total if wall and total > 0 else None,
            "baseline": base,
            "speedup_vs_baseline": fps / base["fps"] if base["fps"] else None,
            "speedup_vs_baseline_geometry_only": (fps / base["geometry_only_fps"]
                                                  if base["geometry_only_fps"] else None),
        }
        if latency:
            del proc, baseline          # the latency run gets a fresh unit; free the timed one's state
            gc.collect()
            result["latency_ms"] = capture_to_bus_latency(rec, procs.make(), picked, Path(tmp) / "latency")
        return result


class _Baseline:
    """Full-frame pseudo-LiDAR, the approach GCDR replaces: lift every pixel, voxelise at 0.5 m,
    drop ground voxels, cluster the rest on a bird's-eye grid, and measure every occupied voxel
    against the site. Same depth input as the pipeline run: the recording's depth when the
    pipeline runs on oracle depth, else the depth model's anchored output of that very frame.

    Its frame time is this geometry plus, when the depth comes from the model, the depth and
    anchoring stages of the same frame (a pseudo-LiDAR unit must run them too)."""

    def __init__(self, site: Site, size: tuple[int, int]):
        cam = site.camera
        if size != cam.size:
            cam = Camera(cam.intrinsics.scaled(*size), cam.pose)
        self.site, self.cam = site, cam
        self.uv = cam.pixel_grid()
        self.geometry_ms: list[float] = []
        self.depth_ms: list[float] = []
        self.skipped = 0
        self.source = None

    @property
    def n(self) -> int:
        return len(self.geometry_ms)

    def frame(self, f, out, oracle_depth: bool) -> None:
        if oracle_depth:
            depth, self.source = f.depth, "recording depth (oracle)"
            model_ms = 0.0
        else:
            a = out.result.anchor
            depth = a.metric_depth if a is not None and a.ok else None
            self.source = "depth model, anchored"
            model_ms = out.result.stage_ms.get("depth", 0.0) + out.result.stage_ms.get("anchor", 0.0)
        if depth is None or np.size(depth) != len(self.uv):
            self.skipped += 1
            return
        self.geometry_ms.append(naive_baseline_ms(self.site, self.cam, self.uv, depth))
        self.depth_ms.append(model_ms)

    def figures(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": "full_frame_pseudo_lidar", "depth_input": self.source,
                               "frames": self.n, "skipped_no_depth": self.skipped,
                               "fps": None, "geometry_only_fps": None}
        if self.n:
            geo = statistics.median(self.geometry_ms)
            full = statistics.median([g + d for g, d in zip(self.geometry_ms, self.depth_ms)])
            out.update(geometry_ms=geo, frame_ms=full, fps=1000.0 / full, geometry_only_fps=1000.0 / geo)
        return out


def naive_baseline_ms(site: Site, cam: Camera, uv: np.ndarray, depth) -> float:
    """One frame of the full-frame pseudo-LiDAR baseline on a metric depth map (ms)."""
    t0 = time.perf_counter()
    depth = np.asarray(depth, dtype=float).ravel()
    ok = np.isfinite(depth) & (depth > 0) & (depth <= BASELINE_MAX_RANGE_M)
    pts = cam.unproject(uv[ok], depth[ok])
    vox = np.unique(np.floor(pts / 0.5).astype(np.int64), axis=0)
    centres = (vox + 0.5) * 0.5
    ground = site.ground.height(centres[:, 0], centres[:, 1])
    above = centres[centres[:, 2] > ground + 0.5]
    if len(above):
        ij = np.floor((above[:, :2] - above[:, :2].min(axis=0)) / 0.5).astype(np.int64)
        grid = np.zeros((int(ij[:, 1].max()) + 1, int(ij[:, 0].max()) + 1), np.uint8)
        grid[ij[:, 1], ij[:, 0]] = 1
        cv2.connectedComponents(grid)
        site.distances.query(above)
    return (time.perf_counter() - t0) * 1e3


def naive_baseline_fps(site: Site, size: tuple[int, int], depths: list) -> float:
    """Frames/s of the baseline's geometry over metric depth maps (frames or arrays); frames
    without a depth map of the right size are skipped, never fatal. 0.0 when none is usable."""
    cam = site.camera
    if size != cam.size:
        cam = Camera(cam.intrinsics.scaled(*size), cam.pose)
    uv = cam.pixel_grid()
    times = []
    for d in depths:
        d = getattr(d, "depth", d)
        if d is None or np.size(d) != len(uv):
            continue
        times.append(naive_baseline_ms(site, cam, uv, d))
    return 1000.0 / statistics.median(times) if times else 0.0


class _InProcessLink(Link):
    """A link that accepts everything and notes when each message was handed to it."""

    name = "bench"

    def __init__(self) -> None:
        self.handed: list[tuple[str, float]] = []

    def publish(self, topic, payload, attachment=None) -> bool:
        self.handed.append((topic, time.perf_counter()))
        return True

    def stop(self) -> None:
        pass


def capture_to_bus_latency(rec: Recording, proc: UnitProcessor, seqs: list[int], state_dir: Path,
                           speed: float = 1.0) -> dict[str, Any]:
    """Capture → alarm on the bus, as a live unit sees it. Frame i is "captured" at its
    recorded time on a wall clock started with the run (t_i − t_first); the loop takes the newest
    captured frame (older ones are dropped, as the live sources drop), reads it, runs the real
    processing step, and hands its alarm events, objects and unit state to a real ``comms.Bus``
    (SQLite outbox, store-before-send) with an in-process link. Latency = when the link got the
    frame's last message − the frame's capture instant; ``alarm`` is the same for the frames
    that raised an alarm event."""
    state_dir.mkdir(parents=True, exist_ok=True)
    link = _InProcessLink()
    bus = Bus([link], Outbox(state_dir / "outbox.sqlite"), tick_s=None)
    bus.start(None)
    entries = {e.seq: e for e in rec.frame_index}
    seqs = [q for q in seqs if q in entries]
    lat, alarm_lat, dropped = [], [], 0
    try:
        if not seqs:
            return {**_percentiles([]), "alarm": _percentiles([]), "frames": 0, "dropped": 0}
        t_first = entries[seqs[0]].t
        captured_at = [(entries[q].t - t_first) / speed for q in seqs]
        # warm-up outside the clock: the first step sets the motion reference and warms caches
        first = rec.read_frame(seqs[0], with_depth=proc.oracle_depth)
        if first is not None:
            proc.step(first)
        start = time.perf_counter()
        i = 1
        while i < len(seqs):
            now = time.perf_counter() - start
            if captured_at[i] > now:
                time.sleep(captured_at[i] - now)
                now = captured_at[i]
            newest = i
            while newest + 1 < len(seqs) and captured_at[newest + 1] <= now:
                newest += 1
            dropped += newest - i
            i = newest
            frame = rec.read_frame(seqs[i], with_depth=proc.oracle_depth)
            t_cap = start + captured_at[i]
            i += 1
            if frame is None:
                continue
            step = proc.step(frame)
            for ev in step.events:
                bus.publish("alarm", ev.to_dict())
            r = step.result
            bus.publish("objects", ObjectsMessage(frame.seq, frame.t_capture, r.as_dict()["tracks"]).to_dict())
            d, s, _ = nearest_distance(r)
            bus.publish("state", {"unit_level": step.unit_level.name, "nearest_m": d, "sigma_m": s})
            ms = (link.handed[-1][1] - t_cap) * 1e3
            lat.append(ms)
            if any(ev.level.name == "ALARM" for ev in step.events):
                alarm_lat.append(ms)
            link.handed.clear()
            del frame, step, r
    finally:
        bus.stop()
        bus.outbox.close()
    return {**_percentiles(lat), "alarm": _percentiles(alarm_lat), "frames": len(lat), "dropped": dropped,
            "clock": f"recorded frame times at {speed:g}x, newest frame taken, older dropped"}
def soak(recording: str | None, frames: int, config: str | None, sample_every: int = 500) -> dict:
    """A long run through the looped recording: RSS, open file descriptors and frames/s sampled
    as it goes, so a leak shows as a slope (memory must stay flat over a long replay)."""
    from firmware_host.unit.health import count_fds, read_rss_bytes
    from firmware_host.unit.models_loader import Models

    with tempfile.TemporaryDirectory(prefix="towerwatch-soak-") as tmp:
        rec_path = _recording(recording, Path(tmp))
        rec = Recording(rec_path)
        store = ConfigStore(config or DEFAULT_CONFIG, state_dir=Path(tmp) / "state")
        site = load_site_text(rec.site_text, str(rec_path / "site.toml"))
        proc = UnitProcessor(site, rec.size, store.config.alarm, Models(), oracle_boxes=True, oracle_depth=True)
        curve = []
        done, t_last, n_last = 0, time.perf_counter(), 0
        offset = 0.0
        span = (rec.frame_index[-1].t - rec.frame_index[0].t) + 1.0 / (rec.fps or 10.0)
        while done < frames:
            for f in rec.frames(with_depth=True):
                f.t_capture += offset
                proc.step(f)
                done += 1
                if done % sample_every == 0 or done == frames:
                    now = time.perf_counter()
                    curve.append({"frame": done, "rss_mb": (read_rss_bytes() or 0) / 2 ** 20,
                                  "fds": count_fds(), "fps": (done - n_last) / max(now - t_last, 1e-9)})
                    t_last, n_last = now, done
                if done >= frames:
                    break
            offset += span
    rss = [c["rss_mb"] for c in curve]
    half = len(rss) // 2
    return {"frames": done, "curve": curve,
            "rss_growth_mb": (statistics.median(rss[half:]) - statistics.median(rss[:half])) if half else 0.0,
            "fds_first_last": [curve[0]["fds"], curve[-1]["fds"]] if curve else None}

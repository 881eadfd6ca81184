"""Pipeline figures of `towerwatch bench`: per-stage times, frames/s, the share of frame time
outside model inference, the naive full-frame pseudo-LiDAR baseline for the speed ratio, and the
capture-to-alarm latency through a real comms Bus.

Each figure is measured for the unit's two-stage loop ("overlapped": firmware_host/unit/
pipelined.py, the models of frame N+1 running while frame N finishes) and for the serial loop
(one frame at a time, models one after the other) in the same process, in alternating passes
over the same frames (serial, overlapped, serial, ... ``rounds`` times), with the load average
noted at each pass, because these machines are shared and noisy. Every pass starts a fresh unit
on the same models and checks that its results and alarm events equal the first serial pass's.

Definitions (README, performance): a pass steps the frames back to back; its frame period is the
loop's time per frame handed out, not counting fetching the frame from the recording (a live
source decodes on its own thread); ``fps`` = 1000 / median period; ``outside_inference_share`` =
1 − median inference wall time / median period, the part of the frame period that the models do
not cover (serial: ≈ everything after the models; overlapped: the time the model worker waits
for the rest of the loop)."""
from __future__ import annotations

import gc
import hashlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from comms.bus import Bus
from comms.config_store import ConfigStore
from comms.link import Link
from comms.messages import ObjectsMessage
from comms.outbox import Outbox
from firmware_host.unit.health import PROCESS_PEAK
from firmware_host.unit.pipelined import PipelinedStep
from firmware_host.unit.processing import UnitProcessor, load_models
from pipeline.camera import Camera
from pipeline.site import Site, load_site_text
from pipeline.unit import nearest_distance
from storage.recording import Recording

from .config import DEFAULT_CONFIG

MODES = ("serial", "overlapped")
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

    def __init__(self, rec: Recording, rec_path: Path, config: str | None, state_dir: Path,
                 threads: int | None = None):
        self.config_path = Path(config or DEFAULT_CONFIG).resolve()
        self.store = ConfigStore(self.config_path, state_dir=state_dir)
        self.site = load_site_text(rec.site_text, str(rec_path / "site.toml"))
        self.rec = rec
        section = self.store.config.models
        if threads:
            section = replace(section, intra_op_threads=threads)
        self.threads = section.intra_op_threads
        try:
            models = load_models(section, self.store.resolve)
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
                             oracle_boxes=self.oracle, oracle_depth=self.oracle_depth,
                             wire_watch=self.store.config.models.wire_watch,
                             slewing_plane=self.store.config.models.slewing_plane)

    @property
    def inputs(self) -> str:
        if not self.oracle:
            m = self.store.config.models
            names = ", ".join(Path(p).name for p in (m.detector, m.depth, m.ppcdo, m.edge) if p)
            whose = "bundled models" if self.config_path == Path(DEFAULT_CONFIG).resolve() else "the config's models"
            return f"{whose} ({names}; {self.config_path})"
        depth = "oracle depth" if self.oracle_depth else "no depth (recording has none)"
        return (f"oracle boxes + {depth} (no models: model stages not measured"
                + (f"; {self.why}" if self.why else "") + ")")


def pipeline_figures(recording: str | None, frames: int, config: str | None, *,
                     latency: bool = True, rounds: int = 1, threads: int | None = None,
                     latency_speed: float = 1.0) -> dict:
    """The overlapped loop's figures at the top level, the serial loop's under ``serial``, and
    every pass under ``passes`` (mode, round, load average, its own figures)."""
    with tempfile.TemporaryDirectory(prefix="towerwatch-bench-") as tmp:
        rec_path = _recording(recording, Path(tmp))
        rec = Recording(rec_path)
        procs = _Processors(rec, rec_path, config, Path(tmp) / "state", threads)
        # the part of the recording with the hazard in view and working, where the work is
        seqs = [e.seq for e in rec.frame_index]
        busy = [q for q in seqs if any(o.get("visible") for o in rec.truth_by_seq.get(q, {}).get("objects", []))]
        picked = (busy or seqs)[-frames:]
        baseline = _Baseline(procs.site, rec.size)
        passes: list[dict[str, Any]] = []
        reference = None
        for rnd in range(max(1, rounds)):
            for mode in MODES:
                load_before = _loadavg()
                proc = procs.make()
                PROCESS_PEAK.start()      # the unit's own peak: its loop, and its loop feeding the links
                run = _timed_pass(rec, proc, set(picked), mode == "overlapped", None)
                del proc
                gc.collect()
                if reference is None:
                    reference = run["digest"]
                run["identical_to_serial"] = run["digest"] == reference
                if latency:
                    run["latency"] = capture_to_bus_latency(rec, procs.make(), picked,
                                                            Path(tmp) / f"latency-{rnd}-{mode}",
                                                            speed=latency_speed, overlap=mode == "overlapped")
                    gc.collect()
                run["peak_rss"] = PROCESS_PEAK.read()
                if mode == "serial" and rnd == 0:
                    # the baseline lifts whole frames: its own pass, outside the unit's peak
                    _timed_pass(rec, procs.make(), set(picked[:BASELINE_FRAMES]), False, baseline)
                    gc.collect()
                run.update(mode=mode, round=rnd + 1, loadavg=[load_before, _loadavg()])
                passes.append(run)
        base = baseline.figures()
        figures = {mode: _mode_figures([r for r in passes if r["mode"] == mode], base, latency) for mode in MODES}
        result = {
            "recording": str(rec_path) if recording else "crane_breach (rendered, 640x360)",
            "frames": figures["overlapped"]["frames"],
            "inputs": procs.inputs,
            "intra_op_threads": procs.threads,
            "loop": "overlapped (two-stage: models of frame N+1 while frame N finishes; depth beside the detector)",
            **{k: v for k, v in figures["overlapped"].items() if k != "frames"},
            "baseline": base,
            "serial": figures["serial"],
            "identical_to_serial": all(r["identical_to_serial"] for r in passes),
            "passes": [_pass_summary(r, base) for r in passes],
            "loop_peak_rss_mb": (max(r["peak_rss"] for r in passes) / 2 ** 20
                                 if all(r["peak_rss"] is not None for r in passes) else None),
            "definitions": {
                "fps": "1000 / median frame period, frames back to back (fetching the frame not counted)",
                "outside_inference_share": "1 - median model-stage wall time / median frame period",
                "objects_ms_by_count": "the objects stage's wall time, by the frame's number of objects",
                "objects_cpu_ms_by_count": "the same stage's own thread CPU time: its cost without the wait "
                                           "for a core the models hold",
                "latency_ms": f"capture -> last message handed to the links, frames released at {latency_speed:g}x "
                              "their recorded times, newest taken, older dropped",
                "loop_peak_rss_mb": "the most resident memory while a pass's unit ran its loop and fed the links "
                                    "(the kernel's high-water mark, reset before each pass); peak_rss_mb is the "
                                    "bench's whole process, the baseline's whole-frame lifts included",
            },
        }
        return result


def _loadavg() -> list[float] | None:
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return None


def _digest_update(h, out) -> None:
    """A frame's result (every field but the timings) and its alarm events into ``h``."""
    row = out.result.as_dict()
    row.pop("stage_ms", None)
    row["unit_level"] = out.unit_level.name
    h.update(json.dumps(row, sort_keys=True).encode())
    for ev in out.events:
        h.update(json.dumps(ev.to_dict(), sort_keys=True).encode())


def _timed_pass(rec: Recording, proc: UnitProcessor, wanted: set[int], overlap: bool,
                baseline: "_Baseline | None") -> dict[str, Any]:
    """The wanted frames back to back through the loop (``overlap``: the two-stage one). Each
    frame's period is the time the loop spent until it was handed out, the frame's fetch from
    the recording excluded; the bookkeeping here runs outside the periods."""
    period: list[float] = []
    stages: dict[str, list[float]] = {}
    by_count: dict[int, list[float]] = {}      # objects stage by the frame's number of objects
    cpu_by_count: dict[int, list[float]] = {}  # the same stage's own thread CPU time
    h = hashlib.sha256()
    n = 0

    def take(done_list, ms: float) -> None:
        nonlocal n
        for i, done in enumerate(done_list):
            out = done.value()
            n += 1
            period.append(ms if i == 0 else 0.0)
            for k, v in out.result.stage_ms.items():
                stages.setdefault(k, []).append(v)
            if "objects" in out.result.stage_ms:
                by_count.setdefault(len(out.result.objects), []).append(out.result.stage_ms["objects"])
                if "objects_cpu" in out.result.stage_ms:
                    cpu_by_count.setdefault(len(out.result.objects), []).append(out.result.stage_ms["objects_cpu"])
            if not overlap:
                stages.setdefault("policy+glue", []).append(ms - out.result.stage_ms.get("total", 0.0))
            _digest_update(h, out)
            if baseline is not None and baseline.n < BASELINE_FRAMES:
                baseline.frame(done.frame, out, proc.oracle_depth)

    with PipelinedStep(proc, overlap=overlap) as pipe:
        # streamed: the bench must not hold frames in memory
        for f in rec.frames(with_depth=proc.oracle_depth):
            if f.seq not in wanted:
                continue
            t0 = time.perf_counter()
            done = pipe.push(f)
            ms = (time.perf_counter() - t0) * 1e3
            del f
            take(done, ms)
            del done
        t0 = time.perf_counter()
        done = pipe.drain()
        take(done, (time.perf_counter() - t0) * 1e3)
    return {"period_ms": period, "stages": stages, "objects_by_count": by_count,
            "objects_cpu_by_count": cpu_by_count, "frames": n,
            "digest": h.hexdigest()}


def _mode_figures(runs: list[dict[str, Any]], base: dict[str, Any], latency: bool) -> dict[str, Any]:
    """One mode's figures over all its passes (their frames pooled)."""
    period = [v for r in runs for v in r["period_ms"]]
    stages: dict[str, list[float]] = {}
    for r in runs:
        for k, v in r["stages"].items():
            stages.setdefault(k, []).extend(v)
    fig = _frame_figures(period, stages, base)
    fig["frames"] = sum(r["frames"] for r in runs) // max(1, len(runs))
    fig["passes"] = len(runs)
    fig["stages_ms"] = {k: _stats(v) for k, v in stages.items()}
    for key, name in (("objects_by_count", "objects_ms_by_count"), ("objects_cpu_by_count", "objects_cpu_ms_by_count")):
        by_count: dict[int, list[float]] = {}
        for r in runs:
            for k, v in r.get(key, {}).items():
                by_count.setdefault(k, []).extend(v)
        fig[name] = {str(k): {**_stats(v), "frames": len(v)} for k, v in sorted(by_count.items())}
    if latency:
        lat = [v for r in runs for v in r["latency"]["values"]]
        alarm = [v for r in runs for v in r["latency"]["alarm_values"]]
        fig["latency_ms"] = {**_percentiles(lat), "alarm": _percentiles(alarm),
                             "frames": sum(r["latency"]["frames"] for r in runs),
                             "dropped": sum(r["latency"]["dropped"] for r in runs),
                             "clock": runs[0]["latency"]["clock"]}
    return fig


def _frame_figures(period: list[float], stages: dict[str, list[float]], base: dict[str, Any]) -> dict[str, Any]:
    total = statistics.median(period) if period else float("nan")
    inference = statistics.median(stages["inference"]) if stages.get("inference") else 0.0
    fps = 1000.0 / total if period and total > 0 else 0.0
    return {
        "fps": fps,
        "frame_ms": _stats(period),
        "outside_inference_share": (max(0.0, total - inference) / total if period and total > 0 else None),
        "speedup_vs_baseline": fps / base["fps"] if base["fps"] else None,
        "speedup_vs_baseline_geometry_only": (fps / base["geometry_only_fps"]
                                              if base["geometry_only_fps"] else None),
    }


def _pass_summary(r: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    fig = _frame_figures(r["period_ms"], r["stages"], base)
    med = {k: statistics.median(v) for k, v in r["stages"].items() if v}
    out = {"mode": r["mode"], "round": r["round"], "loadavg": r["loadavg"], "frames": r["frames"],
           "fps": fig["fps"], "frame_ms_median": fig["frame_ms"]["median"],
           "outside_inference_share": fig["outside_inference_share"],
           "speedup_vs_baseline": fig["speedup_vs_baseline"],
           "stages_ms_median": {k: med[k] for k in ("detect", "depth", "inference", "anchor", "motion",
                                                    "objects", "track") if k in med},
           "identical_to_serial": r["identical_to_serial"],
           "peak_rss_mb": r["peak_rss"] / 2 ** 20 if r["peak_rss"] is not None else None}
    if "latency" in r:
        out["latency_ms"] = {k: r["latency"][k] for k in ("p50", "p99", "n", "dropped")}
    return out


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
            t0 = time.perf_counter()
            # the whole map converted to metres: the unit converts only its boxes, the baseline lifts every pixel
            depth = a.metric_depth if a is not None and a.ok else None
            convert_ms = 1000.0 * (time.perf_counter() - t0)
            self.source = "depth model, anchored"
            model_ms = out.result.stage_ms.get("depth", 0.0) + out.result.stage_ms.get("anchor", 0.0) + convert_ms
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
                           speed: float = 1.0, overlap: bool = True) -> dict[str, Any]:
    """Capture → alarm on the bus, as a live unit sees it. Frame i is "captured" at its
    recorded time on a wall clock started with the run (t_i − t_first); the loop works as the
    daemon's does (daemon.py, pipelined.py): with no frame in flight it waits for the next
    capture; with one in flight it takes a frame only if one is already captured (the newest;
    older ones are dropped, as the live sources drop) and otherwise finishes the one in flight.
    Each frame's alarm events, objects and unit state go to a real ``comms.Bus`` (SQLite outbox,
    store-before-send) with an in-process link. Latency = when the link got the frame's last
    message − the frame's capture instant; ``alarm`` is the same for the frames that raised an
    alarm event. ``overlap=False``: the serial loop."""
    state_dir.mkdir(parents=True, exist_ok=True)
    link = _InProcessLink()
    bus = Bus([link], Outbox(state_dir / "outbox.sqlite"), tick_s=None)
    bus.start(None)
    entries = {e.seq: e for e in rec.frame_index}
    seqs = [q for q in seqs if q in entries]
    lat, alarm_lat, dropped = [], [], 0

    def publish(done) -> None:
        frame, t_cap = done.frame, done.tag
        step = done.value()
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

    pipe = PipelinedStep(proc, overlap=overlap)
    try:
        if not seqs:
            return {**_percentiles([]), "alarm": _percentiles([]), "frames": 0, "dropped": 0,
                    "values": [], "alarm_values": []}
        t_first = entries[seqs[0]].t
        captured_at = [(entries[q].t - t_first) / speed for q in seqs]
        # warm-up outside the clock: the first step sets the motion reference and warms caches
        first = rec.read_frame(seqs[0], with_depth=proc.oracle_depth)
        if first is not None:
            pipe.push(first)
            for done in pipe.drain():
                done.value()
        del first
        start = time.perf_counter()
        i = 1
        while i < len(seqs) or pipe.pending:
            now = time.perf_counter() - start
            if i < len(seqs) and (captured_at[i] <= now or not pipe.pending):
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
                for done in pipe.push(frame, t_cap):
                    publish(done)
                del frame
            else:
                for done in pipe.drain():
                    publish(done)
    finally:
        pipe.close()
        bus.stop()
        bus.outbox.close()
    return {**_percentiles(lat), "alarm": _percentiles(alarm_lat), "frames": len(lat), "dropped": dropped,
            "clock": f"recorded frame times at {speed:g}x, newest frame taken, older dropped",
            "values": lat, "alarm_values": alarm_lat}


def soak(recording: str | None, frames: int, config: str | None, sample_every: int = 500,
         models: bool = False) -> dict:
    """A long run through the looped recording: RSS, open file descriptors and frames/s sampled
    as it goes, so a leak shows as a slope (memory must stay flat over a long replay). With
    ``models`` the config's networks run on every frame in the loop ``run`` uses (the two-stage
    one where the config's ``models.overlap`` says so: its second lane and the models side by
    side hold memory the serial loop does not); without, the recording's truth boxes and depth
    stand in for them, serially."""
    from firmware_host.unit.health import count_fds, read_rss_bytes
    from firmware_host.unit.models_loader import Models

    with tempfile.TemporaryDirectory(prefix="towerwatch-soak-") as tmp:
        rec_path = _recording(recording, Path(tmp))
        rec = Recording(rec_path)
        if models:
            procs = _Processors(rec, rec_path, config, Path(tmp) / "state")
            proc = procs.make()
            inputs = f"oracle (the config's models failed to load: {procs.why})" if procs.oracle else \
                "the config's models"
            with_depth = procs.oracle_depth
        else:
            store = ConfigStore(config or DEFAULT_CONFIG, state_dir=Path(tmp) / "state")
            site = load_site_text(rec.site_text, str(rec_path / "site.toml"))
            proc = UnitProcessor(site, rec.size, store.config.alarm, Models(), oracle_boxes=True, oracle_depth=True)
            inputs, with_depth = "oracle (truth boxes and depth)", True
        overlap = bool(models and not procs.oracle and procs.store.config.models.overlap)
        curve = []
        done, t_last, n_last = 0, time.perf_counter(), 0
        offset = 0.0
        span = (rec.frame_index[-1].t - rec.frame_index[0].t) + 1.0 / (rec.fps or 10.0)
        with PipelinedStep(proc, overlap=overlap) as pipe:
            while done < frames:
                for f in rec.frames(with_depth=with_depth):
                    f.t_capture += offset
                    for out in pipe.push(f):
                        out.value()
                    done += 1
                    if done % sample_every == 0 or done == frames:
                        now = time.perf_counter()
                        curve.append({"frame": done, "rss_mb": (read_rss_bytes() or 0) / 2 ** 20,
                                      "fds": count_fds(), "fps": (done - n_last) / max(now - t_last, 1e-9)})
                        t_last, n_last = now, done
                    if done >= frames:
                        break
                offset += span
            for out in pipe.drain():
                out.value()
    rss = [c["rss_mb"] for c in curve]
    half = len(rss) // 2
    return {"frames": done, "inputs": inputs, "loop": "overlapped" if overlap else "serial", "curve": curve,
            "rss_growth_mb": (statistics.median(rss[half:]) - statistics.median(rss[:half])) if half else 0.0,
            "fds_first_last": [curve[0]["fds"], curve[-1]["fds"]] if curve else None}

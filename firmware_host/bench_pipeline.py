"""Pipeline figures of `towerwatch bench`: per-stage times, frames/s, the share of frame time
outside model inference, and the naive full-frame pseudo-LiDAR baseline for the speed ratio."""
from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from comms.config_store import ConfigStore
from pipeline.anchoring import background_depth
from pipeline.camera import Camera
from pipeline.site import Site, load_site_text
from sim.recording import Recording

from .config_cmd import DEFAULT_CONFIG
from .processing import UnitProcessor, load_models

INFERENCE_STAGES = ("detect", "depth")


def _stats(values: list[float]) -> dict[str, float]:
    v = sorted(values)
    return {"median": statistics.median(v), "p90": v[min(len(v) - 1, int(0.9 * len(v)))]}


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


def pipeline_figures(recording: str | None, frames: int, config: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="towerwatch-bench-") as tmp:
        rec_path = _recording(recording, Path(tmp))
        rec = Recording(rec_path)
        store = ConfigStore(config or DEFAULT_CONFIG, state_dir=Path(tmp) / "state")
        site = load_site_text(rec.site_text, str(rec_path / "site.toml"))
        try:
            models = load_models(store.config.models, store.resolve)
        except Exception as exc:  # noqa: BLE001 - reported, the bench goes on with oracle inputs
            models, why = None, str(exc)
        else:
            why = ""
        oracle = models is None or models.detector is None or models.depth is None
        if oracle:
            from .models_loader import Models

            models = Models()
        proc = UnitProcessor(site, rec.size, store.config.alarm, models, oracle_boxes=oracle, oracle_depth=oracle)
        # the part of the recording with the hazard in view and working, where the work is
        seqs = [e.seq for e in rec.frame_index]
        busy = [q for q in seqs if any(o.get("visible") for o in rec.truth_by_seq.get(q, {}).get("objects", []))]
        wanted = set((busy or seqs)[-frames:])
        stages: dict[str, list[float]] = {}
        wall = []
        baseline_frames = []
        n_picked = 0
        for f in rec.frames(with_depth=True):  # streamed: the bench must not hold frames in memory
            if f.seq not in wanted:
                continue
            n_picked += 1
            if len(baseline_frames) < 20:
                baseline_frames.append(f)
            t0 = time.perf_counter()
            out = proc.step(f)
            wall.append((time.perf_counter() - t0) * 1e3)
            for k, v in out.result.stage_ms.items():
                stages.setdefault(k, []).append(v)
        stages["policy+glue"] = [w - t for w, t in zip(wall, stages["total"])]
        total = statistics.median(wall)
        inference = sum(statistics.median(stages[k]) for k in INFERENCE_STAGES if k in stages)
        baseline_fps = naive_baseline_fps(site, rec.size, baseline_frames)
        fps = 1000.0 / total
        return {
            "recording": str(rec_path) if recording else "crane_breach (rendered, 640x360)",
            "frames": n_picked,
            "inputs": ("oracle boxes + oracle depth (no bundled models: model stages not measured"
                       + (f"; {why}" if why else "") + ")") if oracle else "bundled models",
            "fps": fps,
            "frame_ms": _stats(wall),
            "stages_ms": {k: _stats(v) for k, v in stages.items()},
            "outside_inference_share": (total - inference) / total if total > 0 else None,
            "baseline": {"name": "full_frame_pseudo_lidar", "fps": baseline_fps},
            "speedup_vs_baseline": fps / baseline_fps if baseline_fps > 0 else None,
        }


def naive_baseline_fps(site: Site, size: tuple[int, int], frames: list) -> float:
    """Full-frame pseudo-LiDAR, the approach GCDR replaces: lift every pixel, voxelise at 0.5 m,
    drop ground voxels, cluster the rest on a bird's-eye grid, and measure every occupied voxel
    against the site. Same depth input as the pipeline run."""
    cam = site.camera
    if size != cam.size:
        cam = Camera(cam.intrinsics.scaled(*size), cam.pose)
    bg = background_depth(site, cam)
    uv = cam.pixel_grid()
    times = []
    for f in frames:
        t0 = time.perf_counter()
        depth = np.asarray(f.depth, dtype=float).ravel()
        ok = np.isfinite(depth) & (depth > 0)
        pts = cam.unproject(uv[ok], depth[ok])
        vox = np.unique(np.floor(pts / 0.5).astype(np.int64), axis=0)
        centres = (vox + 0.5) * 0.5
        ground = site.ground.height(centres[:, 0], centres[:, 1])
        above = centres[centres[:, 2] > ground + 0.5]
        if len(above):
            ij = np.floor((above[:, :2] - above[:, :2].min(axis=0)) / 0.5).astype(np.int64)
            grid = np.zeros((int(ij[:, 1].max()) + 1, int(ij[:, 0].max()) + 1), np.uint8)
            grid[ij[:, 1], ij[:, 0]] = 1
            n, labels = cv2.connectedComponents(grid)
            site.distances.query(above)
        times.append(time.perf_counter() - t0)
    del bg
    return 1.0 / statistics.median(times) if times else 0.0


def soak(recording: str | None, frames: int, config: str | None, sample_every: int = 500) -> dict:
    """A long run through the looped recording: RSS, open file descriptors and frames/s sampled
    as it goes, so a leak shows as a slope (DESIGN §7: memory flat over a long replay)."""
    from .health import count_fds, read_rss_bytes
    from .models_loader import Models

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

"""`towerwatch replay REC --out DIR`: the unit's perception and alarm policy over a recording,
with everything an engineer needs to see what it did: results.jsonl, events.jsonl, an annotated
video and the distance chart."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from comms.config_store import ConfigStore
from firmware_host.unit.annotate import annotate, distance_chart
from firmware_host.unit.pipelined import PipelinedStep
from firmware_host.unit.processing import UnitProcessor, load_models
from pipeline.schema import ConfigError
from pipeline.site import load_site_text
from pipeline.unit import nearest_distance
from storage.recording import Recording, RecordingError

from .config import DEFAULT_CONFIG


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="unit config (alarm settings, models)")
    p.add_argument("--detector", help="detector manifest (default: the config's)")
    p.add_argument("--depth", help="depth model manifest (default: the config's)")
    p.add_argument("--ppcdo", help="PPCDO manifest (default: the config's)")
    p.add_argument("--edge", help="box-edge model manifest (default: the config's)")
    p.add_argument("--no-config-models", action="store_true",
                   help="use only the models named on the command line")
    p.add_argument("--oracle-boxes", action="store_true", help="evaluation: truth 2D boxes instead of the detector")
    p.add_argument("--oracle-depth", action="store_true", help="evaluation: truth depth instead of the depth model")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run perception and alarms over a recording")
    p.add_argument("recording", help="recording folder (docs/recording.md)")
    p.add_argument("--out", required=True, help="output folder")
    add_model_arguments(p)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--no-video", action="store_true", help="skip the annotated video")
    p.set_defaults(func=run)


def build_processor(args: argparse.Namespace, rec: Recording) -> UnitProcessor:
    store = ConfigStore(args.config, state_dir=Path(args.out) / "state")
    if not rec.site_text:
        raise ConfigError(["recording has no site.toml"], str(rec.path))
    site = load_site_text(rec.site_text, str(Path(rec.path) / "site.toml"))
    models = load_models(store.config.models, store.resolve, detector=args.detector, depth=args.depth,
                         ppcdo=args.ppcdo, edge=args.edge, use_config=not (args.no_config_models or args.oracle_boxes))
    if args.oracle_boxes and args.detector is None:
        models.detector = None
    if args.oracle_depth and args.depth is None:
        models.depth = None
    return UnitProcessor(site, rec.size, store.config.alarm, models, oracle_boxes=args.oracle_boxes,
                         oracle_depth=args.oracle_depth, wire_watch=store.config.models.wire_watch,
                         slewing_plane=store.config.models.slewing_plane)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    try:
        rec = Recording(args.recording)
        out.mkdir(parents=True, exist_ok=True)
        proc = build_processor(args, rec)
    except (RecordingError, ConfigError, ValueError) as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    summary = replay(rec, proc, out, max_frames=args.max_frames, video=not args.no_video)
    print(json.dumps(summary, indent=2))
    return 0


def replay(rec: Recording, proc: UnitProcessor, out: Path, *, max_frames: int | None = None,
           video: bool = True, progress=None, overlap: bool = True) -> dict:
    """``progress(i, n)``: called after each frame (i done of n). The frames go through the
    daemon's two-stage loop (firmware_host/unit/pipelined.py; ``overlap=False``: one at a time),
    which gives the serial step's results in the serial order; a frame whose step raises stops
    the replay with that error, as it always has."""
    writer = None
    total = min(len(rec.frame_index), max_frames) if max_frames else len(rec.frame_index)
    times, dist, sigma, true_d = [], [], [], []
    n_frames, n_events = 0, 0
    levels_seen: dict[str, int] = {}
    t_start = time.perf_counter()
    with open(out / "results.jsonl", "w") as rf, open(out / "events.jsonl", "w") as ef, \
            PipelinedStep(proc, overlap=overlap) as pipe:
        frames = rec.frames(with_depth=proc.oracle_depth, with_truth=True, stop=max_frames)
        for stepped in _stepped(pipe, frames):
            frame, step = stepped.frame, stepped.value()
            r = step.result
            row = r.as_dict()
            row["unit_level"] = step.unit_level.name
            rf.write(json.dumps(row) + "\n")
            for ev in step.events:
                ef.write(json.dumps(ev.to_dict()) + "\n")
                levels_seen[ev.level.name] = levels_seen.get(ev.level.name, 0) + 1
                n_events += 1
            d, s, _ = nearest_distance(r)
            times.append(frame.t_capture)
            dist.append(d)
            sigma.append(s)
            true_d.append(_true_nearest(frame.truth))
            if video:
                img = annotate(frame.image, r, proc.perception.camera, step.levels, step.unit_level)
                if writer is None:
                    writer = _open_video(out / "annotated.mp4", rec.fps or 10.0, img.shape[1], img.shape[0])
                writer.write(img)
            n_frames += 1
            if progress is not None:
                progress(n_frames, total)
    if writer is not None:
        writer.release()
    th = proc.thresholds(None)
    series = {"measured d": (np.asarray(dist), np.asarray(sigma))}
    if np.isfinite(np.asarray(true_d, float)).any():
        series["true d"] = (np.asarray(true_d, float), None)
    chart = distance_chart(np.asarray(times), series,
                           {"alarm": th.alarm_m, "warning": th.warning_m, "notice": th.notice_m},
                           title=f"{Path(rec.path).name}: nearest hazard distance (m), band = +/-2 sigma")
    cv2.imwrite(str(out / "distance.png"), chart)
    elapsed = time.perf_counter() - t_start
    return {"recording": str(rec.path), "frames": n_frames, "events": n_events, "levels": levels_seen,
            "problems": [str(p) for p in rec.problems], "seconds": round(elapsed, 2),
            "fps": round(n_frames / elapsed, 2) if elapsed > 0 else None,
            "thresholds": th.text,
            "files": {k: str(out / v) for k, v in (("results", "results.jsonl"), ("events", "events.jsonl"),
                                                  ("video", "annotated.mp4"), ("chart", "distance.png"))
                      if (out / v).exists()}}


def _stepped(pipe: PipelinedStep, frames):
    """Every frame of ``frames`` through ``pipe``, in order (one in flight at a time)."""
    for frame in frames:
        yield from pipe.push(frame)
    yield from pipe.drain()


def _true_nearest(truth: dict | None) -> float:
    ds = [o["nearest"]["distance"] for o in (truth or {}).get("objects", [])
          if o.get("visible") and o.get("nearest")]
    return float(min(ds)) if ds else float("nan")


def _open_video(path: Path, fps: float, w: int, h: int):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write mp4v video here")
    return writer

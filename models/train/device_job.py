"""One time-limited training job for a machine with a GPU, prepared here so that a session lent one
spends its few minutes training rather than writing code.

    python3 -m models.train.device_job --recipe depth_gpu --out "$OUT" --minutes 9

1. renders the recipe's train scenes and the held-out split (models/train/data.py) on every core,
   in parallel chunks, until the render share of the time is spent; the scenes rendered by then are
   the run's data;
2. fine-tunes the recipe (models/train/all.py GPU_RECIPES) on the GPU for the rest of the time,
   its checkpoint written into --out every 200 steps and when the time is up;
3. writes ``device_job.json`` beside it: the recipe, the scenes rendered, the steps reached, the
   minutes each phase took and the device.

The checkpoint comes back through --out; here, ``python -m models.train.all --stages bundle``
exports and scores it once it is copied to models/checkpoints/, and the tuning seeds decide
whether it ships (docs/evaluation.md). A run that stops short of its steps resumes with
``--resume`` (on either device). The same recipe runs here on the CPU with
``python -m models.train.all --stages NAME``, many times slower.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, wait, FIRST_COMPLETED
from pathlib import Path

from .data import DATA_DIR, HELDOUT_SEED, parse_per_seed

CHUNK_SCENES = 8                # scenes per render task: short tasks, so the deadline bites soon
HELDOUT_SCENES = 60


def _render(data: str, split: str, start: int, count: int, seed: int) -> int:
    import cv2

    cv2.setNumThreads(1)
    from .data import build
    return build(data, split, scenes=count, frames=4, start=start, seed=seed, log=lambda *_: None)["made"]


def render(data: Path, scenes: str, workers: int, deadline: float,
           heldout_scenes: int = HELDOUT_SCENES, log=print) -> dict:
    """Render the held-out split, then the train scenes ``scenes`` (seed:start-stop,...), in
    chunks on ``workers`` processes, interleaving the seeds so that a run cut short by the
    deadline keeps their proportions. Chunks not started by the deadline are skipped."""
    tasks = [("heldout", s, min(CHUNK_SCENES, heldout_scenes - s), HELDOUT_SEED)
             for s in range(0, heldout_scenes, CHUNK_SCENES)]
    spans = parse_per_seed(scenes)
    per_seed = {seed: list(range(a, b, CHUNK_SCENES)) for seed, (a, b) in spans.items()}
    while any(per_seed.values()):
        for seed, starts in per_seed.items():
            if starts:
                s = starts.pop(0)
                tasks.append(("train", s, min(CHUNK_SCENES, spans[seed][1] - s), seed))
    made, skipped = 0, 0
    # spawned, not forked: a fork of a process whose torch or OpenCV threads have run can deadlock
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        running = set()
        queue = list(tasks)
        while queue or running:
            while queue and len(running) < workers and time.monotonic() < deadline:
                split, s, n, seed = queue.pop(0)
                running.add(pool.submit(_render, str(data), split, s, n, seed))
            if not running:
                skipped = len(queue)
                break
            done, running = wait(running, timeout=5, return_when=FIRST_COMPLETED)
            made += sum(f.result() for f in done)
    log(f"rendered {made} scenes ({skipped} chunks left at the deadline)")
    return {"scenes_made": made, "chunks_skipped": skipped}


def main(argv=None) -> int:
    from .all import GPU_RECIPES, recipe_argv

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipe", required=True, choices=sorted(GPU_RECIPES))
    ap.add_argument("--out", required=True, help="folder the checkpoint and device_job.json go to")
    ap.add_argument("--minutes", type=float, default=9.0, help="the whole job, render and training")
    ap.add_argument("--render-share", type=float, default=0.4,
                    help="the share of --minutes the render may take")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--data", default=str(DATA_DIR))
    ap.add_argument("--device", default="cuda", help="cuda, cpu or auto")
    ap.add_argument("--threads", type=int, default=4, help="torch's CPU threads beside the GPU")
    ap.add_argument("--heldout-scenes", type=int, default=HELDOUT_SCENES,
                    help="scenes of the held-out split the trainer scores the run on")
    ap.add_argument("--steps", type=int, default=None, help="override the recipe's steps (a test)")
    ap.add_argument("--batch", type=int, default=None, help="override the recipe's batch (a test)")
    ap.add_argument("--scenes", default=None, help="override the recipe's scenes (a test)")
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = {k: getattr(a, k) for k in ("steps", "batch", "scenes") if getattr(a, k) is not None}
    recipe = {**GPU_RECIPES[a.recipe], **overrides}
    summary = {"recipe": a.recipe, "settings": recipe, "minutes": a.minutes, "workers": a.workers}
    summary.update(render(Path(a.data), recipe["scenes"], a.workers,
                          t0 + 60 * a.minutes * a.render_share, a.heldout_scenes))
    summary["render_minutes"] = round((time.monotonic() - t0) / 60, 2)
    left = a.minutes - (time.monotonic() - t0) / 60 - 0.7      # the trainer's own eval and save
    if left <= 0.1:
        raise SystemExit(f"device_job: no time left to train after the render ({summary})")
    module, targv = recipe_argv(a.recipe, out / f"{a.recipe}.pt", **overrides)
    targv += ["--data", a.data, "--device", a.device, "--threads", str(a.threads),
              "--max-minutes", f"{left:.2f}", "--save-every", "200"]
    import importlib

    t1 = time.monotonic()
    importlib.import_module(f".{module}", __package__).main(targv)
    summary["train_minutes"] = round((time.monotonic() - t1) / 60, 2)
    from .common import load_checkpoint

    st = load_checkpoint(out / f"{a.recipe}.pt")
    summary.update({"steps_reached": st["step"], "train_frames": st["config"].get("train_frames"),
                    "device": a.device})
    tmp = out / "device_job.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1) + "\n")
    os.replace(tmp, out / "device_job.json")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

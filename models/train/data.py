"""Training data from the twin: render seeded random scenes (sim.dataset.random_scenario) and
held-out named scenarios into an on-disk cache of small .npz files, one per scene.

Each scene file holds F frames of one randomised scene (the static scene is rendered once per
camera pose, so extra frames of the same scene are cheap; actors move between them):

    images   (F, H, W, 3) uint8 BGR          (what the unit's camera gives)
    depth    (F, H, W)    float16 planar metres, +inf = sky
    obj_frame (M,) int16   frame index of each visible object
    obj_cls   (M,) int16   class index in CLASSES
    obj_box   (M, 4) float32 x1, y1, x2, y2 (continuous pixels: mask extents, x2 = last px + 1)
    obj_height (M,) float32 the object's physical 3D height (m), from its posed geometry
    obj_range  (M,) float32 camera-centre to object-origin distance (m)
    obj_trunc  (M,) bool    the visible mask touches the image border
    meta       JSON text: split, seed, scene index, scenario name, conditions, generator version

Splits never share seeds: ``train`` uses seed TRAIN_SEED, ``heldout`` uses HELDOUT_SEED (another
random-scene stream) and ``named`` renders the bundled named scenarios (sim/scenarios/*.toml),
which no training scene is drawn from. Building is resumable: a scene whose file exists is
skipped, and files are written atomically (tmp + rename), so a killed build just continues.

    python -m models.train.data --out out/models_data --split train --scenes 200 --frames 4
    python -m models.train.data --out out/models_data --split heldout --scenes 40
    python -m models.train.data --out out/models_data --split named --frames 8
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
CLASSES = ("mobile_crane", "excavator", "pump_truck", "tower_crane", "dump_truck", "car",
           "person", "kite", "balloon", "bird")
TRAIN_SEED = 1
FOCUS_SEED = 3              # more training scenes, drawn from sim.dataset.FOCUS_MIX (v0.3 fine-tune)
SPAN_SEED = 4               # scenes with actors along the whole watched span (sim.dataset.SPAN_MIX)
HELDOUT_SEED = 2            # random scenes, a seed no training run uses
NAMED_SEED = 5
NAMED_HELDOUT = ("crane_breach", "excavator_pass", "night_crane_breach", "haze_excavator",
                 "pump_truck_under_line", "dump_truck_tipping", "people_under_line",
                 "tower_crane_slew", "birds_flyby", "traffic_far", "kite_on_line", "empty_day")
DEFAULT_SIZE = (512, 288)
MIN_BOX_PX = 2.0            # objects whose visible box is thinner than this are not labelled
DATA_VERSION = 1
DATA_DIR = REPO / "out" / "models_data"   # git-ignored (out/); rebuilt from seeds


def generator_version() -> str:
    """The git commit of sim/ (the twin generator) plus a dirty flag, for the model cards."""
    try:
        h = subprocess.run(["git", "log", "-1", "--format=%h", "--", "sim"], cwd=REPO,
                           capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "sim"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (h or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _objects(tw, t: float, ids: np.ndarray, frame_k: int) -> list[tuple]:
    """(frame, class, box, height, range, truncated) per visible actor, from the instance mask
    and the posed geometry (skips the twin's clearance truth: not needed for training)."""
    from sim.truth import box3d, mask_box
    cam = tw.camera_at(t)
    centre = np.asarray(cam.pose.centre, dtype=float)
    out = []
    for p in tw.actors_at(t):
        if p.cls not in CLASSES:
            continue
        box, n, trunc = mask_box(ids, p.ident)
        if box is None:
            continue
        x1, y1, x2, y2 = box[0], box[1], box[2] + 1, box[3] + 1
        if min(x2 - x1, y2 - y1) < MIN_BOX_PX:
            continue
        b3 = box3d(p.geom, p.heading)
        out.append((frame_k, CLASSES.index(p.cls), (x1, y1, x2, y2), float(b3["size"][2]),
                    float(np.linalg.norm(np.asarray(p.origin) - centre)), bool(trunc)))
    return out


def _f16(d: np.ndarray) -> np.ndarray:
    """float16 depth: finite values clipped to 60000 m so they stay finite; inf stays inf."""
    d = np.asarray(d, np.float32)
    return np.where(np.isfinite(d), np.minimum(d, 60000.0), d).astype(np.float16)


def _save(path: Path, images, depths, objs, meta) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    o = list(zip(*objs)) if objs else [[], [], [], [], [], []]
    np.savez_compressed(
        tmp, images=np.stack(images), depth=_f16(np.stack(depths)),
        obj_frame=np.asarray(o[0], np.int16), obj_cls=np.asarray(o[1], np.int16),
        obj_box=np.asarray(o[2], np.float32).reshape(-1, 4),
        obj_height=np.asarray(o[3], np.float32), obj_range=np.asarray(o[4], np.float32),
        obj_trunc=np.asarray(o[5], bool), meta=np.asarray(json.dumps(meta)))
    os.replace(tmp, path)


def render_random_scene(index: int, seed: int, frames: int, stride: int,
                        size: tuple[int, int]) -> tuple[list, list, list, dict]:
    from sim.dataset import DEFAULT_MIX, FOCUS_MIX, SPAN_MIX, random_scenario, toml_dumps
    from sim.scenario import from_dict
    from sim.twin import Twin
    mix = {FOCUS_SEED: FOCUS_MIX, SPAN_SEED: SPAN_MIX}.get(seed, DEFAULT_MIX)
    data, site_data = random_scenario(index, seed, frames * stride, size, mix)
    sc = from_dict(data, source=data["name"], site_text=toml_dumps(site_data))
    tw = Twin(sc, seed=seed * 100003 + index, size=size)
    images, depths, objs = [], [], []
    for k in range(frames):
        f = tw.render(k * stride, with_truth=False)
        images.append(f.image)
        depths.append(f.depth)
        objs += _objects(tw, f.t, f.ids, k)
    meta = {"scenario": data["name"], "conditions": data["conditions"],
            "classes_placed": [a["class"] for a in data["actors"]]}
    return images, depths, objs, meta


def render_named(name: str, seed: int, frames: int, size: tuple[int, int]):
    from sim.scenario import load
    from sim.twin import Twin
    sc = load(name)
    tw = Twin(sc, seed=seed, size=size)
    n = tw.n_frames
    picks = np.linspace(0, n - 1, frames).round().astype(int) if frames > 1 else [n // 2]
    images, depths, objs = [], [], []
    for k, i in enumerate(picks):
        f = tw.render(int(i), with_truth=False)
        images.append(f.image)
        depths.append(f.depth)
        objs += _objects(tw, f.t, f.ids, k)
    return images, depths, objs, {"scenario": name, "frame_indices": [int(i) for i in picks]}


def build(out: str | Path, split: str, scenes: int = 100, frames: int = 4, stride: int = 15,
          size: tuple[int, int] = DEFAULT_SIZE, start: int = 0, seed: int | None = None,
          log=print) -> dict:
    """Render (or skip, if present) scenes [start, start+scenes) of ``split`` into out/split/.
    Returns counts and the measured frames per minute of what was rendered now."""
    out = Path(out) / split
    out.mkdir(parents=True, exist_ok=True)
    gen = generator_version()
    t0 = time.perf_counter()
    made = skipped = n_frames = n_objs = 0
    if split == "named":
        jobs = [(i, name) for i, name in enumerate(NAMED_HELDOUT)]
        seed = NAMED_SEED if seed is None else seed
    else:
        seed = (TRAIN_SEED if split == "train" else HELDOUT_SEED) if seed is None else seed
        jobs = [(i, None) for i in range(start, start + scenes)]
    for i, name in jobs:
        path = out / (f"{name}.npz" if name else f"scene_s{seed}_{i:05d}.npz")
        if path.exists():
            skipped += 1
            continue
        if name:
            images, depths, objs, meta = render_named(name, seed, frames, size)
        else:
            images, depths, objs, meta = render_random_scene(i, seed, frames, stride, size)
        meta.update({"split": split, "seed": seed, "index": i, "size": list(size),
                     "frames": len(images), "stride": stride, "generator": gen,
                     "data_version": DATA_VERSION, "classes": list(CLASSES)})
        _save(path, images, depths, objs, meta)
        made += 1
        n_frames += len(images)
        n_objs += len(objs)
        if made % 10 == 0:
            el = time.perf_counter() - t0
            log(f"{split}: {made} scenes, {n_frames} frames, {60 * n_frames / el:.1f} frames/min")
    el = time.perf_counter() - t0
    res = {"split": split, "made": made, "skipped": skipped, "frames": n_frames, "objects": n_objs,
           "seconds": round(el, 1), "frames_per_min": round(60 * n_frames / el, 1) if n_frames else None,
           "generator": gen, "size": list(size)}
    log(json.dumps(res))
    return res


@dataclass
class FrameSet:
    """All frames of the scene files under a folder, in memory (uint8 images, float16 depth)."""

    images: np.ndarray
    depth: np.ndarray
    targets: list[dict]      # per frame: cls (k,), box (k, 4), height (k,), range (k,), trunc (k,)
    metas: list[dict]

    def __len__(self) -> int:
        return len(self.images)


def scene_files(folder: str | Path | list[Path],
                per_seed: dict[int, tuple[int, int]] | None = None) -> list[Path]:
    """The finished scene files of a folder (or the given list); with ``per_seed``
    {seed: (start, stop)}, only random scenes ``scene_s{seed}_{index}`` with start <= index < stop:
    a training run names the scenes it uses, so a folder that has grown since does not change
    what it reproduces."""
    files = folder if isinstance(folder, list) else sorted(Path(folder).glob("*.npz"))
    files = [Path(f) for f in files if not str(f).endswith(".tmp.npz")]
    if per_seed is None:
        return files
    keep = []
    for f in files:
        parts = f.stem.split("_")
        if len(parts) == 3 and parts[0] == "scene" and parts[1][1:].isdigit() and parts[2].isdigit():
            seed, index = int(parts[1][1:]), int(parts[2])
            start, stop = per_seed.get(seed, (0, 0))
            if start <= index < stop:
                keep.append(f)
    return keep


def parse_per_seed(text: str) -> dict[int, tuple[int, int]]:
    """"1:500,3:579" -> {1: (0, 500), 3: (0, 579)}: seed: number of scenes from index 0;
    "1:1600-3200" -> {1: (1600, 3200)}: the scenes from index 1600 up to 3200."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        seed, _, n = (v.strip() for v in part.partition(":"))
        start, dash, stop = n.partition("-")
        if not dash:
            start, stop = "0", n
        if not (seed.isdigit() and start.strip().isdigit() and stop.strip().isdigit()):
            raise ValueError(f"--scenes: expected seed:count or seed:start-stop[,...], got {part!r}")
        out[int(seed)] = (int(start), int(stop))
    return out


def ordered_map(fn, items, workers: int | None = None, window: int = 64):
    """``fn`` over ``items`` on a pool of threads, in order, with at most ``window`` results
    waiting: for the decompression and resizing of training frames, which release the GIL, so
    that loading many frames uses every core without holding all of them at once."""
    workers = workers or min(8, os.cpu_count() or 1)
    if workers <= 1:
        yield from map(fn, items)
        return
    it = iter(items)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending = [pool.submit(fn, x) for x in itertools.islice(it, window)]
        while pending:
            head = pending.pop(0)
            for x in itertools.islice(it, 1):
                pending.append(pool.submit(fn, x))
            yield head.result()


def _read_scene(f: Path, with_depth: bool) -> tuple:
    with np.load(f) as z:
        return (json.loads(str(z["meta"])), z["images"], z["depth"] if with_depth else None,
                z["obj_frame"], z["obj_cls"], z["obj_box"], z["obj_height"], z["obj_range"],
                z["obj_trunc"])


def iter_frames(folder: str | Path | list[Path], limit: int | None = None,
                with_depth: bool = True):
    """(image, depth or None, targets, meta) per frame of the scene files under ``folder``.
    Each array is decompressed once per file (files read ahead on a few threads) and frames are
    copied out of it, so no frame keeps its whole scene's array alive (indexing
    ``z["images"][k]`` would decompress the file again and hold all its frames per frame kept).
    ``folder`` may be a list of scene files."""
    n = 0
    files = folder if isinstance(folder, list) else scene_files(folder)
    for meta, images, depth, fr, cls, box, hgt, rng, trunc in ordered_map(
            lambda f: _read_scene(f, with_depth), files, window=16):
        for k in range(len(images)):
            sel = fr == k
            yield (images[k].copy(), None if depth is None else depth[k].copy(),
                   {"cls": cls[sel].astype(np.int64), "box": box[sel], "height": hgt[sel],
                    "range": rng[sel], "trunc": trunc[sel]}, meta)
            n += 1
            if limit and n >= limit:
                return


def load_frames(folder: str | Path | list[Path], limit: int | None = None, with_depth: bool = True,
                per_seed: dict[int, tuple[int, int]] | None = None) -> FrameSet:
    """All frames under ``folder`` (at most ``limit``; ``per_seed``: see scene_files), filled into
    arrays allocated once from the scene files' frame counts, so loading 10 k frames needs their
    size in memory, not twice it."""
    files = scene_files(folder, per_seed)
    if not files:
        raise FileNotFoundError(f"{folder}: no scene files (build them with models.train.data)")
    total = 0
    for f in files:
        with np.load(f) as z:
            total += int(json.loads(str(z["meta"]))["frames"])
    total = min(total, limit) if limit else total
    images = depths = None
    targets, metas = [], []
    for k, (img, d, t, meta) in enumerate(iter_frames(files, limit, with_depth)):
        if images is None:
            images = np.empty((total,) + img.shape, img.dtype)
            depths = np.empty((total,) + d.shape, d.dtype) if with_depth else np.zeros(0)
        images[k] = img
        if with_depth:
            depths[k] = d
        targets.append(t)
        metas.append(meta)
    n = len(targets)
    return FrameSet(images[:n], depths[:n] if with_depth else depths, targets, metas)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(DATA_DIR))
    ap.add_argument("--split", choices=("train", "heldout", "named"), default="train")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--frames", type=int, default=4, help="frames per scene")
    ap.add_argument("--stride", type=int, default=15, help="twin frames between kept frames")
    ap.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}")
    ap.add_argument("--seed", type=int, default=None)
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    build(a.out, a.split, a.scenes, a.frames, a.stride, (w, h), a.start, a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""twedge-s: where a detection's bottom edge lies, from the frame's own rows (pipeline/box_edge.py).

Samples come from the twin's scene files (models/train/data.py) rendered at the unit's 640 × 360:
every untruncated labelled object whose box clears the frame's bottom row. Each time an object
is drawn its box is moved as a detector's would be (the bottom edge by a Laplace of scale 1.8 px,
one draw in ten by up to ±7 px, each side by 7 % of the width), the window is cut around the
moved edge with ``edge_window``, and the target is the label's edge (corner-origin: the last
mask row + 1) in the window's boundaries. Frames are JPEG-coded once at load at quality 55-95
(recordings and camera streams are JPEG), half of them first through the detector trainer's
appearance changes (hue, grey, down-up resampling); windows are flipped and noised per draw.

Network: four 3 × 3 convolutions that keep every row (columns pooled by 2 after the first three),
the columns' mean and max, two 1-D convolutions down the rows, and one logit per boundary between
rows. Loss: cross-entropy against the target split between its two nearest boundaries, plus a
third of the L1 error of the softmax mean.

    python -m models.train.edge --data out/edge_data/train --scenes 1:674,4:661 --steps 3300 [--resume]
    python -m models.train.edge --eval-only --export
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.box_edge import COLS, MARGIN, ROWS, edge_from_logits, edge_window

from .common import (CKPT_DIR, MODELS_DIR, TrainingRun, add_run_arguments, count_params, export_onnx, load_weights,
                     resume, setup, torch_or_exit, warmup_cosine_lr, write_json)
from .data import CLASSES, parse_per_seed, scene_files

torch = torch_or_exit()
import torch.nn as nn                     # noqa: E402
import torch.nn.functional as F          # noqa: E402

NAME = "twedge-s"
VERSION = "0.1.0"
EDGE_SCALE_PX = 1.8
WIDE_SHARE, WIDE_PX = 0.1, 7.0
SIDE_JITTER = 0.07
MIN_BOX_H = 3.0
MACHINES = ("mobile_crane", "excavator", "pump_truck", "tower_crane", "dump_truck", "car")


class EdgeNet(nn.Module):
    def __init__(self, width: int = 32):
        super().__init__()

        def block(cin, cout, dil=1):
            return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=(dil, 1), dilation=(dil, 1), bias=False),
                                 nn.BatchNorm2d(cout), nn.ReLU(inplace=True))
        self.features = nn.Sequential(
            block(3, 16), nn.MaxPool2d((1, 2)),
            block(16, 24), nn.MaxPool2d((1, 2)),
            block(24, width), nn.MaxPool2d((1, 2)),
            block(width, width, dil=2))
        self.rows = nn.Sequential(nn.Conv1d(2 * width, 48, 3, padding=2, dilation=2), nn.ReLU(inplace=True),
                                  nn.Conv1d(48, 48, 3, padding=1), nn.ReLU(inplace=True))
        self.head = nn.Conv1d(48, 1, 2, padding=1)      # ROWS rows -> ROWS + 1 boundaries

    def forward(self, x):
        f = self.features(x)                            # (N, C, ROWS, COLS / 8)
        f = torch.cat([f.mean(dim=3), f.amax(dim=3)], dim=1)
        return self.head(self.rows(f))[:, 0, :]         # (N, ROWS + 1)


# ---------------------------------------------------------------------------------- samples
class Samples:
    """Frames (JPEG-coded once) and the objects whose bottom edge is a target."""

    def __init__(self, files: list[Path], rng: np.random.Generator, appearance_share: float = 0.5):
        from .detector import appearance
        frames, objs, cls = [], [], []
        for f in files:
            with np.load(f) as z:
                images = z["images"]
                fr, bx, tr, oc = z["obj_frame"], z["obj_box"], z["obj_trunc"], z["obj_cls"]
            base = len(frames)
            for img in images:
                if rng.random() < appearance_share:
                    img = appearance(img, rng)
                ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(55, 96))])
                frames.append(cv2.imdecode(enc, cv2.IMREAD_COLOR) if ok else img)
            h = images.shape[1]
            for k in range(len(fr)):
                x1, y1, x2, y2 = (float(v) for v in bx[k])
                if tr[k] or y2 - y1 < MIN_BOX_H or x2 - x1 < 2.0 or y2 > h - 2:
                    continue
                objs.append((base + int(fr[k]), x1, y1, x2, y2))
                cls.append(int(oc[k]))
        self.frames = frames
        self.objs = np.asarray(objs, dtype=np.float64).reshape(-1, 5)
        self.cls = np.asarray(cls, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.objs)

    def batch(self, idx, rng: np.random.Generator, augment: bool = True):
        xs, ts = np.empty((len(idx), 3, ROWS, COLS), np.float32), np.empty(len(idx), np.float32)
        for j, i in enumerate(idx):
            f, x1, y1, x2, y2 = self.objs[i]
            w = x2 - x1
            if augment:
                e = rng.uniform(-WIDE_PX, WIDE_PX) if rng.random() < WIDE_SHARE else rng.laplace(0.0, EDGE_SCALE_PX)
                e = float(np.clip(e, -WIDE_PX, WIDE_PX))
                sx = rng.normal(0.0, SIDE_JITTER * w + 0.5, 2)
                box = (x1 + sx[0], y1, max(x2 + sx[1], x1 + sx[0] + 1.0), y2 + e)
            else:
                box = (x1, y1, x2, y2)
            x, r0 = edge_window(self.frames[int(f)], box)
            if augment:
                if rng.random() < 0.5:
                    x = x[:, :, ::-1]
                x = x + rng.normal(0.0, rng.uniform(0.0, 0.08), x.shape).astype(np.float32)
            xs[j], ts[j] = x, y2 - r0
        return torch.from_numpy(xs), torch.from_numpy(ts)


def loss_fn(logits, t):
    n = logits.shape[1]
    t = t.clamp(0, n - 1)
    lo = t.floor().long().clamp(0, n - 2)
    frac = (t - lo.float()).unsqueeze(1)
    target = torch.zeros_like(logits)
    target.scatter_(1, lo.unsqueeze(1), 1 - frac)
    target.scatter_add_(1, (lo + 1).unsqueeze(1), frac)
    logp = F.log_softmax(logits, dim=1)
    ce = -(target * logp).sum(dim=1).mean()
    mean = (logp.exp() * torch.arange(n, dtype=logits.dtype)).sum(dim=1)
    l1 = (mean - t).abs().mean()
    return ce + l1 / 3.0, {"ce": round(float(ce.detach()), 4), "l1_px": round(float(l1.detach()), 3)}


def evaluate(net, samples: Samples, n: int = 4000, seed: int = 7) -> dict:
    """Edge error in frame pixels on jittered boxes of ``samples`` (a split no step trained on),
    against the jittered edge itself: how much the model gains over the box it was handed."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(samples), min(n, len(samples)), replace=False)
    x, t = samples.batch(idx, rng, augment=True)
    start = np.full(len(idx), ROWS // 2, dtype=float)     # where the moved edge sits, to ±0.5 px
    net.eval()
    with torch.no_grad():
        logits = net(x).numpy()
    mean, mad = edge_from_logits(logits)
    err, t = mean - t.numpy(), t.numpy()
    machine = np.isin(samples.cls[idx], [CLASSES.index(c) for c in MACHINES])
    out = {}
    for name, m in (("all", np.ones(len(idx), bool)), ("machines", machine)):
        e, b = err[m], (start - t)[m]
        z = np.abs(e) / np.maximum(mad[m] * math.sqrt(2.0), 1e-6)
        out[name] = {"n": int(m.sum()), "median_px": float(np.median(e)), "mean_abs_px": float(np.mean(np.abs(e))),
                     "p90_abs_px": float(np.percentile(np.abs(e), 90)),
                     "given_mean_abs_px": float(np.mean(np.abs(b))),
                     "within_1px": float(np.mean(np.abs(e) <= 1.0)), "within_2sigma": float(np.mean(z <= 2.0))}
    return out


def score_on_detector(edge_manifest: Path, recordings: list[Path], detector_manifest: Path,
                      every: int = 2) -> dict:
    """The bundled detector's bottom edges against the truth's, before and after the edge model,
    on twin recordings with truth (every ``every``-th frame): untruncated boxes matched at IoU >= 0.5.
    Offsets in frame pixels, + = below the truth (reads the object nearer), far = more than 1 px
    above it (reads it farther: the unsafe side)."""
    from models.verify import load_runner
    from storage.recording import Recording

    from .detector import _iou_matrix
    (_, det), (_, edge) = load_runner(detector_manifest, 1), load_runner(edge_manifest, 1)
    before, after, per, heights = [], [], {}, []
    for rp in recordings:
        rec = Recording(rp)
        for f in rec.frames(with_truth=True):
            if f.seq % every or not f.truth:
                continue
            truth = [o for o in f.truth.get("objects", []) if o.get("visible") and o.get("box2d")
                     and not o.get("truncated")]
            boxes = [d.box for d in det.detect(f.image) if d.hazard != "ignore"]
            if not (boxes and truth):
                continue
            ious = _iou_matrix(boxes, [_corner(o["box2d"]) for o in truth])
            for b, r, row in zip(boxes, edge.refine(f.image, boxes), ious):
                if row.max() < 0.5:
                    continue
                match = truth[int(row.argmax())]
                ty2 = match["box2d"][3] + 1.0
                heights.append(b[3] - b[1])
                before.append(b[3] - ty2)
                after.append((r.y2 if r is not None else b[3]) - ty2)
                per.setdefault(f"{rec.path.name.split('-s')[0]} {match['class']}", []).append((before[-1], after[-1]))

    def stats(v) -> dict:
        v = np.asarray(v, dtype=float)
        return {"n": int(v.size), "median_px": float(np.median(v)), "mean_abs_px": float(np.mean(np.abs(v))),
                "p90_abs_px": float(np.percentile(np.abs(v), 90)), "far": float(np.mean(v < -1.0)),
                "near": float(np.mean(v > 1.0)), "sigma_px": float(np.percentile(np.abs(v), 68.27))}
    if not before:
        return {"n": 0}
    heights, after_a = np.asarray(heights), np.asarray(after)
    bands = [(lo, hi, (heights >= lo) & (heights < hi)) for lo, hi in ((0, 20), (20, 40), (40, 80), (80, 10000))]
    return {"detector": str(detector_manifest.name), "recordings": [Path(r).name for r in recordings], "every": every,
            "before": stats(before), "after": stats(after),
            "after_by_height": {f"{lo}-{hi} px": stats(after_a[m]) for lo, hi, m in bands if m.any()},
            "per_scene_class": {k: {"n": len(v), "before_median_px": float(np.median([a for a, _ in v])),
                                    "after_median_px": float(np.median([b for _, b in v])),
                                    "before_mean_abs_px": float(np.mean([abs(a) for a, _ in v])),
                                    "after_mean_abs_px": float(np.mean([abs(b) for _, b in v]))}
                                for k, v in sorted(per.items())}}


def _corner(box) -> tuple[float, float, float, float]:
    """A truth box (pixel-inclusive extents) in corner-origin coordinates, as a detector gives boxes."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return x1, y1, x2 + 1.0, y2 + 1.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="out/edge_data/train", help="scene files at 640x360")
    ap.add_argument("--scenes", default=None, help="seed:count or seed:start-stop, comma-separated (default: every file)")
    ap.add_argument("--heldout", default="out/edge_data/heldout")
    ap.add_argument("--checkpoint", default=str(CKPT_DIR / "edge.pt"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=2e-3)
    add_run_arguments(ap, log_every=50, save_every=250)
    ap.add_argument("--export", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--score-recordings", nargs="*", default=[],
                    help="with --export: twin recordings with truth (tuning seeds) to score the bundled detector's "
                         "bottom edges on, before and after the model")
    ap.add_argument("--detector", default=str(MODELS_DIR / "twdet-s.int8.json"))
    a = ap.parse_args(argv)
    setup(a.threads, a.seed)
    rng = np.random.default_rng(a.seed)
    net = EdgeNet()
    ckpt = Path(a.checkpoint)
    if not a.eval_only:
        files = scene_files(a.data, parse_per_seed(a.scenes) if a.scenes else None)
        t0 = time.perf_counter()
        train = Samples(files, rng)
        print(f"{len(files)} scenes, {len(train.frames)} frames, {len(train)} objects "
              f"({time.perf_counter() - t0:.0f} s to load)", flush=True)
        opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
        cfg = {"model": NAME, "version": VERSION, "window": [ROWS, COLS], "batch": a.batch, "lr": a.lr,
               "total_steps": a.steps, "warmup": 100, "threads": a.threads, "data": a.data, "scenes": a.scenes,
               "train_scenes": len(files), "train_objects": len(train),
               "jitter": {"edge_laplace_px": EDGE_SCALE_PX, "wide_share": WIDE_SHARE, "wide_px": WIDE_PX,
                          "side": SIDE_JITTER}}
        step, history = resume(ckpt, net, opt, cfg, a.steps) if a.resume and ckpt.exists() else (0, [])
        run = TrainingRun(a, cfg, ckpt, net, opt, step, history)
        net.train()
        while run.running:
            for g in opt.param_groups:
                g["lr"] = warmup_cosine_lr(run.step, cfg)
            x, t = train.batch(rng.integers(0, len(train), a.batch), rng)
            loss, parts = loss_fn(net(x), t)
            if not run.update(loss, parts, clip=5.0):
                break
        run.save()
    net, st = load_weights(ckpt, net)
    report = {"step": st["step"], "params": count_params(net), "config": st["config"]}
    held = scene_files(a.heldout) if Path(a.heldout).exists() else []
    if held:
        report["heldout"] = evaluate(net, Samples(held, np.random.default_rng(99)))
        print(json.dumps(report["heldout"], indent=1))
    if a.export:
        man = export(net)
        if a.score_recordings:
            report["detector_boxes"] = score_on_detector(man, [Path(r) for r in a.score_recordings], Path(a.detector))
            print(json.dumps({k: report["detector_boxes"][k] for k in ("before", "after")}, indent=1))
        write_json(MODELS_DIR / f"{NAME}.train.json", report)
        (MODELS_DIR / f"{NAME}.md").write_text(card(report))
    return 0


def card(r: dict) -> str:
    """The model card from the training report (models/twedge-s.train.json)."""
    c = r["config"]
    L = [f"# {NAME}: box-edge model (v{c['version']})\n",
         "Trained by towerwatch's own code (models/train/edge.py) on scenes of towerwatch's own synthetic twin, "
         "rendered at the unit's 640 × 360; no outside weights or data.\n",
         "## What it does",
         f"It reads a window of {ROWS} frame rows × the box's width (±{MARGIN:.0%}, resampled to {COLS} columns) "
         "around a detection's bottom edge and gives a distribution over where that edge lies; the unit "
         "(pipeline/box_edge.py) takes its mean as the box's bottom, which the ground cue ranges from.\n",
         "## Training",
         f"- {c['train_scenes']} scenes ({c.get('scenes') or 'every file'}), {c['train_objects']} objects; "
         f"{r['step']} steps of {c['batch']}, AdamW lr {c['lr']}, {c.get('train_seconds', 0) / 60:.0f} min on "
         f"{c['threads']} CPU thread(s); {r['params']} parameters.",
         f"- Boxes moved as a detector's: the bottom edge by a Laplace of scale {c['jitter']['edge_laplace_px']} px "
         f"({c['jitter']['wide_share']:.0%} of draws uniform within ±{c['jitter']['wide_px']} px), each side by "
         f"{c['jitter']['side']:.0%} of the width; frames JPEG-coded at quality 55–95, half of them recoloured, "
         "greyed or resampled first.\n"]
    h = r.get("heldout")
    if h:
        L += ["## Scores (random held-out scenes, seed 2, 640 × 360, the same box moves)",
              "| objects | n | edge error median | mean abs | p90 abs | within 1 px | within 2σ | the moved box's mean abs |",
              "|---|---|---|---|---|---|---|---|"]
        for k in ("all", "machines"):
            v = h[k]
            L.append(f"| {k} | {v['n']} | {v['median_px']:+.2f} px | {v['mean_abs_px']:.2f} px | {v['p90_abs_px']:.2f} px | "
                     f"{v['within_1px']:.0%} | {v['within_2sigma']:.0%} | {v['given_mean_abs_px']:.2f} px |")
        L.append("")
    d = r.get("detector_boxes")
    if d and d.get("n", 1):
        L += [f"## The bundled detector's boxes ({d['detector']}), before and after",
              f"Twin recordings with truth ({', '.join(d['recordings'])}; one frame in {d['every']}), untruncated "
              "boxes matched at IoU ≥ 0.5; offset of the bottom edge from the truth's, + = below it (reads nearer), "
              "far = more than 1 px above it (reads farther, the unsafe side).\n",
              "| bottom edge | n | median | mean abs | p90 abs | far | near |", "|---|---|---|---|---|---|---|"]
        for k, name in (("before", "the detector's"), ("after", "the edge model's")):
            v = d[k]
            L.append(f"| {name} | {v['n']} | {v['median_px']:+.2f} px | {v['mean_abs_px']:.2f} px | "
                     f"{v['p90_abs_px']:.2f} px | {v['far']:.1%} | {v['near']:.1%} |")
        for band, v in d.get("after_by_height", {}).items():
            L.append(f"| … the edge model's, boxes {band} high | {v['n']} | {v['median_px']:+.2f} px | "
                     f"{v['mean_abs_px']:.2f} px | {v['p90_abs_px']:.2f} px | {v['far']:.1%} | {v['near']:.1%} |")
        L.append("")
    L += ["The unit runs it only where the config names it (`models.edge`); the bundled config does not yet. "
          "Through the unit (tuning and held-out suites): docs/models.md (the box-edge model).", ""]
    return "\n".join(L)


def manifest_dict(file: str) -> dict:
    return {"name": NAME, "version": VERSION, "kind": "edge", "file": file,
            "description": "towerwatch box-edge model trained on twin scenes (models/twedge-s.md): where a "
                           "detection's bottom edge lies, from the frame's own rows",
            "input": {"name": "window", "rows": ROWS, "cols": COLS, "margin": MARGIN},
            "output": {"name": "logits"}}


def export(net, folder: Path = MODELS_DIR) -> Path:
    """ONNX (any batch of windows) and its manifest, checked through the unit's own runner."""
    from pipeline.box_edge import EdgeModel
    from pipeline.manifest import load_manifest
    onnx_path = folder / f"{NAME}.onnx"
    export_onnx(net, torch.zeros(2, 3, ROWS, COLS), onnx_path, ["window"], ["logits"],
                dynamic_axes={"window": {0: "n"}, "logits": {0: "n"}})
    man = manifest_dict(onnx_path.name)
    path = write_json(folder / f"{NAME}.json", man)
    EdgeModel(load_manifest(man, str(path)), onnx_path.read_bytes(), 1)
    print(f"exported {onnx_path} and {path}")
    return path


if __name__ == "__main__":
    raise SystemExit(main())

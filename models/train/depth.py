"""The bundled depth network: a compact U-Net predicting relative inverse depth (the MiDaS
contract: larger = nearer, unknown scale and shift, sky -> 0), so the unit anchors it to the
site exactly as it would a production MiDaS / Depth Anything model.

Architecture ("twdepth-s"): encoder of strided conv-BN-SiLU stages with residual depthwise
blocks to stride 16, a decoder of upsample + skip concat + conv back to stride 2, a 1x1 head and
a bilinear upsample to the input size; softplus keeps the output >= 0.
Loss: the scale-and-shift-invariant loss of MiDaS (Ranftl et al. 2020): prediction and target
disparity 1/z (sky = 0) are each normalised per image by median and mean absolute deviation and
the mean absolute difference is taken, plus a multi-scale gradient matching term on the
residual. (v0 used a free least-squares scale and shift instead, whose scale may go negative:
it learnt an inverted map, which the pipeline's anchoring rightly refused. v1 = v0's weights
with the output conv negated, fine-tuned with this loss: ``--init-from CKPT --negate-head``.)
Evaluation: AbsRel of depth after per-frame scale/shift alignment in inverse depth, over pixels
with finite truth between 1 m and 400 m.

    python -m models.train.depth --steps 600                # new run
    python -m models.train.depth --resume --steps 3000      # continue
    python -m models.train.depth --eval-only --export
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from .common import (CKPT_DIR, MODELS_DIR, GrowingFolder, TrainingRun, count_params, export_onnx,
                     init_weights, load_weights, photometric, resume, setup, torch_or_exit,
                     train_device, warmup_cosine_lr)
from .data import DATA_DIR, iter_frames, load_frames, ordered_map, parse_per_seed, scene_files

torch = torch_or_exit()
import torch.nn as nn                     # noqa: E402
import torch.nn.functional as F          # noqa: E402

from .detector import DWBlock, conv      # noqa: E402

INPUT_W, INPUT_H = 384, 216    # v0.1 ran at 256x144, which smeared booms a pixel or two wide
NAME = "twdepth-s"
VERSION = "0.3.0"
AUGMENT = "flip, gain, per-channel tint, noise"
EVAL_MIN_M, EVAL_MAX_M = 1.0, 400.0
FG_MARGIN_PX = 2        # the foreground mask's margin around a box at the input size: the edge
                        # where a thin boom's depth bleeds into the sky behind it
# How a frame's disparity becomes the target at the input size. "area": the mean over each input
# pixel's footprint (v0-v0.3.0), which blends a boom one frame pixel wide with the sky behind it,
# so that the target itself reads thin parts far (p90 of object pixels +10 to +29 % on tuning
# scenes, docs/models.md). "nearest": the largest disparity in the footprint, the nearest
# surface, so a thin part keeps its own depth and the object grows by under one input pixel.
TARGETS = ("area", "nearest")


class TwDepth(nn.Module):
    def __init__(self, width=(24, 40, 64, 96)):
        super().__init__()
        w = width
        self.e1 = nn.Sequential(conv(3, w[0], 3, 2), DWBlock(w[0]))              # /2
        self.e2 = nn.Sequential(conv(w[0], w[1], 3, 2), DWBlock(w[1]))           # /4
        self.e3 = nn.Sequential(conv(w[1], w[2], 3, 2), DWBlock(w[2]), DWBlock(w[2]))  # /8
        self.e4 = nn.Sequential(conv(w[2], w[3], 3, 2), DWBlock(w[3]), DWBlock(w[3]))  # /16
        self.d3 = nn.Sequential(conv(w[3] + w[2], w[2]), DWBlock(w[2]))
        self.d2 = nn.Sequential(conv(w[2] + w[1], w[1]), DWBlock(w[1]))
        self.d1 = nn.Sequential(conv(w[1] + w[0], w[0]), DWBlock(w[0]))
        self.head = nn.Conv2d(w[0], 1, 1)

    def forward(self, x):
        f1 = self.e1(x)
        f2 = self.e2(f1)
        f3 = self.e3(f2)
        f4 = self.e4(f3)
        up = lambda a, b: F.interpolate(a, size=b.shape[-2:], mode="bilinear",
                                        align_corners=False)
        y = self.d3(torch.cat([up(f4, f3), f3], 1))
        y = self.d2(torch.cat([up(y, f2), f2], 1))
        y = self.d1(torch.cat([up(y, f1), f1], 1))
        y = F.interpolate(self.head(y), size=x.shape[-2:], mode="bilinear", align_corners=False)
        return F.softplus(y)


# ----------------------------------------------------------------------------------- data
def _footprints(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, k) indices of the input pixels each output pixel's footprint touches (the last
    repeated where a footprint is shorter), for a resize from n_in to n_out pixels."""
    s = n_in / n_out
    lo = np.floor(np.arange(n_out) * s).astype(int)
    hi = np.minimum(np.ceil((np.arange(n_out) + 1) * s).astype(int), n_in) - 1
    k = int((hi - lo).max()) + 1
    return np.minimum(lo[:, None] + np.arange(k)[None, :], hi[:, None])


def max_resize(a: np.ndarray, width: int, height: int) -> np.ndarray:
    """Each output pixel the largest value in its footprint on ``a`` (a separable max, exact for
    the rectangular footprints of a downscale)."""
    rows = _footprints(a.shape[0], height)
    cols = _footprints(a.shape[1], width)
    return a[rows].max(axis=1)[:, cols].max(axis=2)


def prepare_frame(img, d, boxes=(), target: str = "area"):
    """One frame resized to the network input (uint8 BGR), its target disparity 1/z (float16:
    sky 0, unknown NaN; ``target`` in TARGETS says how a footprint becomes one value) and its
    foreground mask (bool: inside an object's box grown by FG_MARGIN_PX), all at the network's
    input size. ``boxes`` are x1, y1, x2, y2 in the frame's pixels."""
    if target not in TARGETS:
        raise ValueError(f"depth target {target!r}: expected one of {TARGETS}")
    z = d.astype(np.float32)
    inv = np.where(np.isposinf(z), 0.0, np.where(np.isfinite(z) & (z > 0), 1.0 / np.maximum(z, 1e-3), np.nan))
    known = np.isfinite(inv).astype(np.float32)
    inv0 = np.nan_to_num(inv, nan=0.0).astype(np.float32)
    den = cv2.resize(known, (INPUT_W, INPUT_H), interpolation=cv2.INTER_AREA)
    if target == "nearest":
        value = max_resize(inv0, INPUT_W, INPUT_H)
    else:
        value = cv2.resize(inv0, (INPUT_W, INPUT_H), interpolation=cv2.INTER_AREA) / np.maximum(den, 1e-6)
    fg = np.zeros((INPUT_H, INPUT_W), bool)
    sx, sy = INPUT_W / img.shape[1], INPUT_H / img.shape[0]
    for x1, y1, x2, y2 in np.asarray(boxes, np.float64).reshape(-1, 4):
        c0, r0 = max(0, int(x1 * sx) - FG_MARGIN_PX), max(0, int(y1 * sy) - FG_MARGIN_PX)
        c1, r1 = int(math.ceil(x2 * sx)) + FG_MARGIN_PX, int(math.ceil(y2 * sy)) + FG_MARGIN_PX
        fg[r0:r1, c0:c1] = True
    return (cv2.resize(img, (INPUT_W, INPUT_H), interpolation=cv2.INTER_AREA),
            np.where(den > 0.99, value, np.nan).astype(np.float16), fg)


def prepare(frames, target: str = "area"):
    """Stacked network inputs, target disparities and foreground masks of a FrameSet or of
    ``data.iter_frames``'s tuples (which stream, so the full-size frames are never all in
    memory)."""
    triples = zip(frames.images, frames.depth, (t["box"] for t in frames.targets)) \
        if hasattr(frames, "images") else ((f[0], f[1], f[2]["box"]) for f in frames)
    imgs, disp, fg = zip(*ordered_map(lambda f: prepare_frame(*f, target), triples))
    return np.stack(imgs), np.stack(disp), np.stack(fg)


def to_tensor(images_bgr):
    x = torch.from_numpy(np.ascontiguousarray(images_bgr[..., ::-1]))
    return x.permute(0, 3, 1, 2).float() / 255.0


# ----------------------------------------------------------------------------------- loss
def _normalise(x, mask):
    """MiDaS normalisation per image: (x − median) / mean |x − median| over the mask. Both
    prediction and target are normalised the same way, so the loss is invariant to a
    *positive* scale and any shift -- an inverted prediction (far = large) costs, unlike a
    free least-squares fit, whose scale can go negative (v0 of this model learnt exactly
    that: the anchoring stage refused it)."""
    out = torch.zeros_like(x)
    for b in range(len(x)):
        m = mask[b]
        if not m.any():
            continue
        v = x[b][m]
        med = v.median()
        mad = (v - med).abs().mean().clamp(min=1e-6)
        out[b] = (x[b] - med) / mad
    return out * mask


def ssi_loss(pred, target, w_grad=0.5, scales=3, weight=None):
    """MiDaS loss; ``weight`` (B, 1, H, W), where given, weighs each pixel's data and gradient
    terms (the normalisation stays the whole image's, so the weight moves no scale)."""
    mask = torch.isfinite(target)
    tgt = torch.nan_to_num(target, nan=0.0)
    res = (_normalise(pred, mask) - _normalise(tgt, mask)) * mask
    m = mask.float()
    w = m if weight is None else weight * m
    l_data = (res.abs() * w).sum() / w.sum().clamp(min=1)
    l_grad = pred.new_zeros(())
    r = res
    for _ in range(scales):
        wx = 0.5 * (w[..., 1:] + w[..., :-1]) * m[..., 1:] * m[..., :-1]
        wy = 0.5 * (w[..., 1:, :] + w[..., :-1, :]) * m[..., 1:, :] * m[..., :-1, :]
        gx = (r[..., 1:] - r[..., :-1]).abs() * wx
        gy = (r[..., 1:, :] - r[..., :-1, :]).abs() * wy
        l_grad = l_grad + (gx.sum() + gy.sum()) / w.sum().clamp(min=1)
        r = F.avg_pool2d(r, 2); m = (F.avg_pool2d(m, 2) > 0.99).float()
        w = F.avg_pool2d(w, 2) * m
    return l_data + w_grad * l_grad, {"data": float(l_data.detach()), "grad": float(l_grad.detach())}


# ----------------------------------------------------------------------------------- eval
def absrel_aligned(pred_disp: np.ndarray, depth_m: np.ndarray) -> float | None:
    """AbsRel of depth after the least-squares scale/shift fit of the predicted inverse depth to
    the true inverse depth, on pixels with truth in [EVAL_MIN_M, EVAL_MAX_M]. A fit with a
    non-positive scale (an inverted map) scores 1.0."""
    z = depth_m.astype(np.float64)
    ok = np.isfinite(z) & (z >= EVAL_MIN_M) & (z <= EVAL_MAX_M) & np.isfinite(pred_disp)
    if ok.sum() < 100:
        return None
    p, g = pred_disp[ok].astype(np.float64), 1.0 / z[ok]
    A = np.column_stack([p, np.ones_like(p)])
    (s, t), *_ = np.linalg.lstsq(A, g, rcond=None)
    if s <= 0:                       # inverted (far = large): not the contract; worst score
        return 1.0
    inv = s * p + t
    zp = 1.0 / np.clip(inv, 1.0 / (10 * EVAL_MAX_M), None)
    return float(np.mean(np.abs(zp - z[ok]) / z[ok]))


def evaluate_runner(predict, fs) -> dict:
    """``predict(image_bgr) -> (H, W) relative inverse depth`` at the frame's size (a pipeline
    DepthModel's .predict(...).values) on every frame: mean and median per-frame AbsRel."""
    vals = []
    for img, d in zip(fs.images, fs.depth):
        v = absrel_aligned(np.asarray(predict(img), np.float64), d.astype(np.float32))
        if v is not None:
            vals.append(v)
    return {"absrel_aligned_mean": float(np.mean(vals)) if vals else None,
            "absrel_aligned_median": float(np.median(vals)) if vals else None,
            "frames": len(vals), "range_m": [EVAL_MIN_M, EVAL_MAX_M]}


def manifest_dict(onnx_file: str) -> dict:
    return {"name": NAME, "version": VERSION, "kind": "depth", "file": onnx_file,
            "description": "towerwatch bundled relative-inverse-depth network, trained on the "
                           "synthetic twin only (models/twdepth-s.md). PRELIMINARY.",
            "input": {"name": "images", "width": INPUT_W, "height": INPUT_H, "colour": "rgb",
                      "scale": 1 / 255, "letterbox": True, "pad_value": 114},
            "output": {"name": "depth", "kind": "relative_inverse"}}


class TorchRunner:
    def __init__(self, net):
        from pipeline.depth_model import depth_to_image
        from pipeline.manifest import load_manifest
        from pipeline.onnx_session import preprocess
        self.m = load_manifest(manifest_dict("x.onnx"), "<train>")
        self.net = net.eval()
        self.pre, self.post = preprocess, depth_to_image

    def __call__(self, image_bgr):
        x, tr = self.pre(image_bgr, self.m.input)
        with torch.no_grad():
            y = self.net(torch.from_numpy(x)).numpy()
        return self.post(y, tr)


# ----------------------------------------------------------------------------------- train
def train(a) -> dict:
    setup(a.threads, a.seed)
    dev = train_device(a.device)
    ckpt = Path(a.checkpoint)
    net = TwDepth().to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=0.01)
    step, history = 0, []
    cfg = {"model": NAME, "version": VERSION, "input": [INPUT_W, INPUT_H], "data": str(a.data),
           "train_split": "train", "batch": a.batch, "lr": a.lr, "seed": a.seed,
           "threads": a.threads, "total_steps": a.steps, "warmup": 30, "augment": AUGMENT,
           "fg_weight": a.fg_weight, "target": a.target}
    if a.init_from:
        cfg["init_from"] = {**init_weights(a.init_from, net), "negate_head": bool(a.negate_head)}
        if a.negate_head:        # an inverted model: flip the head so the output rises with 1/z
            with torch.no_grad():
                net.head.weight.neg_()
                net.head.bias.neg_()
    if a.resume and ckpt.exists():
        step, history = resume(ckpt, net, opt, cfg, a.steps)
    if a.scenes:
        cfg["scenes"] = a.scenes
    per_seed = parse_per_seed(cfg["scenes"]) if cfg.get("scenes") else None
    folder = GrowingFolder(Path(cfg["data"]) / "train", a.reload_every, per_seed)
    target = cfg.get("target", "area")        # runs saved before the choice used the area mean
    imgs, disp, fg = prepare(iter_frames(scene_files(folder.folder, per_seed), limit=a.limit), target)
    cfg["train_frames"] = len(imgs)
    rng = np.random.default_rng([cfg["seed"], step, 7])
    print(f"{NAME}: {count_params(net)} params, {len(imgs)} train frames, steps {step}->"
          f"{cfg['total_steps']}", flush=True)
    net.train()
    run = TrainingRun(a, cfg, ckpt, net, opt, step, history)
    while run.running:
        step = run.step
        for g in opt.param_groups:
            g["lr"] = warmup_cosine_lr(step, cfg)
        if folder.changed(step):
            imgs, disp, fg = prepare(iter_frames(scene_files(folder.folder, per_seed), limit=a.limit),
                                     target)
            cfg["train_frames"] = len(imgs)
            print(f"reloaded: {len(imgs)} train frames", flush=True)
        idx = rng.integers(0, len(imgs), cfg["batch"])
        xb, tb, fb = imgs[idx].copy(), disp[idx].copy(), fg[idx].copy()
        flip = rng.random(len(idx)) < 0.5
        xb[flip] = xb[flip, :, ::-1]
        tb[flip] = tb[flip, :, ::-1]
        fb[flip] = fb[flip, :, ::-1]
        x = photometric(to_tensor(xb), rng).to(dev)
        weight = None if not cfg["fg_weight"] else \
            torch.from_numpy(1.0 + cfg["fg_weight"] * fb.astype(np.float32))[:, None].to(dev)
        disparity = torch.from_numpy(tb.astype(np.float32))[:, None].to(dev)
        loss, parts = ssi_loss(net(x), disparity, weight=weight)
        if not run.update(loss, parts, clip=5.0):
            break
    run.save()
    return {"net": net, "cfg": cfg, "history": run.history}


def load_net(path):
    return load_weights(path, TwDepth())


def export(net, out_dir=MODELS_DIR, name="depth") -> Path:
    path = Path(out_dir) / f"{name}.onnx"
    export_onnx(net.eval(), torch.zeros(1, 3, INPUT_H, INPUT_W), path, ["images"], ["depth"])
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="train / evaluate / export the twin depth network")
    ap.add_argument("--data", default=str(DATA_DIR))
    ap.add_argument("--checkpoint", default=str(CKPT_DIR / "depth.pt"))
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--fg-weight", type=float, default=0.0,
                    help="extra loss weight of the pixels in and around object boxes (a new run's "
                         "choice; a resumed run keeps its own)")
    ap.add_argument("--target", choices=TARGETS, default="area",
                    help="how a frame's disparity becomes the target at the input size (a new "
                         "run's choice; a resumed run keeps its own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto (the same recipe either way)")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--scenes", default=None,
                    help="train only on these random scenes: seed:count or seed:start-stop[,...] (e.g. 1:1600-3200)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--save-every", type=int, default=50)
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--reload-every", type=int, default=200,
                    help="re-read the train folder every N steps if scenes were added")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init-from", help="start a new run from this checkpoint's weights")
    ap.add_argument("--negate-head", action="store_true",
                    help="with --init-from: negate the output conv (fix an inverted model)")
    ap.add_argument("--eval-only", action="store_true")
    ap.add_argument("--eval-split", default="heldout")
    ap.add_argument("--export", action="store_true", help="write models/depth.onnx")
    a = ap.parse_args(argv)
    if not a.eval_only:
        train(a)
    setup(a.threads, a.seed)
    net, st = load_net(a.checkpoint)
    hs = load_frames(Path(a.data) / a.eval_split)
    res = evaluate_runner(TorchRunner(net), hs)
    res.update({"split": a.eval_split, "step": st["step"], "params": count_params(net)})
    print(json.dumps(res, indent=1))
    if a.export:
        print("exported", export(net))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

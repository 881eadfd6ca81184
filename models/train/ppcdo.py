"""PPCDO: a Transformer refiner of an object's pseudo points.

Pairs come from the twin, by default at the unit's frame size (the shipped v0.2's were
`--size 512x288 --no-mode-filter`): for each visible object in a rendered frame,
the *pseudo* cloud lifts the object's mask pixels with the depth our bundled depth model predicts
(relative inverse depth brought to metres by a least-squares scale/shift fit of 1/z on the
frame's background pixels against the true depth -- a stand-in for the unit's scene anchoring),
kept by the lifting's dominant-mode filter as the unit keeps them (pipeline/lifting.py), and the
*exact* cloud lifts an independent sample of the same mask's pixels with the renderer's depth.
Both are in the camera frame (x right, y down, z forward: the frame the unit refines in) and
normalised by the pseudo cloud's centroid and RMS radius (the runner's contract,
pipeline/ppcdo.py), N = 512 points each.

Network ("twppcdo-s"): per-point embedding, two set-abstraction layers (kNN grouping, k = 16,
around all 512 points as centres -- the paper's "2 SA layers of 512 points" -- with a shared
PointNet on relative coordinates + features and max pooling), Transformer blocks (multi-head
self-attention + MLP, pre-norm), and a decoder MLP on [point, global] features giving per-point
offsets (tanh-bounded to 0.5 normalised units, the runner's clip).
Loss: Chamfer distance (squared, both ways) between refined pseudo and exact clouds (paper
Eq. 6) + the mean / std alignment of encoder features of pseudo vs exact clouds (Eq. 5; the
exact side detached).

    python -m models.train.ppcdo --build-pairs --split train --frames 300
    python -m models.train.ppcdo --build-pairs --split heldout --frames 80
    python -m models.train.ppcdo --steps 500 [--resume | --init-from CKPT]
    python -m models.train.ppcdo --eval-only --export
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from pipeline.lifting import dominant_mode
from sim.cli import frame_size

from .common import (CKPT_DIR, MODELS_DIR, TrainingRun, add_run_arguments, count_params, export_onnx,
                     init_weights, load_weights, resume, setup, torch_or_exit)
from .data import CLASSES, DATA_DIR, HELDOUT_SEED, TRAIN_SEED, generator_version

torch = torch_or_exit()
import torch.nn as nn                     # noqa: E402
import torch.nn.functional as F          # noqa: E402

N_POINTS = 512
K_NEIGHBOURS = 16
MIN_PIXELS = 40
NAME = "twppcdo-s"
VERSION = "0.2.0"      # the shipped one; the ppcdo3 experiment says what it started from
RANGE_BANDS = ((0, 40), (40, 80), (80, 1e9))


# ----------------------------------------------------------------------------------- pairs
def _lift(us, vs, z, k):
    return np.column_stack([(us + 0.5 - k.cx) * z / k.fx, (vs + 0.5 - k.cy) * z / k.fy, z])


def frame_pairs(image, depth, ids, placed, intr, depth_model, rng, n=N_POINTS, mode_filter=True):
    """(pseudo, exact, class, range) per object with enough mask pixels in one frame;
    ``mode_filter``: the pseudo cloud keeps only the pixels the unit's lifting would keep."""
    rel = depth_model.predict(image).values.astype(np.float64)
    z = depth.astype(np.float64)
    bg = (ids == 0) & np.isfinite(z) & (z > 0) & (z < 2000) & np.isfinite(rel)
    if bg.sum() < 500:
        return []
    A = np.column_stack([rel[bg], np.ones(int(bg.sum()))])
    (s, t), *_ = np.linalg.lstsq(A, 1.0 / z[bg], rcond=None)
    z_pseudo = 1.0 / np.clip(s * rel + t, 1e-4, None)
    out = []
    for p in placed:
        if p.cls not in CLASSES:
            continue
        vs, us = np.nonzero((ids == p.ident) & np.isfinite(z))
        if len(us) < MIN_PIXELS:
            continue
        zp = z_pseudo[vs, us]
        keep = np.isfinite(zp)
        if mode_filter and keep.any():      # the mode of the finite depths, as the lifting takes it
            keep[keep] = dominant_mode(zp[keep])
        if keep.sum() < MIN_PIXELS:
            continue
        pu, pv = us[keep], vs[keep]
        i = rng.choice(len(pu), n, replace=len(pu) < n)
        j = rng.choice(len(us), n, replace=len(us) < n)
        pseudo = _lift(pu[i], pv[i], z_pseudo[pv[i], pu[i]], intr)
        exact = _lift(us[j], vs[j], z[vs[j], us[j]], intr)
        if not (np.isfinite(pseudo).all() and np.isfinite(exact).all()):
            continue
        out.append((pseudo.astype(np.float32), exact.astype(np.float32), CLASSES.index(p.cls),
                    float(np.median(z[vs, us]))))
    return out


UNIT_SIZE = (640, 360)
"""The frame size the unit runs at (config/default.toml): a boom's width in pixels, and so the
depth network's smear of it, depend on it."""


def build_pairs(out: Path, split: str, frames: int, depth_manifest: Path, size=UNIT_SIZE,
                per_scene: int = 2, stride: int = 15, log=print, mode_filter: bool = True) -> dict:
    """Render twin frames of ``split`` (train: seed TRAIN_SEED, scenes from 5000 up so they are
    not the detector/depth training scenes; heldout: HELDOUT_SEED) and save the pairs."""
    from models.verify import load_runner
    from sim.dataset import random_scenario, toml_dumps
    from sim.scenario import from_dict
    from sim.twin import Twin
    seed = TRAIN_SEED if split == "train" else HELDOUT_SEED
    first = 5000 if split == "train" else 0
    dm = load_runner(depth_manifest, 1)[1]
    rng = np.random.default_rng([seed, 77])
    pairs, t0, done, scene = [], time.perf_counter(), 0, first
    failed = []
    while done < frames:
        try:
            data, site_data = random_scenario(scene, seed, per_scene * stride, size)
            sc = from_dict(data, source=data["name"], site_text=toml_dumps(site_data))
            tw = Twin(sc, seed=seed * 100003 + scene, size=size)
        except Exception as exc:      # a generator bug in one scene must not end the build
            failed.append([scene, f"{type(exc).__name__}: {exc}"])
            scene += 1
            if len(failed) > 50:
                raise
            continue
        for k in range(per_scene):
            f = tw.render(k * stride, with_truth=False)
            pairs += frame_pairs(f.image, f.depth, f.ids, tw.actors_at(f.t), tw.intrinsics, dm,
                                 rng, mode_filter=mode_filter)
            done += 1
        scene += 1
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"ppcdo_pairs_{split}.npz"
    tmp = path.with_name(path.name + ".tmp.npz")
    meta = {"split": split, "seed": seed, "scenes": [first, scene], "frames": done,
            "size": list(size), "mode_filter": mode_filter, "depth_model": str(depth_manifest), "generator":
            generator_version(), "points": N_POINTS, "failed_scenes": failed}
    np.savez_compressed(tmp, pseudo=np.stack([p[0] for p in pairs]),
                        exact=np.stack([p[1] for p in pairs]),
                        cls=np.array([p[2] for p in pairs], np.int16),
                        range=np.array([p[3] for p in pairs], np.float32),
                        meta=np.asarray(json.dumps(meta)))
    os.replace(tmp, path)
    res = {**meta, "pairs": len(pairs), "seconds": round(time.perf_counter() - t0, 1)}
    log(json.dumps(res))
    return res


def normalise(pseudo, exact):
    """Both clouds in the pseudo cloud's frame (its centroid, its RMS radius): the runner's
    normalisation, so offsets learnt here apply there."""
    c = pseudo.mean(1, keepdims=True)
    rel = pseudo - c
    s = np.sqrt((rel ** 2).sum(-1).mean(1, keepdims=True))[..., None]
    s = np.where(s > 0, s, 1.0)
    return rel / s, (exact - c) / s, s[:, 0, 0]


# ----------------------------------------------------------------------------------- network
def knn(x, k):
    """Indices (B, N, k) of each point's k nearest neighbours (itself included)."""
    d = torch.cdist(x, x)
    return d.topk(k, dim=-1, largest=False).indices


def gather(feat, idx):
    """feat (B, N, C), idx (B, N, k) -> (B, N, k, C)."""
    B, N, k = idx.shape
    flat = idx.reshape(B, N * k, 1).expand(-1, -1, feat.shape[-1])
    return torch.gather(feat, 1, flat).reshape(B, N, k, feat.shape[-1])


class SetAbstraction(nn.Module):
    def __init__(self, c_in, c_out):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(c_in + 3, c_out), nn.GELU(), nn.Linear(c_out, c_out))

    def forward(self, xyz, feat, idx):
        rel = gather(xyz, idx) - xyz[:, :, None]
        g = torch.cat([rel, gather(feat, idx)], -1)
        return self.mlp(g).max(2).values


class Block(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.h = heads
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))

    def forward(self, x):
        B, N, D = x.shape
        q, k, v = self.qkv(self.n1(x)).reshape(B, N, 3, self.h, D // self.h).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(D // self.h), -1)
        x = x + self.proj((att @ v).transpose(1, 2).reshape(B, N, D))
        return x + self.ff(self.n2(x))


class TwPpcdo(nn.Module):
    def __init__(self, d=64, heads=4, blocks=2, k=K_NEIGHBOURS):
        super().__init__()
        self.k = k
        self.embed = nn.Sequential(nn.Linear(3, d), nn.GELU())
        self.sa1, self.sa2 = SetAbstraction(d, d), SetAbstraction(d, d)
        self.blocks = nn.ModuleList([Block(d, heads) for _ in range(blocks)])
        self.norm = nn.LayerNorm(d)
        self.dec = nn.Sequential(nn.Linear(3 * d, d), nn.GELU(), nn.Linear(d, 3))
        nn.init.zeros_(self.dec[-1].weight)
        nn.init.zeros_(self.dec[-1].bias)

    def encode(self, x):
        idx = knn(x, self.k)
        f1 = self.sa1(x, self.embed(x), idx)
        f2 = self.sa2(x, f1, idx)
        h = f2
        for b in self.blocks:
            h = b(h)
        return [f1, f2, self.norm(h)]

    def forward(self, x):
        feats = self.encode(x)
        h = feats[-1]
        g = h.max(1, keepdim=True).values.expand_as(h)
        return 0.5 * torch.tanh(self.dec(torch.cat([feats[0], h, g], -1)))


def chamfer(a, b):
    """Mean squared nearest-neighbour distance both ways, per cloud (B,)."""
    d = torch.cdist(a, b) ** 2
    return d.min(2).values.mean(1) + d.min(1).values.mean(1)


def ppcdo_loss(net, pseudo, exact, w_feat=0.1):
    offsets = net(pseudo)
    l_cd = chamfer(pseudo + offsets, exact).mean()
    fp = net.encode(pseudo)
    with torch.no_grad():
        fe = net.encode(exact)
    l_f = sum(((a.mean(1) - b.mean(1)) ** 2).mean() + ((a.std(1) - b.std(1)) ** 2).mean()
              for a, b in zip(fp, fe)) / len(fp)
    return l_cd + w_feat * l_f, {"chamfer": float(l_cd.detach()), "feat": float(l_f.detach())}


# ----------------------------------------------------------------------------------- eval
def gcdr_rescale(pseudo, exact, rng=None, sigma=0.0):
    """What GCDR does before PPCDO in the pipeline (pipeline/gcdr.py): slide the pseudo points along
    their camera rays (scale about the camera centre, the origin here) so their median depth
    equals the object's fused depth -- here the exact cloud's median, times (1 + N(0, sigma))
    to mimic the fused depth's error. PPCDO then has shape and edge smear to fix, not range."""
    k = np.median(exact[..., 2], -1) / np.median(pseudo[..., 2], -1)
    if rng is not None and sigma > 0:
        k = k * (1 + rng.normal(0, sigma, k.shape))
    return pseudo * k[..., None, None]


def load_pairs(path, rescale: bool = True):
    """Pairs; with ``rescale`` the pseudo clouds are GCDR-rescaled to the exact median depth."""
    z = np.load(path)
    pairs = {k: z[k] for k in ("pseudo", "exact", "cls", "range")}
    if rescale:
        pairs["pseudo"] = gcdr_rescale(pairs["pseudo"].astype(np.float64),
                                       pairs["exact"].astype(np.float64)).astype(np.float32)
    return pairs, json.loads(str(z["meta"]))


def evaluate(refine, pairs) -> dict:
    """Chamfer (m², squared NN both ways) pseudo vs exact before and after ``refine``
    (points (N, 3) m -> (N, 3) m; e.g. a pipeline Ppcdo's .refine), overall, by class, by range."""
    before, after = [], []
    for p, e in zip(pairs["pseudo"], pairs["exact"]):
        r = refine(p.astype(np.float64))
        for store, q in ((before, p), (after, r)):
            d = ((q[:, None] - e[None]) ** 2).sum(-1)
            store.append(float(d.min(1).mean() + d.min(0).mean()))
    before, after = np.array(before), np.array(after)

    def summary(sel):
        if not sel.any():
            return None
        b, a = float(before[sel].mean()), float(after[sel].mean())
        rel = (after[sel] - before[sel]) / np.maximum(before[sel], 1e-12)
        return {"n": int(sel.sum()), "chamfer_before_m2": b, "chamfer_after_m2": a,
                "change_pct": 100.0 * (a - b) / b if b > 0 else None,
                "median_before_m2": float(np.median(before[sel])),
                "median_after_m2": float(np.median(after[sel])),
                "median_pair_change_pct": float(100.0 * np.median(rel))}

    res = {"overall": summary(np.ones(len(before), bool)), "by_class": {}, "by_range_m": {}}
    for c, name in enumerate(CLASSES):
        s = summary(pairs["cls"] == c)
        if s:
            res["by_class"][name] = s
    for lo, hi in RANGE_BANDS:
        s = summary((pairs["range"] >= lo) & (pairs["range"] < hi))
        if s:
            res["by_range_m"][f"{lo}-{hi if hi < 1e9 else 'inf'}"] = s
    return res


def manifest_dict(onnx_file: str) -> dict:
    return {"name": NAME, "version": VERSION, "kind": "ppcdo", "file": onnx_file,
            "description": "towerwatch PPCDO point refiner trained on twin pairs "
                           "(models/twppcdo-s.md). PRELIMINARY.",
            "points": N_POINTS, "input": {"name": "points"}, "output": {"name": "offsets"}}


class TorchRefine:
    def __init__(self, net):
        self.net = net.eval()

    def __call__(self, p):
        from pipeline.ppcdo import normalise as norm
        x, nm = norm(p)
        with torch.no_grad():
            o = self.net(torch.from_numpy(x[None].astype(np.float32)))[0].numpy()
        return (x + np.clip(o, -0.5, 0.5)) * nm.scale + nm.centre


# ----------------------------------------------------------------------------------- train
def train(a):
    setup(a.threads, a.seed)
    ckpt = Path(a.checkpoint)
    net = TwPpcdo()
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=0.01)
    step, history = 0, []
    cfg = {"model": NAME, "version": VERSION, "points": N_POINTS, "data": str(a.data),
           "batch": a.batch, "lr": a.lr, "seed": a.seed, "threads": a.threads,
           "total_steps": a.steps}
    if a.init_from:
        cfg["init_from"] = init_weights(a.init_from, net)
    if a.resume and ckpt.exists():
        step, history = resume(ckpt, net, opt, cfg, a.steps)
    pairs, meta = load_pairs(Path(cfg["data"]) / "ppcdo_pairs_train.npz")
    xs, ys, _ = normalise(pairs["pseudo"].astype(np.float64), pairs["exact"].astype(np.float64))
    xs, ys = xs.astype(np.float32), ys.astype(np.float32)
    cfg["train_pairs"], cfg["pairs_meta"] = len(xs), meta
    rng = np.random.default_rng([cfg["seed"], step, 9])
    print(f"{NAME}: {count_params(net)} params, {len(xs)} pairs, steps {step}->"
          f"{cfg['total_steps']}", flush=True)
    run = TrainingRun(a, cfg, ckpt, net, opt, step, history)
    net.train()
    while run.running:
        step = run.step
        p = min(1.0, step / max(1, cfg["total_steps"]))
        for g in opt.param_groups:
            g["lr"] = cfg["lr"] * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p)))
        idx = rng.integers(0, len(xs), cfg["batch"])
        loss, parts = ppcdo_loss(net, torch.from_numpy(xs[idx]), torch.from_numpy(ys[idx]))
        if not run.update(loss, parts, clip=5.0):
            break
    run.save()


def load_net(path):
    return load_weights(path, TwPpcdo())


def export(net, out_dir=MODELS_DIR, name="ppcdo") -> Path:
    path = Path(out_dir) / f"{name}.onnx"
    export_onnx(net.eval(), torch.zeros(1, N_POINTS, 3), path, ["points"], ["offsets"])
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="PPCDO: build pairs / train / evaluate / export")
    ap.add_argument("--data", default=str(DATA_DIR))
    ap.add_argument("--checkpoint", default=str(CKPT_DIR / "ppcdo.pt"))
    ap.add_argument("--build-pairs", action="store_true")
    ap.add_argument("--split", choices=("train", "heldout"), default="train")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", type=frame_size, default=UNIT_SIZE, help="pairs: frame size WxH")
    ap.add_argument("--no-mode-filter", action="store_true",
                    help="pairs: lift every mask pixel (the v0.2 pairs), not the lifting's depth mode")
    ap.add_argument("--depth-manifest", default=str(MODELS_DIR / "depth.json"))
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init-from", help="start a new run from this checkpoint's weights")
    add_run_arguments(ap, log_every=10, save_every=50)
    ap.add_argument("--export", action="store_true", help="write models/ppcdo.onnx")
    a = ap.parse_args(argv)
    if a.build_pairs:
        build_pairs(Path(a.data), a.split, a.frames, Path(a.depth_manifest), size=a.size,
                    mode_filter=not a.no_mode_filter)
        return 0
    if not a.eval_only:
        train(a)
    setup(a.threads, a.seed)
    net, st = load_net(a.checkpoint)
    pairs, _ = load_pairs(Path(a.data) / "ppcdo_pairs_heldout.npz")
    res = evaluate(TorchRefine(net), pairs)
    res["step"] = st["step"]
    res["params"] = count_params(net)
    print(json.dumps(res, indent=1))
    if a.export:
        print("exported", export(net))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

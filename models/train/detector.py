"""The bundled detector: a compact anchor-free single-stage network with a 3D-height head.

Architecture ("twdet-s"): a stride-32 CSP-lite backbone (conv-BN-SiLU, residual depthwise blocks),
a top-down FPN to strides 8 / 16 / 32, and one shared decoupled head per level predicting
  * box: l, t, r, b distances from the anchor point (softplus x stride),
  * class: nc logits (sigmoid),
  * 3D height: H (metres, softplus) and ln sigma (metres) -- the paper's uncertainty learning,
    trained with GUPNet's Laplace loss sqrt(2)·e^(−ln σ)·|ΔH| + ln σ.
Export gives the YOLOv8 contract the pipeline decodes: ``output0`` [1, 4+nc, N] (cx, cy, w, h in
input pixels, sigmoid scores) and ``height`` [1, 2, N] (channels_first, log_sigma).

Targets: FCOS-style centre sampling (anchor inside the box and within 2.5 strides of its centre),
per-level size ranges, the nearest stride-8 anchor forced positive for tiny objects (birds,
people far away), smallest box wins an anchor. Losses: focal BCE on classes with an IoU-aware
soft target (varifocal-style), GIoU + L1 on boxes, Laplace NLL on heights.

    python -m models.train.detector --steps 400 --batch 8            # new run
    python -m models.train.detector --resume --steps 2000             # continue the checkpoint
    python -m models.train.detector --eval-only --export              # score + export ONNX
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
                     init_weights, load_weights, photometric, resume, setup, torch_or_exit, train_device,
                     warmup_cosine_lr)
from .data import CLASSES, DATA_DIR, load_frames, parse_per_seed

torch = torch_or_exit()
import torch.nn as nn                     # noqa: E402
import torch.nn.functional as F          # noqa: E402

STRIDES = (8, 16, 32)
SIZE_RANGES = ((0.0, 64.0), (32.0, 160.0), (96.0, 1e9))   # max(w, h) in input px per level
INPUT_W, INPUT_H = 512, 288
CENTRE_RADIUS = 2.5
NAME = "twdet-s"
VERSION = "0.2.1"   # the shipped checkpoint; the v0.3 fine-tune was not shipped


# ----------------------------------------------------------------------------------- network
def conv(c_in, c_out, k=3, s=1, groups=1):
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(c_out), nn.SiLU(inplace=True))


class DWBlock(nn.Module):
    """Residual: depthwise 3x3 -> pointwise 1x1 (MobileNet-style, cheap on CPU)."""

    def __init__(self, c):
        super().__init__()
        self.dw = conv(c, c, 3, 1, groups=c)
        self.pw = conv(c, c, 1)

    def forward(self, x):
        return x + self.pw(self.dw(x))


def stage(c_in, c_out, blocks):
    return nn.Sequential(conv(c_in, c_out, 3, 2), *[DWBlock(c_out) for _ in range(blocks)])


class TwDet(nn.Module):
    def __init__(self, nc: int = len(CLASSES), width=(16, 32, 64, 96, 128), neck: int = 64,
                 blocks=(1, 2, 3, 2)):
        super().__init__()
        w = width
        self.nc = nc
        self.stem = conv(3, w[0], 3, 2)                       # /2
        self.s2 = stage(w[0], w[1], blocks[0])                # /4
        self.s3 = stage(w[1], w[2], blocks[1])                # /8
        self.s4 = stage(w[2], w[3], blocks[2])                # /16
        self.s5 = stage(w[3], w[4], blocks[3])                # /32
        self.l3, self.l4, self.l5 = conv(w[2], neck, 1), conv(w[3], neck, 1), conv(w[4], neck, 1)
        self.f3, self.f4 = nn.Sequential(conv(neck, neck), DWBlock(neck)), nn.Sequential(
            conv(neck, neck), DWBlock(neck))
        self.stem_head = nn.ModuleList([conv(neck, neck) for _ in STRIDES])
        self.cls_tower = nn.Sequential(DWBlock(neck), DWBlock(neck))
        self.reg_tower = nn.Sequential(DWBlock(neck), DWBlock(neck))
        self.cls_out = nn.Conv2d(neck, nc, 1)
        self.box_out = nn.Conv2d(neck, 4, 1)
        self.hgt_out = nn.Conv2d(neck, 2, 1)
        prior = 0.01
        nn.init.constant_(self.cls_out.bias, -math.log((1 - prior) / prior))
        nn.init.constant_(self.box_out.bias, 1.0)
        nn.init.constant_(self.hgt_out.bias, 0.0)
        self.hgt_out.bias.data[0] = 2.0        # softplus(2) ~ 2.1 m
        self.hgt_out.bias.data[1] = 1.0        # sigma ~ 2.7 m to start

    def features(self, x):
        x = self.s2(self.stem(x))
        c3 = self.s3(x)
        c4 = self.s4(c3)
        c5 = self.s5(c4)
        p5 = self.l5(c5)
        p4 = self.f4(self.l4(c4) + F.interpolate(p5, size=c4.shape[-2:], mode="nearest"))
        p3 = self.f3(self.l3(c3) + F.interpolate(p4, size=c3.shape[-2:], mode="nearest"))
        return [p3, p4, p5]

    def forward_raw(self, x):
        """Per level flattened: cls logits (B, A, nc), ltrb raw (B, A, 4), height raw (B, A, 2)."""
        cls, box, hgt = [], [], []
        for i, p in enumerate(self.features(x)):
            p = self.stem_head[i](p)
            c = self.cls_tower(p)
            r = self.reg_tower(p)
            cls.append(self.cls_out(c).flatten(2))
            box.append(self.box_out(r).flatten(2))
            hgt.append(self.hgt_out(r).flatten(2))
        return (torch.cat(cls, 2).transpose(1, 2), torch.cat(box, 2).transpose(1, 2),
                torch.cat(hgt, 2).transpose(1, 2))


def anchor_points(h: int, w: int, device=None):
    """(A, 2) anchor centres in input px and (A,) strides, level by level, row-major."""
    pts, strides = [], []
    for s in STRIDES:
        gh, gw = math.ceil(h / s), math.ceil(w / s)
        ys, xs = torch.meshgrid(torch.arange(gh, device=device), torch.arange(gw, device=device),
                                indexing="ij")
        pts.append(torch.stack([xs, ys], -1).reshape(-1, 2).float() * s + s / 2)
        strides.append(torch.full((gh * gw,), float(s), device=device))
    return torch.cat(pts), torch.cat(strides)


def decode_ltrb(raw, strides):
    return F.softplus(raw) * strides[None, :, None]


def boxes_from(anchors, ltrb):
    return torch.cat([anchors[None] - ltrb[..., :2], anchors[None] + ltrb[..., 2:]], -1)


def height_from(raw):
    """(H metres, ln sigma metres) from the raw height channels."""
    return F.softplus(raw[..., 0]) + 0.05, raw[..., 1].clamp(-6.0, 6.0)


class ExportWrapper(nn.Module):
    """The YOLOv8 contract: images [1,3,H,W] float (RGB / 255) -> output0 [1, 4+nc, N] (cx, cy,
    w, h, sigmoid scores), height [1, 2, N] (H m, ln sigma m)."""

    def __init__(self, net: TwDet, h: int, w: int, sigma_scale: float = 1.0):
        super().__init__()
        self.net = net
        self.log_scale = math.log(sigma_scale)
        a, s = anchor_points(h, w)
        self.register_buffer("anchors", a)
        self.register_buffer("strides", s)

    def forward(self, images):
        cls, box, hgt = self.net.forward_raw(images)
        ltrb = decode_ltrb(box, self.strides)
        xy = self.anchors[None] + (ltrb[..., 2:] - ltrb[..., :2]) / 2
        wh = ltrb[..., :2] + ltrb[..., 2:]
        out = torch.cat([xy, wh, torch.sigmoid(cls)], -1).transpose(1, 2)
        hm, ls = height_from(hgt)
        return out, torch.stack([hm, ls + self.log_scale], 1)


# ----------------------------------------------------------------------------------- targets
def box_iou_pairs(a, b):
    """IoU of matching rows (…, 4) xyxy."""
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area = lambda x: (x[..., 2:] - x[..., :2]).clamp(min=0).prod(-1)
    return inter / (area(a) + area(b) - inter + 1e-9)


def giou_loss(a, b):
    iou = box_iou_pairs(a, b)
    lt = torch.minimum(a[..., :2], b[..., :2])
    rb = torch.maximum(a[..., 2:], b[..., 2:])
    hull = (rb - lt).clamp(min=0).prod(-1) + 1e-9
    lt2 = torch.maximum(a[..., :2], b[..., :2])
    rb2 = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb2 - lt2).clamp(min=0).prod(-1)
    area = lambda x: (x[..., 2:] - x[..., :2]).clamp(min=0).prod(-1)
    union = area(a) + area(b) - inter + 1e-9
    return 1 - (iou - (hull - union) / hull)


def assign(anchors, strides, gt_boxes):
    """Per anchor the index of its GT (-1 = background) for one image. gt_boxes (G, 4)."""
    A = len(anchors)
    if len(gt_boxes) == 0:
        return torch.full((A,), -1, dtype=torch.long, device=anchors.device)
    g = gt_boxes
    cx, cy = (g[:, 0] + g[:, 2]) / 2, (g[:, 1] + g[:, 3]) / 2
    size = torch.maximum(g[:, 2] - g[:, 0], g[:, 3] - g[:, 1])
    ax, ay = anchors[:, 0:1], anchors[:, 1:2]                       # (A, 1)
    inside = (ax > g[:, 0]) & (ax < g[:, 2]) & (ay > g[:, 1]) & (ay < g[:, 3])   # (A, G)
    r = CENTRE_RADIUS * strides[:, None]
    near = ((ax - cx).abs() < r) & ((ay - cy).abs() < r)
    lo = torch.tensor([a for a, _ in SIZE_RANGES], device=anchors.device)
    hi = torch.tensor([b for _, b in SIZE_RANGES], device=anchors.device)
    lvl = torch.log2(strides / STRIDES[0]).round().long()
    in_range = (size[None] >= lo[lvl][:, None]) & (size[None] <= hi[lvl][:, None])
    ok = inside & near & in_range
    area = ((g[:, 2] - g[:, 0]) * (g[:, 3] - g[:, 1]))[None].expand(A, -1)
    cost = torch.where(ok, area, torch.full_like(area, float("inf")))
    best, idx = cost.min(1)
    out = torch.where(torch.isfinite(best), idx, torch.full_like(idx, -1))
    # every GT gets at least its nearest anchor on its finest eligible level
    d = (ax - cx) ** 2 + (ay - cy) ** 2
    d = torch.where(in_range, d, torch.full_like(d, float("inf")))
    nearest = d.argmin(0)
    for j in range(len(g)):
        if not (out == j).any():
            out[nearest[j]] = j
    return out


def detection_loss(net_out, anchors, strides, targets, w_box=2.0, w_l1=0.5, w_hgt=0.1):
    cls, box, hgt = net_out
    B = cls.shape[0]
    ltrb = decode_ltrb(box, strides)
    pred_boxes = boxes_from(anchors, ltrb)
    cls_t = torch.zeros_like(cls)
    l_box = l_l1 = l_h = cls.new_zeros(())
    n_pos = 0
    for b in range(B):
        gt = torch.as_tensor(targets[b]["box"], dtype=torch.float32, device=anchors.device)
        gc = torch.as_tensor(targets[b]["cls"], dtype=torch.long, device=anchors.device)
        gh = torch.as_tensor(targets[b]["height"], dtype=torch.float32, device=anchors.device)
        a = assign(anchors, strides, gt)
        pos = a >= 0
        if not pos.any():
            continue
        j = a[pos]
        pb, tb = pred_boxes[b, pos], gt[j]
        iou = box_iou_pairs(pb.detach(), tb).clamp(min=0)
        cls_t[b, pos, gc[j]] = iou.clamp(min=0.25)         # IoU-aware soft target
        l_box = l_box + giou_loss(pb, tb).sum()
        s = strides[pos][:, None]
        t_ltrb = torch.cat([anchors[pos] - tb[:, :2], tb[:, 2:] - anchors[pos]], -1) / s
        l_l1 = l_l1 + F.smooth_l1_loss(ltrb[b, pos] / s, t_ltrb.clamp(min=0), reduction="sum")
        hm, ls = height_from(hgt[b, pos])
        l_h = l_h + (math.sqrt(2) * torch.exp(-ls) * (hm - gh[j]).abs() + ls).sum()
        n_pos += int(pos.sum())
    n = max(n_pos, 1)
    p = torch.sigmoid(cls)
    # varifocal-style: positives weighted by their target, negatives by p^2 (focal)
    weight = torch.where(cls_t > 0, cls_t, 0.75 * p.detach() ** 2)
    l_cls = (F.binary_cross_entropy_with_logits(cls, cls_t, reduction="none") * weight).sum() / n
    total = l_cls + w_box * l_box / n + w_l1 * l_l1 / n + w_hgt * l_h / n
    return total, {"cls": float(l_cls.detach()), "box": float(l_box.detach() / n),
                   "l1": float(l_l1.detach() / n),
                   "hgt": float(l_h.detach() / n), "pos": n_pos}


# ----------------------------------------------------------------------------------- data
def to_tensor(images_bgr: np.ndarray):
    """(B, H, W, 3) uint8 BGR -> (B, 3, H, W) float RGB / 255 (the manifest's preprocessing)."""
    x = torch.from_numpy(np.ascontiguousarray(images_bgr[..., ::-1]))
    return x.permute(0, 3, 1, 2).float() / 255.0


AUGMENT = "flip, zoom-crop 1-2x (p 0.5), gain/bias, per-channel tint, noise, blur"
AUGMENT_APPEARANCE = ("flip, zoom-crop 1-2x (p 0.5), zoom-out 0.6-1x (p 0.15), hue rotation + "
                      "saturation 0.6-1.4 (p 0.4), grey (p 0.1), down-up resampling 1.5-2.5x (p 0.15), "
                      "JPEG q 25-85 (p 0.25), gain/bias, per-channel tint, noise, blur")
MIN_KEEP = 0.2           # a zoom crop keeps a box only if this share of its area stays in view


def zoom_crop(img, t, rng, max_zoom=2.0):
    """Zoom into a random window (1..max_zoom x), resized back to the input size: distant
    machines are a few pixels tall, so this is the cheap way to show the net more of them at
    many scales. Boxes are clipped to the window; mostly-cut boxes are dropped."""
    h, w = img.shape[:2]
    z = float(rng.uniform(1.0, max_zoom))
    cw, ch = w / z, h / z
    x0, y0 = float(rng.uniform(0, w - cw)), float(rng.uniform(0, h - ch))
    m = np.array([[z, 0, -x0 * z], [0, z, -y0 * z]], np.float32)
    out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    bx = t["box"].reshape(-1, 4).astype(np.float64)
    if len(bx):
        nb = (bx - [x0, y0, x0, y0]) * z
        cl = np.clip(nb, 0, [w, h, w, h])
        area = lambda b: np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
        keep = (area(cl) >= MIN_KEEP * np.maximum(area(nb), 1e-9)) & \
            (np.minimum(cl[:, 2] - cl[:, 0], cl[:, 3] - cl[:, 1]) >= 2.0)
        t = {k: (v[keep] if np.ndim(v) and len(v) == len(bx) else v) for k, v in t.items()}
        t["box"] = cl[keep].astype(np.float32)
    return out, t


def zoom_out(img, t, rng, min_scale=0.6):
    """Shrink the frame into a random place on a canvas of its edge pixels: a wider lens or a farther
    machine than the twin drew."""
    h, w = img.shape[:2]
    z = float(rng.uniform(min_scale, 1.0))
    x0, y0 = float(rng.uniform(0, w * (1 - z))), float(rng.uniform(0, h * (1 - z)))
    m = np.array([[z, 0, x0], [0, z, y0]], np.float32)
    # replicate, not reflect: a reflected border would copy machines without their labels
    out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)
    t = dict(t)
    if len(t["box"]):
        t["box"] = (t["box"].reshape(-1, 4) * z + [x0, y0, x0, y0]).astype(np.float32)
    return out, t


def appearance(img, rng):
    """Colours, resolution and compression the twin never drew, so the net learns machines by
    their shape: a crane painted another colour, under another sky, through a softer lens or a
    harsher encoder is still a crane. ``img`` is one uint8 BGR frame."""
    if rng.random() < 0.4:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + int(rng.integers(0, 180))) % 180).astype(np.uint8)
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.4), 0, 255).astype(np.uint8)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    if rng.random() < 0.1:
        img = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    if rng.random() < 0.15:
        h, w = img.shape[:2]
        f = float(rng.uniform(1.5, 2.5))
        small = cv2.resize(img, (max(8, int(w / f)), max(8, int(h / f))), interpolation=cv2.INTER_AREA)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.25:
        ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 86))])
        if ok:
            img = cv2.imdecode(enc, cv2.IMREAD_COLOR)
    return img


def batch(fs, idx, rng, augment=True, randomise_appearance=False):
    imgs = fs.images[idx].copy()
    tg = []
    for k, i in enumerate(idx):
        t = {key: np.array(v) for key, v in fs.targets[i].items()}
        if augment and rng.random() < 0.5:
            imgs[k] = imgs[k, :, ::-1]
            w = imgs.shape[2]
            bx = t["box"].copy()
            t["box"] = np.stack([w - bx[:, 2], bx[:, 1], w - bx[:, 0], bx[:, 3]], 1) \
                if len(bx) else bx
        if augment and rng.random() < 0.5:
            imgs[k], t = zoom_crop(imgs[k], t, rng)
        elif augment and randomise_appearance and rng.random() < 0.3:
            imgs[k], t = zoom_out(imgs[k], t, rng)
        if augment and randomise_appearance:
            imgs[k] = appearance(imgs[k], rng)
        if augment and rng.random() < 0.15:
            imgs[k] = cv2.GaussianBlur(imgs[k], (3, 3), 0)
        tg.append(t)
    x = to_tensor(imgs)
    return (photometric(x, rng, bias=0.08) if augment else x), tg


# ----------------------------------------------------------------------------------- eval
def manifest_dict(onnx_file: str, score_threshold: float = 0.3) -> dict:
    """The detector manifest (pipeline/manifest.py schema)."""
    import tomllib
    from .common import REPO
    hz = tomllib.loads((REPO / "config" / "hazard_classes.toml").read_text())["classes"]
    classes = []
    for c in CLASSES:
        e = hz[c]
        prior = ({"mean_m": e["height_m"], "sigma_m": e["height_sigma_m"]}
                 if "height_m" in e else False)
        classes.append({"name": c, "hazard": e["hazard"], "height_prior": prior})
    return {"name": NAME, "version": VERSION, "kind": "detector", "file": onnx_file,
            "description": "towerwatch bundled detector, trained on the synthetic twin only "
                           "(models/twdet-s.md). PRELIMINARY.",
            "input": {"name": "images", "width": INPUT_W, "height": INPUT_H, "colour": "rgb",
                      "scale": 1 / 255, "letterbox": True, "pad_value": 114},
            "output": {"name": "output0", "decoder": "yolov8"},
            "classes": classes, "score_threshold": score_threshold, "nms_iou": 0.5, "agnostic_nms_iou": 0.7,
            "max_detections": 100,
            "height_head": {"output": "height", "layout": "channels_first",
                            "uncertainty": "log_sigma"}}


def average_precision(scores, matched, n_gt):
    """All-point interpolated AP (VOC 2010+) from per-detection scores and TP flags."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.asarray(matched, float)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1e-9)
    mrec = np.concatenate([[0], rec, [1]])
    mpre = np.concatenate([[0], prec, [0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    i = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def _iou_matrix(a, b):
    a, b = np.asarray(a, float).reshape(-1, 4), np.asarray(b, float).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    ar = lambda x: np.clip(x[:, 2:] - x[:, :2], 0, None).prod(-1)
    return inter / (ar(a)[:, None] + ar(b)[None] - inter + 1e-9)


def evaluate_detections(dets_per_frame, targets, iou_thr=0.5, range_band=None, min_px=4.0):
    """mAP@iou_thr per class and overall. dets_per_frame: lists of (box, score, cls, h, ls).
    GTs outside ``range_band`` (m) or smaller than ``min_px`` on their short side are 'ignore':
    a detection matching one is neither TP nor FP. Also the height head's errors on TPs."""
    per = {c: {"scores": [], "tp": [], "n": 0} for c in range(len(CLASSES))}
    h_err, h_rel, h_cov1, h_cov2, h_ratio = [], [], [], [], []
    edges: dict[int, list[np.ndarray]] = {}     # per class: (det - truth) of x1, y1, x2, y2, TPs only
    for dets, t in zip(dets_per_frame, targets):
        gb, gc = np.asarray(t["box"]).reshape(-1, 4), np.asarray(t["cls"])
        short = np.minimum(gb[:, 2] - gb[:, 0], gb[:, 3] - gb[:, 1]) if len(gb) else np.zeros(0)
        ignore = short < min_px
        if range_band is not None:
            r = np.asarray(t["range"])
            ignore |= (r < range_band[0]) | (r > range_band[1])
        for c in range(len(CLASSES)):
            gsel = np.flatnonzero(gc == c)
            per[c]["n"] += int((~ignore[gsel]).sum())
            ds = sorted([d for d in dets if d[2] == c], key=lambda d: -d[1])
            used = np.zeros(len(gsel), bool)
            ious = _iou_matrix([d[0] for d in ds], gb[gsel]) if ds and len(gsel) else None
            for k, d in enumerate(ds):
                if ious is None:
                    per[c]["scores"].append(d[1]); per[c]["tp"].append(0)
                    continue
                row = np.where(used, -1, ious[k])
                j = int(np.argmax(row))
                if row[j] >= iou_thr:
                    used[j] = True
                    if ignore[gsel[j]]:
                        continue
                    per[c]["scores"].append(d[1]); per[c]["tp"].append(1)
                    edges.setdefault(c, []).append(np.asarray(d[0], float) - gb[gsel[j]])
                    H = float(t["height"][gsel[j]])
                    if d[3] is not None and H > 0:
                        e = abs(d[3] - H)
                        s = math.exp(d[4]) if d[4] is not None else float("inf")
                        h_err.append(e); h_rel.append(e / H)
                        h_cov1.append(e <= s); h_cov2.append(e <= 2 * s)
                        h_ratio.append(e / s)
                else:
                    per[c]["scores"].append(d[1]); per[c]["tp"].append(0)
    aps = {CLASSES[c]: average_precision(v["scores"], v["tp"], v["n"]) for c, v in per.items()}
    counts = {CLASSES[c]: v["n"] for c, v in per.items()}
    valid = [a for a in aps.values() if not math.isnan(a)]
    res = {"mAP50": float(np.mean(valid)) if valid else float("nan"), "AP50": aps, "gt": counts,
           "box_edges": box_edge_figures(edges)}
    if h_err:
        res["height"] = {"median_abs_m": float(np.median(h_err)),
                         "median_rel": float(np.median(h_rel)),
                         "coverage_1sigma": float(np.mean(h_cov1)),
                         "coverage_2sigma": float(np.mean(h_cov2)),
                         "laplace_expected": [0.757, 0.941], "n": len(h_err),
                         "sigma_scale_for_laplace": float(np.quantile(h_ratio, LAPLACE_1SIGMA))}
    return res


def box_edge_figures(edges: dict[int, list[np.ndarray]]) -> dict:
    """Where a detector's matched boxes sit against the truth's, pooled and per class, in frame
    pixels (detection − truth; y grows downwards): the bottom edge's median, p10 and p90, and the
    shares more than a pixel below the truth's (the ground contact then reads the object nearer)
    and above it (farther: the unsafe side); the sides' median outward growth. mAP does not show
    these, and the unit's ground cue turns a pixel of bottom edge into metres at range."""
    def block(rows: list[np.ndarray]) -> dict:
        e = np.asarray(rows, float).reshape(-1, 4)
        if not len(e):
            return {"n": 0}
        bottom = e[:, 3]
        return {"n": int(len(e)),
                "bottom_px": {"median": float(np.median(bottom)), "p10": float(np.quantile(bottom, 0.1)),
                              "p90": float(np.quantile(bottom, 0.9))},
                "bottom_below_1px": float(np.mean(bottom > 1.0)),
                "bottom_above_1px": float(np.mean(bottom < -1.0)),
                "top_px_median": float(np.median(e[:, 1])),
                "sides_out_px_median": float(np.median(np.concatenate([-e[:, 0], e[:, 2]])))}
    out = {"all": block([r for rows in edges.values() for r in rows])}
    out.update({CLASSES[c]: block(rows) for c, rows in sorted(edges.items())})
    return out


MACHINES = ("mobile_crane", "excavator", "pump_truck", "dump_truck")
LAPLACE_1SIGMA = 1 - math.exp(-math.sqrt(2))      # P(|x| <= sigma) of a Laplace with std sigma


def sigma_scale(net, fs) -> float:
    """The factor that makes the height head's sigma cover a Laplace's share (75.7 %) of its
    errors on ``fs`` -- training frames, never the held-out ones it is scored on. The head
    learns an over-confident sigma on a small set; the export multiplies sigma by this."""
    res = evaluate_detections([[(d.box, d.score, d.class_id, d.height_m, d.height_log_sigma)
                                for d in TorchRunner(net, 0.05)(img)] for img in fs.images],
                              fs.targets)
    return float((res.get("height") or {}).get("sigma_scale_for_laplace", 1.0))


def evaluate_runner(detect, fs, range_band=None):
    """``detect(image_bgr) -> [Detection]`` (a pipeline Detector's .detect) on every frame."""
    dets = []
    for img in fs.images:
        dets.append([(d.box, d.score, d.class_id, d.height_m, d.height_log_sigma)
                     for d in detect(img)])
    res = evaluate_detections(dets, fs.targets)
    band = evaluate_detections(dets, fs.targets, range_band=(20.0, 150.0))
    m = [band["AP50"][c] for c in MACHINES if not math.isnan(band["AP50"][c])]
    res["machines_20_150m_mAP50"] = float(np.mean(m)) if m else float("nan")
    res["machines_20_150m_AP50"] = {c: band["AP50"][c] for c in MACHINES}
    return res


class TorchRunner:
    """Runs the torch model through the pipeline's own decoder, so training-time scores use the
    same decode / NMS path as the unit."""

    def __init__(self, net, score_threshold=0.05):
        from pipeline.manifest import load_manifest
        from pipeline.onnx_session import preprocess
        self.m = load_manifest(manifest_dict("x.onnx", score_threshold), "<train>")
        self.wrap = ExportWrapper(net, INPUT_H, INPUT_W).eval()
        self.pre = preprocess

    def __call__(self, image_bgr):
        from pipeline.detector import decode
        x, tr = self.pre(image_bgr, self.m.input)
        with torch.no_grad():
            o, h = self.wrap(torch.from_numpy(x))
        return decode({"output0": o.numpy(), "height": h.numpy()}, self.m, tr)


# ----------------------------------------------------------------------------------- train
def default_config(a) -> dict:
    return {"model": NAME, "version": VERSION, "input": [INPUT_W, INPUT_H],
            "data": str(a.data), "train_split": "train", "heldout_split": "heldout",
            "batch": a.batch, "lr": a.lr, "weight_decay": 0.05, "seed": a.seed,
            "threads": a.threads, "total_steps": a.steps, "warmup": 50,
            "augment": AUGMENT_APPEARANCE if a.appearance else AUGMENT}


def train(a) -> dict:
    setup(a.threads, a.seed)
    dev = train_device(a.device)
    ckpt = Path(a.checkpoint)
    net = TwDet().to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=0.05)
    step, history = 0, []
    cfg = default_config(a)
    if a.resume and ckpt.exists():
        step, history = resume(ckpt, net, opt, cfg, a.steps)
    elif a.init_from:
        # a fine-tune: the earlier run's weights, a fresh optimiser and schedule
        cfg["init_from"] = {**init_weights(a.init_from, net), "checkpoint": Path(a.init_from).name}
    if a.scenes:
        cfg["scenes"] = a.scenes
    per_seed = parse_per_seed(cfg["scenes"]) if cfg.get("scenes") else None
    folder = GrowingFolder(Path(cfg["data"]) / "train", a.reload_every, per_seed)
    fs = load_frames(folder.folder, limit=a.limit, with_depth=False, per_seed=per_seed)
    cfg["train_frames"] = len(fs)
    anchors, strides = anchor_points(INPUT_H, INPUT_W, device=dev)
    rng = np.random.default_rng([cfg["seed"], step])
    print(f"{NAME}: {count_params(net)} params, {len(fs)} train frames, steps {step}->"
          f"{cfg['total_steps']}")
    net.train()
    run = TrainingRun(a, cfg, ckpt, net, opt, step, history)
    while run.running:
        step = run.step
        for g in opt.param_groups:
            g["lr"] = warmup_cosine_lr(step, cfg)
        if folder.changed(step):
            fs = load_frames(folder.folder, limit=a.limit, with_depth=False, per_seed=per_seed)
            cfg["train_frames"] = len(fs)
            print(f"reloaded: {len(fs)} train frames", flush=True)
        idx = rng.integers(0, len(fs), cfg["batch"])
        x, tg = batch(fs, idx, rng, randomise_appearance=cfg["augment"] == AUGMENT_APPEARANCE)
        loss, parts = detection_loss(net.forward_raw(x.to(dev)), anchors, strides, tg)
        if not run.update(loss, parts, clip=10.0):
            break
    run.save()
    return {"net": net, "cfg": cfg, "history": run.history}


def load_net(path):
    return load_weights(path, TwDet())


def export(net, out_dir=MODELS_DIR, name="detector", sigma_scale: float = 1.0) -> Path:
    wrap = ExportWrapper(net.eval(), INPUT_H, INPUT_W, sigma_scale).eval()
    path = Path(out_dir) / f"{name}.onnx"
    export_onnx(wrap, torch.zeros(1, 3, INPUT_H, INPUT_W), path, ["images"],
                ["output0", "height"])
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="train / evaluate / export the twin detector")
    ap.add_argument("--data", default=str(DATA_DIR))
    ap.add_argument("--checkpoint", default=str(CKPT_DIR / "detector.pt"))
    ap.add_argument("--steps", type=int, default=400, help="train until this total step")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto (the same recipe either way)")
    ap.add_argument("--limit", type=int, default=None, help="use at most this many train frames")
    ap.add_argument("--scenes", default=None,
                    help="train only on these random scenes: seed:count[,seed:count] (e.g. 1:500,3:579)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--save-every", type=int, default=50)
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="checkpoint and stop after this much training time")
    ap.add_argument("--reload-every", type=int, default=100,
                    help="re-read the train folder every N steps if scenes were added")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--appearance", action="store_true",
                    help="also randomise appearance (hue, grey, resampling, JPEG, zoom-out)")
    ap.add_argument("--init-from", default=None,
                    help="start a new run from this checkpoint's weights (fine-tune)")
    ap.add_argument("--eval-only", action="store_true")
    ap.add_argument("--eval-split", default="heldout")
    ap.add_argument("--export", action="store_true", help="write models/detector.onnx")
    a = ap.parse_args(argv)
    if not a.eval_only:
        train(a)
    setup(a.threads, a.seed)
    net, st = load_net(a.checkpoint)
    hs = load_frames(Path(a.data) / a.eval_split, with_depth=False)
    res = evaluate_runner(TorchRunner(net, 0.05), hs)
    res.update({"split": a.eval_split, "frames": len(hs), "step": st["step"],
                "params": count_params(net)})
    print(json.dumps(res, indent=1))
    if a.export:
        print("exported", export(net))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

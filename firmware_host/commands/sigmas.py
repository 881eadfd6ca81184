"""Measure the σ the bundled models' manifests state, from product-path replays with truth.

GCDR fuses its depth cues by their σ. Two of those σ are properties of the models, not of the
geometry, and were placeholders: the σ of a detector box's edge (the ground cue turns one pixel at
the bottom edge into metres) and the network depth's distance-sensitivity table (DSF). This
module measures both on an evaluation suite's product-path results (`towerwatch eval --suite
config/eval/tuning_fit.toml --work DIR`), which must be tuning seeds, never the held-out suite
(docs/evaluation.md). Replay with manifests that state neither σ (the placeholders): the DSF fit
divides out the placeholder table.

* box edge: each detector box matched to a visible, untruncated truth box at IoU >= 0.5 gives
  the error of its bottom edge against the truth box's; binned by box height, the Laplace σ of
  a bin is median |error| / (ln 2 / √2), and σ(h) = √(floor² + (per_height·h)²) is fitted to the
  bins in log space (each bin weighs the same, so a few tall cranes do not set the floor).
* DSF: each valid network cue gives its relative error against the object's true depth (the
  planar depth of its footprint centre) and the relative σ it had before the DSF; per depth bin
  of the placeholder table the factor that makes the errors Laplace-consistent is the median of
  |error| / σ_before over ln 2 / √2. Bins with fewer than MIN_PER_BIN cues keep the placeholder,
  and the table is made non-decreasing with range (a network never gets better with distance).
* fused σ: with the cue σ measured, the fused depth's error is not what inverse-variance fusion
  of independent cues predicts (a detector box reaching into the grass reads near, a network
  depth mixing in the background reads far: the errors of the two cues partly cancel). For each
  set of cues used, the scale that makes the fused errors Laplace-consistent is median
  |error| / σ over ln 2 / √2; it is measured on results produced with the measured cue σ
  (a second replay of the same suite) and only where a set has MIN_PER_BIN objects.

    towerwatch models sigmas --work out/fit [--tag product] [--json out/fit/sigmas.json]

It lives with the commands, not in models/, because it reads replays through the scorer's own
matching (firmware_host.commands.scoring), which models/ may not import (tests/test_layering.py).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from storage.atomic_file import atomic_write_text

LAPLACE_MEDIAN = math.log(2.0) / math.sqrt(2.0)
"""median |x| / σ of a Laplace variable: σ = median |x| / 0.490."""
HEIGHT_BINS = (0.0, 15.0, 25.0, 40.0, 60.0, 90.0, math.inf)
MIN_PER_BIN = 50
MATCH_IOU = 0.5


def _rows(work: Path, tag: str):
    """(box pairs, network cues) over every run of ``work``/results/``tag``."""
    from .scoring import associate, iou
    from pipeline.gcdr import DEFAULT_DSF
    from pipeline.site import load_site_text

    edges, net, fused = [], [], []
    runs = sorted(p for p in (work / "results" / tag).iterdir() if p.is_dir())
    if not runs:
        raise FileNotFoundError(f"{work / 'results' / tag}: no replay results")
    for out in runs:
        rec = work / "rec" / out.name
        cam = load_site_text((rec / "site.toml").read_text(), str(rec / "site.toml")).camera
        truth = {}
        with open(rec / "truth.jsonl") as f:
            for line in f:
                row = json.loads(line)
                truth[row["seq"]] = row
        with open(out / "results.jsonl") as f:
            for line in f:
                r = json.loads(line)
                if r.get("seq") not in truth:
                    continue
                visible = [o for o in truth[r["seq"]].get("objects", [])
                           if o.get("visible") and o.get("box2d") and o.get("box3d")]
                objs = [o for o in r.get("objects", []) if o.get("box2d") and o.get("gcdr")]
                for tid, mine in associate(visible, objs).items():
                    t = next(v for v in visible if v["id"] == tid)
                    tb = t["box2d"]                   # pixel-inclusive extents
                    c, size = np.asarray(t["box3d"]["center"], float), t["box3d"]["size"]
                    foot = np.array([[c[0], c[1], c[2] - 0.5 * size[2]]])
                    z_true = float(cam.world_to_camera(foot)[0, 2])
                    for o in mine:
                        b = o["box2d"]
                        g = o["gcdr"]
                        if g.get("z") and g.get("sigma") and z_true > 0:
                            fused.append(("+".join(sorted(g.get("used") or [])),
                                          (float(g["z"]) - z_true) / float(g["sigma"])))
                        if not t.get("truncated") and iou(b, [tb[0], tb[1], tb[2] + 1, tb[3] + 1]) >= MATCH_IOU:
                            edges.append((tb[3] - tb[1] + 1.0, b[3] - tb[3]))
                        n = (o["gcdr"].get("cues") or {}).get("network") or {}
                        if n.get("valid") and z_true > 0:
                            z, s = float(n["z"]), float(n["sigma"])
                            net.append((z, (z - z_true) / z_true, s / z / DEFAULT_DSF.factor(z)))
    return np.array(edges, float).reshape(-1, 2), np.array(net, float).reshape(-1, 3), fused


def fit_edge_sigma(edges: np.ndarray) -> dict:
    """(floor_px, per_height) of σ(h) = √(floor² + (per_height·h)²) from (height, error) pairs."""
    bins = []
    for lo, hi in zip(HEIGHT_BINS, HEIGHT_BINS[1:]):
        sel = (edges[:, 0] >= lo) & (edges[:, 0] < hi)
        if sel.sum() >= MIN_PER_BIN:
            bins.append((float(np.median(edges[sel, 0])),
                         float(np.median(np.abs(edges[sel, 1]))) / LAPLACE_MEDIAN, int(sel.sum())))
    if not bins:
        raise ValueError(f"no height bin has {MIN_PER_BIN} matched boxes")
    h, s = np.array([b[0] for b in bins]), np.array([b[1] for b in bins])
    best = None
    for floor in np.arange(0.5, 6.0001, 0.05):
        for per in np.arange(0.0, 0.30001, 0.0025):
            err = float(np.sum((np.log(np.hypot(floor, per * h)) - np.log(s)) ** 2))
            if best is None or err < best[0]:
                best = (err, float(floor), float(per))
    _, floor, per = best
    return {"floor_px": round(floor, 2), "per_height": round(per, 4),
            "bins": [{"height_px": round(b[0], 1), "sigma_px": round(b[1], 2), "n": b[2],
                      "fitted_px": round(math.hypot(floor, per * b[0]), 2)} for b in bins],
            "bottom_error_median_px": round(float(np.median(edges[:, 1])), 2), "n": int(len(edges))}


def fit_dsf(net: np.ndarray) -> dict:
    """A DSF table on the placeholder's depth bins from (z, relative error, relative σ before DSF)."""
    from pipeline.gcdr import DEFAULT_DSF
    edges = DEFAULT_DSF.edges
    lows, highs = (0.0,) + edges, edges + (math.inf,)
    factors, bins = [], []
    for k, (lo, hi) in enumerate(zip(lows, highs)):
        sel = (net[:, 0] >= lo) & (net[:, 0] < hi)
        n = int(sel.sum())
        if n >= MIN_PER_BIN:
            f = float(np.median(np.abs(net[sel, 1]) / net[sel, 2])) / LAPLACE_MEDIAN
            measured = True
        else:
            f, measured = DEFAULT_DSF.factors[k], False
        factors.append(f)
        bins.append({"from_m": lo, "to_m": None if math.isinf(hi) else hi, "n": n, "measured": measured,
                     "factor": round(f, 2),
                     "rel_error_median": round(float(np.median(net[sel, 1])), 3) if n else None})
    factors = list(np.maximum.accumulate(factors))
    return {"edges_m": list(edges), "factors": [round(float(f), 2) for f in factors], "bins": bins,
            "n": int(len(net))}


def fit_fused_scale(fused: list[tuple[str, float]]) -> dict:
    """σ scale of the fused depth per set of cues used, from (cues, error / σ) pairs."""
    out = {}
    for cues in sorted({c for c, _ in fused}):
        r = np.array([x for c, x in fused if c == cues])
        out[cues] = {"n": int(len(r)), "median_abs_z": round(float(np.median(np.abs(r))), 3),
                     "scale": round(float(np.median(np.abs(r))) / LAPLACE_MEDIAN, 2) if len(r) >= MIN_PER_BIN else None}
    return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sigmas", help="measure a detector's box-edge σ and a depth network's DSF "
                                      "from product-path replays of a tuning suite")
    p.add_argument("--work", required=True, help="the eval --work folder (rec/ and results/)")
    p.add_argument("--tag", default="product", help="results/<tag>: product, oracle-b, ...")
    p.add_argument("--json", help="write the fit here too")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        edges, net, fused = _rows(Path(args.work), args.tag)
        fit = {"work": args.work, "tag": args.tag, "box_edge_sigma": fit_edge_sigma(edges), "dsf": fit_dsf(net),
               "fused_sigma_scale": fit_fused_scale(fused)}
    except (OSError, ValueError) as exc:
        print(f"models sigmas: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(fit, indent=1)
    if args.json:
        atomic_write_text(args.json, text + "\n", mode=0o644)
    print(text)
    return 0

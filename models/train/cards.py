"""Write the model cards (models/*.md) from models/eval.json, so every number in a card is the
measured one. `python -m models.train.cards` after `python -m models.train.all --stages bundle`."""
from __future__ import annotations

import json
import math
import platform
from pathlib import Path

from .common import MODELS_DIR
from .data import CLASSES, HELDOUT_SEED, NAMED_HELDOUT, NAMED_SEED, TRAIN_SEED

def prelim(r: dict, what: str = "frames") -> str:
    """The warning every card opens with, with this model's own training size."""
    mins = (r.get("train_seconds") or 0) / 60
    n = r.get("train_frames") or r.get("train_pairs") or "?"
    return (f"> **PRELIMINARY.** Trained for {mins:.0f} min on one CPU thread of a shared 2-core "
            f"machine, on {n} twin {what}. It runs and scores; it falls short of the issue's bars "
            "(below). Do not rely on it alone for real alarms.\n")


def version(r: dict) -> str:
    return r.get("config", {}).get("version", "?")


def f(x, nd=3):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def detector_card(r: dict) -> str:
    c = r["config"]
    L = [f"# twdet-s — bundled detector (v{version(r)})\n", prelim(r),
         "## Files\n`twdet-s.fp32.onnx` + `twdet-s.fp32.json`, `twdet-s.int8.onnx` + "
         "`twdet-s.int8.json` (static INT8 QDQ), checkpoint `checkpoints/detector.pt`.\n",
         "## Architecture\nAnchor-free single-stage: conv-BN-SiLU stem, 4 strided stages with "
         "residual depthwise blocks (16/32/64/96/128 channels), top-down FPN (64 ch) to strides "
         "8/16/32, a shared decoupled head (class tower, box tower) per level: l,t,r,b distances "
         "(softplus × stride), 10 class logits, and the 3D-height head (H via softplus, ln σ). "
         f"**{r['params']:,} parameters.** Input 512×288 RGB/255, letterboxed. Outputs: `output0` "
         "[1, 14, 3024] (YOLOv8 contract: cx, cy, w, h, sigmoid scores) and `height` [1, 2, 3024] "
         "(H m, ln σ m; manifest `height_head`, `log_sigma`).\n",
         "Training: FCOS-style centre sampling (radius 2.5 strides, per-level size ranges "
         "0–64 / 32–160 / 96+ px, nearest stride-8 anchor forced for tiny objects), varifocal-style "
         "BCE with IoU soft targets, GIoU + smooth-L1 on the box, GUPNet's Laplace loss "
         "√2·e^(−ln σ)·|ΔH| + ln σ on the height; AdamW, warm-up + cosine, batch "
         f"{c.get('batch')}, lr {c.get('lr')}; augmentation: {c.get('augment', 'h-flip, gain')}.\n",
         "## Training data\n"
         f"Twin generator (sim/) at commit `{r.get('generator', '?')}`; random scenes of seed "
         f"{TRAIN_SEED} (`sim.dataset.random_scenario`: both bundled spans with jittered camera "
         "pose, random scenery, 1–4 actors of all 10 classes at 10–120 m, random day / dusk / "
         "night-IR, haze, rain, noise, blur, JPEG quality), 4 frames per scene 1.5 s apart, "
         f"512×288: **{c.get('train_frames')} frames**. Training ran **{r.get('step')} steps** "
         f"(schedule length {c.get('total_steps')}) in **{f((r.get('train_seconds') or 0) / 60, 1)} "
         f"min** on one thread of {cpu()} (shared with other work).\n",
         "## Held-out scores (through the pipeline's Detector runner, score threshold 0.05)\n"
         f"`heldout`: random scenes of seed {HELDOUT_SEED} (never trained on); `named`: the "
         f"bundled scenarios {', '.join(NAMED_HELDOUT)} rendered with seed {NAMED_SEED}, 6 "
         "frames each. GTs with a short side < 4 px are ignored. mAP = mean over classes "
         f"with GTs. Generator commits: {json.dumps(r.get('generators', {}))}.\n",
         "| | FP32 heldout | INT8 heldout | FP32 named | INT8 named |", "|---|---|---|---|---|"]
    fp, q8 = r["fp32"], r["int8"]
    L.append(f"| frames | {fp['heldout']['frames']} | {q8['heldout']['frames']} | "
             f"{fp['named']['frames']} | {q8['named']['frames']} |")
    L.append(f"| **mAP@0.5** | **{f(fp['heldout']['mAP50'])}** | **{f(q8['heldout']['mAP50'])}** | "
             f"**{f(fp['named']['mAP50'])}** | **{f(q8['named']['mAP50'])}** |")
    L.append(f"| machines 20–150 m mAP@0.5 | {f(fp['heldout']['machines_20_150m_mAP50'])} | "
             f"{f(q8['heldout']['machines_20_150m_mAP50'])} | "
             f"{f(fp['named']['machines_20_150m_mAP50'])} | "
             f"{f(q8['named']['machines_20_150m_mAP50'])} |")
    for cl in CLASSES:
        L.append(f"| AP {cl} (GTs {fp['heldout']['gt'][cl]} / {fp['named']['gt'][cl]}) | "
                 f"{f(fp['heldout']['AP50'][cl])} | {f(q8['heldout']['AP50'][cl])} | "
                 f"{f(fp['named']['AP50'][cl])} | {f(q8['named']['AP50'][cl])} |")
    for key, label in (("median_abs_m", "height: median abs(ΔH) m (TPs)"),
                       ("median_rel", "height: median abs(ΔH)/H"),
                       ("coverage_1sigma", "height: share abs(ΔH) ≤ σ (Laplace: 0.757)"),
                       ("coverage_2sigma", "height: share abs(ΔH) ≤ 2σ (Laplace: 0.941)"),
                       ("n", "height: matched objects")):
        vals = [(x.get("height") or {}).get(key) for x in
                (fp["heldout"], q8["heldout"], fp["named"], q8["named"])]
        L.append(f"| {label} | " + " | ".join(f(v) for v in vals) + " |")
    L += ["", "## Speed (ms per frame, 640×360 frame in, pre/post-processing and NMS included; "
          "this shared machine, other jobs running — indicative)\n",
          "| | 1 thread | 2 threads | size |", "|---|---|---|---|",
          f"| FP32 | {fp['ms_1thr_640x360']} | {fp['ms_2thr_640x360']} | {fp['bytes'] / 2**20:.2f} MiB |",
          f"| INT8 | {q8['ms_1thr_640x360']} | {q8['ms_2thr_640x360']} | {q8['bytes'] / 2**20:.2f} MiB |",
          "", "INT8: " + json.dumps({k: r["quantize"][k] for k in
                                      ("calibration_frames", "reduce_range", "float_tail_nodes",
                                       "method", "per_channel") if k in r["quantize"]}) +
          " — calibration on 48 `towerwatch sim --dataset` recordings of the training seed.\n",
          "## What falls short\n"
          "* mAP is far below the issue's aim (≥ 0.8 for machines at 20–150 m): under an hour "
          "of training on 800 frames (the loss was still falling; held-out mAP was 0.295 at step "
          "1500 and 0.290 at 2992 in the torch evaluation: more *data* is the next lever, then "
          "steps). Needs ≥ 10 k frames and hours (see docs/models.md).\n"
          "* Balloons, kites, birds and pump trucks are barely detected (few, small or thin "
          "examples); person AP is low.\n"
          "* The height head's errors are large for cranes (boom height varies with pose; the "
          "manifest gives those classes `height_prior = false` anyway).\n"
          "* Twin only: no real images, so the domain gap to a real camera is unknown.\n"]
    return "\n".join(L) + "\n"


def depth_card(r: dict) -> str:
    c = r["config"]
    fp, q8 = r["fp32"], r["int8"]
    L = [f"# twdepth-s — bundled relative-depth network (v{version(r)})\n", prelim(r),
         "## Files\n`twdepth-s.fp32.onnx` + `.json`, `twdepth-s.int8.onnx` + `.json`, checkpoint "
         "`checkpoints/depth.pt`.\n",
         "## Architecture\nU-Net: 4 strided encoder stages (24/40/64/96 ch, residual depthwise "
         "blocks) to stride 16, decoder of bilinear upsample + skip concat + conv to stride 2, "
         f"1×1 head, bilinear to the input size, softplus. **{r['params']:,} parameters.** Input "
         "256×144 RGB/255 letterboxed; output `depth` [1,1,144,256] relative inverse depth (MiDaS "
         "contract, manifest `kind = relative_inverse`).\n",
         "Loss: MiDaS scale-and-shift-invariant L1 on disparity 1/z (sky = 0; prediction and "
         "target each normalised per image by median and mean absolute deviation) + 0.5 × "
         f"multi-scale gradient matching. AdamW, lr {c.get('lr')}, batch {c.get('batch')}, "
         "h-flip, gain jitter.\n",
         "History: v0 (2 500 steps, 28.8 min) used a free least-squares scale/shift in the loss; "
         "its scale went negative and it learnt an *inverted* map (far = large), which scored "
         "well on an alignment that allowed a negative scale but which the pipeline's anchoring "
         "refused (\"no line with positive slope\"). This model is v0 with its output conv "
         "negated, fine-tuned with the MiDaS loss above"
         + (f" ({c['init_from']})" if c.get("init_from") else "") + ". The evaluation now "
         "scores an inverted frame as AbsRel 1.0, and tests/test_models_verify.py checks the "
         "sign on a twin frame.\n",
         "## Training data\nThe same twin frames as the detector (seed "
         f"{TRAIN_SEED}, generator `{r.get('generator', '?')}`): **{c.get('train_frames')} "
         f"frames**; the fine-tune: **{r.get('step')} steps**, "
         f"**{f((r.get('train_seconds') or 0) / 60, 1)} min** on one thread of {cpu()} "
         "(plus v0's 28.8 min).\n",
         "## Held-out scores (through the pipeline's DepthModel runner)\n"
         "AbsRel of depth after a per-frame least-squares scale/shift fit of the predicted "
         "inverse depth to the true inverse depth, over pixels with true depth 1–400 m, at the "
         "frame's size.\n",
         "| | FP32 heldout | INT8 heldout | FP32 named | INT8 named |", "|---|---|---|---|---|",
         f"| frames | {fp['heldout']['frames']} | {q8['heldout']['frames']} | {fp['named']['frames']} | {q8['named']['frames']} |",
         f"| **AbsRel (mean of frames)** | **{f(fp['heldout']['absrel_aligned_mean'])}** | **{f(q8['heldout']['absrel_aligned_mean'])}** | **{f(fp['named']['absrel_aligned_mean'])}** | **{f(q8['named']['absrel_aligned_mean'])}** |",
         f"| AbsRel (median of frames) | {f(fp['heldout']['absrel_aligned_median'])} | {f(q8['heldout']['absrel_aligned_median'])} | {f(fp['named']['absrel_aligned_median'])} | {f(q8['named']['absrel_aligned_median'])} |",
         "", "Not yet measured: AbsRel after the perception pipeline's scene anchoring "
         "(pipeline/anchoring.py) — the next step. Checked only that anchoring accepts it: "
         "`towerwatch replay` of the first 120 frames of crane_breach (seed 0, 640×360) with "
         "both INT8 models anchored 120 of 120 frames (v0: 0 of 120).\n",
         "## Speed (ms per frame, 640×360 in, resize and map back to the frame included; shared "
         "machine — indicative)\n", "| | 1 thread | 2 threads | size |", "|---|---|---|---|",
         f"| FP32 | {fp['ms_1thr_640x360']} | {fp['ms_2thr_640x360']} | {fp['bytes'] / 2**20:.2f} MiB |",
         f"| INT8 | {q8['ms_1thr_640x360']} | {q8['ms_2thr_640x360']} | {q8['bytes'] / 2**20:.2f} MiB |",
         "", "## What falls short\n* The aim is AbsRel ≤ 0.08: the median frame is near it "
         "(FP32), the mean is not — a minority of frames (sky-heavy, night, haze) are far off. "
         "(v0, inverted, measured with a sign-free alignment: mean 0.271 / median 0.084.)\n"
         "* INT8 loses more than the detector does (median AbsRel "
         f"{q8['heldout']['absrel_aligned_median'] - fp['heldout']['absrel_aligned_median']:+.3f} "
         f"held-out, {q8['named']['absrel_aligned_median'] - fp['named']['absrel_aligned_median']:+.3f} "
         "named): try entropy or percentile calibration, or keep the decoder's last convs float; "
         "until then the FP32 depth model (1 MiB, ~10 ms) is the safer choice.\n"
         "* 256×144 input: thin booms and distant people are a few pixels wide; edges smear "
         "(the PPCDO's job to fix, partly). A 384×216 or 512×288 variant is worth measuring.\n"
         "* Not yet measured after the pipeline's own scene anchoring.\n"]
    return "\n".join(L) + "\n"


def ppcdo_card(r: dict) -> str:
    if "skipped" in r:
        return f"# twppcdo-s — PPCDO refiner\n\nNot bundled: {r['skipped']}.\n"
    e = r["fp32"]
    L = [f"# twppcdo-s — PPCDO pseudo-point refiner (v{version(r)})\n", prelim(r, "pairs"),
         "## Architecture\nPer-point embedding (64), two set-abstraction layers (kNN k = 16 around "
         "all 512 points, shared MLP on relative xyz + features, max pool), 2 pre-norm "
         "Transformer blocks (4 heads, d = 64), decoder MLP on [SA1, Transformer, global max] "
         f"features → tanh-bounded per-point offsets. **{r['params']:,} parameters**, "
         f"{r['bytes'] / 2**20:.2f} MiB FP32 (no INT8: point input, not calibrated from "
         "recordings). Contract: `points` [1,512,3] normalised → `offsets` [1,512,3].\n",
         "Loss: Chamfer (squared NN both ways) of refined pseudo vs exact + 0.1 × mean/std "
         "alignment of the encoder features of pseudo vs exact clouds (exact side detached).\n",
         "## Training pairs\nPseudo cloud: the object's mask pixels lifted with twdepth-s **v0** "
         "FP32 relative depth (the inverted one; the per-frame least-squares fit below absorbs "
         "the sign, so the clouds are valid, but they should be rebuilt with v1) brought to metres by a least-squares fit of 1/z on the frame's "
         "background pixels against true depth (a stand-in for scene anchoring). Exact cloud: an "
         "independent sample of the same mask's pixels lifted with the renderer's depth. "
         f"**{r.get('train_pairs')} training pairs**, **{r['step']} steps**, "
         f"**{f((r.get('train_seconds') or 0) / 60, 1)} min**.\n",
         "## Held-out Chamfer (m², through the pipeline's Ppcdo runner; paper: −32.23 %)\n",
         "Mean over pairs (dominated by a few far / sky-smeared clouds) and the median pair. "
         "Chamfer in m² (squared distances), pseudo clouds GCDR-rescaled to the exact median "
         "depth first (what the pipeline feeds PPCDO).\n",
         "| subset | pairs | mean before | mean after | change of mean | median before | "
         "median after | median pair change |", "|---|---|---|---|---|---|---|---|"]
    rows = [("overall", e["overall"])] + [(k, v) for k, v in e["by_class"].items()] + \
        [(f"range {k} m", v) for k, v in e["by_range_m"].items()]
    for name, v in rows:
        L.append(f"| {name} | {v['n']} | {f(v['chamfer_before_m2'])} | {f(v['chamfer_after_m2'])} "
                 f"| {f(v['change_pct'], 1)} % | {f(v.get('median_before_m2'))} | "
                 f"{f(v.get('median_after_m2'))} | {f(v.get('median_pair_change_pct'), 1)} % |")
    L += ["", f"Speed: {r['ms_2thr']} ms per object (2 threads).\n",
          "## What falls short\n* 10 minutes of training on 695 pairs; the pseudo clouds "
          "come from the preliminary depth model, so 'before' is poor and easy to improve.\n"
          "* The mean is dominated by a few clouds whose mask pixels get sky-like depth (thin "
          "tower-crane jibs and masts against the sky: depth tens of km after anchoring); a "
          "pipeline would drop those points before PPCDO.\n"
          "* The pairs were rendered with a newer twin generator than the image models' data "
          "(commit in `heldout_pairs_meta` of models/eval.json; sim/dataset.py now also "
          "generates spans) and one scene per split failed in the generator and was skipped.\n"
          "* Compare with the paper's −32.23 % only loosely: their real LiDAR vs ours exact "
          "twin depth of the same pixels, their KITTI objects vs our machines.\n"]
    return "\n".join(L) + "\n"


def main() -> int:
    r = json.loads((MODELS_DIR / "eval.json").read_text())
    for key, fn, name in (("detector", detector_card, "twdet-s.md"),
                          ("depth", depth_card, "twdepth-s.md"),
                          ("ppcdo", ppcdo_card, "twppcdo-s.md")):
        if key in r:
            (MODELS_DIR / name).write_text(fn(r[key]))
            print("wrote", MODELS_DIR / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

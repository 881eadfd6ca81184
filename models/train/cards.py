"""Write the model cards (models/*.md) from models/eval.json, so every number in a card is the
measured one. `python -m models.train.cards` after `python -m models.train.all --stages bundle`."""
from __future__ import annotations

import json
import math
import platform
from pathlib import Path

from .all import DEPTH_CKPT
from .common import MODELS_DIR
from .data import CLASSES, HELDOUT_SEED, NAMED_HELDOUT, NAMED_SEED, TRAIN_SEED

def prelim(r: dict, what: str = "frames") -> str:
    """The warning every card opens with, with this model's own training size."""
    mins = (r.get("train_seconds") or 0) / 60
    n = r.get("train_frames") or r.get("train_pairs") or "?"
    threads = (r.get("config") or {}).get("threads", 1)
    on = "one CPU thread" if threads == 1 else f"{threads} CPU threads"
    base = " (this run; a fine-tune of the base run below)" if (r.get("config") or {}).get("init_from") else ""
    return (f"> **PRELIMINARY.** Trained for {mins:.0f} min{base} on {on} of a shared 2-core "
            f"machine, on {n} twin {what}. It runs and scores; it falls short of the issue's bars "
            "(below). Do not rely on it alone for real alarms.\n")


def version(r: dict) -> str:
    return r.get("version") or r.get("config", {}).get("version", "?")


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


AIM_MAP, AIM_INT8_POINTS, AIM_ABSREL, AIM_E2E_REL = 0.8, 0.02, 0.08, 0.02


def detector_shortfalls(r: dict) -> list[str]:
    fp, q8 = r["fp32"]["heldout"], r["int8"]["heldout"]
    m = fp["machines_20_150m_mAP50"]
    out = ["## What falls short\n"]
    if m < AIM_MAP:
        out.append(f"* Machines at 20–150 m: mAP@0.5 {m:.3f} held-out (FP32), aim ≥ {AIM_MAP}, "
                   f"after {r.get('step')} steps on {r.get('train_frames')} frames (v0.1: 0.496 "
                   "after 2 992 steps on 800). Which of more steps or more data helps most next "
                   "was not measured.")
    cw = fp.get("classwise_nms_only")
    if cw:
        out.append(f"* Without the class-agnostic NMS the same network scores "
                   f"{cw['machines_20_150m_mAP50']:.3f} on machines at 20–150 m (INT8 "
                   f"{(q8.get('classwise_nms_only') or {}).get('machines_20_150m_mAP50', float('nan')):.3f}): "
                   "where its best box has the wrong class, the agnostic pass removes the right "
                   "one. The unit keeps the pass (one object per machine); per-class AP pays.")
    nm = r["fp32"]["named"]["machines_20_150m_mAP50"]
    out.append(f"* The named scenarios score lower than the random held-out scenes (machines "
               f"{nm:.3f}): their sites, poses and actions (a dump truck tipping, a crane "
               "luffing under the wire) are rarer in the random training scenes, and each has "
               "only 6 frames, so single objects swing the figure.")
    out.append("* Its training actors stand 10–120 m from the camera, the named scenes' mostly farther. "
               "A fine-tune with actors along the whole watched span (2026-12-22, docs/models.md) "
               "doubled the named-scenario mAP (INT8 0.290 → 0.573) and found the tower crane, but "
               "was not shipped: on the tuning seeds it raised the false ALARM entries (6 → 7) and "
               "the range error.")
    d = abs(fp["mAP50"] - q8["mAP50"])
    out.append(f"* INT8 vs FP32: {d * 100:.1f} points of held-out mAP (aim ≤ "
               f"{AIM_INT8_POINTS * 100:.0f}){'' if d <= AIM_INT8_POINTS else ' — misses'}.")
    weak = [c for c, v in fp["AP50"].items() if v == v and v < 0.3]
    if weak:
        out.append(f"* Weak classes (held-out AP < 0.3): {', '.join(weak)} — few, small or thin "
                   "examples in the twin data.")
    h = fp.get("height") or {}
    if h:
        out.append(f"* Height head: median error {h['median_abs_m']:.2f} m, σ covers "
                   f"{h['coverage_1sigma'] * 100:.0f} % (a calibrated Laplace covers 76 %)"
                   + (": σ is too small, an over-confident head." if h["coverage_1sigma"] < 0.7
                      else "."))
    out.append("* Class confusion among machines (crane / pump truck / excavator) is common, and "
               "a transmission tower is sometimes called a tower crane; the end-to-end runs below "
               "show what that costs.")
    out.append("* Twin only: no real images, so the domain gap to a real camera is unknown.\n")
    return out


def heldout_section(suite: dict | None) -> list[str]:
    """The unit end to end on the held-out suite (config/eval/heldout.toml), frame-level scores."""
    if not suite:
        return ["## End to end\nNot measured yet (`python -m models.train.end_to_end --write`).\n"]
    out = ["## End to end: the unit on the held-out suite\n",
           "`towerwatch eval --suite config/eval/heldout.toml` (docs/evaluation.md): every bundled "
           "scenario at a seed never used for training, tests or tuning, 640×360, scored frame by frame. "
           "breach: alarmed within 1 s / true breaches; missed / over: seconds not in ALARM while the truth "
           "is under the clearance / in ALARM while every hazard is farther than clearance + 2 m; "
           "coverage: hazard-visible frames ranged; error: |operator distance − truth| in metres; near: "
           "true distance < 2 × clearance; unsafe: read > 1 m farther than the truth. "
           f"Aims: near-wire median ≤ 0.5 m, relative ≤ {AIM_E2E_REL:.0%}, coverage ≥ 95 %, 0 s over-alarm.\n"]
    for tag, res in suite.items():
        out += [f"**{tag}** — {res.get('inputs')}; models `{' '.join(res['models']) or 'of the bundled config'}` "
                f"({res['measured_utc']})\n",
                "| scenario | seed | frames | breach | missed s | over s | false entries | coverage (n) | "
                "error median / p90 m | near median / p90 m (n) | unsafe | rel. ≥ 5 m | truth in ±2σ | "
                "det. R / P |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for v in res["runs"] + [res["pooled"]]:
            out.append(f"| {v['scenario']} | {v['seed'] if v['seed'] is not None else ''} | {v['frames']} | "
                       f"{v['alarmed_within_1s']}/{v['breaches']} | {f(v['missed_breach_s'], 1)} | "
                       f"{f(v['over_alarm_s'], 1)} | {v['false_alarm_entries']} | "
                       f"{pct(v['coverage'])} ({v['distance_n']}) | {f(v['abs_error_median_m'], 2)} / "
                       f"{f(v['abs_error_p90_m'], 2)} | {f(v['near_abs_error_median_m'], 2)} / "
                       f"{f(v['near_abs_error_p90_m'], 2)} ({v['near_n']}) | {pct(v['unsafe_share'])} | "
                       f"{pct(v['rel_error_5m_plus_median'])} | {pct(v['sigma2_coverage'])} | "
                       f"{f(v['detection_recall'], 2)} / {f(v['detection_precision'], 2)} |")
        out.append("")
    return out


def pct(x) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f} %"


def detector_card(r: dict, e2e: dict | None = None) -> str:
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
         f"512×288: **{c.get('train_frames')} frames**. v0.1 trained 2 992 steps on 800 of these "
         "frames with flips and gain only; this version resumed it on all of them with the "
         f"augmentation above. Training ran **{r.get('step')} steps** in all "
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
    cw = [x.get("classwise_nms_only") for x in (fp["heldout"], q8["heldout"], fp["named"], q8["named"])]
    if any(cw):
        L.append("| without the class-agnostic NMS: mAP@0.5 / machines | " + " | ".join(
            f"{f(c['mAP50'])} / {f(c['machines_20_150m_mAP50'])}" if c else "–" for c in cw) + " |")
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
          ] + box_edge_section((e2e or {}).get("box_edges")) + detector_shortfalls(r) + heldout_section((e2e or {}).get("suite"))
    return "\n".join(L) + "\n"


def box_edge_section(be: dict | None) -> list[str]:
    """Where the matched boxes' bottoms sit against the truth's (eval.json ``detector_box_edges``):
    the figure the unit's ground cue turns into metres, which mAP does not show."""
    if not be:
        return []
    cols = [(t, s) for t in ("fp32", "int8") for s in ("heldout", "named") if s in be.get(t, {})]
    L = [f"## Box bottoms against the truth (score threshold {be.get('score_threshold')}; "
         f"{be.get('definition')}; renders {json.dumps(be.get('generators', {}))}, measured "
         f"{be.get('measured_utc')})\n",
         "| | " + " | ".join(f"{t.upper()} {s}" for t, s in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    a = [be[t][s]["all"] for t, s in cols]
    L.append("| mAP@0.5 on these renders | " + " | ".join(f(be[t][s]["mAP50"]) for t, s in cols) + " |")
    L.append("| matched boxes | " + " | ".join(str(x["n"]) for x in a) + " |")
    L.append("| bottom edge, median (p10 / p90) px | " + " | ".join(
        f"{x['bottom_px']['median']:+.2f} ({x['bottom_px']['p10']:+.1f} / {x['bottom_px']['p90']:+.1f})" for x in a) + " |")
    L.append("| bottom > 1 px below the truth's (ground cue reads near) | " + " | ".join(pct(x["bottom_below_1px"]) for x in a) + " |")
    L.append("| bottom > 1 px above (reads far: the unsafe side) | " + " | ".join(pct(x["bottom_above_1px"]) for x in a) + " |")
    L.append("| sides, median outward px | " + " | ".join(f"{x['sides_out_px_median']:+.2f}" for x in a) + " |")
    return L + ["", "A next detector is screened on these before it goes through the unit: a better mAP "
                "that moves the bottoms changes every ground-contact range (docs/models.md).\n"]


def anchored_section(e2e: dict | None) -> list[str]:
    rows = [(tag, name, v) for tag, res in ((e2e or {}).get("anchored") or {}).items()
            for name, v in res.get("anchored_depth", {}).items()]
    if not rows:
        return ["After the pipeline's scene anchoring: not measured yet.\n"]
    out = ["## After the pipeline's own scene anchoring (what the unit measures with)\n",
           "Every 10th frame of the end-to-end recordings (640×360, seed 7): the model's output "
           "anchored to the site's ground by pipeline/anchoring.py, against the twin's depth "
           "(1–400 m). Per frame: AbsRel (mean over pixels; a few pixels near the sky blow it "
           "up) and the median pixel; per visible object, on its own mask pixels: the median "
           "signed error (negative = read nearer).\n",
           "| run | scenario | frames (anchor failed) | AbsRel anchored, median frame | median "
           "pixel | best-fit AbsRel | objects | object signed error | object abs. error | "
           "objects read nearer |", "|---|---|---|---|---|---|---|---|---|---|"]
    for tag, name, v in rows:
        out.append(f"| {tag} | {name} | {v['frames']} ({v['anchor_failed']}) | "
                   f"{f(v['absrel_anchored_mean'])} | {f(v['absrel_anchored_median_pixel'])} | "
                   f"{f(v['absrel_aligned_mean'])} | {v['objects']} | "
                   f"{f(v['object_signed_rel_error_median'])} | "
                   f"{f(v['object_abs_rel_error_median'])} | "
                   f"{f(v['object_read_nearer_share'], 2)} |")
    return out + [""]


def depth_card(r: dict, e2e: dict | None = None) -> str:
    c = r["config"]
    fp, q8 = r["fp32"], r["int8"]
    w, h = c.get("input", [384, 216])
    init = c.get("init_from") or {}
    d_med = q8["heldout"]["absrel_aligned_median"] - fp["heldout"]["absrel_aligned_median"]
    L = [f"# twdepth-s — bundled relative-depth network (v{version(r)})\n", prelim(r),
         "## Files\n`twdepth-s.fp32.onnx` + `.json`, `twdepth-s.int8.onnx` + `.json`, checkpoint "
         f"`checkpoints/{DEPTH_CKPT}` (its base run: `checkpoints/depth.pt`).\n",
         "## Architecture\nU-Net: 4 strided encoder stages (24/40/64/96 ch, residual depthwise "
         "blocks) to stride 16, decoder of bilinear upsample + skip concat + conv to stride 2, "
         f"1×1 head, bilinear to the input size, softplus. **{r['params']:,} parameters.** Input "
         f"{w}×{h} RGB/255 letterboxed; output `depth` [1,1,{h},{w}] relative inverse depth "
         "(MiDaS contract, manifest `kind = relative_inverse`).\n",
         "Loss: MiDaS scale-and-shift-invariant L1 on disparity 1/z (sky = 0; prediction and "
         "target each normalised per image by median and mean absolute deviation) + 0.5 × "
         f"multi-scale gradient matching. AdamW, lr {c.get('lr')}, batch {c.get('batch')}; "
         f"augmentation: {c.get('augment', 'h-flip, gain')}.\n",
         "History: v0 (256×144, 2 500 steps) used a free least-squares scale/shift in the loss; "
         "its scale went negative and it learnt an *inverted* map, which the pipeline's "
         "anchoring refused. v0.1 = v0 with its output conv negated, fine-tuned 1 000 steps "
         "with the MiDaS loss. v0.2.1 resumed v0.1 at the larger input 384×216 (at 256×144 a "
         "boom one or two pixels wide smeared into the sky): 5 300 steps on 10 000 frames in "
         "96.8 min. This version starts from v0.2.1's weights"
         + (f" (`{Path(init['checkpoint']).name}`, step {init.get('step')})" if init else "")
         + " and weighs the pixels in and around every object's box (depth.py `FG_MARGIN_PX` "
         f"at the input) {1 + float(c.get('fg_weight') or 0):g}× in "
         "the data and gradient terms: with the plain loss a boom's few pixels count like any sky "
         "pixel, and v0.2.1's object cue read cranes and pump trucks far. The evaluation scores an "
         "inverted frame 1.0 and tests/test_models_verify.py checks the sign of every bundled "
         "depth model.\n",
         "## Training data\nThe same twin frames as the detector (seed "
         f"{TRAIN_SEED}, generator `{r.get('generator', '?')}`): this fine-tune "
         f"**{c.get('train_frames')} frames** (the split's first, `--limit`); "
         f"**{r.get('step')} steps** (schedule {c.get('total_steps')}), "
         f"**{f((r.get('train_seconds') or 0) / 60, 1)} min** on {c.get('threads', 1)} thread(s) "
         f"of {cpu()} (`make models`: stage `depth_fg`).\n",
         "## Held-out scores (through the pipeline's DepthModel runner)\n"
         "AbsRel of depth after a per-frame least-squares scale/shift fit of the predicted "
         "inverse depth to the true inverse depth, over pixels with true depth 1–400 m, at the "
         "frame's size.\n",
         "| | FP32 heldout | INT8 heldout | FP32 named | INT8 named |", "|---|---|---|---|---|",
         f"| frames | {fp['heldout']['frames']} | {q8['heldout']['frames']} | {fp['named']['frames']} | {q8['named']['frames']} |",
         f"| **AbsRel (mean of frames)** | **{f(fp['heldout']['absrel_aligned_mean'])}** | **{f(q8['heldout']['absrel_aligned_mean'])}** | **{f(fp['named']['absrel_aligned_mean'])}** | **{f(q8['named']['absrel_aligned_mean'])}** |",
         f"| AbsRel (median of frames) | {f(fp['heldout']['absrel_aligned_median'])} | {f(q8['heldout']['absrel_aligned_median'])} | {f(fp['named']['absrel_aligned_median'])} | {f(q8['named']['absrel_aligned_median'])} |",
         ""] + anchored_section(e2e) + [
         "## Speed (ms per frame, 640×360 in, resize and map back to the frame included; shared "
         "machine — indicative)\n", "| | 1 thread | 2 threads | size |", "|---|---|---|---|",
         f"| FP32 | {fp['ms_1thr_640x360']} | {fp['ms_2thr_640x360']} | {fp['bytes'] / 2**20:.2f} MiB |",
         f"| INT8 | {q8['ms_1thr_640x360']} | {q8['ms_2thr_640x360']} | {q8['bytes'] / 2**20:.2f} MiB |",
         "", "## What falls short\n"
         f"* The aim is AbsRel ≤ {AIM_ABSREL}: held-out median frame "
         f"{fp['heldout']['absrel_aligned_median']:.3f}, mean {fp['heldout']['absrel_aligned_mean']:.3f} "
         "(FP32); sky-heavy, night and hazy frames are the worst.\n"
         f"* INT8 costs {d_med:+.3f} of median AbsRel held-out and "
         f"{q8['named']['absrel_aligned_median'] - fp['named']['absrel_aligned_median']:+.3f} on the "
         "named scenarios, with percentile-99.99 calibration, per-tensor weights and reduce_range "
         f"({json.dumps({k: r['quantize'].get(k) for k in ('method', 'percentile', 'per_channel', 'reduce_range')})}), "
         f"calibrated on {r['quantize'].get('calibration', 'the training seed')}. "
         "Calibrated on the random scenes alone it lost +0.003 / +0.007; MinMax lost 0.014–0.041 "
         "(a few outlying activations stretched the 8 bits; docs/models.md). The alarm figures move "
         "with quantisation noise more than AbsRel says: on the tuning seeds (`tuning_pool`) this file "
         "reads safer than FP32 (near-threshold unsafe share 4.9 → 4.2 %) but holds ALARM longer "
         "(over-alarm 121.9 → 134.0 s, 10 → 12 false entries), so the default config keeps the FP32 "
         "depth model (docs/evaluation.md).\n"
         "* The held-out split was re-rendered on 2026-12-17 (generator above: 60 scenes, 240 "
         "frames, a high camera now looks down at its span): its figures are not comparable with "
         "earlier cards' (120 frames, median 0.071). About a dozen of its frames score AbsRel 5–10 "
         "after the fit and carry the mean; read the median.\n"
         "* Thin parts (booms, jibs, people far away) are still a few pixels wide and their "
         "depth smears towards the sky; the pipeline pulls points smeared far behind an object "
         "back to its fused depth (pipeline/gcdr.py `gate_far_tail`), which bounds the error "
         "but reads the object nearer than it is (pessimistic).\n"]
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
         "## Training pairs\nPseudo cloud: the object's mask pixels lifted with twdepth-s "
         f"(`{(r.get('heldout_pairs_meta') or {}).get('depth_model', '?')}`, v0.2) relative depth, "
         "brought to metres by a least-squares fit of 1/z on the frame's background pixels "
         "against true depth (a stand-in for scene anchoring). Exact cloud: an independent "
         "sample of the same mask's pixels lifted with the renderer's depth. Pairs come from "
         "random scenes 5000+ of the training seed (not the image models' scenes). v0.1 "
         "trained 390 steps on 695 pairs from depth v0; this version resumed it on pairs "
         f"rebuilt with depth v0.2: **{r.get('train_pairs')} training pairs**, **{r['step']} "
         f"steps** in all, **{f((r.get('train_seconds') or 0) / 60, 1)} min**.\n",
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
          "## What falls short\n* The median pair improves by more than the paper's "
          "−32.23 %, the mean less: a few clouds whose mask pixels get sky-like depth (thin "
          "tower-crane jibs and masts against the sky, tens of km after anchoring) dominate it; "
          "the pipeline pulls such points in before PPCDO (pipeline/gcdr.py `gate_far_tail`), "
          "the pairs here do not.\n"
          f"* {r.get('train_pairs')} pairs and {f((r.get('train_seconds') or 0) / 60, 0)} min "
          "of training; tower cranes have 8 held-out pairs only.\n"
          "* Compare with the paper's −32.23 % only loosely: their real LiDAR vs ours exact "
          "twin depth of the same pixels, their KITTI objects vs our machines.\n"]
    return "\n".join(L) + "\n"


def main() -> int:
    r = json.loads((MODELS_DIR / "eval.json").read_text())
    # anchored depth: measured on the seed-7 named recordings (`end_to_end --anchored-depth`)
    anchored = {tag: {"anchored_depth": v.get("scenarios", {})} for tag, v in r.get("anchored_depth", {}).items()}
    e2e = {"suite": r.get("heldout_suite"), "anchored": anchored, "box_edges": r.get("detector_box_edges")}
    for key, fn, name in (("detector", detector_card, "twdet-s.md"),
                          ("depth", depth_card, "twdepth-s.md"),
                          ("ppcdo", ppcdo_card, "twppcdo-s.md")):
        if key in r:
            (MODELS_DIR / name).write_text(fn(r[key], e2e) if key != "ppcdo" else fn(r[key]))
            print("wrote", MODELS_DIR / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

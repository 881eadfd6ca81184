"""End-to-end scores of a model set: render held-out named scenarios with the twin, run the unit
over them with `towerwatch replay`, and score them with `towerwatch eval` -- the same three
commands an engineer would type, so the figures in the model cards are the product's own.

No named scenario is ever drawn for training (training scenes are random ones of TRAIN_SEED), and
the recordings here use their own seed, so these are held-out runs.

    python -m models.train.end_to_end                         # the bundled INT8 models
    python -m models.train.end_to_end --oracle-boxes          # bundled depth, truth boxes
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from .common import MODELS_DIR, REPO, write_json

E2E_SEED = 7
BREACH_SCENARIOS = ("crane_breach", "excavator_pass", "night_crane_breach", "haze_excavator")
QUIET_SCENARIOS = ("birds_flyby", "traffic_far", "empty_day")
OUT_DIR = REPO / "out" / "e2e"


def towerwatch(*args: str) -> str:
    """One `towerwatch` command; its stdout. A failure raises with the command's stderr."""
    cmd = [sys.executable, "-m", "firmware_host.cli", *args]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:2])}: exit {p.returncode}: {p.stderr.strip()[-2000:]}")
    return p.stdout


def recording(name: str, out: Path = OUT_DIR, seed: int = E2E_SEED) -> Path:
    rec = out / "rec" / name
    if not (rec / "meta.json").exists() or not (rec / "masks").is_dir():
        towerwatch("sim", name, "--out", str(rec), "--seed", str(seed), "--with-depth",
                   "--with-masks")
    return rec


def anchored_depth(rec_path: Path, depth_manifest: str | Path, every: int = 10) -> dict:
    """The depth model's output after the pipeline's own scene anchoring (the metric depth the
    unit measures with) against the twin's depth, every ``every``-th frame, over pixels with
    true depth 1-400 m: per-frame AbsRel (mean over pixels, and the median pixel), beside the
    per-frame best scale/shift fit; and on each visible object's own mask pixels the median
    signed relative error (negative = read nearer than it is, the pessimistic side)."""
    import numpy as np

    from models.verify import load_runner
    from pipeline.anchoring import anchor as fit_anchor
    from pipeline.anchoring import background_depth
    from pipeline.site import load_site_text
    from sim.recording import Recording

    from .depth import EVAL_MAX_M, EVAL_MIN_M, absrel_aligned
    rec = Recording(rec_path)
    site = load_site_text(rec.site_text or "", str(rec_path / "site.toml"))
    bg = background_depth(site, size=rec.size)
    dm = load_runner(Path(depth_manifest), 1)[1]
    mean, median, aligned, objects, failed = [], [], [], [], 0
    for e in rec.frame_index[::every]:
        f = rec.read_frame(e.seq, with_depth=True, with_masks=True, with_truth=True)
        if f is None or f.depth is None:
            continue
        rel = dm.predict(f.image).values
        objs = [o for o in (f.truth or {}).get("objects", []) if o.get("box2d")]
        a = fit_anchor(rel, bg, [o["box2d"] for o in objs])
        z = np.asarray(f.depth, np.float64)
        ok = np.isfinite(z) & (z >= EVAL_MIN_M) & (z <= EVAL_MAX_M)
        v = absrel_aligned(rel, z)
        if v is not None:
            aligned.append(v)
        if not a.ok:
            failed += 1
            continue
        m = np.asarray(a.metric_depth, np.float64)
        good = ok & np.isfinite(m) & (m > 0)
        if good.sum() < 100:
            continue
        err = (m[good] - z[good]) / z[good]
        mean.append(float(np.mean(np.abs(err))))
        median.append(float(np.median(np.abs(err))))
        for o in objs:
            px = good & (f.mask == o["id"]) if f.mask is not None else None
            if px is not None and px.sum() >= 20:
                objects.append(float(np.median((m[px] - z[px]) / z[px])))
    med = lambda v: float(np.median(v)) if v else None  # noqa: E731
    return {"frames": len(aligned), "anchor_failed": failed,
            "absrel_anchored_mean": med(mean), "absrel_anchored_median_pixel": med(median),
            "absrel_aligned_mean": med(aligned), "objects": len(objects),
            "object_signed_rel_error_median": med(objects),
            "object_abs_rel_error_median": med([abs(v) for v in objects]),
            "object_read_nearer_share": float(np.mean([v < 0 for v in objects])) if objects else None}


def score_scenario(name: str, tag: str, model_args: list[str], out: Path = OUT_DIR) -> dict:
    rec = recording(name, out)
    res = out / tag / name
    t0 = time.perf_counter()
    towerwatch("replay", str(rec), "--out", str(res), "--no-video", "--no-config-models",
               *model_args)
    seconds = time.perf_counter() - t0
    score = json.loads(towerwatch("eval", str(rec), "--results", str(res), "--json"))
    score["replay_seconds"] = round(seconds, 1)
    score["recording"] = str(rec.relative_to(REPO))
    return score


def summarise(scores: dict[str, dict]) -> dict:
    """The figures the issue asks for: distance median error and alarm recall on the breach
    scenarios, false alarms on the quiet ones."""
    out = {}
    for name, s in scores.items():
        a, d, det = s["alarms"], s["distance"], s["detection"]
        out[name] = {"distance_median_rel_error": d.get("median_rel_error"),
                     "distance_p90_rel_error": d.get("p90_rel_error"), "distance_n": d.get("n"),
                     "alarm_recall": a["recall"], "breaches": a["breaches"],
                     "median_time_to_alarm_s": a["median_time_to_alarm_s"],
                     "false_alarms": a["false_alarms"], "detection_recall": det["recall"],
                     "detection_precision": det["precision"], "frames": s["frames"],
                     "replay_seconds": s["replay_seconds"]}
    return out


def run(tag: str, model_args: list[str], scenarios=BREACH_SCENARIOS + QUIET_SCENARIOS,
        depth_manifest: str | None = None, log=print) -> dict:
    scores, depth = {}, {}
    for name in scenarios:
        scores[name] = score_scenario(name, tag, model_args)
        log(f"{tag} {name}: {json.dumps(summarise({name: scores[name]})[name])}", flush=True)
        if depth_manifest:
            depth[name] = anchored_depth(recording(name), depth_manifest)
            log(f"{tag} {name} depth: {json.dumps(depth[name])}", flush=True)
    return {"models": [a.replace(str(REPO) + "/", "") for a in model_args], "seed": E2E_SEED,
            "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "scenarios": summarise(scores), "anchored_depth": depth}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--detector", default=str(MODELS_DIR / "twdet-s.int8.json"))
    ap.add_argument("--depth", default=str(MODELS_DIR / "twdepth-s.int8.json"))
    ap.add_argument("--ppcdo", default=str(MODELS_DIR / "twppcdo-s.json"))
    ap.add_argument("--oracle-boxes", action="store_true")
    ap.add_argument("--tag", default=None, help="results folder and eval.json key")
    ap.add_argument("--scenarios", default=",".join(BREACH_SCENARIOS + QUIET_SCENARIOS))
    ap.add_argument("--write", action="store_true", help="store the result in models/eval.json")
    a = ap.parse_args(argv)
    args = ["--depth", a.depth, "--ppcdo", a.ppcdo]
    args += ["--oracle-boxes"] if a.oracle_boxes else ["--detector", a.detector]
    tag = a.tag or ("oracle_boxes" if a.oracle_boxes else "bundled")
    res = run(tag, args, tuple(s for s in a.scenarios.split(",") if s), depth_manifest=a.depth)
    print(json.dumps(res, indent=1))
    if a.write:
        path = MODELS_DIR / "eval.json"
        results = json.loads(path.read_text()) if path.exists() else {}
        results.setdefault("end_to_end", {})[tag] = res
        write_json(path, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

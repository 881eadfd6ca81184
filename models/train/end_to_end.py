"""End-to-end scores of a model set: the held-out suite (config/eval/heldout.toml) through
`towerwatch eval --suite`, the command an engineer types, so the figures in the model cards are
the product's own and scored frame by frame (docs/evaluation.md).

    python -m models.train.end_to_end --write                  # the bundled config's models
    python -m models.train.end_to_end --tag int8 --depth models/twdepth-s.int8.json --write

``--anchored-depth`` also measures the depth model after the pipeline's anchoring on the named
scenarios at seed 7 (a tuning seed: a diagnostic of the depth model, not a held-out figure).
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
    from storage.recording import Recording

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


HELDOUT_SUITE = REPO / "config" / "eval" / "heldout.toml"


def heldout_suite(model_args: list[str], suite: Path = HELDOUT_SUITE, work: Path = REPO / "out" / "eval") -> dict:
    """`towerwatch eval --suite` on the held-out suite with these models: per-run figures and the
    pooled row, as eval.json and the model cards store them."""
    saved = work / "suite.json"
    towerwatch("eval", "--suite", str(suite), "--work", str(work), "--save", str(saved), *model_args)
    return from_saved(saved, model_args, suite)


def from_saved(saved: Path, model_args: list[str] = (), suite: Path = HELDOUT_SUITE) -> dict:
    """eval.json's entry from a `towerwatch eval --suite --save` file."""
    doc = json.loads(Path(saved).read_text())
    suite = Path(suite).resolve()
    return {"suite": str(suite.relative_to(REPO)) if suite.is_relative_to(REPO) else str(suite),
            "models": [a.replace(str(REPO) + "/", "") for a in model_args],
            "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(Path(saved).stat().st_mtime)),
            "inputs": doc["inputs"], "runs": [summary(r) for r in doc["runs"]], "pooled": summary(doc["pooled"])}


def summary(s: dict) -> dict:
    """The headline figures of one scored run (eval JSON), flat, as the cards print them."""
    a, d, det = s["alarms"], s["distance"] or {}, s["detection"]
    near = d.get("near_threshold") or {}
    g = lambda blk, k: (blk or {}).get(k)  # noqa: E731
    return {"scenario": s.get("scenario"), "seed": s.get("seed"), "frames": s["frames"],
            "breaches": a["breaches"], "alarmed_within_1s": a["alarmed_within_1s"],
            "missed_breach_s": a["missed_breach_s"], "over_alarm_s": a["over_alarm_s"],
            "false_alarm_entries": a["false_alarm_entries"],
            "distance_n": d.get("n"), "coverage": d.get("coverage"),
            "abs_error_median_m": g(d.get("abs_error_m"), "median"), "abs_error_p90_m": g(d.get("abs_error_m"), "p90"),
            "near_n": near.get("n"), "near_abs_error_median_m": g(near.get("abs_error_m"), "median"),
            "near_abs_error_p90_m": g(near.get("abs_error_m"), "p90"),
            "unsafe_share": d.get("unsafe_share"), "rel_error_5m_plus_median": g(d.get("rel_error_5m_plus"), "median"),
            "sigma2_coverage": d.get("sigma2_coverage"),
            "detection_recall": det.get("recall"), "detection_precision": det.get("precision")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--detector", default=None, help="detector manifest (default: the bundled config's)")
    ap.add_argument("--depth", default=None, help="depth manifest (default: the bundled config's)")
    ap.add_argument("--ppcdo", default=None, help="PPCDO manifest (default: the bundled config's)")
    ap.add_argument("--tag", default="default", help="eval.json key under heldout_suite")
    ap.add_argument("--suite", default=str(HELDOUT_SUITE))
    ap.add_argument("--anchored-depth", action="store_true",
                    help="also measure anchored depth on the old seed-7 named recordings")
    ap.add_argument("--write", action="store_true", help="store the result in models/eval.json")
    ap.add_argument("--from-saved", help="take the figures from a `towerwatch eval --suite --save` file "
                                         "instead of running the suite again")
    a = ap.parse_args(argv)
    model_args = [x for k in ("detector", "depth", "ppcdo") if getattr(a, k)
                  for x in (f"--{k}", getattr(a, k))]
    res = (from_saved(Path(a.from_saved), model_args, Path(a.suite)) if a.from_saved
           else heldout_suite(model_args, Path(a.suite)))
    print(json.dumps(res, indent=1))
    depth = {}
    if a.anchored_depth:
        manifest = a.depth or str(MODELS_DIR / "twdepth-s.fp32.json")
        for name in BREACH_SCENARIOS:
            depth[name] = anchored_depth(recording(name), manifest)
            print(f"{name} depth: {json.dumps(depth[name])}", flush=True)
    if a.write:
        path = MODELS_DIR / "eval.json"
        results = json.loads(path.read_text()) if path.exists() else {}
        results.setdefault("heldout_suite", {})[a.tag] = res
        if depth:
            results.setdefault("anchored_depth", {})[a.tag] = {"seed": E2E_SEED, "scenarios": depth}
        write_json(path, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

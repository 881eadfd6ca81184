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


def towerwatch(*args: str, log=print) -> str:
    """One `towerwatch` command; its stdout. A failure raises with the command's stderr."""
    cmd = [sys.executable, "-m", "firmware_host.cli", *args]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:2])}: exit {p.returncode}: {p.stderr.strip()[-2000:]}")
    return p.stdout


def recording(name: str, out: Path = OUT_DIR, seed: int = E2E_SEED) -> Path:
    rec = out / "rec" / name
    if not (rec / "meta.json").exists():
        towerwatch("sim", name, "--out", str(rec), "--seed", str(seed))
    return rec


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
        log=print) -> dict:
    scores = {}
    for name in scenarios:
        scores[name] = score_scenario(name, tag, model_args)
        log(f"{tag} {name}: {json.dumps(summarise({name: scores[name]})[name])}")
    return {"models": model_args, "seed": E2E_SEED,
            "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "scenarios": summarise(scores)}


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
    res = run(tag, args, tuple(s for s in a.scenarios.split(",") if s))
    print(json.dumps(res, indent=1))
    if a.write:
        path = MODELS_DIR / "eval.json"
        results = json.loads(path.read_text()) if path.exists() else {}
        results.setdefault("end_to_end", {})[tag] = res
        write_json(path, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

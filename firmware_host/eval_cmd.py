"""`towerwatch eval REC --results DIR [--json]`: score a replay against the recording's truth.

distance: per matched object and frame, |d − d_true| / d_true, d taken over the same elements the
truth measures (conductors and towers) with each wire on its nominal curve (the twin's wires hang
there; alarms use the sag envelope's worst case instead), banded by the object's range from the
camera;
alarms: a true breach is the truth distance under the ALARM threshold for ≥ 1 s; it is alarmed
when the unit level is ALARM within 1 s of the breach starting; a false alarm is a unit entry into
ALARM whose ALARM period (± 2 s) never had a truth object within the ALARM threshold + 1 m;
detection: recall / precision of boxes at IoU ≥ 0.5.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comms.config_store import ConfigStore, load_clearance_file
from pipeline.clearance import thresholds_for
from pipeline.schema import ConfigError
from pipeline.site import load_site_text
from sim.recording import Recording, RecordingError

from .config_cmd import DEFAULT_CONFIG
from .models_loader import load_hazard_classes
from .processing import ALARM_HAZARDS

RANGE_BANDS = ((0, 10), (10, 40), (40, 80), (80, 120), (120, 1e9))
BREACH_MIN_S = 1.0
ALARM_WITHIN_S = 1.0
FALSE_ALARM_TOLERANCE_M = 1.0
FALSE_ALARM_WINDOW_S = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="score replay results against a recording's truth")
    p.add_argument("recording")
    p.add_argument("--results", required=True, help="the folder `towerwatch replay --out` wrote")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="unit config (alarm thresholds)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        rec = Recording(args.recording)
        store = ConfigStore(args.config, state_dir=Path(args.results) / "state")
        site = load_site_text(rec.site_text or "", str(Path(args.recording) / "site.toml"))
        results = _read_jsonl(Path(args.results) / "results.jsonl")
        events = _read_jsonl(Path(args.results) / "events.jsonl")
    except (RecordingError, ConfigError, OSError, ValueError) as exc:
        print(f"eval: {exc}", file=sys.stderr)
        return 2
    table = load_clearance_file()
    alarm_m = lambda cls: thresholds_for(store.config.alarm, table, site.voltage_kv, cls).alarm_m  # noqa: E731
    classes = load_hazard_classes()
    alarmable = {name for name, c in classes.items() if c.hazard in ALARM_HAZARDS}
    score = evaluate(rec, results, events, alarm_m, site.camera.pose.centre, alarmable)
    if args.json:
        print(json.dumps(score, indent=2))
    else:
        _print(score)
    return 0


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not JSON ({exc.msg})") from None
    return rows


def iou(a, b) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def match(truth_objs: list[dict], result_objs: list[dict], min_iou: float = 0.5) -> list[tuple[dict, dict]]:
    """Oracle runs carry the truth id; otherwise greedy by IoU."""
    pairs = []
    by_id = {o.get("truth_id"): o for o in result_objs if o.get("truth_id") is not None}
    if by_id:
        return [(t, by_id[t["id"]]) for t in truth_objs if t.get("id") in by_id]
    cand = sorted(((iou(t["box2d"], r["box2d"]), i, j) for i, t in enumerate(truth_objs)
                   for j, r in enumerate(result_objs)), reverse=True)
    used_t, used_r = set(), set()
    for v, i, j in cand:
        if v < min_iou:
            break
        if i not in used_t and j not in used_r:
            used_t.add(i)
            used_r.add(j)
            pairs.append((truth_objs[i], result_objs[j]))
    return pairs


@dataclass
class Interval:
    start: float
    end: float


def _level_timeline(events: list[dict]) -> list[tuple[float, str]]:
    return [(e["time"], e["level"]) for e in events if e.get("scope") == "unit"]


def _alarm_intervals(timeline: list[tuple[float, str]], t_end: float) -> list[Interval]:
    out, start = [], None
    for t, level in timeline:
        if level == "ALARM" and start is None:
            start = t
        elif level != "ALARM" and start is not None:
            out.append(Interval(start, t))
            start = None
    if start is not None:
        out.append(Interval(start, t_end + 1e9))
    return out


def evaluate(rec: Recording, results: list[dict], events: list[dict], alarm_m, camera_centre,
             alarmable: set[str] | None = None) -> dict[str, Any]:
    """``alarmable``: the classes whose breaches count (default all); others (birds) are scored
    for distance and detection only."""
    truth = rec.truth_by_seq
    rows_by_seq = {r["seq"]: r for r in results}
    times = {e.seq: e.t for e in rec.frame_index}
    rel_errors: list[tuple[float, float]] = []  # (error, range)
    tp = fp = fn = 0
    per_object: dict[Any, list[tuple[float, float, str]]] = {}  # id -> [(t, d_true, class)]
    for seq, row in sorted(rows_by_seq.items()):
        t_objs = [o for o in truth.get(seq, {}).get("objects", []) if o.get("visible") and o.get("box2d")]
        for o in truth.get(seq, {}).get("objects", []):
            if o.get("nearest") and (alarmable is None or o.get("class") in alarmable):
                per_object.setdefault(o["id"], []).append((times.get(seq, row["t"]), o["nearest"]["distance"], o["class"]))
        r_objs = row.get("objects", [])
        pairs = match(t_objs, r_objs)
        tp += len(pairs)
        fn += len(t_objs) - len(pairs)
        fp += len(r_objs) - len(pairs)
        for t_obj, r_obj in pairs:
            d_true = t_obj["nearest"]["distance"]
            dists = r_obj.get("distances") or {}
            ds = [v.get("nominal_m", v["distance_m"]) for k, v in dists.items()
                  if k in t_obj.get("distances", {}) and v.get("nominal_m", v["distance_m"]) is not None]
            if not ds or d_true <= 0:
                continue
            rng = float(np.linalg.norm(np.asarray(t_obj["box3d"]["center"]) - np.asarray(camera_centre)))
            rel_errors.append((abs(min(ds) - d_true) / d_true, rng))
    distance = _distance_summary(rel_errors)

    t_end = max(times.values()) if times else 0.0
    t_begin = min(times.values()) if times else 0.0
    timeline = _level_timeline(events)
    alarm_iv = _alarm_intervals(timeline, t_end)
    breaches, alarmed, delays = 0, 0, []
    for oid, series in per_object.items():
        for b in _breaches(series, alarm_m(series[0][2])):
            breaches += 1
            hit = [max(0.0, iv.start - b.start) for iv in alarm_iv
                   if iv.start <= b.start + ALARM_WITHIN_S and iv.end >= b.start]
            if hit:
                alarmed += 1
                delays.append(min(hit))
    false = 0
    for iv in alarm_iv:
        lo, hi = iv.start - FALSE_ALARM_WINDOW_S, iv.end + FALSE_ALARM_WINDOW_S
        close = any(lo <= tt <= hi and d <= alarm_m(cls) + FALSE_ALARM_TOLERANCE_M
                    for series in per_object.values() for tt, d, cls in series)
        false += 0 if close else 1
    entries = alarm_iv
    hours = max(t_end - t_begin, 1e-9) / 3600.0
    return {
        "recording": str(rec.path),
        "frames": len(rows_by_seq),
        "distance": distance,
        "alarms": {"breaches": breaches, "alarmed": alarmed,
                   "recall": (alarmed / breaches) if breaches else None,
                   "median_time_to_alarm_s": float(np.median(delays)) if delays else None,
                   "max_time_to_alarm_s": float(max(delays)) if delays else None,
                   "alarm_entries": len(entries), "false_alarms": false,
                   "false_alarms_per_hour": false / hours, "hours": hours},
        "detection": {"recall": tp / (tp + fn) if tp + fn else None,
                      "precision": tp / (tp + fp) if tp + fp else None,
                      "true_positives": tp, "false_positives": fp, "false_negatives": fn},
    }


def _breaches(series: list[tuple[float, float, str]], threshold: float) -> list[Interval]:
    out, start, last = [], None, None
    for t, d, _ in series:
        if d < threshold:
            start = t if start is None else start
            last = t
        elif start is not None:
            if last - start >= BREACH_MIN_S:
                out.append(Interval(start, last))
            start = None
    if start is not None and last - start >= BREACH_MIN_S:
        out.append(Interval(start, last))
    return out


def _distance_summary(errors: list[tuple[float, float]]) -> dict[str, Any]:
    def stats(e: np.ndarray) -> dict[str, Any]:
        if len(e) == 0:
            return {"n": 0, "median_rel_error": None, "p90_rel_error": None}
        return {"n": int(len(e)), "median_rel_error": float(np.median(e)), "p90_rel_error": float(np.percentile(e, 90))}

    e = np.asarray([x for x, _ in errors])
    r = np.asarray([y for _, y in errors])
    out = stats(e)
    out["by_range"] = {}
    for lo, hi in RANGE_BANDS:
        sel = (r >= lo) & (r < hi)
        if sel.any():
            out["by_range"][f"{lo:g}-{hi:g}" if hi < 1e8 else f"{lo:g}+"] = stats(e[sel])
    return out


def _print(score: dict[str, Any]) -> None:
    d, a, det = score["distance"], score["alarms"], score["detection"]
    fmt = lambda v, p=".3f": "n/a" if v is None else format(v, p)  # noqa: E731
    print(f"{score['recording']}: {score['frames']} frames")
    print(f"distance   median rel error {fmt(d['median_rel_error'])}  p90 {fmt(d['p90_rel_error'])}  (n={d['n']})")
    for band, s in d["by_range"].items():
        print(f"  {band:>8} m  median {fmt(s['median_rel_error'])}  p90 {fmt(s['p90_rel_error'])}  (n={s['n']})")
    print(f"alarms     breaches {a['breaches']}  alarmed {a['alarmed']}  recall {fmt(a['recall'], '.2f')}  "
          f"median time to alarm {fmt(a['median_time_to_alarm_s'], '.2f')} s  false alarms {a['false_alarms']} "
          f"({a['false_alarms_per_hour']:.1f}/h)")
    print(f"detection  recall {fmt(det['recall'])}  precision {fmt(det['precision'])}")

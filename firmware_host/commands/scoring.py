"""Frame-level scoring of a replay against the twin's truth: what `towerwatch eval` reports.

The scorer is built so that a unit which is always in ALARM, always silent, or never ranges
anything cannot look good (docs/evaluation.md):

* **alarms** are judged per frame. The true level of a frame is the worst level over the
  alarmable actors' true distances to conductors and towers, against the thresholds the policy
  uses for their class; the unit's level is the one its unit-scope events put it in. Missed-breach
  seconds, over-alarm seconds (ALARM while every alarmable actor is farther than clearance + 2 m)
  and false ALARM entries follow from the two timelines.
* **distance** is scored on every frame in which an alarmable actor is visible. A frame in which
  the unit reported no distance for it lowers the coverage; it never leaves the denominator.
  The operator's distance (to the sag envelope: the one the alarm uses and Modbus carries) and
  the nominal-curve one are both scored, with σ calibration and the unsafe share (the unit read
  more than 1 m farther than the truth).
* **keep-outs** are scored on their own and never make or excuse a breach.
* **over-alarm by cause**: each over-alarm second is put down to what held the unit in ALARM
  then, from the tracks in ALARM (their track-scope events) and their state in that frame
  (OVER_ALARM_CAUSES), so that a change can be aimed at the eyes or at the holding logic.

Everything here is pure: plain dicts in (truth rows, result rows, event rows), a dict out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np

LEVELS = ("NONE", "NOTICE", "WARNING", "ALARM")
BREACH_MIN_S = 1.0          # a true breach is under the clearance for at least this long
ALARM_WITHIN_S = 1.0        # ... and is alarmed when the unit is in ALARM within this of its start
OVER_ALARM_MARGIN_M = 2.0   # ALARM while every actor is farther than clearance + this is over-alarm
UNSAFE_M = 1.0              # reading farther than the truth by more than this is unsafe
REL_ERROR_MIN_M = 5.0       # relative error only where the true distance is at least this
NEAR_FACTOR = 2.0           # near-threshold band: true distance < NEAR_FACTOR x clearance
DETECTION_IOU = 0.5         # detection recall / precision
ASSOCIATION_IOU = 0.3       # a result box is "for" the visible actor it overlaps most, at least this
RANGE_BANDS = ((0, 40), (40, 80), (80, 120), (120, 1e9))
BOX_HEIGHT_BANDS = ((0, 12), (12, 20), (20, 40), (40, 1e9))
"""Truth box heights in pixels: what the detector is given to see, whatever the lens and range."""
ALARM_ELEMENT_KINDS = ("conductor", "tower")
OVER_ALARM_CAUSES = ("reading", "hysteresis", "clearing", "unmeasured", "unseen", "unattributed")
"""Why an over-alarm frame was in ALARM, the first that holds for a track in ALARM then:
``reading``: ranged this frame with d_low (its nearest element's d − kσ) under the threshold of
its ALARM event, the eyes read it near; ``hysteresis``: over the threshold but within the
policy's hysteresis of it, not yet evidence for clearing; ``clearing``: ranged beyond that, the
level waiting out its clearing run (clear_s); ``unmeasured``: detected but not ranged;
``unseen``: not detected this frame, the level held by the lost timeout; ``unattributed``: no
track in ALARM (events without one)."""


@dataclass(frozen=True)
class LevelThresholds:
    """The true-level thresholds of one class (metres, on the true distance)."""

    alarm_m: float
    warning_m: float
    notice_m: float

    def level(self, d: float) -> int:
        if not math.isfinite(d):
            return 0
        return 3 if d < self.alarm_m else 2 if d < self.warning_m else 1 if d < self.notice_m else 0


@dataclass(frozen=True)
class SiteElements:
    """Element ids of the site by kind: which truth distances are alarm distances."""

    conductors: tuple[str, ...]
    towers: tuple[str, ...]
    keepouts: tuple[str, ...]

    @property
    def alarm_ids(self) -> tuple[str, ...]:
        return self.conductors + self.towers

    @classmethod
    def of(cls, site) -> "SiteElements":
        return cls(tuple(c.id for c in site.conductors), tuple(t.id for t in site.towers),
                   tuple(k.name for k in site.keepouts))


def iou(a, b) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def match(truth_objs: list[dict], result_objs: list[dict], min_iou: float = DETECTION_IOU) -> list[tuple[dict, dict]]:
    """One-to-one pairs: by truth id where the run carries it (oracle boxes), else greedy IoU."""
    by_id = {o.get("truth_id"): o for o in result_objs if o.get("truth_id") is not None}
    if by_id:
        return [(t, by_id[t["id"]]) for t in truth_objs if t.get("id") in by_id]
    cand = sorted(((iou(t["box2d"], r["box2d"]), i, j) for i, t in enumerate(truth_objs)
                   for j, r in enumerate(result_objs)), key=lambda c: c[0], reverse=True)
    used_t, used_r, pairs = set(), set(), []
    for v, i, j in cand:
        if v < min_iou:
            break
        if i not in used_t and j not in used_r:
            used_t.add(i)
            used_r.add(j)
            pairs.append((truth_objs[i], result_objs[j]))
    return pairs


def associate(truth_objs: list[dict], result_objs: list[dict]) -> dict[Any, list[dict]]:
    """Each result object goes to the visible actor it overlaps most (IoU >= ASSOCIATION_IOU), or
    to its truth id: one crane reported as two boxes is still ranged, by the nearer of the two."""
    out: dict[Any, list[dict]] = {}
    ids = {t["id"] for t in truth_objs}
    for r in result_objs:
        tid = r.get("truth_id")
        if tid is None:
            best = max(((iou(t["box2d"], r["box2d"]), t["id"]) for t in truth_objs),
                       key=lambda c: c[0], default=(0.0, None))
            tid = best[1] if best[0] >= ASSOCIATION_IOU else None
        if tid is not None and tid in ids:
            out.setdefault(tid, []).append(r)
    return out


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def true_distance(obj: dict, ids: Iterable[str]) -> float:
    """An actor's true distance to the nearest of ``ids`` (from its truth row)."""
    dists = obj.get("distances") or {}
    vals = [float(dists[k]) for k in ids if _finite(dists.get(k))]
    return min(vals) if vals else math.inf


def reported(objs: list[dict], ids: tuple[str, ...]) -> dict | None:
    """What the unit reported for one actor: of its result objects, the one with the smallest
    d_low to the ``ids`` elements (the one the unit acts on), and of that object its nearest
    reading over those elements (the operator distance: how near the line the unit reads it),
    with that element's σ and the nearest nominal-curve distance. The truth it is scored against
    is the actor's nearest element too, so the two need not be the same element: an object read
    right against wire B whose tower has the smallest d_low (a wide σ along the ray that points at
    the tower) is scored by its wire-B reading, not by its tower distance against wire B's truth.
    None when no object has a distance."""
    best = None
    for o in objs:
        dists = o.get("distances") or {}
        elems = [dists[k] for k in ids if isinstance(dists.get(k), dict) and _finite(dists[k].get("distance_m"))]
        if not elems:
            continue
        d_low = min(e["d_low_m"] if _finite(e.get("d_low_m")) else e["distance_m"] for e in elems)
        if best is None or d_low < best["d_low"]:
            e = min(elems, key=lambda x: x["distance_m"])
            nominal = min(x["nominal_m"] if _finite(x.get("nominal_m")) else x["distance_m"] for x in elems)
            best = {"d": float(e["distance_m"]), "d_low": float(d_low), "element": e.get("element"),
                    "nominal": float(nominal),
                    "sigma": float(e["sigma_m"]) if _finite(e.get("sigma_m")) else None}
    return best


def stats(values: Iterable[float]) -> dict[str, Any]:
    v = np.asarray(list(values), float)
    if len(v) == 0:
        return {"n": 0, "median": None, "p90": None}
    return {"n": int(len(v)), "median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


def share(flags: list[bool]) -> dict[str, Any]:
    return {"n": len(flags), "share": (float(np.mean(flags)) if flags else None)}


def frame_durations(times: list[float]) -> list[float]:
    """Each frame stands for the time until the next one (the last: the median step)."""
    if not times:
        return []
    steps = np.diff(np.asarray(times, float))
    med = float(np.median(steps)) if len(steps) else 0.1
    # a gap in the recording is not time the unit was watched
    steps = np.minimum(np.maximum(steps, 0.0), 3.0 * med) if len(steps) else steps
    return [float(s) for s in steps] + [med]


def unit_levels(events: list[dict], times: list[float]) -> list[int]:
    """The unit level at each frame time, from the unit-scope events (level after the last
    event at or before the frame)."""
    return _levels([e for e in events if e.get("scope") == "unit"], times)


def track_levels(events: list[dict], times: list[float]) -> dict[Any, list[int]]:
    """Each track's level at each frame time, from its track-scope events."""
    by_track: dict[Any, list[dict]] = {}
    for e in events:
        if e.get("scope") == "track" and e.get("track_id") is not None:
            by_track.setdefault(e["track_id"], []).append(e)
    return {tid: _levels(evs, times) for tid, evs in by_track.items()}


def _levels(events: list[dict], times: list[float]) -> list[int]:
    """The level after the last of ``events`` at or before each of ``times``."""
    ordered = sorted((e for e in events if _finite(e.get("time"))), key=lambda e: (e["time"], e.get("seq", 0)))
    out, k, level = [], 0, 0
    for t in times:
        while k < len(ordered) and ordered[k]["time"] <= t + 1e-6:
            name = ordered[k].get("level")
            level = LEVELS.index(name) if name in LEVELS else level
            k += 1
        out.append(level)
    return out


def over_alarm_causes(frames: list[tuple[int, float]], dts: list[float], over: list[bool],
                      results: dict[int, dict], events: list[dict], hysteresis_m: float = 0.0) -> dict[str, float]:
    """Over-alarm seconds by OVER_ALARM_CAUSES: for each frame flagged in ``over``, the first
    cause that holds for a track in ALARM then (its level from its events, its state from the
    frame's results row); ``hysteresis_m``: the alarm policy's."""
    times = [t for _, t in frames]
    levels = track_levels(events, times)
    alarm_events: dict[Any, list[dict]] = {}
    for e in events:
        if e.get("scope") == "track" and e.get("level") == "ALARM" and _finite(e.get("time")):
            alarm_events.setdefault(e.get("track_id"), []).append(e)
    out = {c: 0.0 for c in OVER_ALARM_CAUSES}
    for i, ((seq, t), dt) in enumerate(zip(frames, dts)):
        if not over[i]:
            continue
        row = results.get(seq) or {}
        states = {tr.get("id"): tr for tr in row.get("tracks", [])}
        found = set()
        for tid, lv in levels.items():
            if lv[i] != 3:
                continue
            found.add(_track_cause(tid, t, states.get(tid), row.get("objects", []), alarm_events.get(tid, []),
                                   hysteresis_m))
        out[next((c for c in OVER_ALARM_CAUSES if c in found), "unattributed")] += dt
    return {c: round(v, 3) for c, v in out.items()}


def _track_cause(tid: Any, t: float, state: dict | None, objects: list[dict], alarms: list[dict],
                 hysteresis_m: float) -> str:
    if state is None or not state.get("measured"):
        return "unseen"
    if state.get("unmeasured"):
        return "unmeasured"
    entered = [e for e in alarms if e["time"] <= t + 1e-6]
    threshold = entered[-1].get("threshold_m") if entered else None
    d_low = [o["nearest"]["d_low_m"] for o in objects
             if o.get("track_id") == tid and (o.get("nearest") or {}).get("d_low_m") is not None]
    if not (_finite(threshold) and d_low):
        return "clearing"
    if min(d_low) < threshold:
        return "reading"
    return "hysteresis" if min(d_low) <= threshold + hysteresis_m else "clearing"


def _intervals(flags: list[bool]) -> list[tuple[int, int]]:
    """[start, end) frame index runs where flags hold."""
    out, start = [], None
    for i, f in enumerate(flags):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(flags)))
    return out


def evaluate(frames: list[tuple[int, float]], truth: dict[int, dict], results: dict[int, dict],
             events: list[dict], elements: SiteElements,
             thresholds: Callable[[str], LevelThresholds], alarmable: Callable[[str], bool],
             camera_centre=None, hysteresis_m: float = 0.0) -> dict[str, Any]:
    """Score one replay. ``frames``: (seq, capture time) of the frames scored, in order;
    ``truth`` / ``results``: rows by seq; ``thresholds(class)``: the levels in force for a class;
    ``alarmable(class)``: whether its distance can alarm (others are scored for detection only);
    ``hysteresis_m``: the alarm policy's, for the over-alarm causes."""
    times = [t for _, t in frames]
    dts = frame_durations(times)
    unit = unit_levels(events, times)
    th_cache: dict[str, LevelThresholds] = {}

    def th(cls: str) -> LevelThresholds:
        if cls not in th_cache:
            th_cache[cls] = thresholds(cls)
        return th_cache[cls]

    true_level, near_margin = [], []            # per frame
    series: dict[Any, list[tuple[int, float, str]]] = {}   # actor -> [(frame index, d_true, class)]
    conf = {a: {b: 0 for b in LEVELS} for a in LEVELS}
    dist_rows: list[dict] = []
    keep_rows: list[dict] = []
    tp = fp = fn = 0
    tp_alarm = fn_alarm = 0
    for i, (seq, _) in enumerate(frames):
        objs = (truth.get(seq) or {}).get("objects", [])
        row = results.get(seq) or {}
        r_objs = [o for o in row.get("objects", []) if o.get("box2d")]
        level, within_margin = 0, False
        for o in objs:
            if not alarmable(o.get("class")):
                continue
            d = true_distance(o, elements.alarm_ids)
            t = th(o["class"])
            level = max(level, t.level(d))
            within_margin |= d <= t.alarm_m + OVER_ALARM_MARGIN_M
            series.setdefault(o.get("id"), []).append((i, d, o["class"]))
        true_level.append(level)
        near_margin.append(within_margin)
        conf[LEVELS[level]][LEVELS[unit[i]]] += 1

        visible = [o for o in objs if o.get("visible") and o.get("box2d")]
        pairs = match(visible, r_objs)
        tp += len(pairs)
        fn += len(visible) - len(pairs)
        fp += len(r_objs) - len(pairs)
        paired = {t["id"] for t, _ in pairs}
        for o in visible:
            if alarmable(o.get("class")):
                tp_alarm += o["id"] in paired
                fn_alarm += o["id"] not in paired
        assoc = associate(visible, r_objs)
        for o in visible:
            if not alarmable(o.get("class")):
                continue
            d_true = true_distance(o, elements.alarm_ids)
            if not math.isfinite(d_true):
                continue
            rep = reported(assoc.get(o["id"], []), elements.alarm_ids)
            rng = None
            if camera_centre is not None and (o.get("box3d") or {}).get("center") is not None:
                rng = float(np.linalg.norm(np.asarray(o["box3d"]["center"], float) - np.asarray(camera_centre, float)))
            box = o.get("box2d")
            dist_rows.append({"d_true": d_true, "rep": rep, "alarm_m": th(o["class"]).alarm_m, "range": rng,
                              "box_px": float(box[3] - box[1]) if box else None})
            if elements.keepouts:
                k_true = true_distance(o, elements.keepouts)
                if math.isfinite(k_true):
                    keep_rows.append({"d_true": k_true, "rep": reported(assoc.get(o["id"], []), elements.keepouts),
                                      "unit": unit[i], "dt": dts[i]})

    alarms = _alarm_scores(times, dts, unit, true_level, near_margin, series, th, conf)
    alarms["over_alarm_by_cause_s"] = over_alarm_causes(
        frames, dts, [u == 3 and not nm for u, nm in zip(unit, near_margin)], results, events, hysteresis_m)
    return {"frames": len(frames), "seconds": float(sum(dts)), "alarms": alarms,
            "distance": distance_scores(dist_rows), "_distance_rows": dist_rows,
            "detection": {"iou": DETECTION_IOU,
                          "recall": tp / (tp + fn) if tp + fn else None,
                          "precision": tp / (tp + fp) if tp + fp else None,
                          "alarmable_recall": tp_alarm / (tp_alarm + fn_alarm) if tp_alarm + fn_alarm else None,
                          "true_positives": tp, "false_positives": fp, "false_negatives": fn},
            "keepouts": _keepout_scores(keep_rows, elements.keepouts)}


def _alarm_scores(times, dts, unit, true_level, near_margin, series, th, conf) -> dict[str, Any]:
    n = len(times)
    breaches, alarmed, delays, missed_list = 0, 0, [], []
    for actor, rows in series.items():
        cls = rows[0][2]
        under = [False] * n
        for i, d, _ in rows:
            under[i] = d < th(cls).alarm_m
        for s, e in _intervals(under):
            if sum(dts[s:e]) < BREACH_MIN_S - 1e-9:
                continue
            breaches += 1
            t0 = times[s]
            on = [times[i] - t0 for i in range(s, e) if unit[i] == 3]
            if on and on[0] <= ALARM_WITHIN_S + 1e-9:
                alarmed += 1
            delays.append(on[0] if on else None)
            if not on or on[0] > ALARM_WITHIN_S + 1e-9:
                missed_list.append({"actor": actor, "class": cls, "start_s": round(t0 - times[0], 2),
                                    "duration_s": round(sum(dts[s:e]), 2),
                                    "alarm_after_s": None if not on else round(on[0], 2)})
    missed_s = sum(dt for dt, tl, ul in zip(dts, true_level, unit) if tl == 3 and ul != 3)
    over_s = sum(dt for dt, nm, ul in zip(dts, near_margin, unit) if ul == 3 and not nm)
    alarm_iv = _intervals([u == 3 for u in unit])
    false_entries = sum(1 for s, e in alarm_iv if not any(near_margin[s:e]))
    seconds = float(sum(dts))
    hours = seconds / 3600.0 if seconds > 0 else None
    got = [d for d in delays if d is not None]
    return {
        "breaches": breaches, "alarmed_within_1s": alarmed,
        "missed_breach_s": round(float(missed_s), 3), "over_alarm_s": round(float(over_s), 3),
        "alarm_entries": len(alarm_iv), "false_alarm_entries": false_entries,
        "false_alarms_per_hour": (false_entries / hours) if hours else None,
        "alarm_s": round(float(sum(dt for dt, u in zip(dts, unit) if u == 3)), 3),
        "true_alarm_s": round(float(sum(dt for dt, tl in zip(dts, true_level) if tl == 3)), 3),
        "median_time_to_alarm_s": float(np.median(got)) if got else None,
        "max_time_to_alarm_s": float(max(got)) if got else None,
        "missed_breaches": missed_list, "confusion": conf, "hours": hours,
    }


def _distance_block(rows: list[dict]) -> dict[str, Any]:
    ranged = [r for r in rows if r["rep"] is not None]
    err = [r["rep"]["d"] - r["d_true"] for r in ranged]
    nominal = [abs(r["rep"]["nominal"] - r["d_true"]) for r in ranged if math.isfinite(r["rep"]["nominal"])]
    return {"n": len(rows), "ranged": len(ranged),
            "coverage": (len(ranged) / len(rows)) if rows else None,
            "abs_error_m": stats(abs(e) for e in err),
            "nominal_abs_error_m": stats(nominal),
            "signed_error_m": stats(err),
            "unsafe_share": (float(np.mean([e > UNSAFE_M for e in err])) if err else None),
            "under_d_low_share": (float(np.mean([r["d_true"] < r["rep"]["d_low"] for r in ranged]))
                                  if ranged else None)}


def distance_scores(rows: list[dict]) -> dict[str, Any]:
    out = _distance_block(rows)
    ranged = [r for r in rows if r["rep"] is not None]
    out["unsafe_n"] = len(ranged)
    near = [r for r in rows if r["d_true"] < NEAR_FACTOR * r["alarm_m"]]
    out["near_threshold"] = _distance_block(near)
    far = [r for r in ranged if r["d_true"] >= REL_ERROR_MIN_M]
    out["rel_error_5m_plus"] = stats(abs(r["rep"]["d"] - r["d_true"]) / r["d_true"] for r in far)
    out["nominal_rel_error_5m_plus"] = stats(abs(r["rep"]["nominal"] - r["d_true"]) / r["d_true"]
                                             for r in far if math.isfinite(r["rep"]["nominal"]))
    cov = [r["rep"]["sigma"] is not None and abs(r["rep"]["d"] - r["d_true"]) <= 2.0 * r["rep"]["sigma"]
           for r in ranged]
    out["sigma2_coverage"] = float(np.mean(cov)) if cov else None
    out["sigma2_n"] = len(cov)
    out["by_range"] = _banded(rows, "range", RANGE_BANDS)
    out["by_box_height_px"] = _banded(rows, "box_px", BOX_HEIGHT_BANDS)
    return out


def _banded(rows: list[dict], key: str, bands) -> dict[str, Any]:
    """n, coverage and abs error of the rows whose ``key`` falls in each band (empty bands left out)."""
    out = {}
    for lo, hi in bands:
        band = [r for r in rows if r.get(key) is not None and lo <= r[key] < hi]
        if band:
            b = _distance_block(band)
            out[f"{lo:g}-{hi:g}" if hi < 1e8 else f"{lo:g}+"] = {
                "n": b["n"], "coverage": b["coverage"], "abs_error_m": b["abs_error_m"]}
    return out


def _keepout_scores(rows: list[dict], names: tuple[str, ...]) -> dict[str, Any]:
    """Keep-outs apart: how often a visible alarmable actor was inside one, the unit's level while
    it was, and the error of the unit's keep-out distance."""
    inside = [r for r in rows if r["d_true"] <= 0.0]
    level_inside = {name: 0 for name in LEVELS}
    for r in inside:
        level_inside[LEVELS[r["unit"]]] += 1
    block = _distance_block(rows)
    return {"elements": list(names), "n": len(rows), "inside_frames": len(inside),
            "inside_s": round(sum(r["dt"] for r in inside), 3), "unit_level_inside": level_inside,
            "coverage": block["coverage"], "abs_error_m": block["abs_error_m"]}

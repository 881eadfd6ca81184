"""The frame-level scorer (firmware_host.commands.scoring): bad units must score badly.

Each test builds a truth timeline whose right answer is known by construction, then feeds the
scorer a unit behaviour (always ALARM, silent, late, blind) and checks the figure that exposes it.
"""
from __future__ import annotations

import pytest

from firmware_host.commands import scoring

DT = 0.1
TH = scoring.LevelThresholds(alarm_m=4.0, warning_m=6.0, notice_m=10.0)
ELEMENTS = scoring.SiteElements(conductors=("A", "B"), towers=("T1",), keepouts=("yard",))
BOX = [100.0, 100.0, 160.0, 180.0]


def truth_rows(distances: list[float], keepout: list[float] | None = None, cls: str = "mobile_crane",
               visible: bool = True) -> dict[int, dict]:
    rows = {}
    for i, d in enumerate(distances):
        dist = {"A": d, "B": d + 5.0, "T1": d + 30.0, "yard": (keepout[i] if keepout else 50.0)}
        rows[i + 1] = {"seq": i + 1, "objects": [{"id": 7, "class": cls, "visible": visible,
                                                   "box2d": BOX if visible else None, "distances": dist,
                                                   "box3d": {"center": [0.0, 60.0, 2.0]}}]}
    return rows


def frames(n: int) -> list[tuple[int, float]]:
    return [(i + 1, 1000.0 + i * DT) for i in range(n)]


def unit_event(t: float, level: str, seq: int = 1) -> dict:
    return {"scope": "unit", "time": t, "level": level, "seq": seq}


def result_rows(distances: list[float | None], sigma: float = 0.5, box=BOX) -> dict[int, dict]:
    rows = {}
    for i, d in enumerate(distances):
        objs = []
        if d is not None:
            objs.append({"box2d": box, "class": "mobile_crane", "truth_id": None, "distances": {
                "A": {"element": "A", "kind": "conductor", "distance_m": d, "nominal_m": d + 0.2,
                      "sigma_m": sigma, "d_low_m": d - 2 * sigma},
                "T1": {"element": "T1", "kind": "tower", "distance_m": d + 30, "nominal_m": d + 30,
                       "sigma_m": sigma, "d_low_m": d + 30 - 2 * sigma}}})
        rows[i + 1] = {"seq": i + 1, "objects": objs}
    return rows


def score(dist, events, results=None, keepout=None, cls="mobile_crane", alarmable=lambda c: c != "bird"):
    n = len(dist)
    return scoring.evaluate(frames(n), truth_rows(dist, keepout, cls), results or {}, events, ELEMENTS,
                            lambda c: TH, alarmable)


# 10 s safe (20 m), 2 s breach (3 m), 8 s safe again
BREACH = [20.0] * 100 + [3.0] * 20 + [20.0] * 80


def test_an_always_on_alarm_over_a_safe_recording_is_all_over_alarm_and_a_false_entry():
    s = score([20.0] * 150, [unit_event(1000.0, "ALARM")])["alarms"]
    assert s["over_alarm_s"] == pytest.approx(15.0)
    assert s["false_alarm_entries"] == 1
    assert s["breaches"] == 0
    assert s["false_alarms_per_hour"] == pytest.approx(3600.0 / 15.0)
    assert s["confusion"]["NONE"]["ALARM"] == 150


def test_an_always_on_alarm_over_a_breach_scores_the_safe_time_as_over_alarm():
    s = score(BREACH, [unit_event(1000.0, "ALARM")])["alarms"]
    # alarmed (it was in ALARM at the breach), but every second the crane was > clearance + 2 m
    # counts against it: 10 s before and 8 s after
    assert s["breaches"] == 1 and s["alarmed_within_1s"] == 1
    assert s["over_alarm_s"] == pytest.approx(18.0)
    assert s["missed_breach_s"] == 0.0


def test_a_silent_unit_over_a_breach_misses_it():
    s = score(BREACH, [])["alarms"]
    assert s["breaches"] == 1
    assert s["alarmed_within_1s"] == 0
    assert s["missed_breach_s"] == pytest.approx(2.0)
    assert s["confusion"]["ALARM"]["NONE"] == 20
    assert s["missed_breaches"][0]["alarm_after_s"] is None


def test_a_late_alarm_is_not_within_1s_and_its_lag_is_missed_time():
    ev = [unit_event(1000.0 + 115 * DT, "ALARM"), unit_event(1000.0 + 125 * DT, "NONE", 2)]
    s = score(BREACH, ev)["alarms"]
    assert s["alarmed_within_1s"] == 0
    assert s["missed_breach_s"] == pytest.approx(1.5)
    assert s["missed_breaches"][0]["alarm_after_s"] == pytest.approx(1.5)
    # the ALARM held 0.5 s after the breach ended, while the crane was 20 m away
    assert s["over_alarm_s"] == pytest.approx(0.5)
    assert s["false_alarm_entries"] == 0


def test_a_timely_alarm_that_clears_after_the_breach_scores_clean():
    ev = [unit_event(1000.0 + 100 * DT, "ALARM"), unit_event(1000.0 + 120 * DT, "NOTICE", 2)]
    s = score(BREACH, ev)["alarms"]
    assert (s["breaches"], s["alarmed_within_1s"], s["false_alarm_entries"]) == (1, 1, 0)
    assert s["missed_breach_s"] == 0.0 and s["over_alarm_s"] == 0.0
    assert s["median_time_to_alarm_s"] == pytest.approx(0.0)


def test_a_short_dip_under_the_clearance_is_not_a_breach_but_is_still_missed_time():
    s = score([20.0] * 50 + [3.0] * 5 + [20.0] * 50, [])["alarms"]
    assert s["breaches"] == 0
    assert s["missed_breach_s"] == pytest.approx(0.5)


def test_a_unit_that_never_ranges_scores_zero_coverage_not_no_error():
    d = score(BREACH, [], results=result_rows([None] * len(BREACH)))["distance"]
    assert d["n"] == len(BREACH)
    assert d["coverage"] == 0.0
    assert d["abs_error_m"]["n"] == 0
    assert d["near_threshold"]["n"] == 20 and d["near_threshold"]["coverage"] == 0.0


def test_distance_errors_sigma_coverage_and_unsafe_share():
    n = len(BREACH)
    # the unit reads 1.5 m too far on the breach frames (unsafe), exact elsewhere, and misses
    # every 10th frame
    reads = [None if i % 10 == 0 else (BREACH[i] + (1.5 if BREACH[i] < 5 else 0.0)) for i in range(n)]
    d = score(BREACH, [], results=result_rows(reads, sigma=0.5))["distance"]
    assert d["coverage"] == pytest.approx(0.9)
    near = d["near_threshold"]
    assert near["n"] == 20 and near["ranged"] == 18
    assert near["abs_error_m"]["median"] == pytest.approx(1.5)
    assert d["unsafe_share"] == pytest.approx(18 / 180)
    assert d["sigma2_coverage"] == pytest.approx(162 / 180)      # |1.5| > 2 x 0.5 on 18 frames
    # d_low = d − 2σ lies 0.5 m over the truth on those 18 frames: the alarm's own bound read far
    assert d["under_d_low_share"] == pytest.approx(18 / 180)
    assert near["under_d_low_share"] == pytest.approx(1.0)
    assert d["nominal_abs_error_m"]["median"] == pytest.approx(0.2)
    assert d["rel_error_5m_plus"]["n"] == 162 and d["rel_error_5m_plus"]["median"] == pytest.approx(0.0)


def test_the_operator_distance_is_the_nearest_reading_not_the_acting_elements():
    """An object read right against wire A (20 m, as the truth) whose tower distance has the
    smallest d_low (σ 8 m along a ray pointing at the tower) is scored by its 20 m, not by the
    tower's 35 m against wire A's truth: that would call a correct reading 15 m unsafe."""
    n = 50
    rows = {}
    for i in range(n):
        rows[i + 1] = {"seq": i + 1, "objects": [{"box2d": BOX, "class": "mobile_crane", "truth_id": None, "distances": {
            "A": {"element": "A", "kind": "conductor", "distance_m": 20.0, "nominal_m": 20.0,
                  "sigma_m": 0.5, "d_low_m": 19.0},
            "T1": {"element": "T1", "kind": "tower", "distance_m": 35.0, "nominal_m": 35.0,
                   "sigma_m": 8.0, "d_low_m": 19.0 - 2.0 * (i % 2)}}}]}
    d = score([20.0] * n, [], results=rows)["distance"]
    assert d["abs_error_m"]["median"] == pytest.approx(0.0)
    assert d["unsafe_share"] == 0.0
    assert d["sigma2_coverage"] == 1.0                 # wire A's σ, the element read
    rep = scoring.reported(rows[2]["objects"], ELEMENTS.alarm_ids)
    assert rep["element"] == "A" and rep["d_low"] == pytest.approx(17.0)   # the unit acts on T1's d_low
    # of two boxes on one actor, the one the unit acts on (smaller d_low) is scored
    near = {"box2d": BOX, "distances": {"A": {"distance_m": 12.0, "d_low_m": 11.0, "sigma_m": 0.5}}}
    far = {"box2d": BOX, "distances": {"A": {"distance_m": 9.0, "d_low_m": 12.0, "sigma_m": 1.5}}}
    assert scoring.reported([far, near], ("A",))["d"] == 12.0


def test_coverage_by_box_height_shows_which_sizes_the_unit_misses():
    small = [100.0, 100.0, 106.0, 108.0]        # 8 px tall
    truth = truth_rows(BREACH)
    for i in range(0, len(BREACH), 2):          # every other frame the actor is a far, small box
        truth[i + 1]["objects"][0]["box2d"] = small
    # the unit ranges only the big box (its result box overlaps only that one)
    reads = [None if i % 2 == 0 else d for i, d in enumerate(BREACH)]
    d = scoring.evaluate(frames(len(BREACH)), truth, result_rows(reads), [], ELEMENTS,
                         lambda c: TH, lambda c: True)["distance"]
    bands = d["by_box_height_px"]
    assert set(bands) == {"0-12", "40+"}
    assert bands["0-12"]["n"] == 100 and bands["0-12"]["coverage"] == 0.0
    assert bands["40+"]["n"] == 100 and bands["40+"]["coverage"] == 1.0
    assert d["coverage"] == pytest.approx(0.5)


def test_a_box_that_does_not_overlap_the_hazard_does_not_range_it():
    elsewhere = [400.0, 10.0, 450.0, 40.0]
    d = score(BREACH, [], results=result_rows(BREACH, box=elsewhere))["distance"]
    assert d["coverage"] == 0.0


def test_a_keepout_approach_is_neither_a_breach_nor_an_excuse():
    dist = [20.0] * 100                       # always far from every wire and tower
    keep = [30.0] * 40 + [0.0] * 30 + [30.0] * 30   # 3 s inside the keep-out
    ev = [unit_event(1000.0 + 40 * DT, "ALARM"), unit_event(1000.0 + 70 * DT, "NONE", 2)]
    s = score(dist, ev, keepout=keep)
    assert s["alarms"]["breaches"] == 0
    assert s["alarms"]["false_alarm_entries"] == 1       # not excused by the keep-out
    assert s["alarms"]["over_alarm_s"] == pytest.approx(3.0)
    k = s["keepouts"]
    assert k["inside_frames"] == 30 and k["unit_level_inside"]["ALARM"] == 30


def test_non_alarmable_actors_neither_breach_nor_count_for_distance():
    s = score(BREACH, [unit_event(1000.0, "ALARM")], cls="bird")
    assert s["alarms"]["breaches"] == 0
    assert s["alarms"]["over_alarm_s"] == pytest.approx(20.0)
    assert s["distance"]["n"] == 0


def test_a_hidden_actor_still_counts_for_the_alarm_truth():
    s = scoring.evaluate(frames(len(BREACH)), truth_rows(BREACH, visible=False), {}, [], ELEMENTS,
                         lambda c: TH, lambda c: True)
    assert s["alarms"]["breaches"] == 1 and s["alarms"]["missed_breach_s"] == pytest.approx(2.0)
    assert s["distance"]["n"] == 0


def test_true_levels_follow_the_thresholds():
    assert [TH.level(d) for d in (3.9, 4.0, 5.9, 9.9, 10.0, float("inf"))] == [3, 2, 2, 1, 0, 0]


def test_over_alarm_seconds_are_put_down_to_what_held_the_alarm():
    """A crane 20 m from every wire for 10 s, track 3 in ALARM throughout: 2 s of readings
    whose d_low is under its ALARM threshold (the eyes), 1 s over it by less than the policy's
    hysteresis, 2 s beyond that (waiting out the clearing run), 1 s detected but not ranged,
    4 s not detected (the lost hold). Track 9, also
    in ALARM for the last 4 s and read near then, makes those readings. With no track in ALARM
    the unit's own event is all there is: unattributed."""
    n = 100
    results = {}
    for i in range(n):
        seq = i + 1
        tracks, objs = [], []
        if i < 60:
            measured = True
            unmeasured = "no depth cue" if 50 <= i < 60 else ""
            tracks.append({"id": 3, "measured": measured, "unmeasured": unmeasured})
            if not unmeasured:
                d_low = 1.0 if i < 20 else 4.3 if i < 30 else 8.0
                objs.append({"box2d": BOX, "track_id": 3, "nearest": {"element": "A", "d_low_m": d_low}})
        if i >= 60:
            tracks.append({"id": 3, "measured": False, "unmeasured": ""})
        results[seq] = {"seq": seq, "tracks": tracks, "objects": objs}
    events = [unit_event(1000.0, "ALARM"),
              {"scope": "track", "track_id": 3, "time": 1000.0, "level": "ALARM", "threshold_m": 4.0, "seq": 2}]
    causes = scoring.evaluate(frames(n), truth_rows([20.0] * n), results, events, ELEMENTS, lambda c: TH,
                              lambda c: True, hysteresis_m=0.5)["alarms"]["over_alarm_by_cause_s"]
    assert causes == pytest.approx({"reading": 2.0, "hysteresis": 1.0, "clearing": 2.0, "unmeasured": 1.0,
                                    "unseen": 4.0, "unattributed": 0.0})
    for i in range(60, n):
        results[i + 1]["tracks"].append({"id": 9, "measured": True, "unmeasured": ""})
        results[i + 1]["objects"].append({"box2d": BOX, "track_id": 9, "nearest": {"element": "A", "d_low_m": 2.0}})
    events.append({"scope": "track", "track_id": 9, "time": 1000.0 + 60 * DT - 1e-3, "level": "ALARM",
                   "threshold_m": 4.0, "seq": 3})
    both = score([20.0] * n, events, results)["alarms"]
    assert both["over_alarm_by_cause_s"]["reading"] == pytest.approx(6.0)
    assert both["over_alarm_by_cause_s"]["unseen"] == pytest.approx(0.0)
    assert sum(both["over_alarm_by_cause_s"].values()) == pytest.approx(both["over_alarm_s"])
    alone = score([20.0] * n, [unit_event(1000.0, "ALARM")], results)["alarms"]["over_alarm_by_cause_s"]
    assert alone["unattributed"] == pytest.approx(10.0)

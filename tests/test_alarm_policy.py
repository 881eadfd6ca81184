"""Alarm policy on synthetic distance series, frame by frame at 15 fps; events and sequences.

Thresholds are the 110 kV auto rule (OSHA 4.57 m): ALARM < 4.57, WARNING < 6.57, NOTICE < 9.57 m on
d_low = d − 2σ; raise 0.5 s, clear 3 s above threshold + 0.5 m.
"""
from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from conftest import CONFIG_DIR
from pipeline.alarm_policy import AlarmPolicy
from pipeline.tracking import TrackMeasurement
from pipeline.clearance import load_clearance_table, thresholds_for
from pipeline.events import AlarmEvent, EventSequence, Level
from pipeline.schema import ConfigError
from pipeline.unit_config import AlarmSection, ClassThresholds

TABLE = load_clearance_table(tomllib.loads((CONFIG_DIR / "clearances.toml").read_text()))
DT = 1 / 15
T0 = 1_750_000_000.0


def make_policy(alarm: AlarmSection = AlarmSection(), sequence: EventSequence | None = None,
                **kw) -> AlarmPolicy:
    return AlarmPolicy(lambda a, c: thresholds_for(a, TABLE, 110, c), alarm,
                       sequence or EventSequence(1), "demo-110", "cam01", **kw)


class Feed:
    """Drives a policy frame by frame; ``frames`` maps track id -> distance (None: not seen)."""

    def __init__(self, policy: AlarmPolicy, t0: float = T0):
        self.policy, self.t, self.events = policy, t0, []

    def frame(self, tracks: dict[int, float | None], sigma: float = 0.0, cls: str = "mobile_crane",
              stationary: bool = False) -> list[AlarmEvent]:
        ms = [TrackMeasurement(tid, cls, d, sigma, "phase-A", stationary)
              for tid, d in tracks.items() if d is not None]
        out = self.policy.update(self.t, ms)
        self.events += out
        self.t += DT
        return out

    def hold(self, seconds: float, tracks: dict[int, float | None], **kw) -> list[AlarmEvent]:
        out: list[AlarmEvent] = []
        for _ in range(round(seconds / DT)):
            out += self.frame(tracks, **kw)
        return out


def track_events(events):
    return [e for e in events if e.scope == "track"]


def unit_events(events):
    return [e for e in events if e.scope == "unit"]


# -- raising ------------------------------------------------------------------------------------
def test_raise_after_raise_s_and_not_before() -> None:
    feed = Feed(make_policy())
    assert feed.hold(1.0, {1: 20.0}) == []
    t_under = feed.t
    early = feed.hold(0.45, {1: 4.0})
    assert early == [] and feed.policy.unit_level == Level.NONE
    feed.hold(0.2, {1: 4.0})
    (ev,) = track_events(feed.events)
    assert (ev.previous_level, ev.level, ev.reason) == (Level.NONE, Level.ALARM, "raise")
    assert 0.5 <= ev.time - t_under < 0.5 + DT + 1e-6
    assert ev.threshold_m == 4.57 and ev.rule_id == "osha-1926.1408-A-200" and ev.verified
    (unit,) = unit_events(feed.events)
    assert (unit.level, unit.track_id, unit.reason) == (Level.ALARM, 1, "raise")


def test_dip_shorter_than_raise_s_raises_nothing() -> None:
    feed = Feed(make_policy())
    for _ in range(20):
        feed.hold(0.4, {1: 3.0})
        feed.hold(0.2, {1: 20.0})
    assert feed.events == []


def test_alarm_uses_d_low_so_uncertainty_errs_toward_safety() -> None:
    sure, unsure = Feed(make_policy()), Feed(make_policy())
    sure.hold(1.0, {1: 5.0}, sigma=0.0)
    unsure.hold(1.0, {1: 5.0}, sigma=0.5)                    # d_low = 4.0 < 4.57
    assert sure.policy.unit_level == Level.WARNING
    assert unsure.policy.unit_level == Level.ALARM
    assert unsure.events[0].d_low_m == pytest.approx(4.0) and unsure.events[0].sigma_m == 0.5


def test_graded_approach_escalates_then_lowers_and_clears() -> None:
    feed = Feed(make_policy())
    for d in np.linspace(20, 3, 300):                        # 20 s approach
        feed.frame({1: float(d)})
    feed.hold(2.0, {1: 3.0})
    for d in np.linspace(3, 8, 150):                         # back out to the WARNING band ...
        feed.frame({1: float(d)})
    feed.hold(10.0, {1: 8.0})                                 # ... NOTICE zone (8 < 9.57)
    feed.hold(10.0, {1: 30.0})
    steps = [(e.previous_level, e.level, e.reason, e.threshold_m) for e in track_events(feed.events)]
    assert steps == [(Level.NONE, Level.NOTICE, "raise", 9.57),
                     (Level.NOTICE, Level.WARNING, "escalate", pytest.approx(6.57)),
                     (Level.WARNING, Level.ALARM, "escalate", 4.57),
                     (Level.ALARM, Level.WARNING, "lower", 4.57),
                     (Level.WARNING, Level.NOTICE, "lower", pytest.approx(6.57)),
                     (Level.NOTICE, Level.NONE, "clear", pytest.approx(9.57))]


def test_class_thresholds_apply_per_track() -> None:
    alarm = AlarmSection(by_class={"person": ClassThresholds(alarm_m=3.0)})
    crane, person = Feed(make_policy(alarm)), Feed(make_policy(alarm))
    crane.hold(1.0, {1: 4.0})
    person.hold(1.0, {1: 4.0}, cls="person")
    assert crane.policy.unit_level == Level.ALARM and person.policy.unit_level == Level.WARNING


# -- no flapping --------------------------------------------------------------------------------
def noisy_visit(policy: AlarmPolicy, seed: int = 4) -> list[AlarmEvent]:
    """Approach, sit 10 min with d_low at the WARNING threshold under ±σ noise, leave."""
    rng = np.random.default_rng(seed)
    sigma = 0.25
    d_sit = 6.57 + 2 * sigma                                  # true d_low exactly on the threshold
    path = np.concatenate([np.linspace(20, d_sit, 300), np.full(15 * 600, d_sit),
                           np.linspace(d_sit, 20, 300), np.full(15 * 30, 20.0)])
    feed = Feed(policy)
    for d in path + rng.normal(0, sigma, path.size):
        feed.frame({1: float(d)}, sigma=sigma)
    return feed.events


def test_no_flapping_under_noise_around_a_threshold() -> None:
    events = noisy_visit(make_policy())
    levels = [e.level for e in track_events(events)]
    # true transitions: up through NOTICE to WARNING, then down (via NOTICE at most) to NONE
    assert len(levels) <= 4
    assert max(levels) == Level.WARNING and levels[-1] == Level.NONE
    peak = levels.index(Level.WARNING)
    assert levels[:peak + 1] == sorted(levels[:peak + 1])
    assert levels[peak:] == sorted(levels[peak:], reverse=True)
    assert len(unit_events(events)) == len(levels)


def test_without_hysteresis_and_timers_the_same_series_flaps() -> None:
    events = noisy_visit(make_policy(AlarmSection(raise_s=0, clear_s=0, hysteresis_m=0)))
    assert len(track_events(events)) > 100


# -- clearing -----------------------------------------------------------------------------------
def test_clear_only_after_clear_s_above_threshold_plus_hysteresis() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    assert feed.policy.unit_level == Level.ALARM
    assert feed.hold(20.0, {1: 4.9}) == []                   # above 4.57 but inside the 0.5 m band
    feed.hold(2.5, {1: 5.2})
    assert feed.hold(0.0 + DT, {1: 4.9}) == []                # one sample back in the band: restart
    t_above = feed.t
    assert feed.hold(2.9, {1: 5.2}) == []
    out = feed.hold(0.2, {1: 5.2})
    (ev,) = track_events(out)
    assert (ev.previous_level, ev.level, ev.reason) == (Level.ALARM, Level.WARNING, "lower")
    assert 3.0 <= ev.time - t_above < 3.0 + DT + 1e-6


def test_far_exit_drops_straight_to_none() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    feed.hold(4.0, {1: 40.0})
    ev = track_events(feed.events)[-1]
    assert (ev.previous_level, ev.level, ev.reason) == (Level.ALARM, Level.NONE, "clear")


# -- unit level ---------------------------------------------------------------------------------
def test_unit_level_is_the_max_over_tracks() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 6.0, 2: 4.0})
    assert feed.policy.track_levels() == {1: Level.WARNING, 2: Level.ALARM}
    assert feed.policy.unit_level == Level.ALARM
    feed.hold(4.0, {1: 6.0, 2: 40.0})
    assert feed.policy.unit_level == Level.WARNING
    feed.hold(4.0, {1: 40.0, 2: 40.0})
    steps = [(e.previous_level, e.level, e.reason, e.track_id) for e in unit_events(feed.events)]
    assert steps == [(Level.NONE, Level.ALARM, "raise", 2),
                     (Level.ALARM, Level.WARNING, "lower", 1),
                     (Level.WARNING, Level.NONE, "clear", 1)]
    assert feed.events[-1].seq == max(e.seq for e in feed.events)


def test_a_second_track_in_the_same_level_adds_no_unit_event() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    feed.hold(1.0, {1: 4.0, 2: 4.2})
    assert len(unit_events(feed.events)) == 1 and len(track_events(feed.events)) == 2


# -- parked and hidden hazards ------------------------------------------------------------------
def test_parked_crane_in_warning_is_not_realarmed_over_ten_minutes() -> None:
    rng = np.random.default_rng(7)
    feed = Feed(make_policy())
    for minute in range(10):
        for _ in range(15 * 55):
            feed.frame({1: 6.0 + float(rng.normal(0, 0.1))}, sigma=0.1, stationary=True)
        gap = 30.0 if minute == 5 else 2.0                     # tree, truck, detector misses
        feed.hold(gap, {1: None})
    assert [(e.scope, e.level) for e in feed.events] == [("track", Level.WARNING), ("unit", Level.WARNING)]
    assert feed.policy.track_levels() == {1: Level.WARNING}


def test_a_moving_crane_unseen_for_30_s_is_lost_and_raised_again() -> None:
    feed = Feed(make_policy())
    feed.hold(5.0, {1: 6.0})
    feed.hold(30.0, {1: None})
    feed.hold(5.0, {1: 6.0})
    assert [e.reason for e in track_events(feed.events)] == ["raise", "lost", "raise"]


def test_hidden_crane_keeps_its_alarm_then_is_lost_after_the_timeout() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    assert feed.hold(2.0, {1: None}) == []                   # behind a tree: no early clear
    feed.hold(1.0, {1: 4.0})
    last_seen = feed.t - DT
    assert feed.hold(9.9, {1: None}) == []
    out = feed.hold(0.3, {1: None})
    track, unit = out
    assert (track.reason, track.level, track.previous_level) == ("lost", Level.NONE, Level.ALARM)
    assert (unit.reason, unit.level) == ("lost", Level.NONE)
    assert track.time - last_seen >= 10.0 - 1e-6
    assert feed.policy.track_levels() == {}


def test_lost_never_clears_faster_than_clear_s() -> None:
    feed = Feed(make_policy(AlarmSection(clear_s=8.0, lost_s=1.0)))
    feed.hold(1.0, {1: 4.0})
    assert feed.hold(7.5, {1: None}) == []
    assert [e.reason for e in feed.hold(1.0, {1: None})] == ["lost", "lost"]


def test_missed_frames_restart_clearing_but_not_raising() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    for _ in range(10):                                       # 2 s above, 0.2 s unseen: never 3 s
        feed.hold(2.0, {1: 6.0})
        feed.hold(0.2, {1: None})
    assert feed.policy.unit_level == Level.ALARM
    rise = Feed(make_policy())
    rise.hold(0.3, {1: 4.0})
    rise.hold(0.1, {1: None})
    rise.hold(0.2, {1: 4.0})
    assert rise.policy.unit_level == Level.ALARM


def test_time_gap_neither_clears_nor_loses() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    feed.hold(2.9, {1: 6.0})
    feed.t += 3600.0                                          # camera outage / clock step
    assert feed.frame({1: 6.0}) == []
    assert feed.policy.unit_level == Level.ALARM
    feed.t += 3600.0
    assert feed.frame({}) == [] and feed.policy.track_levels() == {1: Level.ALARM}


def test_non_finite_distance_never_clears_and_is_itself_a_warning() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    feed.hold(5.0, {1: math.nan})
    assert feed.policy.unit_level == Level.ALARM              # NaN never clears an ALARM
    assert feed.policy.tracks_with("hazard_unmeasured") == [1]
    fresh = Feed(make_policy())
    fresh.hold(0.4, {1: math.nan})
    assert fresh.policy.unit_level == Level.NONE              # raise_s applies to it too
    fresh.hold(0.2, {1: math.nan})
    (ev,) = unit_events(fresh.events)
    assert ev.level == Level.WARNING and ev.distance_m is None and "hazard_unmeasured" in ev.causes


def test_unmeasured_tracks_are_listed_while_in_view_only() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: math.nan, 2: 30.0})
    assert feed.policy.tracks_with("hazard_unmeasured") == [1]
    feed.hold(0.2, {2: 30.0})                                  # track 1 out of view
    assert feed.policy.tracks_with("hazard_unmeasured") == []
    assert feed.policy.unit_level == Level.WARNING             # its WARNING is held meanwhile


@pytest.mark.parametrize("sigma", [math.nan, math.inf, -1.0])
def test_bad_sigma_is_unmeasured_not_zero(sigma) -> None:
    # Issue 13: a non-finite σ used to be taken as 0 (d_low = d), the unsafe direction. Now it is
    # HAZARD_UNMEASURED: WARNING whatever the distance says, even a far one.
    far = Feed(make_policy())
    far.hold(1.0, {1: 40.0}, sigma=sigma)
    assert far.policy.unit_level == Level.WARNING
    (ev,) = unit_events(far.events)
    assert ev.causes == ("hazard_unmeasured",) and ev.sigma_m is None and ev.d_low_m is None
    # and a hazard that becomes ranged and far again clears after clear_s, not before
    assert far.hold(2.9, {1: 40.0}) == [] and far.policy.unit_level == Level.WARNING
    far.hold(0.2, {1: 40.0})
    assert far.policy.unit_level == Level.NONE


# -- live configuration -------------------------------------------------------------------------
def test_live_config_change_takes_effect_without_restart() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 6.0})
    assert feed.policy.unit_level == Level.WARNING
    feed.policy.set_alarm_config(AlarmSection(thresholds=ClassThresholds(alarm_m=7.0)))
    feed.hold(0.4, {1: 6.0})
    assert feed.policy.unit_level == Level.WARNING
    feed.hold(0.2, {1: 6.0})
    ev = track_events(feed.events)[-1]
    assert (ev.previous_level, ev.level, ev.reason, ev.threshold_m) == (
        Level.WARNING, Level.ALARM, "escalate", 7.0)
    feed.policy.set_alarm_config(AlarmSection())            # back: clears only after clear_s
    assert feed.hold(2.9, {1: 6.0}) == []
    assert [e.level for e in track_events(feed.hold(0.2, {1: 6.0}))] == [Level.WARNING]
    seqs = [e.seq for e in feed.events]
    assert seqs == sorted(set(seqs))


def test_live_time_change_applies_to_a_pending_raise() -> None:
    feed = Feed(make_policy(AlarmSection(raise_s=5.0)))
    feed.hold(1.0, {1: 4.0})
    assert feed.policy.unit_level == Level.NONE
    feed.policy.set_alarm_config(AlarmSection(raise_s=0.5))
    feed.frame({1: 4.0})
    assert feed.policy.unit_level == Level.ALARM


def test_rejected_live_config_changes_nothing() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    before = feed.policy.alarm
    with pytest.raises(ConfigError, match="no-such-rule"):
        feed.policy.set_alarm_config(AlarmSection(clearance_rule="no-such-rule"))
    assert feed.policy.alarm is before and feed.policy.unit_level == Level.ALARM
    assert feed.hold(5.0, {1: 4.0}) == []


# -- sequence numbers ---------------------------------------------------------------------------
class MarkStore:
    """The daemon's durable high-water mark, in memory."""

    def __init__(self):
        self.mark: int | None = None
        self.fail = False

    def reserve(self, mark: int) -> None:
        if self.fail:
            raise OSError("disk full")
        self.mark = mark


def visits(policy: AlarmPolicy, n: int, t0: float) -> list[AlarmEvent]:
    feed = Feed(policy, t0)
    for _ in range(n):
        feed.hold(1.0, {1: 4.0})
        feed.hold(4.0, {1: 40.0})
    return feed.events


def test_sequence_numbers_never_repeat_across_a_restart() -> None:
    store = MarkStore()
    outbox: list[AlarmEvent] = []
    t = T0
    for boot in range(4):                                     # each boot ends in a crash
        start = EventSequence.resume(store.mark, max((e.seq for e in outbox), default=None))
        seq = EventSequence(start, reserve=store.reserve, block=5)
        outbox += visits(make_policy(sequence=seq), 1 + boot, t)
        t += 100.0
    seqs = [e.seq for e in outbox]
    assert len(seqs) == 4 * (1 + 2 + 3 + 4) and len(set(seqs)) == len(seqs)
    assert seqs == sorted(seqs)


def test_restart_with_a_lost_outbox_still_does_not_reuse() -> None:
    store = MarkStore()
    seq = EventSequence(EventSequence.resume(store.mark, None), reserve=store.reserve, block=3)
    used = [seq.next() for _ in range(7)]
    assert store.mark is not None and store.mark > max(used)
    again = EventSequence(EventSequence.resume(store.mark, None), reserve=store.reserve, block=3)
    assert again.next() > max(used)


def test_a_failed_reserve_hands_out_no_number() -> None:
    store = MarkStore()
    seq = EventSequence(1, reserve=store.reserve, block=2)
    assert [seq.next(), seq.next()] == [1, 2]
    store.fail = True
    with pytest.raises(OSError):
        seq.next()
    store.fail = False
    assert EventSequence(EventSequence.resume(store.mark, 2)).next() == 3
    assert seq.next() == 3                                    # nothing was skipped or reused


def test_resume_takes_the_higher_of_mark_and_outbox() -> None:
    assert EventSequence.resume(None, None) == 1
    assert EventSequence.resume(50, 10) == 50
    assert EventSequence.resume(50, 80) == 81


# -- event format -------------------------------------------------------------------------------
def test_event_json_round_trip_and_no_nan() -> None:
    feed = Feed(make_policy())
    feed.hold(1.0, {1: 4.0})
    ev = feed.events[0]
    text = json.dumps(ev.to_dict(), allow_nan=False)
    data = json.loads(text)
    assert data["schema"] == "towerwatch.alarm/1" and data["level"] == "ALARM"
    assert AlarmEvent.from_dict(data) == ev
    odd = AlarmEvent(seq=9, time=T0, site_id="s", unit_id="u", scope="unit", track_id=None,
                     hazard_class=None, level=Level.NONE, previous_level=Level.WARNING,
                     distance_m=math.nan, sigma_m=math.inf, d_low_m=None, element=None,
                     threshold_m=6.57, rule_id=None, reason="clear")
    json.dumps(odd.to_dict(), allow_nan=False)
    assert odd.to_dict()["distance_m"] is None and odd.to_dict()["sigma_m"] is None


@pytest.mark.parametrize("key, value, message", [
    ("schema", "towerwatch.alarm/0", "schema"),
    ("level", "PANIC", "level"),
    ("seq", 0, "seq"),
    ("distance_m", "far", "distance_m"),
    ("scope", "site", "scope"),
])
def test_event_from_dict_names_the_bad_key(key, value, message) -> None:
    data = Feed(make_policy()).hold(1.0, {1: 4.0})[0].to_dict()
    data[key] = value
    with pytest.raises(ValueError, match=message):
        AlarmEvent.from_dict(data)


def test_unverified_rule_is_visible_on_events() -> None:
    feed = Feed(make_policy(AlarmSection(clearance_rule="gb26859-2011-110")))
    feed.hold(1.0, {1: 4.0})
    ev = feed.events[0]
    assert ev.verified is False and ev.rule_status == "unverified" and ev.threshold_m == 5.0


# -- unit conditions: camera moved, model failed (issue 13) ---------------------------------------
def test_camera_moved_is_a_unit_warning_that_clears_after_clear_s():
    p = make_policy()
    ev = []
    t = T0
    for _ in range(15):                                   # 1 s with the condition in force
        ev += p.update(t, [], ["camera_moved"])
        t += DT
    raised = unit_events(ev)
    assert [e.level for e in raised] == [Level.WARNING]
    assert raised[0].track_id is None and raised[0].causes == ("camera_moved",)
    assert raised[0].threshold_m is None and raised[0].distance_m is None
    assert raised[0].time - T0 == pytest.approx(AlarmSection().raise_s, abs=DT)
    assert p.conditions() == {"camera_moved": Level.WARNING}
    ev = []
    for _ in range(int(AlarmSection().clear_s / DT) - 2):  # not yet clear_s without it
        ev += p.update(t, [])
        t += DT
    assert ev == [] and p.unit_level == Level.WARNING
    for _ in range(5):
        ev += p.update(t, [])
        t += DT
    assert [(e.level, e.reason) for e in unit_events(ev)] == [(Level.NONE, "clear")]
    assert p.conditions() == {}


def test_a_condition_never_lowers_a_hazard_and_the_hazard_drives_the_unit_event():
    p = make_policy()
    f = Feed(p)
    f.hold(1.0, {1: 2.0})                                 # ALARM on a crane at 2 m
    assert p.unit_level == Level.ALARM
    ev = []
    for _ in range(30):
        ev += p.update(f.t, [TrackMeasurement(1, "mobile_crane", 2.0, 0.0, "phase-A")], ["camera_moved"])
        f.t += DT
    assert unit_events(ev) == [] and p.unit_level == Level.ALARM


def test_blind_frames_hold_every_track_and_raise_model_failed():
    a = AlarmSection()
    p = make_policy(a)
    f = Feed(p)
    f.hold(1.0, {1: 2.0})
    assert p.unit_level == Level.ALARM
    ev = []
    for _ in range(int((p.lost_timeout(False) + 5) / DT)):   # blind past the lost timeout
        ev += p.update(f.t, [], ["model_failed"], blind=True)
        f.t += DT
    assert ev == [] and p.unit_level == Level.ALARM and p.track_levels() == {1: Level.ALARM}
    assert p.conditions() == {"model_failed": Level.WARNING}
    # without the blind flag the same frames would have lost the crane
    q = make_policy(a)
    g = Feed(q)
    g.hold(1.0, {1: 2.0})
    g.hold(p.lost_timeout(False) + 5, {})
    assert q.unit_level == Level.NONE


def test_a_blind_unit_with_no_hazard_goes_to_warning_and_an_unknown_condition_is_refused():
    p = make_policy()
    ev = []
    t = T0
    for _ in range(15):
        ev += p.update(t, [], ["model_failed"], blind=True)
        t += DT
    assert [(e.level, e.causes) for e in unit_events(ev)] == [(Level.WARNING, ("model_failed",))]
    with pytest.raises(ValueError, match="unknown unit condition"):
        p.update(t, [], ["camera_tilted"])


def test_an_absorbed_track_hands_its_alarm_over_and_it_clears_on_evidence() -> None:
    # Track 1 (the crane) is in ALARM; the tracker then finds track 2, which reads the same
    # crane 12 m away, to be that object. The unit stays in ALARM through the hand-over and
    # leaves it after clear_s of track 2's evidence, not after the 10 s lost hold.
    def run(hand_over: bool) -> tuple[list[AlarmEvent], float]:
        p = make_policy()
        events, t = [], T0
        for _ in range(15):
            events += p.update(t, [TrackMeasurement(1, "mobile_crane", 3.0, 0.1, "phase-A")])
            t += DT
        absorbed = (1,) if hand_over else ()
        cleared = None
        for k in range(15 * 12):
            m = TrackMeasurement(2, "excavator", 12.0, 0.1, "phase-A", absorbed=absorbed if k == 0 else ())
            out = p.update(t, [m])
            events += out
            if cleared is None and p.unit_level < Level.ALARM:
                cleared = t
            t += DT
        return events, cleared - T0 - 1.0

    events, cleared = run(True)
    merged = [e for e in events if e.reason == "merged"]
    assert [(e.track_id, e.previous_level, e.level) for e in merged] == [(1, Level.ALARM, Level.NONE)]
    handed = [e for e in events if e.scope == "track" and e.track_id == 2]
    assert handed[0].level == Level.ALARM                       # the level came with the object
    units = [(e.previous_level, e.level) for e in unit_events(events)]
    assert units == [(Level.NONE, Level.ALARM), (Level.ALARM, Level.NONE)]   # nothing at the hand-over
    assert 3.0 - 1e-3 <= cleared < 3.5                          # clear_s of evidence
    _, held = run(False)
    assert held >= 10.0 - 1e-3                                  # without it: the lost hold

"""Tracker on synthetic targets seen by a pinhole camera at the site origin looking along +y."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.tracking import TrackMeasurement
from pipeline.tracking import Tracker, TrackerParams, TrackInput

FPS = 15
DT = 1 / FPS
T0 = 1_750_000_000.0
F_PX, CX, CY = 1000.0, 640.0, 360.0
KIND = {"car": "vehicle", "person": "person", "bird": "animal", "kite": "foreign_object"}


def detect(centre, size_m, sigma, rng, cls="mobile_crane", distance=None, distance_sigma=None,
           jitter_px=2.0, extent=True) -> TrackInput:
    """A detection of an object of ``size_m`` at site ``centre``: its image box and noisy position
    (and its extent, as perception reports it, unless ``extent`` is false)."""
    x, y, z = centre
    u, v = CX + F_PX * x / y, CY - F_PX * z / y
    half = F_PX * size_m / 2 / y
    box = tuple(float(b) for b in np.array([u - half, v - half, u + half, v + half])
                + rng.normal(0, jitter_px, 4))
    pos = tuple(float(c) for c in np.asarray(centre) + rng.normal(0, sigma, 3))
    return TrackInput(box, pos, sigma, cls, 0.9, distance, distance_sigma, "phase-A",
                      extent_m=size_m if extent else 0.0, kind=KIND.get(cls, "machine"))


def by_id(states):
    return {s.track_id: s for s in states}


def test_two_crossing_objects_keep_their_ids() -> None:
    # A at 30 m range drives right and stops for 4 s exactly in front of B, a parked crane at 60 m
    # twice its size: their boxes coincide in the image, so 2D overlap alone cannot tell them
    # apart; the 3D gate must. Then A drives on.
    rng = np.random.default_rng(3)
    tracker = Tracker()
    owner: dict[int, set[str]] = {}
    overlap = []
    for k in range(16 * FPS):
        t = k * DT
        xa = -20 + 3 * min(t, 6.0) + 3 * max(t - 10.0, 0.0)
        objs = {"A": ((xa, 30.0, 4.0), 8.0, 0.5), "B": ((-4.0, 60.0, 8.0), 16.0, 1.0)}
        names = list(objs)
        rng.shuffle(names)
        dets = [detect(*objs[n], rng) for n in names]
        states = tracker.update(T0 + t, dets)
        for s in states:
            if s.confirmed and s.measured:
                owner.setdefault(s.track_id, set()).add(names[s.detection])
        a, b = (np.asarray(d.box2d) for d in dets)
        overlap.append(min(a[2], b[2]) - max(a[0], b[0]) > 0.9 * (a[2] - a[0]))
    assert sum(overlap) > 4 * FPS                               # the boxes really did coincide
    assert sorted(owner.values(), key=sorted) == [{"A"}, {"B"}]


@pytest.mark.parametrize("extent", [True, False])
def test_a_slewing_tower_crane_keeps_one_track(extent) -> None:
    # A tower crane's mast stands still while its jib slews: the centre of what the camera sees
    # swings 12 m about the mast, 1.2 m a frame, with a depth σ of 0.2 m (good depth makes it
    # tight). The boxes overlap throughout. With the crane's 50 m extent in the gate it stays one
    # track; a gate of the depth σ alone breaks it again and again (each break a new track, and
    # the old one's level held for the policy's lost timeout).
    rng = np.random.default_rng(21)
    tracker = Tracker()
    ids = set()
    mast = np.array([-40.0, 120.0, 20.0])
    for k in range(12 * FPS):
        t = k * DT
        a = 1.5 * t
        centre = mast + 12.0 * np.array([math.cos(a), math.sin(a), 0.0])
        d = detect(tuple(centre), 50.0, 0.2, rng, cls="tower_crane", extent=extent)
        ids |= {s.track_id for s in tracker.update(T0 + t, [d]) if s.measured}
    if extent:
        assert len(ids) == 1
    else:
        assert len(ids) > 5


@pytest.mark.parametrize("seed", range(8))
def test_velocity_of_a_constant_velocity_target_within_5_percent(seed) -> None:
    rng = np.random.default_rng(seed)
    tracker = Tracker()
    v = np.array([3.0, -4.0, 0.0])                              # 5 m/s
    for k in range(20 * FPS):
        t = k * DT
        (s,) = tracker.update(T0 + t, [detect((10 + v[0] * t, 150 + v[1] * t, 5.0), 8.0, 0.3, rng,
                                              jitter_px=0.0)])
    assert np.linalg.norm(np.asarray(s.velocity) - v) / np.linalg.norm(v) < 0.05
    assert s.speed_mps == pytest.approx(5.0, rel=0.05)
    assert not s.stationary


def test_stationary_after_stationary_s_and_not_while_moving() -> None:
    rng = np.random.default_rng(11)
    tracker = Tracker(TrackerParams(stationary_s=5.0))
    history = []
    for k in range(40 * FPS):
        t = k * DT
        parked = (20.0, 60.0, 3.0) if t < 25 else (20.0 + 2.0 * (t - 25), 60.0, 3.0)
        moving = (-30 + 1.0 * t, 40.0, 3.0)
        states = tracker.update(T0 + t, [detect(parked, 10.0, 0.4, rng), detect(moving, 6.0, 0.3, rng)])
        history.append({s.detection: s.stationary for s in states if s.measured})
    first = next(i for i, h in enumerate(history) if h.get(0)) * DT
    assert 5.0 <= first <= 9.0
    assert all(h.get(0) for h in history[int(10 * FPS):int(25 * FPS)])
    assert not any(h.get(1) for h in history)                   # 1 m/s is not parked
    assert not any(h.get(0) for h in history[int(28 * FPS):])   # drove off


def test_time_to_breach_on_an_approaching_target() -> None:
    rng = np.random.default_rng(5)
    tracker = Tracker(breach_m=lambda cls: 4.57)
    for k in range(10 * FPS):
        t = k * DT
        d = 50.0 - 2.0 * t
        (s,) = tracker.update(T0 + t, [detect((10.0, 60.0 - 2.0 * t, 5.0), 8.0, 0.3, rng,
                                              distance=d + float(rng.normal(0, 0.3)), distance_sigma=0.3)])
    true_ttb = (50.0 - 2.0 * 10 * (1 - 1 / (10 * FPS)) - 4.57) / 2.0
    assert s.approach_speed_mps == pytest.approx(2.0, rel=0.1)
    assert s.time_to_breach_s == pytest.approx(true_ttb, rel=0.1)
    assert s.distance_m == pytest.approx(30.0, abs=0.5)


def test_no_time_to_breach_when_receding_or_parked() -> None:
    rng = np.random.default_rng(6)
    for rate in (+1.5, 0.0):
        tracker = Tracker(breach_m=lambda cls: 4.57)
        for k in range(8 * FPS):
            t = k * DT
            (s,) = tracker.update(T0 + t, [detect((10.0, 60.0, 5.0), 8.0, 0.3, rng,
                                                  distance=20.0 + rate * t + float(rng.normal(0, 0.2)),
                                                  distance_sigma=0.2)])
        assert s.time_to_breach_s is None


def test_confirmation_after_k_hits_and_one_frame_false_positives_die() -> None:
    rng = np.random.default_rng(8)
    tracker = Tracker(TrackerParams(confirm_k=3, confirm_n=15, confirm_window_s=1.5))
    confirmed_at = None
    ghost_ids = set()
    for k in range(30):
        dets = [detect((0.0, 50.0, 4.0), 8.0, 0.3, rng)]
        if k % 7 == 3:
            dets.append(detect((30.0 + k, 80.0, 20.0), 2.0, 0.5, rng, cls="bird"))
        states = tracker.update(T0 + k * DT, dets)
        real = [s for s in states if s.detection == 0]
        if confirmed_at is None and real[0].confirmed:
            confirmed_at = k
        ghost_ids |= {s.track_id for s in states if s.detection == 1}
        assert not any(s.confirmed for s in states if s.track_id in ghost_ids)
    assert confirmed_at == 2
    # a tentative track lives while a hit is left in its confirmation window, then dies
    assert all(s.track_id not in ghost_ids for s in tracker.update(T0 + 24 * DT + 1.6, []))


def test_deleted_after_miss_timeout_but_parked_tracks_wait_longer() -> None:
    rng = np.random.default_rng(9)
    tracker = Tracker(TrackerParams(miss_timeout_s=2.0, stationary_miss_timeout_s=30.0, stationary_s=3.0))
    t = 0.0
    for _ in range(6 * FPS):
        states = tracker.update(T0 + t, [detect((0.0, 50.0, 4.0), 8.0, 0.2, rng),
                                         detect((-40.0 + 2.0 * t, 40.0, 4.0), 6.0, 0.2, rng)])
        t += DT
    ids = {s.detection: s.track_id for s in states}
    assert by_id(states)[ids[0]].stationary and not by_id(states)[ids[1]].stationary
    for _ in range(int(2.5 * FPS)):                             # both hidden 2.5 s
        states = tracker.update(T0 + t, [])
        t += DT
    assert set(by_id(states)) == {ids[0]}
    states = tracker.update(T0 + t, [detect((0.0, 50.0, 4.0), 8.0, 0.2, rng)])
    assert states[0].track_id == ids[0] and states[0].measured   # same id after the occlusion


def test_to_measurement_only_for_confirmed_measured_tracks() -> None:
    rng = np.random.default_rng(10)
    tracker = Tracker()
    outs = []
    for k in range(4):
        (s,) = tracker.update(T0 + k * DT, [detect((0.0, 50.0, 4.0), 8.0, 0.4, rng, distance=7.5)])
        outs.append(s.to_measurement())
    assert outs[:2] == [None, None]
    m = outs[3]
    assert isinstance(m, TrackMeasurement) and m.distance_m == 7.5 and m.sigma_m == pytest.approx(0.4)
    (coasting,) = tracker.update(T0 + 4 * DT, [])
    assert coasting.to_measurement() is None and not coasting.measured


def test_boxless_detections_are_skipped_and_unranged_ones_are_tracked_as_unmeasured() -> None:
    # Issue 13: a detection without a usable position (NaN, infinite σ) is a hazard in view that
    # cannot be ranged; it used to be dropped here, silently. Only a box without area is dropped.
    rng = np.random.default_rng(12)
    tracker = Tracker()
    good = detect((0.0, 50.0, 4.0), 8.0, 0.4, rng)
    bad = [TrackInput((10, 10, 5, 20), (1.0, 2.0, 3.0), 0.5, "person"),
           TrackInput((10, 10, 20, 20), (math.nan, 2.0, 3.0), 0.5, "person"),
           TrackInput((100, 10, 120, 20), (1.0, 2.0, 3.0), math.inf, "person")]
    states = tracker.update(T0, [*bad, good])
    assert sorted(s.detection for s in states) == [1, 2, 3]
    unranged = {s.detection: s for s in states if s.detection in (1, 2)}
    assert all(s.unmeasured and math.isnan(s.position[0]) for s in unranged.values())


def test_class_flicker_does_not_change_the_track_class() -> None:
    rng = np.random.default_rng(13)
    tracker = Tracker()
    for k in range(60):
        cls = "pump_truck" if k % 5 == 4 else "mobile_crane"
        (s,) = tracker.update(T0 + k * DT, [detect((0.0, 50.0, 4.0), 8.0, 0.3, rng, cls=cls)])
        if k > 0:
            assert s.hazard_class == "mobile_crane"


def test_tracker_into_policy_a_hidden_crane_keeps_the_unit_in_alarm() -> None:
    # The crane is hidden for 4 s: the tracker gives it a new id when it comes back, the policy
    # holds the old track's ALARM meanwhile, so the unit raises once and never clears.
    import tomllib

    from conftest import CONFIG_DIR
    from pipeline.alarm_policy import AlarmPolicy
    from pipeline.clearance import load_clearance_table, thresholds_for
    from pipeline.events import EventSequence, Level
    from pipeline.unit_config import AlarmSection

    table = load_clearance_table(tomllib.loads((CONFIG_DIR / "clearances.toml").read_text()))
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, table, 110, c), AlarmSection(),
                         EventSequence(1), "demo-110", "cam01")
    tracker = Tracker(breach_m=lambda c: policy.thresholds(c).alarm_m)
    rng = np.random.default_rng(14)
    events, ids = [], set()
    for k in range(20 * FPS):
        t = k * DT
        hidden = 8.0 <= t < 12.0
        dets = [] if hidden else [detect((5.0 + 0.6 * t, 50.0, 6.0), 8.0, 0.3, rng,
                                         distance=4.0 - 0.05 * t, distance_sigma=0.2)]
        states = tracker.update(T0 + t, dets)
        ids |= {s.track_id for s in states}
        events += policy.update(T0 + t, [m for s in states if (m := s.to_measurement())])
    assert len(ids) == 2                                        # the tracker did lose it
    assert [(e.scope, e.level) for e in events if e.scope == "unit"] == [("unit", Level.ALARM)]
    assert policy.unit_level == Level.ALARM



@pytest.mark.parametrize("fixed", [False, True])
def test_a_tower_crane_out_of_sight_keeps_its_alarm_as_a_parked_machine_does(fixed) -> None:
    # A tower crane seen in flashes (a partial box, then nothing for 15 s) while its jib is over
    # the line: a class that does not drive is held lost_stationary_s, not lost_s, from its
    # first measurement; a machine that may have driven away is lost after lost_s.
    import dataclasses
    import tomllib

    from conftest import CONFIG_DIR
    from pipeline.alarm_policy import AlarmPolicy
    from pipeline.clearance import load_clearance_table, thresholds_for
    from pipeline.events import EventSequence, Level
    from pipeline.unit_config import AlarmSection

    table = load_clearance_table(tomllib.loads((CONFIG_DIR / "clearances.toml").read_text()))
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, table, 110, c), AlarmSection(),
                         EventSequence(1), "demo-110", "cam01")
    tracker = Tracker(breach_m=lambda c: policy.thresholds(c).alarm_m)
    rng = np.random.default_rng(15)
    levels = []
    for k in range(25 * FPS):
        t = k * DT
        seen = t < 3.0
        # its last boxes, on a part of it, are called a person: the track stays a tower crane's
        cls = "tower_crane" if t < 2.0 else "person"
        dets = [dataclasses.replace(detect((5.0, 60.0, 20.0), 30.0, 0.5, rng, cls=cls, distance=1.0,
                                           distance_sigma=0.3), fixed=fixed and cls == "tower_crane")] if seen else []
        states = tracker.update(T0 + t, dets)
        policy.update(T0 + t, [m for s in states if (m := s.to_measurement())])
        levels.append((t, policy.unit_level))
    alarm_until = max(t for t, lv in levels if lv == Level.ALARM)
    if fixed:
        assert alarm_until >= 24.9                     # held past lost_s (10 s) to the end
    else:
        assert 12.0 <= alarm_until < 14.0              # lost 10 s after its last measurement


# -- issue 13 ------------------------------------------------------------------------------------
def test_a_hazard_seen_one_frame_in_three_confirms_within_a_second() -> None:
    rng = np.random.default_rng(20)
    tracker = Tracker()
    confirmed_at, ids = None, set()
    for k in range(3 * FPS):
        dets = [detect((0.0, 50.0, 4.0), 8.0, 0.3, rng)] if k % 3 == 0 else []
        states = tracker.update(T0 + k * DT, dets)
        ids |= {s.track_id for s in states}
        if confirmed_at is None and any(s.confirmed for s in states):
            confirmed_at = k * DT
    assert len(ids) == 1 and confirmed_at is not None and confirmed_at <= 7 * DT   # the 3rd hit
    # under the old rule (3 hits, a tentative track dropped after 0.2 s of misses) it never did
    old = Tracker(TrackerParams(confirm_k=3, confirm_n=3, confirm_window_s=0.2))
    seen = [s.confirmed for k in range(3 * FPS)
            for s in old.update(T0 + k * DT, [detect((0.0, 50.0, 4.0), 8.0, 0.3, rng)] if k % 3 == 0 else [])]
    assert not any(seen)


def test_votes_drifting_to_bird_do_not_make_a_crane_unalarmable() -> None:
    rng = np.random.default_rng(21)
    tracker = Tracker()
    states = []
    for k in range(20 * FPS):
        bird = k >= FPS                                    # 1 s as a crane, then 19 s of 'bird'
        d = detect((0.0, 50.0, 4.0), 8.0, 0.3, rng, cls="bird" if bird else "mobile_crane",
                   distance=3.0, distance_sigma=0.2)
        (s,) = tracker.update(T0 + k * DT, [TrackInput(**{**d.__dict__, "alarmable": not bird})])
        states.append(s)
    assert states[FPS + 2 * FPS].hazard_class == "mobile_crane"   # 2 s of bird: not yet switched
    assert states[-1].hazard_class == "bird"                       # sustained: the label follows
    assert all(s.alarmable for s in states[3:]) and states[-1].alarm_class == "mobile_crane"
    m = states[-1].to_measurement()
    assert m is not None and m.hazard_class == "mobile_crane" and m.distance_m == 3.0


def test_a_bird_track_is_not_alarmable_and_one_kite_frame_does_not_make_it_so() -> None:
    rng = np.random.default_rng(22)
    tracker = Tracker()
    for k in range(3 * FPS):
        kite = k == 20
        d = detect((0.0, 50.0, 20.0), 2.0, 0.3, rng, cls="kite" if kite else "bird", distance=3.0,
                   distance_sigma=0.2)
        (s,) = tracker.update(T0 + k * DT, [TrackInput(**{**d.__dict__, "alarmable": kite})])
        assert s.to_measurement() is None
    assert not s.alarmable


def test_an_unranged_detection_continues_its_track_as_unmeasured() -> None:
    rng = np.random.default_rng(23)
    tracker = Tracker()
    for k in range(10):
        (s,) = tracker.update(T0 + k * DT, [detect((0.0, 50.0, 4.0), 8.0, 0.3, rng, distance=4.0,
                                                   distance_sigma=0.2)])
    tid = s.track_id
    d = detect((0.0, 50.0, 4.0), 8.0, 0.3, rng, distance=4.0, distance_sigma=math.nan)
    (s,) = tracker.update(T0 + 10 * DT, [d])
    assert s.track_id == tid and s.measured and "σ" in s.unmeasured
    m = s.to_measurement()
    assert m.distance_m is None and "hazard_unmeasured" in m.causes and m.floor >= 2
    blind = TrackInput(d.box2d, None, math.nan, "mobile_crane", 0.9, unmeasured="no depth cue")
    (s,) = tracker.update(T0 + 11 * DT, [blind])
    assert s.track_id == tid and s.unmeasured == "no depth cue"


def test_a_duplicate_track_is_absorbed_by_the_one_that_goes_on_measuring() -> None:
    # One crane at 60 m, boxed twice for 2 s (the whole crane, and its chassis called an
    # excavator): two confirmed tracks. Then only the chassis box comes. The crane's track,
    # coasting under the chassis track's box at the same place, is absorbed into it once.
    rng = np.random.default_rng(5)
    tracker = Tracker()
    absorbed, alive = [], set()
    for k in range(5 * FPS):
        t = k * DT
        chassis = detect((0.0, 60.0, 2.0), 10.0, 0.5, rng, cls="excavator")
        dets = [chassis] + ([detect((0.0, 60.0, 4.0), 14.0, 0.5, rng)] if t < 2.0 else [])
        states = tracker.update(T0 + t, dets)
        absorbed += [(s.track_id, s.absorbed) for s in states if s.absorbed]
        alive = {s.track_id for s in states}
    crane = 2                                              # the crane's box came second
    assert len(absorbed) == 1
    survivor, ids = absorbed[0]
    assert ids == (crane,) and survivor != crane and alive == {survivor}


def test_a_missed_object_in_front_of_another_is_not_absorbed_by_it() -> None:
    # An excavator at 30 m works in front of a crane at 60 m whose box covers it; the excavator
    # is missed for half a second. Their boxes overlap, their places do not: its track coasts on.
    rng = np.random.default_rng(6)
    tracker = Tracker()
    ids_seen = set()
    for k in range(6 * FPS):
        t = k * DT
        dets = [detect((0.0, 60.0, 8.0), 30.0, 1.0, rng)]
        if not 3.0 <= t < 3.5:
            dets.append(detect((0.0, 30.0, 1.0), 4.0, 0.5, rng, cls="excavator"))
        states = tracker.update(T0 + t, dets)
        assert not any(s.absorbed for s in states)
        ids_seen |= {s.track_id for s in states if s.confirmed}
    assert len(ids_seen) == 2

"""Graded alarm levels per track and for the unit, from per-frame distances.

Every level change, and only a level change, is an AlarmEvent with the next unit-unique sequence
number. Time is the frames' capture time, passed in; nothing here reads a clock.

Rules, per track, on ``d_low = d − k·σ`` against the thresholds of its hazard class:

* a level is entered when d_low stays under its threshold for ``raise_s``; several levels may be
  entered at once (straight to ALARM when under the ALARM threshold for raise_s);
* the level is left when d_low stays over its threshold + ``hysteresis_m`` for ``clear_s`` of
  continuous measurements; the track then falls to the highest level not itself cleared;
* a frame in which a track is not measured is no evidence either way: it does not interrupt a
  rising run (a hazard seen under the threshold before and after a one-frame miss is still under
  it) but it does restart the clearing run (clearing needs clear_s of uninterrupted evidence);
* a track not measured for ``lost timeout`` = max(lost_s, clear_s) — max(lost_stationary_s,
  clear_s) when it was last stationary — is dropped with a "lost" event. Until then it keeps its
  level and holds the unit level up: a crane hidden behind a tree for a few seconds keeps its
  ALARM, and a parked crane the detector misses for a while is not cleared and re-alarmed. The
  safe error is a level held a little too long after a hazard really left, never an early clear;
  the lost timeout is never shorter than clear_s, so losing sight never clears faster than seeing
  the hazard leave;
* a track the tracker found to be another track's object (``TrackMeasurement.absorbed``) ends with
  a "merged" event and hands its level to that track, whose clearing starts again: a hand-over
  never lowers a level, and the survivor clears only on clear_s of its own evidence;
* time is counted on the frames analysed: a step between frames counts at most ``max_gap_s``
  (a camera outage or a clock step neither raises, clears nor loses anything by itself), and a
  longer step restarts every clearing run. Call ``update`` only for frames actually analysed.

Floors and causes (issue 13, "a hazard in view is never silent"):

* a measurement may carry a ``floor`` level: evidence, this frame, that the track is at least at
  that level (a keep-out's ``on_enter`` rule, an unmeasured hazard). Grades up to the floor are
  counted as "under the threshold" this frame, so they are raised after raise_s and cleared after
  clear_s without the floor, like any other evidence;
* a hazard in view that cannot be ranged is loud: a measurement without a finite distance, or
  with a non-finite or negative σ (a σ that cannot be trusted is never taken as 0), is
  *unmeasured*: its floor is at least WARNING with the cause ``hazard_unmeasured``; the grades
  above its floor get no evidence either way that frame (a track in ALARM that stops being
  ranged keeps its ALARM);
* ``reach_d_low_m`` (the nearest approach the class's working parts could make from the measured
  base, see perception) under the class's ALARM threshold is a NOTICE floor with the cause
  ``reach_envelope``;
* every event names the ``causes`` of the track that sets it (``clearance`` when the distance
  alone decided, plus ``hazard_unmeasured``, ``reach_envelope``, ``keepout:<name>``,
  ``truncated``...).

Unit conditions (issue 13, "camera moved, model failed"): a condition of the whole unit — the
view no longer matches the calibration (``camera_moved``), the frame could not be processed
(``model_failed``) — is a WARNING floor of the unit, raised after raise_s and cleared after
clear_s without it, through the same rules; its unit events have no track and name the condition
as their cause. A frame passed with ``blind=True`` (nothing could be analysed) is no evidence
about any track: none is cleared or lost by it, so an ALARM stays ALARM while the unit is blind.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable

from .clearance import Thresholds
from .events import AlarmEvent, EventSequence, Level
from .tracking import TrackMeasurement
from .unit_config import AlarmSection

GRADES = (Level.NOTICE, Level.WARNING, Level.ALARM)
CONDITIONS = ("camera_moved", "model_failed")
CONDITION_LEVEL = Level.WARNING
ThresholdsFn = Callable[[AlarmSection, "str | None"], Thresholds]


@dataclass
class _Track:
    track_id: int
    hazard_class: str | None
    thresholds: Thresholds
    last_seen: float
    level: Level = Level.NONE
    below_since: dict[Level, float | None] = field(default_factory=lambda: dict.fromkeys(GRADES))
    above_since: dict[Level, float | None] = field(default_factory=lambda: dict.fromkeys(GRADES))
    distance_m: float | None = None
    sigma_m: float | None = None
    d_low_m: float | None = None
    element: str | None = None
    stationary: bool = False
    causes: tuple[str, ...] = ()

    def restart_clearing(self) -> None:
        self.above_since = dict.fromkeys(GRADES)


@dataclass(frozen=True)
class _Snapshot:
    """What a unit event says about the track that sets the unit level."""

    track_id: int | None = None
    hazard_class: str | None = None
    distance_m: float | None = None
    sigma_m: float | None = None
    d_low_m: float | None = None
    element: str | None = None
    thresholds: Thresholds | None = None
    causes: tuple[str, ...] = ()


class AlarmPolicy:
    """Track and unit alarm levels; ``update`` once per analysed frame.

    ``thresholds_fn(alarm, hazard_class)`` gives the thresholds of a class under an alarm
    section, typically ``lambda a, c: thresholds_for(a, table, site.voltage_kv, c)``.
    """

    def __init__(self, thresholds_fn: ThresholdsFn, alarm: AlarmSection, sequence: EventSequence,
                 site_id: str, unit_id: str, *, max_gap_s: float = 1.0):
        self._thresholds_fn = thresholds_fn
        self._sequence = sequence
        self.site_id = site_id
        self.unit_id = unit_id
        self.max_gap_s = max_gap_s
        self._tracks: dict[int, _Track] = {}
        self._conditions: dict[str, _Track] = {}
        self._unit_level = Level.NONE
        self._unit_driver = _Snapshot()
        self._last_t: float | None = None
        self._clock = 0.0
        self._alarm = alarm
        self._cache: dict[str | None, Thresholds] = {None: thresholds_fn(alarm, None)}

    # -- read side ------------------------------------------------------------------------------
    @property
    def alarm(self) -> AlarmSection:
        return self._alarm

    @property
    def unit_level(self) -> Level:
        return self._unit_level

    def track_levels(self) -> dict[int, Level]:
        return {tid: tr.level for tid, tr in self._tracks.items()}

    def conditions(self) -> dict[str, Level]:
        """The unit conditions held now and their levels (those still clearing included)."""
        return {name: tr.level for name, tr in self._conditions.items() if tr.level != Level.NONE}

    def tracks_with(self, cause: str) -> list[int]:
        """Ids of the tracks measured in the latest frame with ``cause`` (e.g. the tracks in view
        now that are ``hazard_unmeasured``), for the unit's state."""
        return sorted(tid for tid, tr in self._tracks.items()
                      if cause in tr.causes and tr.last_seen == self._clock)

    def thresholds(self, hazard_class: str | None) -> Thresholds:
        if hazard_class not in self._cache:
            self._cache[hazard_class] = self._thresholds_fn(self._alarm, hazard_class)
        return self._cache[hazard_class]

    def lost_timeout(self, stationary: bool) -> float:
        a = self._alarm
        return max(a.lost_stationary_s if stationary else a.lost_s, a.clear_s)

    # -- live configuration ---------------------------------------------------------------------
    def set_alarm_config(self, alarm: AlarmSection) -> None:
        """Apply new thresholds and times from the next frame on, keeping every level.

        Thresholds of every class in use are computed first, so a config the table cannot serve
        raises (ConfigError) and changes nothing. Clearing runs restart (a change never shortens
        the evidence needed to clear); rising runs continue against the new thresholds.
        """
        classes = {None, *self._cache, *(tr.hazard_class for tr in self._tracks.values())}
        cache = {c: self._thresholds_fn(alarm, c) for c in classes}
        self._alarm, self._cache = alarm, cache
        for tr in self._tracks.values():
            tr.thresholds = cache[tr.hazard_class]
            tr.restart_clearing()

    # -- per frame ------------------------------------------------------------------------------
    def update(self, t: float, measurements: Iterable[TrackMeasurement],
               conditions: Iterable[str] = (), *, blind: bool = False) -> list[AlarmEvent]:
        """Advance to frame time ``t`` with this frame's measurements and the unit conditions in
        force (``CONDITIONS``); the events it decided. ``blind``: the frame could not be analysed,
        so the tracks it did not measure are held, not aged."""
        if not math.isfinite(t):
            raise ValueError(f"frame time must be finite, got {t!r}")
        active = set(conditions)
        unknown = active - set(CONDITIONS)
        if unknown:
            raise ValueError(f"unknown unit condition(s) {sorted(unknown)}; known: {list(CONDITIONS)}")
        self._advance(t)
        now = self._clock
        events: list[AlarmEvent] = []
        lowered_by_loss: list[bool] = []

        valid = self._valid(measurements)
        for m in (valid[tid] for tid in sorted(valid)):
            tr = self._tracks.get(m.track_id)
            th = self.thresholds(m.hazard_class)
            if tr is None:
                tr = self._tracks[m.track_id] = _Track(m.track_id, m.hazard_class, th, now)
            elif th is not tr.thresholds:
                tr.restart_clearing()
            tr.hazard_class, tr.thresholds, tr.last_seen = m.hazard_class, th, now
            events += self._absorb(t, tr, m.absorbed)
            ranged, floor, causes = _evidence(m, th)
            if ranged:
                tr.distance_m, tr.sigma_m = float(m.distance_m), float(m.sigma_m)
                tr.d_low_m = tr.distance_m - self._alarm.k_sigma * tr.sigma_m
            else:
                tr.distance_m = tr.sigma_m = tr.d_low_m = None
            tr.element, tr.stationary, tr.causes = m.element, m.stationary, causes
            previous = tr.level
            tr.level = self._step(tr, now, ranged, floor)
            if tr.level != previous:
                events.append(self._track_event(t, tr, previous, _reason(previous, tr.level)))
                if tr.level < previous:
                    lowered_by_loss.append(False)

        for tid in sorted(set(self._tracks) - set(valid)):
            tr = self._tracks[tid]
            tr.restart_clearing()
            if blind:
                tr.last_seen = now
                continue
            if now - tr.last_seen > self.lost_timeout(tr.stationary):
                del self._tracks[tid]
                if tr.level != Level.NONE:
                    previous, tr.level = tr.level, Level.NONE
                    events.append(self._track_event(t, tr, previous, "lost"))
                    lowered_by_loss.append(True)

        self._step_conditions(now, active)
        events.extend(self._unit_events(t, lowered_by_loss))
        return events

    def _absorb(self, t: float, tr: _Track, absorbed: Iterable[int]) -> list[AlarmEvent]:
        """Tracks the tracker found to be ``tr``'s object under another id hand their level over:
        ``tr`` takes the highest, and its clearing starts again (it must see the hazard leave for
        clear_s), so no level falls by the hand-over. Each absorbed track ends with a "merged"
        event; ``tr`` gets one if its level rose."""
        events: list[AlarmEvent] = []
        for tid in absorbed:
            old = self._tracks.get(tid)
            if old is None or old is tr:
                continue
            del self._tracks[tid]
            if old.level > tr.level:
                previous, tr.level = tr.level, old.level
                tr.restart_clearing()
                events.append(self._track_event(t, tr, previous, _reason(previous, tr.level)))
            elif old.level == tr.level and old.level != Level.NONE:
                tr.restart_clearing()
            if old.level != Level.NONE:
                previous, old.level = old.level, Level.NONE
                events.append(self._track_event(t, old, previous, "merged"))
        return events

    def _step_conditions(self, now: float, active: set[str]) -> None:
        """A condition in force is a WARNING floor; one not in force is evidence that it has
        cleared (d_low = +inf), so it falls after clear_s and is then forgotten."""
        th = self.thresholds(None)
        for name in CONDITIONS:
            tr = self._conditions.get(name)
            if tr is None:
                if name not in active:
                    continue
                tr = self._conditions[name] = _Track(-1, None, th, now, causes=(name,))
            on = name in active
            tr.thresholds, tr.last_seen = th, now
            tr.d_low_m = None if on else math.inf
            tr.level = self._step(tr, now, not on, CONDITION_LEVEL if on else Level.NONE)
            if not on and tr.level == Level.NONE:
                del self._conditions[name]

    def _advance(self, t: float) -> None:
        if self._last_t is not None:
            dt = t - self._last_t
            if dt > self.max_gap_s:
                for tr in self._tracks.values():
                    tr.restart_clearing()
            self._clock += min(max(dt, 0.0), self.max_gap_s)
        self._last_t = t

    @staticmethod
    def _valid(measurements: Iterable[TrackMeasurement]) -> dict[int, TrackMeasurement]:
        """One measurement per track: if a track comes twice, an unmeasured one wins (the loud
        one), else the nearest."""
        out: dict[int, TrackMeasurement] = {}

        def key(m: TrackMeasurement) -> float:
            return float(m.distance_m) if _ranged(m) else -math.inf

        for m in measurements:
            if m.track_id not in out or key(m) < key(out[m.track_id]):
                out[m.track_id] = m
        return out

    def _step(self, tr: _Track, now: float, ranged: bool = True, floor: Level = Level.NONE) -> Level:
        a = self._alarm
        for grade in GRADES:
            th = tr.thresholds.threshold(grade)
            if grade <= floor:
                below, above = True, False
            elif ranged:
                below, above = tr.d_low_m < th, tr.d_low_m > th + a.hysteresis_m
            else:  # not ranged, above the floor: no evidence either way (keeps a rising run)
                tr.above_since[grade] = None
                continue
            tr.below_since[grade] = (tr.below_since[grade] if tr.below_since[grade] is not None
                                     else now) if below else None
            tr.above_since[grade] = (tr.above_since[grade] if tr.above_since[grade] is not None
                                     else now) if above else None

        def held(since: float | None, need: float) -> bool:
            return since is not None and now - since >= need - 1e-9

        raised = [g for g in GRADES if g > tr.level and held(tr.below_since[g], a.raise_s)]
        if raised:
            return max(raised)
        level = tr.level
        while level != Level.NONE and held(tr.above_since[level], a.clear_s):
            level = Level(level - 1)
        return level

    def _track_event(self, t: float, tr: _Track, previous: Level, reason: str) -> AlarmEvent:
        crossed = max(previous, tr.level)
        return self._event(t, "track", _Snapshot(tr.track_id, tr.hazard_class, tr.distance_m, tr.sigma_m,
                                                 tr.d_low_m, tr.element, tr.thresholds, tr.causes),
                           tr.level, previous, crossed, reason)

    def _unit_events(self, t: float, lowered_by_loss: list[bool]) -> list[AlarmEvent]:
        # a hazard's track sets the unit level before a condition at the same level
        drivers = [*self._tracks.values(), *self._conditions.values()]
        level = max((tr.level for tr in drivers), default=Level.NONE)
        previous, before = self._unit_level, self._unit_driver
        if level != Level.NONE:
            worst = min((tr for tr in drivers if tr.level == level),
                        key=lambda tr: (tr.track_id < 0, math.inf if tr.d_low_m is None else tr.d_low_m,
                                        tr.track_id))
            cond = worst.track_id < 0
            self._unit_driver = _Snapshot(None if cond else worst.track_id, worst.hazard_class,
                                          None if cond else worst.distance_m,
                                          None if cond else worst.sigma_m,
                                          None if cond else worst.d_low_m, worst.element,
                                          None if cond else worst.thresholds, worst.causes)
        self._unit_level = level
        if level == previous:
            return []
        if level > previous:
            reason = _reason(previous, level)
        elif lowered_by_loss and all(lowered_by_loss):
            reason = "lost"
        else:
            reason = _reason(previous, level)
        driver = self._unit_driver if level != Level.NONE else before
        self._unit_driver = driver if level != Level.NONE else _Snapshot()
        return [self._event(t, "unit", driver, level, previous, max(level, previous), reason)]

    def _event(self, t: float, scope: str, s: _Snapshot, level: Level, previous: Level,
               crossed: Level, reason: str) -> AlarmEvent:
        th = s.thresholds
        return AlarmEvent(
            seq=self._sequence.next(), time=float(t), site_id=self.site_id, unit_id=self.unit_id,
            scope=scope, track_id=s.track_id, hazard_class=s.hazard_class, level=level,
            previous_level=previous, distance_m=s.distance_m, sigma_m=s.sigma_m, d_low_m=s.d_low_m,
            element=s.element, threshold_m=th.threshold(crossed) if th and crossed else None,
            rule_id=th.rule_id if th else None, reason=reason,
            verified=th.verified if th else True, rule_status=th.status if th else "",
            causes=tuple(s.causes))


def _ranged(m: TrackMeasurement) -> bool:
    return (isinstance(m.distance_m, (int, float)) and math.isfinite(m.distance_m)
            and isinstance(m.sigma_m, (int, float)) and math.isfinite(m.sigma_m) and m.sigma_m >= 0)


def _evidence(m: TrackMeasurement, th: Thresholds) -> tuple[bool, Level, tuple[str, ...]]:
    """(ranged, floor, causes) of one measurement."""
    ranged = _ranged(m)
    floor = Level(max(int(m.floor), 0)) if isinstance(m.floor, int) else Level.NONE
    causes = [c for c in m.causes if c != "clearance"]
    if not ranged:
        floor = max(floor, Level.WARNING)
        causes.append("hazard_unmeasured")
    r = m.reach_d_low_m
    if isinstance(r, (int, float)) and math.isfinite(r) and r < th.alarm_m:
        floor = max(floor, Level.NOTICE)
        causes.append("reach_envelope")
    if ranged:
        causes.insert(0, "clearance")
    return ranged, floor, tuple(dict.fromkeys(causes))


def _reason(previous: Level, level: Level) -> str:
    if level > previous:
        return "raise" if previous == Level.NONE else "escalate"
    return "clear" if level == Level.NONE else "lower"

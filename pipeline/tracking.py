"""Multi-object tracking of hazards across frames in the site frame.

Association is by 2D box overlap gated by 3D distance: a detection may join a track only where
its site-frame position is statistically compatible with the track's prediction (normalised
distance under ``gate_sigma``), which keeps two objects whose boxes cross in the image apart when
they are at different ranges. A detection whose box no longer overlaps (after a miss, or fast
motion) may still join on a tighter 3D gate alone.

Each track runs two constant-velocity Kalman filters: one on the 3D position (velocity, speed,
stationary state) and one on the distance to the nearest element (smoothed range, approach speed
and time to breach; the distance also changes when a boom luffs while the truck stands still).
The alarm policy gets the frame's *measured* distance, not the smoothed one: smoothing lags an
approach, and the policy's timers already debounce noise.

Confirmation is by evidence, not by a run of hits: a track is confirmed once ``confirm_k`` of its
last ``confirm_n`` analysed frames within ``confirm_window_s`` had a detection, so a hazard seen
in one frame of three behind trees or in rain confirms, while a lone one-frame blob never does. A
tentative track is dropped only when no hit is left in its confirmation window.

A detection that cannot be ranged (no position, a non-finite position or σ, a non-finite distance
or distance σ) is still a hazard in view: it joins or starts a track on 2D overlap alone and the
track reports it as unmeasured (``unmeasured`` says why), which the alarm policy turns into at
least WARNING (HAZARD_UNMEASURED). Nothing a detector sees is dropped for want of a range.

Duplicates: a coasting confirmed track whose box lies inside a measured confirmed track's (or
around it), of the same hazard kind and within the 3D gate, is that object under a second id (a
machine boxed twice for a while, a relabel that started a new track). It is absorbed, and the
survivor names it once in ``absorbed``, so the alarm policy hands its level over instead of
holding it for the lost timeout beside a track that measures the same object.

Class: the track's class is its score-weighted vote, but a change from a class that alarms to one
that does not (a crane whose votes drift to ``bird``) needs the new class to lead for
``class_switch_s``; and a track once confirmed as an alarmable hazard, or with k-of-n alarmable
evidence, stays ``alarmable`` (with ``alarm_class`` the class its thresholds come from) until it
is dropped, i.e. until it leaves the view.

Pure and frame-driven: ``update(t, detections)`` once per analysed frame, ``t`` the capture time.
"""
from __future__ import annotations

import collections
import itertools
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .events import Level

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class TrackMeasurement:
    """One track's distance this frame: to ``element`` (nearest conductor / tower / keep-out id).

    ``distance_m`` None (or non-finite), or a non-finite / negative ``sigma_m``: the hazard is in
    view but not ranged (at least WARNING, cause ``hazard_unmeasured``). ``floor``: the least
    level this frame's evidence supports; ``causes``: why (flags passed on to the events);
    ``reach_d_low_m``: the reach envelope's nearest possible approach (m), if the class has one.
    ``absorbed``: ids of tracks found this frame to be this same object (Tracker, duplicates);
    the policy hands their levels to this track."""

    track_id: int
    hazard_class: str
    distance_m: float | None
    sigma_m: float | None
    element: str | None = None
    stationary: bool = False
    floor: Level = Level.NONE
    causes: tuple[str, ...] = ()
    reach_d_low_m: float | None = None
    absorbed: tuple[int, ...] = ()


@dataclass(frozen=True)
class TrackInput:
    """One detection: image box (x1, y1, x2, y2 px), site-frame position (m) with its σ (m, one
    value or per axis), class and score, and its distance to the nearest element, if measured.

    ``position`` None (or non-finite, or a non-finite σ) is a detection that could not be ranged;
    ``unmeasured`` may say why. ``alarmable``: the class is a hazard that raises alarms.
    ``floor`` / ``causes`` / ``reach_d_low_m`` pass through to the alarm policy (keep-out rule
    level, flags such as ``truncated``, the reach envelope's d_low; see TrackMeasurement).
    ``extent_m``: the object's size across the view (m). Its position is the centre of the parts
    it shows, which moves when a jib slews or a boom luffs while the machine stands still; the
    association gate allows for that (``TrackerParams.shape_gate_frac``). ``kind``: the hazard kind
    (machine, vehicle, person, ...); only tracks of one kind are ever taken for one object.
    ``fixed``: a class that does not drive (config/hazard_classes.toml ``fixed``); its track reads
    as stationary to the alarm policy from its first measurement on, whatever class later boxes of
    it are given (a tower crane seen in parts is also called a person or an excavator)."""

    box2d: Box
    position: tuple[float, float, float] | None
    sigma_m: float | tuple[float, float, float]
    hazard_class: str
    score: float = 1.0
    distance_m: float | None = None
    distance_sigma_m: float | None = None
    element: str | None = None
    alarmable: bool = True
    unmeasured: str = ""
    floor: Level = Level.NONE
    causes: tuple[str, ...] = ()
    reach_d_low_m: float | None = None
    extent_m: float = 0.0
    kind: str = ""
    fixed: bool = False


@dataclass(frozen=True)
class TrackerParams:
    iou_min: float = 0.1
    gate_sigma: float = 6.0
    gate_no_iou_sigma: float = 3.5
    class_penalty: float = 0.5
    accel_sigma: float = 0.5          # m/s², white-acceleration process noise of the position filter
    range_accel_sigma: float = 0.5    # m/s², the same for the distance filter
    initial_speed_sigma: float = 5.0  # m/s, velocity uncertainty of a new track
    confirm_k: int = 3                # hits ...
    confirm_n: int = 15               # ... among the last n analysed frames ...
    confirm_window_s: float = 1.5     # ... within this window confirm a track
    iou_unranged_min: float = 0.3     # an unranged detection joins a track on 2D overlap alone
    class_switch_s: float = 3.0       # a non-alarmable class must lead this long to replace an alarmable one
    miss_timeout_s: float = 2.0
    stationary_miss_timeout_s: float = 30.0
    stationary_speed_mps: float = 0.3
    stationary_exit_factor: float = 1.5
    stationary_s: float = 5.0
    min_approach_mps: float = 0.05
    shape_gate_frac: float = 0.1      # σ per axis the gate adds, as a share of the object's extent
    merge_overlap: float = 0.7        # a coasting track's box this much inside a measured one's (or
                                      # the other way round), same kind, same place: a duplicate


@dataclass(frozen=True)
class TrackState:
    """A track after this frame. ``measured``: a detection (index ``detection``) joined it this
    frame; otherwise it is coasting on its prediction. ``distance_m`` / ``distance_rate_mps`` are
    filtered; ``measured_distance_m`` / ``measured_distance_sigma_m`` are this frame's input (σ
    falling back to the detection's position σ when the distance came without one).
    ``unmeasured``: why this frame's detection could not be ranged ("" when it was). Position and
    velocity are NaN for a track that has never been ranged."""

    track_id: int
    hazard_class: str
    confirmed: bool
    measured: bool
    detection: int | None
    time: float
    first_seen: float
    last_seen: float
    hits: int
    box2d: Box
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    position_sigma_m: float
    speed_mps: float
    stationary: bool
    distance_m: float | None
    distance_rate_mps: float | None
    approach_speed_mps: float | None
    time_to_breach_s: float | None
    measured_distance_m: float | None
    measured_distance_sigma_m: float | None
    element: str | None
    alarmable: bool = True
    alarm_class: str = ""
    unmeasured: str = ""
    floor: Level = Level.NONE
    causes: tuple[str, ...] = ()
    reach_d_low_m: float | None = None
    absorbed: tuple[int, ...] = ()

    def to_measurement(self) -> TrackMeasurement | None:
        """This frame's input to the alarm policy: confirmed alarmable tracks a detection joined
        now, else None. One that could not be ranged goes as unmeasured (distance None, at least
        WARNING, cause ``hazard_unmeasured``), never as nothing."""
        if not (self.confirmed and self.measured and self.alarmable):
            return None
        cls = self.alarm_class or self.hazard_class
        if self.unmeasured or self.measured_distance_m is None:
            return TrackMeasurement(self.track_id, cls, None, None, self.element, self.stationary,
                                    floor=max(self.floor, Level.WARNING),
                                    causes=_add(self.causes, "hazard_unmeasured"),
                                    reach_d_low_m=self.reach_d_low_m, absorbed=self.absorbed)
        return TrackMeasurement(self.track_id, cls, self.measured_distance_m,
                                self.measured_distance_sigma_m, self.element, self.stationary,
                                floor=self.floor, causes=self.causes, reach_d_low_m=self.reach_d_low_m,
                                absorbed=self.absorbed)


class _ConstantVelocity:
    """Independent per-axis constant-velocity Kalman filters (state: position, velocity)."""

    def __init__(self, z: np.ndarray, var: np.ndarray, accel_sigma: float, speed_sigma: float):
        n = z.size
        self.x = np.stack([z, np.zeros(n)], axis=1)
        self.P = np.zeros((n, 2, 2))
        self.P[:, 0, 0] = var
        self.P[:, 1, 1] = speed_sigma ** 2
        self.q = accel_sigma ** 2

    def predicted(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        return self.x @ F.T, F @ self.P @ F.T + Q

    def predict(self, dt: float) -> None:
        if dt > 0:
            self.x, self.P = self.predicted(dt)

    def update(self, z: np.ndarray, var: np.ndarray) -> None:
        S = self.P[:, 0, 0] + var
        K = self.P[:, :, 0] / S[:, None]
        self.x = self.x + K * (z - self.x[:, 0])[:, None]
        self.P = self.P - K[:, :, None] * self.P[:, None, 0, :]


@dataclass
class _Track:
    track_id: int
    pos: _ConstantVelocity | None
    rng: _ConstantVelocity | None
    box: np.ndarray
    box_velocity: np.ndarray
    t: float
    first_seen: float
    last_seen: float
    hits: int = 1
    confirmed: bool = False
    votes: dict[str, float] = field(default_factory=dict)
    hazard_class: str = ""
    still_since: float | None = None
    stationary: bool = False
    detection: int | None = None
    measured_distance: tuple[float | None, float | None] = (None, None)
    element: str | None = None
    history: collections.deque = field(default_factory=collections.deque)  # (t, hit, alarmable hit)
    alarm_of: dict[str, bool] = field(default_factory=dict)
    switch_since: float | None = None
    alarmable: bool = False
    alarm_class: str = ""
    unmeasured: str = ""
    extra: TrackInput | None = None
    absorbed: tuple[int, ...] = ()
    fixed: bool = False      # once a detection of a class that does not drive joined it (sticky)

    def box_at(self, t: float) -> list[float]:
        """The image box moved on by its velocity to time t."""
        return (self.box + self.box_velocity * max(t - self.last_seen, 0.0)).tolist()

    def vote(self, cls: str, score: float, alarmable: bool, t: float, switch_s: float) -> None:
        """Score-weighted class vote. A change away from an alarmable class to one that does not
        alarm waits until the new leader has led for ``switch_s``; any other change is at once."""
        self.alarm_of[cls] = alarmable
        self.votes[cls] = self.votes.get(cls, 0.0) + max(score, 1e-3)
        leader = max(self.votes, key=self.votes.__getitem__)
        if self.votes.get(self.hazard_class, -1.0) >= self.votes[leader]:
            self.switch_since = None
            return
        if self.alarm_of.get(self.hazard_class, True) and not self.alarm_of.get(leader, True):
            if self.switch_since is None:
                self.switch_since = t
            if t - self.switch_since < switch_s - 1e-9:
                return
        self.hazard_class, self.switch_since = leader, None


class Tracker:
    """Frame-driven tracker. ``breach_m(hazard_class)`` is the distance whose crossing is a
    breach (usually the class's ALARM threshold); without it, time to breach is time to contact."""

    def __init__(self, params: TrackerParams = TrackerParams(),
                 breach_m: Callable[[str], float] | None = None, first_id: int = 1):
        self.params = params
        self.breach_m = breach_m
        self._ids = itertools.count(first_id)
        self._tracks: list[_Track] = []

    def update(self, t: float, detections: Sequence[TrackInput]) -> list[TrackState]:
        """Associate this frame's detections; every live track (tentative ones too) after it."""
        p = self.params
        dets = [(i, d) for i, d in enumerate(detections) if _usable_box(d)]
        for tr in self._tracks:
            if tr.pos is not None:
                tr.pos.predict(t - tr.t)
            if tr.rng is not None:
                tr.rng.predict(t - tr.t)
            tr.t = max(tr.t, t)
            tr.detection = None
            tr.absorbed = ()

        # each detection's box and 3D position once, not once per track; the gate's arithmetic
        # in Python floats, in numpy's order (three terms summed left to right)
        placed = {di: (d, np.asarray(d.box2d, dtype=float).tolist(), _placement(d)) for di, d in dets}
        plain = {di: (pos[0].tolist(), _gate_variance(pos[1], d.extent_m, p.shape_gate_frac))
                 for di, (d, _, pos) in placed.items() if pos is not None}
        pairs = []
        for ti, tr in enumerate(self._tracks):
            box = tr.box_at(t)
            if tr.pos is not None:
                tr_x, tr_p = tr.pos.x[:, 0].tolist(), tr.pos.P[:, 0, 0].tolist()
            for di, (d, dbox, position) in placed.items():
                iou = _iou(box, dbox)
                if position is not None and tr.pos is not None:
                    z, var = plain[di]
                    m = math.sqrt(_gate_sum(z, var, tr_x, tr_p))
                    # a one-hit track has no velocity yet: without 2D overlap its 3D gate is
                    # only as tight as the guessed speed, which would chain lone blobs together
                    no_iou_gate = p.gate_no_iou_sigma if tr.hits >= 2 else 0.0
                    if m > p.gate_sigma or (iou < p.iou_min and m > no_iou_gate):
                        continue
                else:  # no 3D position on one side: 2D overlap alone, and a stricter one
                    if iou < p.iou_unranged_min:
                        continue
                    m = p.gate_sigma / 2
                cost = (1.0 - iou) + m / p.gate_sigma
                if d.hazard_class != tr.hazard_class:
                    cost += p.class_penalty
                pairs.append((cost, ti, di))
        used_t: set[int] = set()
        used_d: set[int] = set()
        for _, ti, di in sorted(pairs):
            if ti in used_t or di in used_d:
                continue
            used_t.add(ti)
            used_d.add(di)
            self._join(self._tracks[ti], di, detections[di], t, placed[di][2])
        for di, (d, _, position) in placed.items():
            if di not in used_d:
                self._tracks.append(self._start(di, d, t, position))

        kept = []
        for tr in self._tracks:
            self._evidence(tr, t)
            self._update_stationary(tr, t)
            missed = t - tr.last_seen
            if tr.confirmed:
                timeout = p.stationary_miss_timeout_s if tr.stationary else p.miss_timeout_s
            else:
                timeout = p.confirm_window_s  # while a hit is left in the window it may confirm
            if missed <= timeout:
                kept.append(tr)
        self._tracks = self._merge_duplicates(kept, t)
        return [self._state(tr, t) for tr in self._tracks]

    def _merge_duplicates(self, tracks: list[_Track], t: float) -> list[_Track]:
        """A confirmed track that got no detection this frame, whose predicted box and a measured
        confirmed track's box lie one inside the other (``merge_overlap`` of the smaller), with
        detections of the same kind (machine, person, ...) at a 3D position within the gate, is
        that object again under a second id (two boxes on one machine for a while, then one; a
        relabel that started a new track): it is absorbed. The survivor keeps its alarmability
        and reports the id once (``TrackState.absorbed``), so the alarm policy hands the old
        track's level over to it, to be cleared on evidence, instead of holding it for the lost
        timeout beside a track that reads the same object safe."""
        p = self.params
        live = [tr for tr in tracks if tr.detection is not None and tr.confirmed and tr.pos is not None]
        if not live:
            return tracks
        gone: set[int] = set()
        for tr in tracks:
            if tr.detection is not None or not tr.confirmed or tr.pos is None:
                continue
            box = tr.box_at(t)
            best = None
            for s in live:
                if tr.alarmable and not s.alarmable or id(s) in gone or _kind(tr) != _kind(s):
                    continue
                overlap = _overlap(box, s.box.tolist())
                if overlap < p.merge_overlap:
                    continue
                extent = s.extra.extent_m if s.extra is not None else 0.0
                var = _gate_variance(s.pos.P[:, 0, 0], extent, p.shape_gate_frac)
                m = math.sqrt(_gate_sum(tr.pos.x[:, 0].tolist(), tr.pos.P[:, 0, 0].tolist(), s.pos.x[:, 0].tolist(), var))
                if m <= p.gate_sigma and (best is None or overlap > best[0]):
                    best = (overlap, s)
            if best is not None:
                s = best[1]
                s.absorbed = (*s.absorbed, tr.track_id, *tr.absorbed)
                if tr.alarmable and not s.alarm_class:
                    s.alarm_class = tr.alarm_class
                gone.add(id(tr))
        return [tr for tr in tracks if id(tr) not in gone]

    # -- internals ------------------------------------------------------------------------------
    def _start(self, di: int, d: TrackInput, t: float, position) -> _Track:
        tr = _Track(track_id=next(self._ids), pos=None, rng=None, box=np.asarray(d.box2d, dtype=float),
                    box_velocity=np.zeros(4), t=t, first_seen=t, last_seen=t, hits=0,
                    hazard_class=d.hazard_class)
        self._join(tr, di, d, t, position)
        return tr

    def _join(self, tr: _Track, di: int, d: TrackInput, t: float, position) -> None:
        """``position``: the detection's (z, var) from ``_position``, None when it is not ranged."""
        p = self.params
        if position is not None:
            z, var = position
            if tr.pos is None:
                tr.pos = _ConstantVelocity(z, var, p.accel_sigma, p.initial_speed_sigma)
            else:
                tr.pos.update(z, var)
        box = np.asarray(d.box2d, dtype=float)
        dt = t - tr.last_seen
        if dt > 0:
            tr.box_velocity = 0.5 * tr.box_velocity + 0.5 * (box - tr.box) / dt
        tr.box, tr.last_seen, tr.detection = box, t, di
        tr.hits += 1
        tr.fixed = tr.fixed or d.fixed
        tr.vote(d.hazard_class, d.score, d.alarmable, t, p.class_switch_s)
        tr.extra = d
        self._measure_distance(tr, d, position)

    def _evidence(self, tr: _Track, t: float) -> None:
        """This frame into the track's k-of-n history; confirmation and sticky alarmability."""
        p = self.params
        hit = tr.detection is not None
        alarm_hit = hit and tr.extra is not None and tr.extra.alarmable
        tr.history.append((t, hit, alarm_hit))
        while len(tr.history) > max(p.confirm_n, 1):
            tr.history.popleft()
        recent = [h for h in tr.history if t - h[0] <= p.confirm_window_s + 1e-9]
        if not tr.confirmed and sum(h[1] for h in recent) >= p.confirm_k:
            tr.confirmed = True
        if tr.confirmed and not tr.alarmable:
            # alarmable once its class is, or once alarmable detections alone meet the k-of-n rule
            if tr.alarm_of.get(tr.hazard_class, True) or sum(h[2] for h in recent) >= p.confirm_k:
                tr.alarmable = True
        if tr.alarmable and tr.alarm_of.get(tr.hazard_class, True):
            tr.alarm_class = tr.hazard_class
        elif tr.alarmable and not tr.alarm_class:
            alarm_votes = {c: v for c, v in tr.votes.items() if tr.alarm_of.get(c, True)}
            tr.alarm_class = max(alarm_votes, key=alarm_votes.__getitem__) if alarm_votes else tr.hazard_class

    def _measure_distance(self, tr: _Track, d: TrackInput, position) -> None:
        """Raw distance of this frame and the range filter. σ falls back to the position σ when
        the distance came without one; a non-finite or negative σ, a non-finite distance or an
        unranged detection leaves the frame unmeasured, with the reason."""
        tr.measured_distance, tr.element = (None, None), d.element
        tr.unmeasured = d.unmeasured
        if position is None:
            tr.unmeasured = tr.unmeasured or "no usable position"
            return
        if d.distance_m is None or not math.isfinite(d.distance_m):
            tr.unmeasured = tr.unmeasured or "no finite distance"
            return
        sigma = d.distance_sigma_m
        if sigma is None:
            sigma = float(np.sqrt(np.mean(position[1])))
        elif not math.isfinite(sigma) or sigma < 0:
            tr.unmeasured = tr.unmeasured or f"distance σ is not usable ({sigma})"
            return
        if tr.unmeasured:
            return
        tr.measured_distance = (float(d.distance_m), float(sigma))
        z, var = np.array([float(d.distance_m)]), np.array([max(sigma, 0.05) ** 2])
        if tr.rng is None:
            tr.rng = _ConstantVelocity(z, var, self.params.range_accel_sigma, self.params.initial_speed_sigma)
        else:
            tr.rng.update(z, var)

    def _update_stationary(self, tr: _Track, t: float) -> None:
        p = self.params
        if tr.pos is None:
            tr.still_since, tr.stationary = None, False
            return
        speed = _norm(tr.pos.x[:, 1])
        if speed < p.stationary_speed_mps:
            if tr.still_since is None:
                tr.still_since = t
        elif speed > p.stationary_speed_mps * p.stationary_exit_factor or not tr.stationary:
            tr.still_since = None
        tr.stationary = (tr.confirmed and tr.still_since is not None
                         and t - tr.still_since >= p.stationary_s)

    def _state(self, tr: _Track, t: float) -> TrackState:
        p = self.params
        distance = rate = approach = ttb = None
        if tr.rng is not None:
            distance, rate = float(tr.rng.x[0, 0]), float(tr.rng.x[0, 1])
            approach = -rate
            if approach > p.min_approach_mps:
                breach = self.breach_m(tr.hazard_class) if self.breach_m else 0.0
                ttb = max(distance - breach, 0.0) / approach
        if tr.pos is not None:
            pos, vel = tr.pos.x[:, 0], tr.pos.x[:, 1]
            pos_sigma = math.sqrt(float(np.add.reduce(tr.pos.P[:, 0, 0])) / tr.pos.P.shape[0])
        else:
            pos = vel = np.full(3, math.nan)
            pos_sigma = math.nan
        measured = tr.detection is not None
        x = tr.extra if measured else None
        return TrackState(
            track_id=tr.track_id, hazard_class=tr.hazard_class, confirmed=tr.confirmed,
            measured=tr.detection is not None, detection=tr.detection, time=t,
            first_seen=tr.first_seen, last_seen=tr.last_seen, hits=tr.hits,
            box2d=tuple(tr.box.tolist()), position=tuple(pos.tolist()), velocity=tuple(vel.tolist()),
            position_sigma_m=pos_sigma,
            speed_mps=_norm(vel), stationary=tr.stationary or tr.fixed, distance_m=distance,
            distance_rate_mps=rate, approach_speed_mps=approach, time_to_breach_s=ttb,
            measured_distance_m=tr.measured_distance[0] if tr.detection is not None else None,
            measured_distance_sigma_m=tr.measured_distance[1] if tr.detection is not None else None,
            element=tr.element, alarmable=tr.alarmable, alarm_class=tr.alarm_class,
            unmeasured=tr.unmeasured if measured else "",
            floor=x.floor if x is not None else Level.NONE, causes=tuple(x.causes) if x is not None else (),
            reach_d_low_m=x.reach_d_low_m if x is not None else None, absorbed=tr.absorbed)


def _position(d: TrackInput) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(d.position, dtype=float).reshape(3)
    sigma = np.asarray(d.sigma_m, dtype=float)
    sigma = np.full(3, sigma) if sigma.ndim == 0 else np.broadcast_to(sigma, (3,))
    return z, np.maximum(sigma, 0.05) ** 2


def _usable_box(d: TrackInput) -> bool:
    """A finite box with area: anything else cannot be associated at all."""
    try:
        box = np.asarray(d.box2d, dtype=float).reshape(4)
    except (TypeError, ValueError):
        return False
    return bool(np.all(np.isfinite(box)) and box[2] > box[0] and box[3] > box[1])


def _placement(d: TrackInput) -> tuple[np.ndarray, np.ndarray] | None:
    """``_position`` where it is a finite position with a finite σ (the detection has a place
    in 3D), else None."""
    if d.position is None:
        return None
    try:
        z, var = _position(d)
    except (TypeError, ValueError):
        return None
    return (z, var) if np.isfinite(z).all() and np.isfinite(var).all() else None


def _norm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of a vector (its own formula, √(v·v)), without its dispatch."""
    return math.sqrt(float(v.dot(v)))


def _gate_variance(var: np.ndarray, extent_m: float, frac: float) -> list[float]:
    """A detection's position variance per axis for the association gate: its own, plus the
    share ``frac`` of its extent as a σ (the centre of what is visible moves with the parts in
    view). Only the gate widens; the position filter is updated with the detection's own σ."""
    s = frac * float(extent_m) if math.isfinite(extent_m) and extent_m > 0 else 0.0
    return (np.asarray(var, dtype=float) + s * s).tolist()


def _gate_sum(z: list[float], var: list[float], x: list[float], p: list[float]) -> float:
    """Σ (z − x)² / (p + var) over the three axes: the squared Mahalanobis distance of a
    detection's position from a track's, summed as numpy sums three numbers."""
    total = 0.0
    for zi, vi, xi, pi in zip(z, var, x, p):
        d = zi - xi
        total += d * d / (pi + vi)
    return total


def _add(causes: tuple[str, ...], cause: str) -> tuple[str, ...]:
    return tuple(causes) if cause in causes else (*causes, cause)


def _kind(tr: _Track) -> str:
    return tr.extra.kind if tr.extra is not None else ""


def _intersection(a, b) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return w * h if w > 0 and h > 0 else 0.0


def _overlap(a, b) -> float:
    """Intersection over the smaller box: 1 when one box lies inside the other."""
    inter = _intersection(a, b)
    if inter == 0.0:
        return 0.0
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return float(inter / small) if small > 0 else 0.0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = _intersection(a, b)
    if inter == 0.0:
        return 0.0
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0

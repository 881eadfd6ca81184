"""The register image both Modbus transports serve: the input registers computed from what the
unit publishes (``state`` and ``alarm``), and the holding registers from its config.

Pure: no pymodbus, no sockets, no threads of its own; testable on its own. ``lock`` guards every
read and change (the link's server thread reads while the daemon's thread publishes). The bits
only the link knows (a transport down, a master holding write access) come from ``link_bits``.
"""
from __future__ import annotations

import threading
import time
from functools import partial
from typing import Any, Callable

from pipeline.events import parse_level
from pipeline.finite import finite_or_none

from .. import register_map as rm

MAX_TRACKS = 1000


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


class RegisterImage:
    """Input and holding registers, as ``register_map`` lays them out.

    ``voltage_kv``: the site's line voltage (40015). ``stale_after_s``: without a state for this
    long the heartbeat stops and STATE_STALE is set (None: never stale). ``link_bits(now)``: the
    status bits (30002) the link sets itself, ORed in on every computation. ``link_name``: the
    link's own name in ``state["comms"]["links"]`` (every other link down sets LINK_DOWN).
    """

    def __init__(self, *, voltage_kv: float | None = None, stale_after_s: float | None = 5.0,
                 link_bits: Callable[[float], int] = lambda now: 0, link_name: str = "modbus"):
        self.stale_after_s = stale_after_s
        self.link_name = link_name  # its own entry in state["comms"]["links"] is not "another link"
        self.link_bits = link_bits
        self.lock = threading.RLock()
        self.ir = rm.blank_table(rm.INPUT)
        self.hr = rm.blank_table(rm.HOLDING)
        self.voltage_kv = voltage_kv
        # what the input registers are computed from
        self.heartbeat = 0
        self.faults = 0             # 30002 as the unit's faults set it (link-set bits added on read)
        self.faults2 = 0            # 30025
        self.unit_level = 0
        self.tracks: dict[Any, tuple[str | None, int]] = {}
        self.snapshot: dict[str, Any] = {}
        self.last_seq = 0           # shown in 30013: the newest seq heard of (event or state)
        self.applied_seq = 0        # the newest alarm event applied to the registers
        self.last_time: float | None = None
        self.raise_seq = 0
        self.acked_seq = 0
        self.last_state: float | None = None
        self.recompute()

    def registers(self, table: str) -> list[int]:
        """A copy of one table (``register_map.INPUT`` or ``HOLDING``)."""
        with self.lock:
            return list(self.ir if table == rm.INPUT else self.hr)

    # -- from the unit ---------------------------------------------------------------------------
    def apply_state(self, state: dict[str, Any]) -> None:
        with self.lock:
            names = state.get("faults") or ()
            words = rm.fault_words(names if isinstance(names, (list, tuple)) else (names,))
            faults = words["status"]
            comms = _dict(state.get("comms"))
            if comms.get("storage_ok") is False:
                faults |= 1 << rm.StatusBit.STORAGE_FULL
            if any(not _dict(v).get("connected", True) for k, v in _dict(comms.get("links")).items()
                   if k != self.link_name):
                faults |= 1 << rm.StatusBit.LINK_DOWN
            self.faults = faults
            self.faults2 = words["status2"]
            level = parse_level(state.get("unit_level"), clamp=True, default=None)
            if level is not None:
                self.unit_level = level
            if state.get("track_count") == 0:
                self.tracks.clear()  # nothing tracked: no category can be at a level
            seq = state.get("last_event_seq")
            if isinstance(seq, int) and not isinstance(seq, bool) and seq > self.last_seq:
                self.last_seq = seq
                self.last_time = finite_or_none(state.get("last_event_time"))
            if (kv := finite_or_none(state.get("voltage_kv"))) is not None:
                self.voltage_kv = kv
                rm.put(self.hr, rm.point(rm.HOLDING, "voltage_class_kv"), kv)
            self.snapshot = dict(state)
            self.last_state = time.monotonic()
            self.recompute()

    def apply_alarm(self, event: dict[str, Any]) -> None:
        seq = event.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
            raise ValueError(f"alarm event without a valid seq: {seq!r}")
        level = parse_level(event.get("level"), clamp=True, default=None)
        if level is None:
            raise ValueError(f"alarm event {seq}: bad level {event.get('level')!r}")
        with self.lock:
            if seq <= self.applied_seq:
                return  # a replay of what the registers already show
            self.applied_seq = seq
            if seq >= self.last_seq:
                self.last_seq = seq
                self.last_time = finite_or_none(event.get("time"))
            if event.get("scope") == "unit":
                self.unit_level = level
                previous = parse_level(event.get("previous_level"), clamp=True, default=None)
                if previous is not None and level > previous:
                    self.raise_seq = seq
            elif event.get("scope") == "track":
                tid = event.get("track_id")
                self.tracks.pop(tid, None)
                if level > 0:
                    self.tracks[tid] = (event.get("hazard_class"), level)
                    while len(self.tracks) > MAX_TRACKS:  # a track whose clear never came
                        self.tracks.pop(next(iter(self.tracks)))
            self.recompute()

    def encode_config(self, config: dict[str, Any]) -> None:
        """The holding registers from the unit's effective config."""
        with self.lock:
            rm.encode_config(self.hr, config, self.voltage_kv)

    def tick(self) -> None:
        """Once a second: the heartbeat counts while the unit's state is fresh."""
        with self.lock:
            if not self.stale(time.monotonic()):
                self.heartbeat = (self.heartbeat + 1) & 0xFFFF
            self.recompute()

    # -- computed --------------------------------------------------------------------------------
    def status_bits(self, now: float) -> int:
        bits = self.faults | self.link_bits(now)
        if self.stale(now):
            bits |= 1 << rm.StatusBit.STATE_STALE
        return bits

    def stale(self, now: float) -> bool:
        if self.stale_after_s is None:
            return False
        return self.last_state is None or now - self.last_state > self.stale_after_s

    def alarm_bits(self) -> int:
        bits = 0
        for lvl, bit in ((1, rm.AlarmBit.LEVEL_NOTICE), (2, rm.AlarmBit.LEVEL_WARNING),
                         (3, rm.AlarmBit.LEVEL_ALARM)):
            if self.unit_level >= lvl:
                bits |= 1 << bit
        if self.raise_seq > self.acked_seq:
            bits |= 1 << rm.AlarmBit.UNACKNOWLEDGED
        for hazard_class, lvl in self.tracks.values():
            if lvl >= 2:
                bits |= 1 << rm.class_category(hazard_class)
        return bits

    def recompute(self) -> None:
        """All input registers from the current state (under ``lock``)."""
        s = self.snapshot
        ir = self.ir
        P = partial(rm.point, rm.INPUT)
        now = time.monotonic()
        rm.put(ir, P("heartbeat"), self.heartbeat)
        rm.put(ir, P("status"), self.status_bits(now))
        rm.put(ir, P("unit_level"), self.unit_level)
        rm.put(ir, P("active_alarms"), self.alarm_bits())
        nearest = s.get("nearest") if isinstance(s.get("nearest"), dict) else None
        n = nearest or {}
        distance = finite_or_none(n.get("distance_m"))
        d_low = finite_or_none(n.get("d_low_m"))
        rm.put(ir, P("nearest_distance_m"), distance)
        rm.put(ir, P("nearest_distance_dm"), distance)
        rm.put(ir, P("nearest_d_low_dm"), d_low)
        rm.put(ir, P("nearest_class"), rm.class_code(n.get("hazard_class")) if nearest else None)
        tid = n.get("track_id")
        rm.put(ir, P("nearest_track_id"),
               tid if isinstance(tid, int) and not isinstance(tid, bool) and tid >= 0 else None)
        rm.put(ir, P("track_count"), finite_or_none(s.get("track_count")))
        rm.put(ir, P("last_event_seq"), self.last_seq or None)
        rm.put(ir, P("last_event_time"), self.last_time)
        health = _dict(s.get("health"))
        figure = lambda key: s.get(key, health.get(key))  # noqa: E731
        rm.put(ir, P("fps"), finite_or_none(figure("fps")))
        latency = figure("latency_ms")
        if isinstance(latency, dict):  # Health.snapshot() windowed statistics
            latency = next((latency[k] for k in ("p90", "p50", "max")
                            if finite_or_none(latency.get(k)) is not None), None)
        rm.put(ir, P("latency_ms"), finite_or_none(latency))
        temps = _dict(s.get("temperatures"))
        rm.put(ir, P("cpu_temp"), finite_or_none(temps.get("cpu_c", figure("cpu_temp_c"))))
        rm.put(ir, P("camera_temp"), finite_or_none(temps.get("camera_c", figure("camera_temp_c"))))
        thr = _dict(s.get("thresholds_m"))
        rm.put(ir, P("alarm_threshold_dm"), finite_or_none(thr.get("alarm")))
        rm.put(ir, P("warning_threshold_dm"), finite_or_none(thr.get("warning")))
        rm.put(ir, P("notice_threshold_dm"), finite_or_none(thr.get("notice")))
        rm.put(ir, P("map_version"), rm.MAP_VERSION)
        rm.put(ir, P("status2"), self.faults2)
        rm.put(self.hr, rm.point(rm.HOLDING, "acknowledge"), self.acked_seq)

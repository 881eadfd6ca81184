"""The Modbus register map, as data: one table for Modbus TCP and RTU alike.

Every point is a ``Point``: its table (input registers, FC04, read-only; holding registers,
FC03/06/16), its 0-based wire (PDU) address, its documented 1-based number (30001 + address for
input registers, 40001 + address for holding registers), type, unit, scale, range and meaning.
``docs/modbus.md`` carries the table generated from this module (``python -m comms.register_map``
rewrites it; a test checks the two never drift apart).

Conventions (stated again in the doc):

* each register is big-endian (spec); 32-bit values (u32, f32) take two registers, **high word
  at the lower address** (ABCD);
* a scaled integer holds ``value / scale`` rounded to the nearest integer: a distance of 4.6 m in
  a decimetre register (scale 0.1) reads 46;
* every point has an *n/a* raw value, shown when the quantity is unknown or not applicable.

Pure: no pymodbus, no I/O. The server (comms/modbus/, its image.py) encodes the unit's state with
``encode_*`` and decodes holding-register writes with ``decode_changes``.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, Iterable

from .messages import Fault

MAP_VERSION = 2  # 2: 30025 status2 appended; 30001-30024 unchanged

INPUT = "input"
HOLDING = "holding"
FIRST_NUMBER = {INPUT: 30001, HOLDING: 40001}
WIDTH = {"u16": 1, "i16": 1, "u32": 2, "f32": 2}
RAW_LIMITS = {"u16": (0, 0xFFFF), "i16": (-0x8000, 0x7FFF), "u32": (0, 0xFFFFFFFF)}

F32_NAN = float("nan")  # encoded as 0x7FC0 0x0000 (quiet NaN, the SunSpec "not implemented")


class StatusBit(IntEnum):
    """Bits of the status register (30002); bit 0 is the least significant bit. A bit is set
    while the condition holds; none latches. Names are what the daemon puts in state["faults"]."""

    CAMERA_LOST = 0
    MODEL_FAILED = 1
    CAMERA_MOVED = 2
    LINK_DOWN = 3
    STORAGE_FULL = 4
    IO_BOARD_LOST = 5
    DOOR_OPEN = 6
    TAMPER = 7
    CONFIG_UNVERIFIED_RULE = 8
    CLOCK_UNSYNCED = 9
    TEMPERATURE_HIGH = 10
    STATE_STALE = 11       # set by the Modbus link: no unit state for more than stale_after_s
    WRITES_UNLOCKED = 12   # set by the Modbus link: a master holds write access
    DEPTH_ANCHOR_FAILED = 13
    OTHER_FAULT = 14       # a fault name without a bit of its own (newer software)


STATUS_BIT_TEXT = {
    StatusBit.CAMERA_LOST: "no frames from the camera",
    StatusBit.MODEL_FAILED: "a model failed to load or to run",
    StatusBit.CAMERA_MOVED: "the view no longer matches the calibration (camera knocked or moved)",
    StatusBit.LINK_DOWN: "an outside link is down (Zenoh, IO board, or the other Modbus"
                         " transport: TCP or RTU)",
    StatusBit.STORAGE_FULL: "the state disk is full; alarms still go out live",
    StatusBit.IO_BOARD_LOST: "no answer from the IO board",
    StatusBit.DOOR_OPEN: "cabinet door open",
    StatusBit.TAMPER: "tamper contact or view obstructed",
    StatusBit.CONFIG_UNVERIFIED_RULE: "the clearance rule in use is not a verified rule",
    StatusBit.CLOCK_UNSYNCED: "the unit clock is not synchronised",
    StatusBit.TEMPERATURE_HIGH: "CPU or camera temperature above its limit",
    StatusBit.STATE_STALE: "the unit published no state for more than 5 s: the registers are stale"
                           " and the heartbeat has stopped",
    StatusBit.WRITES_UNLOCKED: "a master (TCP or RTU) holds write access (40001)",
    StatusBit.DEPTH_ANCHOR_FAILED: "the depth map could not be anchored to the site: distances are"
                                   " less certain (wider sigma) until it is",
    StatusBit.OTHER_FAULT: "a fault without a bit of its own in 30002 or 30025 (newer software);"
                           " the unit's log and Zenoh state name it",
}


class StatusBit2(IntEnum):
    """Bits of the second status register (30025), for fault names that found no free bit in
    30002. Same rules: set while the condition holds, none latches, names as in state["faults"]."""

    CONFIG_QUARANTINED = 0
    CONFIG_NOT_APPLIED = 1
    HAZARD_UNMEASURED = 2
    DETECTIONS_CAPPED = 3


STATUS2_BIT_TEXT = {
    StatusBit2.CONFIG_QUARANTINED: "a remote override file was refused at start-up and set aside"
                                   " (`state_dir/overrides.rejected-*.json`): the unit runs on the"
                                   " operator's file; set until an operator clears it"
                                   " (`towerwatch config clear-quarantine`)",
    StatusBit2.CONFIG_NOT_APPLIED: "an accepted and saved config change could not be applied live:"
                                   " the unit runs on the previous values until a later change"
                                   " applies or it restarts",
    StatusBit2.HAZARD_UNMEASURED: "a hazard is in view that cannot be ranged: the unit holds at"
                                  " least WARNING for it (never a silent 'safe'; docs/alarms.md)",
    StatusBit2.DETECTIONS_CAPPED: "a frame reached the per-frame detection cap: objects beyond it"
                                  " were not tracked or ranged",
}

# Link-set bits: the Modbus link sets them itself; a fault name never does.
LINK_BITS = (StatusBit.STATE_STALE, StatusBit.WRITES_UNLOCKED)


def _fault_bit(fault: Fault) -> tuple[str, int]:
    if fault.name in StatusBit2.__members__:
        return "status2", int(StatusBit2[fault.name])
    return "status", int(StatusBit[fault.name])


# each fault (comms.messages.Fault, as in state["faults"]) -> (status register point name, bit):
# the one map; every status bit but the link-set ones is a fault's
FAULT_BITS: dict[Fault, tuple[str, int]] = {f: _fault_bit(f) for f in Fault}
_LINK_BIT_NAMES = frozenset(b.name for b in LINK_BITS)
if {b.name for b in (*StatusBit, *StatusBit2)} - _LINK_BIT_NAMES != set(Fault.__members__):
    raise RuntimeError("register_map: the status bits and comms.messages.Fault disagree")
STATUS_REGISTERS = ("status", "status2")


def fault_words(names: Iterable[Any]) -> dict[str, int]:
    """The status bitfields for a list of fault names: {"status": .., "status2": ..}. A name
    without a bit of its own sets OTHER_FAULT (30002 bit 14); the link-set names (STATE_STALE,
    WRITES_UNLOCKED) are ignored: only the Modbus link itself sets those bits."""
    words = dict.fromkeys(STATUS_REGISTERS, 0)
    for name in names:
        key = str(name).upper()
        if key in _LINK_BIT_NAMES:
            continue
        register, bit = FAULT_BITS.get(key, ("status", int(StatusBit.OTHER_FAULT)))
        words[register] |= 1 << bit
    return words


class AlarmBit(IntEnum):
    """Bits of the active-alarm register (30004). Level bits are cumulative (ALARM sets all three).
    Category bits: some track of that category is at WARNING or above."""

    LEVEL_NOTICE = 0
    LEVEL_WARNING = 1
    LEVEL_ALARM = 2
    UNACKNOWLEDGED = 3     # a unit level rise not yet acknowledged (40002-40003)
    MACHINERY = 4          # cranes, excavators, pump trucks, dump trucks
    PERSON = 5
    AIRBORNE = 6           # kites, balloons, drones, birds
    VEHICLE = 7
    OTHER = 8


ALARM_BIT_TEXT = {
    AlarmBit.LEVEL_NOTICE: "unit level NOTICE or above",
    AlarmBit.LEVEL_WARNING: "unit level WARNING or above",
    AlarmBit.LEVEL_ALARM: "unit level ALARM",
    AlarmBit.UNACKNOWLEDGED: "a rise of the unit level not yet acknowledged (write 40002-40003)",
    AlarmBit.MACHINERY: "machinery (crane, excavator, pump or dump truck) at WARNING or above",
    AlarmBit.PERSON: "a person at WARNING or above",
    AlarmBit.AIRBORNE: "an airborne object (kite, balloon, drone, bird) at WARNING or above",
    AlarmBit.VEHICLE: "another vehicle at WARNING or above",
    AlarmBit.OTHER: "an object of another class at WARNING or above",
}


class EnableBit(IntEnum):
    """Bits of the enables register (40016), a read-only mirror of the operator's file."""

    ZENOH = 0
    MODBUS_TCP = 1
    MODBUS_RTU = 2
    IO_BOARD = 3
    PPCDO = 4
    MODBUS_WRITES = 5      # links.modbus.unlock_code is not 0


ENABLE_BIT_TEXT = {
    EnableBit.ZENOH: "links.zenoh.enabled",
    EnableBit.MODBUS_TCP: "links.modbus_tcp.enabled",
    EnableBit.MODBUS_RTU: "links.modbus_rtu.enabled",
    EnableBit.IO_BOARD: "ioboard.enabled",
    EnableBit.PPCDO: "models.ppcdo set (PPCDO depth refinement on)",
    EnableBit.MODBUS_WRITES: "links.modbus.unlock_code is not 0 (Modbus writes possible)",
}

# Hazard class codes (30009). Detector class names vary with the operator's model manifest; the
# common names map here, anything else is OTHER_CLASS. Category = the active-alarm bit.
NO_CLASS = 0
OTHER_CLASS = 255
HAZARD_CLASSES: tuple[tuple[int, str, tuple[str, ...], AlarmBit], ...] = (
    (1, "mobile_crane", ("crane", "truck_crane", "crane_truck"), AlarmBit.MACHINERY),
    (2, "tower_crane", (), AlarmBit.MACHINERY),
    (3, "excavator", ("digger", "backhoe"), AlarmBit.MACHINERY),
    (4, "concrete_pump", ("pump_truck", "concrete_pump_truck"), AlarmBit.MACHINERY),
    (5, "dump_truck", ("truck", "tipper"), AlarmBit.MACHINERY),
    (6, "person", ("people", "pedestrian", "worker"), AlarmBit.PERSON),
    (7, "kite", (), AlarmBit.AIRBORNE),
    (8, "balloon", (), AlarmBit.AIRBORNE),
    (9, "drone", ("uav",), AlarmBit.AIRBORNE),
    (10, "bird", (), AlarmBit.AIRBORNE),
    (11, "vehicle", ("car", "van", "bus"), AlarmBit.VEHICLE),
    (12, "tree", ("trees", "vegetation"), AlarmBit.OTHER),
)
_CLASS_BY_NAME = {name: (code, cat) for code, main, aliases, cat in HAZARD_CLASSES
                  for name in (main, *aliases)}


def class_code(name: str | None) -> int:
    if not name:
        return NO_CLASS
    return _CLASS_BY_NAME.get(str(name).strip().lower(), (OTHER_CLASS, AlarmBit.OTHER))[0]


def class_category(name: str | None) -> AlarmBit:
    return _CLASS_BY_NAME.get(str(name or "").strip().lower(), (OTHER_CLASS, AlarmBit.OTHER))[1]


@dataclass(frozen=True)
class Point:
    """One documented value: one register, or two for u32/f32."""

    table: str                 # INPUT or HOLDING
    address: int               # 0-based wire (PDU) address of the first register
    name: str
    type: str                  # u16 | i16 | u32 | f32
    description: str
    unit: str = ""
    scale: float = 1.0         # engineering value = raw * scale
    raw_min: int | None = None  # documented range of the raw value (None: the type's limits)
    raw_max: int | None = None
    na: int | float | None = None  # raw value meaning "unknown / not applicable"
    writable: bool = False
    config_key: str | None = None  # holding registers that map to a config key
    command: bool = False      # unlock / acknowledge: written alone, never mixed with others
    bits: str | None = None    # "status" | "status2" | "alarm" | "enables": a bitfield

    @property
    def width(self) -> int:
        return WIDTH[self.type]

    @property
    def number(self) -> int:
        """The documented 1-based register number (30001.. / 40001..)."""
        return FIRST_NUMBER[self.table] + self.address

    @property
    def addresses(self) -> range:
        return range(self.address, self.address + self.width)

    @property
    def access(self) -> str:
        return "R/W" if self.writable else "R"

    def limits(self) -> tuple[int, int] | None:
        if self.type == "f32":
            return None
        lo, hi = RAW_LIMITS[self.type]
        return (lo if self.raw_min is None else self.raw_min,
                hi if self.raw_max is None else self.raw_max)

    # -- encoding ------------------------------------------------------------------------------
    def to_raw(self, value: Any) -> int | float:
        """Engineering value -> raw (scaled, rounded, clipped to the documented range); None or a
        non-finite number -> the n/a value."""
        if self.type == "f32":
            if value is None or isinstance(value, bool):
                return F32_NAN if self.na is None else self.na
            try:
                return float(value)
            except (TypeError, ValueError):
                return F32_NAN if self.na is None else self.na
        if value is None:
            return self.na if self.na is not None else 0
        try:
            scaled = float(value) / self.scale
        except (TypeError, ValueError):
            return self.na if self.na is not None else 0
        if not math.isfinite(scaled):
            return self.na if self.na is not None else 0
        raw = math.floor(scaled + 0.5)
        lo, hi = self.limits()
        return max(lo, min(hi, raw))

    def encode(self, value: Any) -> list[int]:
        """Engineering value -> register words."""
        return self.encode_raw(self.to_raw(value))

    def encode_raw(self, raw: int | float) -> list[int]:
        if self.type == "f32":
            hi, lo = struct.unpack(">HH", struct.pack(">f", float(raw)))
            return [hi, lo]
        raw = int(raw)
        if self.type == "u16":
            return [raw & 0xFFFF]
        if self.type == "i16":
            return [raw & 0xFFFF]
        return [(raw >> 16) & 0xFFFF, raw & 0xFFFF]

    def decode_raw(self, words: Iterable[int]) -> int | float:
        """Register words -> raw value (signed for i16)."""
        w = list(words)
        if len(w) != self.width:
            raise ValueError(f"{self.name}: expected {self.width} registers, got {len(w)}")
        if self.type == "f32":
            return struct.unpack(">f", struct.pack(">HH", w[0], w[1]))[0]
        if self.type == "u16":
            return w[0]
        if self.type == "i16":
            return w[0] - 0x10000 if w[0] & 0x8000 else w[0]
        return (w[0] << 16) | w[1]

    def decode(self, words: Iterable[int]) -> float | int | None:
        """Register words -> engineering value; the n/a value -> None."""
        raw = self.decode_raw(words)
        if self.type == "f32":
            return None if math.isnan(raw) else raw
        if self.na is not None and raw == self.na:
            return None
        if self.scale == 1.0:
            return raw
        return round(raw * self.scale, 6)


# -- the map -------------------------------------------------------------------------------------
def _ir(address: int, name: str, type_: str, description: str, **kw: Any) -> Point:
    return Point(INPUT, address, name, type_, description, **kw)


def _hr(address: int, name: str, type_: str, description: str, **kw: Any) -> Point:
    return Point(HOLDING, address, name, type_, description, **kw)


INPUT_POINTS: tuple[Point, ...] = (
    _ir(0, "heartbeat", "u16", "+1 every second while the unit publishes its state; wraps 65535 -> 0."
        " Stops when the unit is stale (status bit STATE_STALE): a master that sees no change"
        " for 10 s should treat the unit as lost"),
    _ir(1, "status", "u16", "status bitfield, see Status bits", bits="status"),
    _ir(2, "unit_level", "u16", "unit alarm level: 0 NONE, 1 NOTICE, 2 WARNING, 3 ALARM",
        raw_min=0, raw_max=3),
    _ir(3, "active_alarms", "u16", "active-alarm bitfield, see Active-alarm bits", bits="alarm"),
    _ir(4, "nearest_distance_m", "f32", "distance of the nearest hazard to its nearest site element"
        " (the track that sets the unit level, else the nearest tracked object); NaN = no hazard",
        unit="m"),
    _ir(6, "nearest_distance_dm", "i16", "the same, int16 decimetres (clipped to 32766);"
        " 32767 = no hazard", unit="m", scale=0.1, raw_min=0, raw_max=32766, na=32767),
    _ir(7, "nearest_d_low_dm", "i16", "its conservative distance d_low = d - k_sigma * sigma that"
        " alarms are judged on; 32767 = no hazard", unit="m", scale=0.1, raw_min=-32767,
        raw_max=32766, na=32767),
    _ir(8, "nearest_class", "u16", "hazard class code of the nearest hazard, see Hazard class"
        " codes; 0 = no hazard", raw_min=0, raw_max=255, na=0),
    _ir(9, "nearest_track_id", "u32", "track id of the nearest hazard; 4294967295 = no hazard",
        raw_max=0xFFFFFFFE, na=0xFFFFFFFF),
    _ir(11, "track_count", "u16", "number of objects tracked now"),
    _ir(12, "last_event_seq", "u32", "sequence number of the last alarm event (unit-unique,"
        " increasing, not contiguous); 0 = none yet", na=0),
    _ir(14, "last_event_time", "u32", "capture time of the last alarm event, Unix epoch seconds"
        " (UTC); 0 = none yet", unit="s", na=0),
    _ir(16, "fps", "u16", "frames processed per second", unit="1/s", scale=0.01),
    _ir(17, "latency_ms", "u16", "capture-to-decision latency; 65535 = unknown", unit="ms",
        raw_max=0xFFFE, na=0xFFFF),
    _ir(18, "cpu_temp", "i16", "CPU temperature; -32768 = unknown", unit="°C", scale=0.1,
        raw_min=-0x7FFF, na=-0x8000),
    _ir(19, "camera_temp", "i16", "camera chip temperature; -32768 = unknown", unit="°C",
        scale=0.1, raw_min=-0x7FFF, na=-0x8000),
    _ir(20, "alarm_threshold_dm", "u16", "ALARM threshold in force (from the clearance rule or"
        " 40004); 0 = unknown", unit="m", scale=0.1, na=0),
    _ir(21, "warning_threshold_dm", "u16", "WARNING threshold in force; 0 = unknown", unit="m",
        scale=0.1, na=0),
    _ir(22, "notice_threshold_dm", "u16", "NOTICE threshold in force; 0 = unknown", unit="m",
        scale=0.1, na=0),
    _ir(23, "map_version", "u16", f"version of this register map (now {MAP_VERSION})"),
    _ir(24, "status2", "u16", "second status bitfield, see Status bits 2 (map version 2 on)",
        bits="status2"),
)

HOLDING_POINTS: tuple[Point, ...] = (
    _hr(0, "unlock", "u16", "write the unlock code (links.modbus.unlock_code) to allow writes from"
        " this master (TCP: its IP address; RTU: the line) for links.modbus.unlock_timeout_s;"
        " write 0 to lock again. Reads the seconds of write access left (0 = locked), never the"
        " code", unit="s", writable=True, command=True),
    _hr(1, "acknowledge", "u32", "write the sequence number of the last alarm event you have seen"
        " (30013-30014) to acknowledge it and every earlier one; reads the acknowledged sequence"
        " number. Needs no unlock: it changes no setting and silences nothing", writable=True,
        command=True),
    _hr(3, "alarm_threshold_dm", "u16", "explicit unit-wide ALARM threshold; 0 = not set (the"
        " clearance rule's value applies; a set value cannot be unset over Modbus)", unit="m",
        scale=0.1, raw_min=1, raw_max=10000, na=0, writable=True,
        config_key="alarm.thresholds.alarm_m"),
    _hr(4, "warning_threshold_dm", "u16", "explicit WARNING threshold (>= ALARM's); 0 = not set",
        unit="m", scale=0.1, raw_min=1, raw_max=10000, na=0, writable=True,
        config_key="alarm.thresholds.warning_m"),
    _hr(5, "notice_threshold_dm", "u16", "explicit NOTICE threshold (>= WARNING's); 0 = not set",
        unit="m", scale=0.1, raw_min=1, raw_max=10000, na=0, writable=True,
        config_key="alarm.thresholds.notice_m"),
    _hr(6, "raise_time_ds", "u16", "time below a threshold before the level rises", unit="s",
        scale=0.1, raw_min=0, raw_max=600, writable=True, config_key="alarm.raise_s"),
    _hr(7, "clear_time_ds", "u16", "time above threshold + hysteresis before the level falls",
        unit="s", scale=0.1, raw_min=0, raw_max=6000, writable=True, config_key="alarm.clear_s"),
    _hr(8, "hysteresis_dm", "u16", "hysteresis added to a threshold before a level falls",
        unit="m", scale=0.1, raw_min=0, raw_max=100, writable=True,
        config_key="alarm.hysteresis_m"),
    _hr(9, "warning_margin_dm", "u16", "WARNING = clearance + this (when no explicit threshold)",
        unit="m", scale=0.1, raw_min=0, raw_max=500, writable=True,
        config_key="alarm.warning_margin_m"),
    _hr(10, "notice_margin_dm", "u16", "NOTICE = clearance + this (>= the WARNING margin)",
        unit="m", scale=0.1, raw_min=0, raw_max=1000, writable=True,
        config_key="alarm.notice_margin_m"),
    _hr(11, "k_sigma_x100", "u16", "alarms judge d_low = d - k_sigma * sigma", scale=0.01,
        raw_min=0, raw_max=500, writable=True, config_key="alarm.k_sigma"),
    _hr(12, "lost_time_ds", "u16", "a moving track unseen this long is lost (its level falls)",
        unit="s", scale=0.1, raw_min=0, raw_max=6000, writable=True, config_key="alarm.lost_s"),
    _hr(13, "lost_stationary_time_ds", "u16", "the same for a stationary track (a parked crane"
        " stays a hazard while hidden)", unit="s", scale=0.1, raw_min=0, raw_max=36000,
        writable=True, config_key="alarm.lost_stationary_s"),
    _hr(14, "voltage_class_kv", "u16", "line voltage class of the site (read-only; the site file)",
        unit="kV", raw_min=0, raw_max=1200, na=0),
    _hr(15, "enables", "u16", "enabled features, see Enable bits (read-only; the operator's file,"
        " changed only there with a restart)", bits="enables"),
)

POINTS: tuple[Point, ...] = INPUT_POINTS + HOLDING_POINTS
TABLE_SIZE = {t: max(p.address + p.width for p in POINTS if p.table == t) for t in (INPUT, HOLDING)}
BY_NAME = {(p.table, p.name): p for p in POINTS}


def point(table: str, name: str) -> Point:
    return BY_NAME[(table, name)]


def points_at(table: str, address: int, count: int) -> list[Point]:
    """The points overlapping ``count`` registers from ``address``."""
    end = address + count
    return [p for p in POINTS if p.table == table and p.address < end and address < p.address + p.width]


def check_map() -> None:
    """The map's own invariants: no overlaps, no gaps (one block per table), unique names."""
    for table in (INPUT, HOLDING):
        used: dict[int, str] = {}
        for p in (p for p in POINTS if p.table == table):
            for a in p.addresses:
                if a in used:
                    raise AssertionError(f"{table} {a}: {p.name} overlaps {used[a]}")
                used[a] = p.name
        if sorted(used) != list(range(TABLE_SIZE[table])):
            raise AssertionError(f"{table}: gaps in the map")
    names = [(p.table, p.name) for p in POINTS]
    if len(set(names)) != len(names):
        raise AssertionError("duplicate point names")


check_map()


# -- the image of a table ------------------------------------------------------------------------
def blank_table(table: str) -> list[int]:
    regs = [0] * TABLE_SIZE[table]
    for p in POINTS:
        if p.table == table:
            regs[p.address:p.address + p.width] = p.encode(None)
    if table == INPUT:
        put(regs, point(INPUT, "map_version"), MAP_VERSION)
    return regs


def put(regs: list[int], p: Point, value: Any) -> None:
    regs[p.address:p.address + p.width] = p.encode(value)


def get(regs: list[int], p: Point) -> float | int | None:
    return p.decode(regs[p.address:p.address + p.width])


def config_value(config: dict[str, Any], key: str) -> Any:
    cursor: Any = config
    for part in key.split("."):
        if not isinstance(cursor, dict):
            return None
        cursor = cursor.get(part)
    return cursor


def enables_bits(config: dict[str, Any]) -> int:
    links = config.get("links", {})
    flags = {
        EnableBit.ZENOH: links.get("zenoh", {}).get("enabled"),
        EnableBit.MODBUS_TCP: links.get("modbus_tcp", {}).get("enabled"),
        EnableBit.MODBUS_RTU: links.get("modbus_rtu", {}).get("enabled"),
        EnableBit.IO_BOARD: config.get("ioboard", {}).get("enabled"),
        EnableBit.PPCDO: bool(config.get("models", {}).get("ppcdo")),
        EnableBit.MODBUS_WRITES: bool(links.get("modbus", {}).get("unlock_code")),
    }
    return sum(1 << bit for bit, on in flags.items() if on)


def encode_config(regs: list[int], config: dict[str, Any], voltage_kv: float | None) -> None:
    """Fill the holding-register image from the effective config (the command registers are
    left alone)."""
    for p in HOLDING_POINTS:
        if p.config_key:
            put(regs, p, config_value(config, p.config_key))
    put(regs, point(HOLDING, "voltage_class_kv"), voltage_kv)
    put(regs, point(HOLDING, "enables"), enables_bits(config))


class WriteRefused(Exception):
    """A holding-register write that cannot be applied; ``code`` is the Modbus exception code."""

    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code = code
        self.reason = reason


ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_FAILURE, DEVICE_BUSY = 1, 2, 3, 4, 6


def split_write(address: int, values: list[int]) -> list[tuple[Point, list[int]]]:
    """The points a holding-register write covers, each with its words. Refuses (ILLEGAL_ADDRESS)
    a write outside the map, one splitting a 32-bit point, one to a read-only point, and one that
    mixes a command register (unlock, acknowledge) with anything else."""
    count = len(values)
    if count < 1 or address < 0 or address + count > TABLE_SIZE[HOLDING]:
        raise WriteRefused(ILLEGAL_ADDRESS, f"registers {address}..{address + count - 1} are not in the map")
    covered = points_at(HOLDING, address, count)
    out: list[tuple[Point, list[int]]] = []
    for p in covered:
        if p.address < address or p.address + p.width > address + count:
            raise WriteRefused(ILLEGAL_ADDRESS, f"{p.name} ({p.number}) takes {p.width} registers:"
                                                " write them together")
        if not p.writable:
            raise WriteRefused(ILLEGAL_ADDRESS, f"{p.name} ({p.number}) is read-only")
        out.append((p, values[p.address - address:p.address - address + p.width]))
    if any(p.command for p, _ in out) and len(out) > 1:
        raise WriteRefused(ILLEGAL_ADDRESS, "unlock and acknowledge are written alone")
    return out


def decode_changes(parts: list[tuple[Point, list[int]]], current: list[int]) -> dict[str, Any]:
    """Config changes (dotted key -> engineering value) for the config points of a write, leaving
    out registers written with the value they already hold (a master writing back a block it read
    must not pin every key as an override). No range check here: the config validator judges."""
    changes: dict[str, Any] = {}
    for p, words in parts:
        if not p.config_key:
            continue
        if words == current[p.address:p.address + p.width]:
            continue
        raw = p.decode_raw(words)
        value = raw * p.scale
        changes[p.config_key] = round(value, 6) if p.scale != 1.0 else raw
    return changes


# -- the documentation ---------------------------------------------------------------------------
DOC_BEGIN = "<!-- register-map:begin (generated by `python -m comms.register_map`; do not edit) -->"
DOC_END = "<!-- register-map:end -->"


def _fmt(v: float) -> str:
    return f"{v:g}"


def _range(p: Point) -> str:
    if p.type == "f32":
        return "≥ 0"
    if p.bits:
        return "bits"
    lo, hi = p.limits()
    if p.scale == 1.0:
        return f"{lo}..{hi}"
    return f"{lo}..{hi} ({_fmt(lo * p.scale)}..{_fmt(hi * p.scale)} {p.unit})".replace(" )", ")")


def _na(p: Point) -> str:
    if p.type == "f32":
        return "NaN"
    return "" if p.na is None else str(p.na)


def _bits_table(title: str, enum: type[IntEnum], text: dict) -> list[str]:
    lines = [f"#### {title}", "", "| bit | mask | name | set while |", "|---|---|---|---|"]
    for b in enum:
        lines.append(f"| {int(b)} | 0x{1 << int(b):04X} | {b.name} | {text[b]} |")
    return lines + [""]


def markdown_table() -> str:
    """The generated part of docs/modbus.md."""
    lines = [DOC_BEGIN, ""]
    for table, title in ((INPUT, "Input registers (FC04, read-only)"),
                         (HOLDING, "Holding registers (FC03 read, FC06/FC16 write)")):
        lines += [f"### {title}", "",
                  "| number | wire address | name | type | unit | scale | raw range | n/a | R/W |"
                  " config key | description |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for p in (p for p in POINTS if p.table == table):
            num = f"{p.number}" if p.width == 1 else f"{p.number}-{p.number + 1}"
            addr = f"{p.address} (0x{p.address:04X})" if p.width == 1 else \
                f"{p.address}-{p.address + 1} (0x{p.address:04X})"
            key = f"`{p.config_key}`" if p.config_key else ""
            lines.append(f"| {num} | {addr} | {p.name} | {p.type} | {p.unit} | {_fmt(p.scale)} | "
                         f"{_range(p)} | {_na(p)} | {p.access} | {key} | {p.description} |")
        lines.append("")
    lines += _bits_table("Status bits (30002)", StatusBit, STATUS_BIT_TEXT)
    lines += _bits_table("Status bits 2 (30025)", StatusBit2, STATUS2_BIT_TEXT)
    lines += _bits_table("Active-alarm bits (30004)", AlarmBit, ALARM_BIT_TEXT)
    lines += _bits_table("Enable bits (40016)", EnableBit, ENABLE_BIT_TEXT)
    lines += ["#### Hazard class codes (30009)", "", "| code | class | also | active-alarm bit |",
              "|---|---|---|---|", "| 0 | (no hazard) | | |"]
    for code, main, aliases, cat in HAZARD_CLASSES:
        lines.append(f"| {code} | {main} | {', '.join(aliases)} | {cat.name} |")
    lines += [f"| {OTHER_CLASS} | any other class | | OTHER |", "", DOC_END]
    return "\n".join(lines)


DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "modbus.md"


def render_doc(text: str) -> str:
    """``text`` with its generated section replaced by the current map."""
    start, end = text.find(DOC_BEGIN), text.find(DOC_END)
    if start < 0 or end < start:
        raise ValueError(f"the doc has no {DOC_BEGIN!r} ... {DOC_END!r} section")
    return text[:start] + markdown_table() + text[end + len(DOC_END):]


def main() -> None:
    DOC_PATH.write_text(render_doc(DOC_PATH.read_text(encoding="utf-8")), encoding="utf-8")
    print(f"wrote the register map into {DOC_PATH}")


if __name__ == "__main__":
    main()

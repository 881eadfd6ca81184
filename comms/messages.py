"""The messages between the unit and the outside, typed: what the daemon builds and every link
sends (docs/zenoh.md is their wire format; docs/architecture.md §2 where they come from).

* ``SCHEMAS``: every schema id the unit writes, in one table; ``TOPIC_SCHEMAS`` the id of each
  bus topic's payload.
* ``UnitState`` (topic ``state``), ``ConfigChangeEvent`` (topic ``config``) and ``ObjectsMessage``
  (topic ``objects``), each with ``to_dict`` (exactly the JSON object on the wire, keys in wire
  order) and ``from_dict``. The alarm event is ``pipeline.events.AlarmEvent``: the policy makes it.
* ``Fault``: every fault name a unit reports in ``state["faults"]``; ``comms/register_map.py``
  maps each to its Modbus status bit (``FAULT_BITS``), once.

Pure: no sockets, no files.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields
from typing import Any

from pipeline.events import EVENT_SCHEMA

SCHEMAS: dict[str, str] = {
    "alarm": EVENT_SCHEMA,                          # pipeline.events.AlarmEvent
    "config_change": "towerwatch.config_change/1",  # ConfigChangeEvent
    "state": "towerwatch.state/1",                  # UnitState
    "objects": "towerwatch.objects/1",              # ObjectsMessage
    "config": "towerwatch.config/1",                # answer of the config queryable
    "events": "towerwatch.events/1",                # answer of the events queryable (metadata)
    "error": "towerwatch.error/1",                  # a refused query
}
# bus topic -> schema id of its payload
TOPIC_SCHEMAS: dict[str, str] = {"alarm": SCHEMAS["alarm"], "config": SCHEMAS["config_change"],
                                 "state": SCHEMAS["state"], "objects": SCHEMAS["objects"]}


class Fault(enum.StrEnum):
    """A fault, as named in ``state["faults"]``. A fault is a state, set while it holds."""

    CAMERA_LOST = "CAMERA_LOST"
    MODEL_FAILED = "MODEL_FAILED"
    CAMERA_MOVED = "CAMERA_MOVED"
    LINK_DOWN = "LINK_DOWN"
    STORAGE_FULL = "STORAGE_FULL"
    IO_BOARD_LOST = "IO_BOARD_LOST"
    DOOR_OPEN = "DOOR_OPEN"
    TAMPER = "TAMPER"
    CONFIG_UNVERIFIED_RULE = "CONFIG_UNVERIFIED_RULE"
    CLOCK_UNSYNCED = "CLOCK_UNSYNCED"
    TEMPERATURE_HIGH = "TEMPERATURE_HIGH"
    DEPTH_ANCHOR_FAILED = "DEPTH_ANCHOR_FAILED"
    OTHER_FAULT = "OTHER_FAULT"
    CONFIG_QUARANTINED = "CONFIG_QUARANTINED"
    CONFIG_NOT_APPLIED = "CONFIG_NOT_APPLIED"
    HAZARD_UNMEASURED = "HAZARD_UNMEASURED"
    DETECTIONS_CAPPED = "DETECTIONS_CAPPED"


# The faults perception reports in FrameResult.faults (pipeline names them as text).
FRAME_FAULTS = (Fault.CAMERA_MOVED, Fault.DEPTH_ANCHOR_FAILED, Fault.HAZARD_UNMEASURED,
                Fault.DETECTIONS_CAPPED)


def _check_schema(data: Any, kind: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ValueError(f"expected a {kind} object, got {type(data).__name__}")
    if data.get("schema") != SCHEMAS[kind]:
        raise ValueError(f"schema: expected {SCHEMAS[kind]!r}, got {data.get('schema')!r}")
    return data


@dataclass
class UnitState:
    """The unit's status, published about once a second on ``state``. Field order is wire order;
    the bus adds ``comms`` (its links and outbox) as it publishes."""

    site_id: str
    unit_id: str
    time: float
    faults: list[str]
    unit_level: int
    unit_level_name: str
    nearest: dict[str, Any] | None
    track_count: int
    hazard_unmeasured: list[int]
    last_event_seq: int | None
    last_event_time: float | None
    fps: float | None
    latency_ms: Any
    temperatures: dict[str, Any]
    thresholds_m: dict[str, Any]
    rule: dict[str, Any]
    voltage_kv: float
    source: dict[str, Any]
    health: dict[str, Any]
    config: dict[str, Any]
    comms: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "comms"}
        out["schema"] = SCHEMAS["state"]
        if self.comms is not None:
            out["comms"] = self.comms
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "UnitState":
        """Parse ``to_dict`` output; raises ValueError naming the first missing key."""
        _check_schema(data, "state")
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data:
                if f.name == "comms":
                    continue
                raise ValueError(f"{f.name}: required key is missing")
            values[f.name] = data[f.name]
        return cls(**values)


@dataclass
class ConfigChangeEvent:
    """An accepted config change, published (stored first) on ``config``: who changed what, with
    each key's old and new value (``comms.config_store.ConfigChange.as_dict``)."""

    seq: int
    time: float
    site_id: str
    unit_id: str
    source: str
    changes: dict[str, dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMAS["config_change"], "seq": self.seq, "time": self.time,
                "site_id": self.site_id, "unit_id": self.unit_id, "source": self.source,
                "changes": self.changes}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ConfigChangeEvent":
        _check_schema(data, "config_change")
        missing = [f.name for f in fields(cls) if f.name not in data]
        if missing:
            raise ValueError(f"{missing[0]}: required key is missing")
        if not isinstance(data["seq"], int) or isinstance(data["seq"], bool) or data["seq"] < 1:
            raise ValueError(f"seq: expected a positive integer, got {data['seq']!r}")
        return cls(**{f.name: data[f.name] for f in fields(cls)})


@dataclass
class ObjectsMessage:
    """One frame's tracks, best effort on ``objects`` (``FrameResult.as_dict()["tracks"]``)."""

    seq: int
    t: float
    tracks: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMAS["objects"], "seq": self.seq, "t": self.t, "tracks": self.tracks}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ObjectsMessage":
        _check_schema(data, "objects")
        missing = [k for k in ("seq", "t", "tracks") if k not in data]
        if missing:
            raise ValueError(f"{missing[0]}: required key is missing")
        if not isinstance(data["tracks"], list):
            raise ValueError(f"tracks: expected a list, got {type(data['tracks']).__name__}")
        return cls(data["seq"], data["t"], data["tracks"])

"""The typed messages (comms/messages.py): each round-trips through its dict, and the fault map
covers every status bit once."""
from __future__ import annotations

import json

import pytest

import comms.register_map as rm
from comms.messages import SCHEMAS, TOPIC_SCHEMAS, ConfigChangeEvent, Fault, ObjectsMessage, UnitState
from comms.outbox import kind_of


def unit_state() -> UnitState:
    return UnitState(site_id="s", unit_id="u", time=1.7e9, faults=[Fault.CAMERA_MOVED], unit_level=2,
                     unit_level_name="WARNING", nearest=None, track_count=1, hazard_unmeasured=[],
                     last_event_seq=4, last_event_time=1.7e9, fps=12.5, latency_ms={"p50": 40.0},
                     temperatures={"cpu_c": None, "camera_c": None},
                     thresholds_m={"alarm": 4.57, "warning": 6.57, "notice": 9.57},
                     rule={"id": "osha", "verified": True, "status": "verified"}, voltage_kv=110.0,
                     source={"connected": True, "frames": 9, "drops": 0, "reconnects": 0},
                     health={}, config={})


def test_state_round_trips_with_the_keys_in_wire_order() -> None:
    d = unit_state().to_dict()
    assert list(d)[:3] == ["site_id", "unit_id", "time"] and list(d)[-1] == "schema"
    assert d["schema"] == SCHEMAS["state"] and json.loads(json.dumps(d))["faults"] == ["CAMERA_MOVED"]
    assert UnitState.from_dict(d) == unit_state()
    with_comms = {**d, "comms": {"links": {}}}
    assert UnitState.from_dict(with_comms).to_dict() == with_comms
    with pytest.raises(ValueError, match="fps"):
        UnitState.from_dict({k: v for k, v in d.items() if k != "fps"})


def test_config_change_and_objects_round_trip() -> None:
    ev = ConfigChangeEvent(3, 1.7e9, "s", "u", "zenoh", {"alarm.raise_s": {"old": 0.5, "new": 1.0}})
    d = ev.to_dict()
    assert list(d) == ["schema", "seq", "time", "site_id", "unit_id", "source", "changes"]
    assert ConfigChangeEvent.from_dict(d) == ev and kind_of(d) == "config_change"
    with pytest.raises(ValueError, match="seq"):
        ConfigChangeEvent.from_dict({**d, "seq": 0})
    obj = ObjectsMessage(7, 1.7e9, [{"id": 1}])
    assert ObjectsMessage.from_dict(obj.to_dict()) == obj
    with pytest.raises(ValueError, match="schema"):
        ObjectsMessage.from_dict({**obj.to_dict(), "schema": SCHEMAS["state"]})
    assert set(TOPIC_SCHEMAS.values()) <= set(SCHEMAS.values())


def test_every_fault_has_one_status_bit() -> None:
    assert set(rm.FAULT_BITS) == set(Fault) and len(set(rm.FAULT_BITS.values())) == len(Fault)
    assert rm.fault_words([Fault.CONFIG_QUARANTINED]) == {"status": 0, "status2": 1}

"""Modbus TCP and RTU: a real pymodbus server (ModbusLink) against real clients (pymodbus,
mbpoll, raw sockets) on 127.0.0.1 and a pty pair. Every test is bounded: short client timeouts,
no retries, the link stopped in a finalizer."""
from __future__ import annotations

import asyncio
import json
import logging
import random
import re
import shutil
import socket
import struct
import subprocess
import time
from functools import partial
from pathlib import Path

import pytest
from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException

from comms import register_map as rm
from comms.config_store import ConfigStore
from comms.modbus.link import ModbusLink
from pipeline.schema import ConfigError
from pipeline.unit_config import leaves
from pipeline.unit_config import ModbusRtuSection, ModbusSection, ModbusTcpSection

from modbus_helpers import (UNLOCK_CODE, PtyLine, StoreServices, expect, free_port, mbap,
                            read_answer, read_answers, write_unit_config)

N_CONFIG = sum(1 for p in rm.HOLDING_POINTS if p.config_key)  # 40004.. one register each
DT = ModbusTcpClient.DATATYPE
DATATYPE = {"u16": DT.UINT16, "i16": DT.INT16, "u32": DT.UINT32, "f32": DT.FLOAT32}
UNIT = 1


# -- fixtures ------------------------------------------------------------------------------------
@pytest.fixture
def store(tmp_path: Path) -> ConfigStore:
    s = ConfigStore(write_unit_config(tmp_path))
    s.apply({"alarm.clear_s": 4.0}, source="setup")  # so that overrides.json exists to compare
    return s


@pytest.fixture
def services(store: ConfigStore) -> StoreServices:
    return StoreServices(store)


@pytest.fixture
def make_link(services: StoreServices):
    links: list[ModbusLink] = []

    def make(*, tcp: bool = True, rtu_port: str | None = None, modbus: ModbusSection | None = None,
             rtu_unit: int = 7, **kw) -> tuple[ModbusLink, int]:
        port = free_port()
        tcp_section = ModbusTcpSection(True, "127.0.0.1", port, UNIT) if tcp else None
        rtu_section = (ModbusRtuSection(True, rtu_port, 19200, "N", 1, rtu_unit)
                       if rtu_port else None)
        link = ModbusLink(tcp_section, rtu_section,
                          modbus or services.store.config.links.modbus, voltage_kv=110, **kw)
        links.append(link)
        link.start(services)
        assert link.connected(), "the servers are listening when start() returns"
        return link, port

    yield make
    for link in links:
        link.stop()


@pytest.fixture
def client():
    clients: list = []

    def connect(port: int) -> ModbusTcpClient:
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        assert c.connect()
        clients.append(c)
        return c

    yield connect
    for c in clients:
        c.close()


def files(store: ConfigStore) -> tuple[bytes, bytes]:
    return store.overrides_path.read_bytes(), store.audit_path.read_bytes()


def no_tracebacks(caplog) -> None:
    bad = [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    assert not bad, f"tracebacks in the log: {[r.getMessage()[:300] for r in bad]}"


KNOWN_STATE = {
    "faults": ["CAMERA_MOVED", "CONFIG_UNVERIFIED_RULE", "NOT_A_FAULT", "CONFIG_QUARANTINED",
               "HAZARD_UNMEASURED"],
    "unit_level": 2,
    "nearest": {"distance_m": 7.25, "d_low_m": 6.13, "hazard_class": "excavator", "track_id": 17},
    "track_count": 3,
    "fps": 14.5,
    "latency_ms": 85,
    "temperatures": {"cpu_c": 55.3, "camera_c": -4.2},
    "thresholds_m": {"alarm": 4.6, "warning": 6.6, "notice": 9.6},
}
TRACK_EVENT = {"seq": 40, "time": 1765432099.0, "scope": "track", "track_id": 17,
               "hazard_class": "excavator", "level": "WARNING", "previous_level": "NOTICE"}
UNIT_EVENT = {"seq": 41, "time": 1765432100.2, "scope": "unit", "track_id": 17,
              "hazard_class": "excavator", "level": 2, "previous_level": 1}

EXPECTED = {  # engineering values the client must decode after KNOWN_STATE and the two events
    (rm.INPUT, "status"): (1 << rm.StatusBit.CAMERA_MOVED) | (1 << rm.StatusBit.CONFIG_UNVERIFIED_RULE)
                          | (1 << rm.StatusBit.OTHER_FAULT),
    (rm.INPUT, "status2"): (1 << rm.StatusBit2.CONFIG_QUARANTINED) | (1 << rm.StatusBit2.HAZARD_UNMEASURED),
    (rm.INPUT, "unit_level"): 2,
    (rm.INPUT, "active_alarms"): 0b11011,  # NOTICE, WARNING, UNACKNOWLEDGED, MACHINERY
    (rm.INPUT, "nearest_distance_m"): 7.25,
    (rm.INPUT, "nearest_distance_dm"): 7.3,
    (rm.INPUT, "nearest_d_low_dm"): 6.1,
    (rm.INPUT, "nearest_class"): 3,
    (rm.INPUT, "nearest_track_id"): 17,
    (rm.INPUT, "track_count"): 3,
    (rm.INPUT, "last_event_seq"): 41,
    (rm.INPUT, "last_event_time"): 1765432100,
    (rm.INPUT, "fps"): 14.5,
    (rm.INPUT, "latency_ms"): 85,
    (rm.INPUT, "cpu_temp"): 55.3,
    (rm.INPUT, "camera_temp"): -4.2,
    (rm.INPUT, "alarm_threshold_dm"): 4.6,
    (rm.INPUT, "warning_threshold_dm"): 6.6,
    (rm.INPUT, "notice_threshold_dm"): 9.6,
    (rm.INPUT, "map_version"): rm.MAP_VERSION,
    (rm.HOLDING, "unlock"): 0,
    (rm.HOLDING, "acknowledge"): 0,
    (rm.HOLDING, "alarm_threshold_dm"): 0,     # not set: the rule applies
    (rm.HOLDING, "warning_threshold_dm"): 0,
    (rm.HOLDING, "notice_threshold_dm"): 0,
    (rm.HOLDING, "raise_time_ds"): 0.5,
    (rm.HOLDING, "clear_time_ds"): 4.0,
    (rm.HOLDING, "hysteresis_dm"): 0.5,
    (rm.HOLDING, "warning_margin_dm"): 2.0,
    (rm.HOLDING, "notice_margin_dm"): 5.0,
    (rm.HOLDING, "k_sigma_x100"): 2.0,
    (rm.HOLDING, "lost_time_ds"): 10.0,
    (rm.HOLDING, "lost_stationary_time_ds"): 60.0,
    (rm.HOLDING, "voltage_class_kv"): 110,
    (rm.HOLDING, "enables"): (1 << rm.EnableBit.ZENOH) | (1 << rm.EnableBit.MODBUS_TCP)
                             | (1 << rm.EnableBit.MODBUS_WRITES),
}


def publish_known(link: ModbusLink) -> None:
    assert link.publish("alarm", TRACK_EVENT)
    assert link.publish("alarm", UNIT_EVENT)
    assert link.publish("state", KNOWN_STATE)


def read_point(c, p: rm.Point, device_id: int = UNIT):
    """Read one documented point with the documented function code, type and scale, decoding
    with pymodbus' own converter (independent of register_map's)."""
    fn = c.read_input_registers if p.table == rm.INPUT else c.read_holding_registers
    rr = fn(p.address, count=p.width, device_id=device_id)
    assert not rr.isError(), f"{p.number} {p.name}: {rr}"
    raw = c.convert_from_registers(rr.registers, DATATYPE[p.type])
    return raw if p.scale == 1.0 else raw * p.scale


def check_every_point(c, device_id: int = UNIT) -> None:
    assert set(EXPECTED) | {(rm.INPUT, "heartbeat")} == {(p.table, p.name) for p in rm.POINTS}, \
        "EXPECTED must cover every documented point"
    for p in rm.POINTS:
        value = read_point(c, p, device_id)
        if p.name == "heartbeat":
            assert 0 <= value <= 0xFFFF
            continue
        assert value == pytest.approx(EXPECTED[(p.table, p.name)], abs=1e-6), f"{p.number} {p.name}"


def unlock(c, code: int = UNLOCK_CODE, device_id: int = UNIT) -> None:
    rr = c.write_register(0, code, device_id=device_id)
    assert not rr.isError(), rr


# -- the map and its document --------------------------------------------------------------------
def test_doc_matches_the_map():
    text = rm.DOC_PATH.read_text(encoding="utf-8")
    assert rm.render_doc(text) == text, "docs/modbus.md is stale: run python -m comms.register_map"
    for p in rm.POINTS:
        assert f"| {p.number}" in text and p.name in text


def test_map_is_consistent():
    rm.check_map()
    for p in rm.POINTS:
        assert p.number == (30001 if p.table == rm.INPUT else 40001) + p.address
        if p.type != "f32":
            lo, hi = p.limits()
            for value in (lo, hi):
                assert p.decode_raw(p.encode_raw(value)) == value
    p = rm.point(rm.INPUT, "nearest_distance_m")
    assert p.encode(21.5) == [16812, 0], "float32 ABCD: high word first"
    assert p.decode(p.encode(None)) is None
    dm = rm.point(rm.INPUT, "nearest_distance_dm")
    assert dm.encode(None) == [32767] and dm.encode(9999.0) == [32766] and dm.encode(4.64) == [46]
    assert rm.point(rm.INPUT, "cpu_temp").encode(-12.3) == [(-123) & 0xFFFF]


def test_every_live_alarm_setting_has_a_register(store: ConfigStore):
    """A new live setting under [alarm] needs a holding register (or a line here saying why
    not), so the map cannot silently fall behind the config."""
    not_over_modbus = {"alarm.clearance_rule",  # a rule name, not a number
                       "alarm.by_class"}         # per-class tables: Zenoh or the operator's file
    live = {k for k, _ in leaves(store.config.as_dict()) if k.startswith("alarm.")}
    assert live - not_over_modbus == {p.config_key for p in rm.HOLDING_POINTS if p.config_key}
    config = [p for p in rm.HOLDING_POINTS if p.config_key]
    assert [p.address for p in config] == list(range(3, 3 + N_CONFIG)), "one contiguous block"


@pytest.mark.parametrize("p", [p for p in rm.HOLDING_POINTS if p.config_key], ids=lambda p: p.name)
def test_documented_ranges_are_the_validators(store: ConfigStore, p: rm.Point):
    """The raw range in the doc is exactly what the one validator accepts."""
    companions = {"alarm.warning_margin_m": {"alarm.notice_margin_m": 100.0},
                  "alarm.notice_margin_m": {"alarm.warning_margin_m": 0.0}}.get(p.config_key, {})
    lo, hi = p.limits()
    for raw in (lo, hi):
        store.validate({p.config_key: raw * p.scale, **companions})
    for raw in (lo - 1, hi + 1):
        if 0 <= raw <= 0xFFFF:
            with pytest.raises(ConfigError):
                store.validate({p.config_key: raw * p.scale, **companions})


# -- TCP -----------------------------------------------------------------------------------------
def test_tcp_client_reads_every_documented_register(make_link, client, caplog):
    link, port = make_link()
    publish_known(link)
    c = client(port)
    check_every_point(c)
    # one block read of each table gives the same words as the point reads
    ir = c.read_input_registers(0, count=rm.TABLE_SIZE[rm.INPUT], device_id=UNIT).registers
    hr = c.read_holding_registers(0, count=rm.TABLE_SIZE[rm.HOLDING], device_id=UNIT).registers
    assert ir[1:] == link.registers(rm.INPUT)[1:] and hr == link.registers(rm.HOLDING)
    no_tracebacks(caplog)


def test_no_hazard_reads_as_the_documented_na_values(make_link, client):
    link, port = make_link()
    link.publish("state", {"unit_level": 0, "nearest": None})
    c = client(port)
    P = lambda name: rm.point(rm.INPUT, name)  # noqa: E731
    rr = c.read_input_registers(0, count=rm.TABLE_SIZE[rm.INPUT], device_id=UNIT).registers
    words = lambda name: rr[P(name).address:P(name).address + P(name).width]  # noqa: E731
    assert words("nearest_distance_m") == [0x7FC0, 0]        # NaN
    assert words("nearest_distance_dm") == [32767] and words("nearest_d_low_dm") == [32767]
    assert words("nearest_class") == [0] and words("nearest_track_id") == [0xFFFF, 0xFFFF]
    assert words("cpu_temp") == [0x8000] and words("latency_ms") == [0xFFFF]
    assert words("last_event_seq") == [0, 0]


def test_state_in_the_shapes_the_daemon_produces(make_link, client):
    """Health.snapshot() figures at top level or under "health", the bus's "comms" entry."""
    link, port = make_link()
    c = client(port)
    link.publish("state", {"health": {"fps": 9.87, "latency_ms": {"n": 5, "p50": 80.0, "p90": 120.4},
                                      "cpu_temp_c": 61.04, "camera_temp_c": 48.0},
                           "faults": ["DEPTH_ANCHOR_FAILED", "IO_BOARD_LOST"],
                           "comms": {"storage_ok": False,
                                     "links": {"modbus": {"connected": True},
                                               "zenoh": {"connected": False}}}})
    P = partial(rm.point, rm.INPUT)
    assert read_point(c, P("fps")) == pytest.approx(9.87)
    assert read_point(c, P("latency_ms")) == 120
    assert read_point(c, P("cpu_temp")) == pytest.approx(61.0)
    assert read_point(c, P("camera_temp")) == pytest.approx(48.0)
    bits = rm.StatusBit
    assert read_point(c, P("status")) == sum(1 << b for b in (bits.DEPTH_ANCHOR_FAILED, bits.IO_BOARD_LOST,
                                                             bits.STORAGE_FULL, bits.LINK_DOWN))
    link.publish("state", {"cpu_temp_c": -5.0, "latency_ms": 33, "faults": []})
    assert read_point(c, P("cpu_temp")) == pytest.approx(-5.0) and read_point(c, P("latency_ms")) == 33
    assert read_point(c, P("status")) == 0


def test_heartbeat_counts_once_a_second(make_link, client):
    link, port = make_link()
    c = client(port)
    link.publish("state", KNOWN_STATE)
    first = c.read_input_registers(0, count=1, device_id=UNIT).registers[0]
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.3:
        link.publish("state", KNOWN_STATE)
        time.sleep(0.25)
    second = c.read_input_registers(0, count=1, device_id=UNIT).registers[0]
    assert 2 <= (second - first) & 0xFFFF <= 3


def test_heartbeat_stops_and_stale_bit_sets_without_state(make_link, client):
    link, port = make_link(heartbeat_s=0.05, stale_after_s=0.3)
    c = client(port)
    status = rm.point(rm.INPUT, "status")
    assert read_point(c, status) & (1 << rm.StatusBit.STATE_STALE), "stale before any state"
    for _ in range(6):
        link.publish("state", KNOWN_STATE)
        time.sleep(0.05)
    counting = read_point(c, rm.point(rm.INPUT, "heartbeat"))
    assert counting > 0 and not read_point(c, status) & (1 << rm.StatusBit.STATE_STALE)
    time.sleep(0.6)
    frozen = read_point(c, rm.point(rm.INPUT, "heartbeat"))
    time.sleep(0.2)
    assert read_point(c, rm.point(rm.INPUT, "heartbeat")) == frozen
    assert read_point(c, status) & (1 << rm.StatusBit.STATE_STALE)


def test_unlock_then_write_goes_through_the_one_config_path(make_link, client, store, services):
    link, port = make_link()
    c = client(port)
    before = files(store)
    rr = c.write_register(3, 46, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 1, "locked: ILLEGAL_FUNCTION"
    assert files(store) == before and not services.calls
    rr = c.write_register(0, 4321, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 3, "wrong code: ILLEGAL_DATA_VALUE"
    unlock(c)
    left = c.read_holding_registers(0, count=1, device_id=UNIT).registers[0]
    assert 55 <= left <= 60
    assert read_point(c, rm.point(rm.INPUT, "status")) & (1 << rm.StatusBit.WRITES_UNLOCKED)
    rr = c.write_register(3, 46, device_id=UNIT)
    assert not rr.isError(), rr
    assert store.config.alarm.thresholds.alarm_m == pytest.approx(4.6)
    assert json.loads(store.overrides_path.read_text())["alarm"]["thresholds"] == {"alarm_m": 4.6}
    audit = json.loads(store.audit_path.read_text().splitlines()[-1])
    assert audit["source"] == "modbus-tcp"
    assert audit["changes"] == {"alarm.thresholds.alarm_m": {"old": None, "new": 4.6}}
    assert c.read_holding_registers(3, count=1, device_id=UNIT).registers == [46]
    # raise/clear time, hysteresis, k_sigma in one FC16 write
    assert not c.write_registers(6, [10, 55, 7], device_id=UNIT).isError()
    a = store.config.alarm
    assert (a.raise_s, a.clear_s, a.hysteresis_m) == pytest.approx((1.0, 5.5, 0.7))
    assert services.calls[-1] == ({"alarm.raise_s": 1.0, "alarm.clear_s": 5.5,
                                   "alarm.hysteresis_m": 0.7}, "modbus-tcp")
    # lock again
    unlock(c, 0)
    rr = c.write_register(3, 50, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 1


def test_out_of_range_write_is_illegal_data_value_and_changes_nothing(make_link, client, store):
    link, port = make_link()
    c = client(port)
    unlock(c)
    assert not c.write_register(3, 46, device_id=UNIT).isError()  # so that 0 (unset) is a change
    before = files(store)
    hr_before = c.read_holding_registers(3, count=N_CONFIG, device_id=UNIT).registers
    for address, value in ((3, 0), (3, 10001), (6, 601), (7, 6001), (8, 101), (11, 501),
                           (12, 6001), (13, 36001),
                           (9, 60)):  # 9: warning margin 6 m above the notice margin 5 m
        rr = c.write_register(address, value, device_id=UNIT)
        assert rr.isError() and rr.exception_code == 3, (address, value, rr)
    assert files(store) == before
    assert c.read_holding_registers(3, count=N_CONFIG, device_id=UNIT).registers == hr_before


def test_multi_register_write_is_all_or_nothing(make_link, client, store, services):
    link, port = make_link()
    c = client(port)
    unlock(c)
    before = files(store)
    rr = c.write_registers(3, [46, 40, 96], device_id=UNIT)  # WARNING below ALARM
    assert rr.isError() and rr.exception_code == 3
    rr = c.write_registers(6, [10, 20, 999], device_id=UNIT)  # the last one out of range
    assert rr.isError() and rr.exception_code == 3
    voltage = rm.point(rm.HOLDING, "voltage_class_kv").address
    rr = c.write_registers(voltage - 2, [300, 600, 110], device_id=UNIT)  # ends on a read-only one
    assert rr.isError() and rr.exception_code == 2
    assert files(store) == before and services.calls[-1][0] == {"alarm.raise_s": 1.0,
                                                                 "alarm.clear_s": 2.0,
                                                                 "alarm.hysteresis_m": 99.9}
    assert store.config.alarm.raise_s == 0.5
    assert not c.write_registers(3, [46, 66, 96], device_id=UNIT).isError()
    t = store.config.alarm.thresholds
    assert (t.alarm_m, t.warning_m, t.notice_m) == pytest.approx((4.6, 6.6, 9.6))
    assert len(store.audit_path.read_text().splitlines()) == len(before[1].splitlines()) + 1


def test_a_write_a_listener_would_refuse_is_an_exception_and_changes_nothing(make_link, client, store,
                                                                             services):
    """Checks registered by the unit's listeners run inside validation, before the save: over
    Modbus such a refusal is exception 03 and overrides.json stays byte-identical. (No holding
    register can make the clearance-rule selection fail: the rule and the voltage are not
    writable, and an explicit threshold cannot be unset; so a listener's check stands in.)"""
    def policy_check(cfg):
        if cfg.alarm.hysteresis_m > cfg.alarm.warning_margin_m:
            raise ConfigError([f"alarm.hysteresis_m: {cfg.alarm.hysteresis_m:g} m is more than the "
                               f"WARNING margin {cfg.alarm.warning_margin_m:g} m"])
    store.add_check(policy_check)
    link, port = make_link()
    c = client(port)
    unlock(c)
    before = files(store)
    hr_before = c.read_holding_registers(3, count=N_CONFIG, device_id=UNIT).registers
    rr = c.write_register(rm.point(rm.HOLDING, "hysteresis_dm").address, 30, device_id=UNIT)  # 3 m > 2 m
    assert rr.isError() and rr.exception_code == 3, rr
    assert services.calls[-1][0] == {"alarm.hysteresis_m": 3.0}, "it reached the validator"
    assert files(store) == before and store.config.alarm.hysteresis_m == 0.5
    assert c.read_holding_registers(3, count=N_CONFIG, device_id=UNIT).registers == hr_before
    assert not c.write_register(rm.point(rm.HOLDING, "hysteresis_dm").address, 15, device_id=UNIT).isError()
    assert store.config.alarm.hysteresis_m == pytest.approx(1.5)


def test_config_faults_have_their_own_status2_bits(make_link, client):
    """The fault names the config store publishes map to 30025, generic over state["faults"]."""
    link, port = make_link()
    c = client(port)
    P = partial(rm.point, rm.INPUT)
    link.publish("state", {"faults": ["CONFIG_QUARANTINED"]})
    assert read_point(c, P("status2")) == 1 << rm.StatusBit2.CONFIG_QUARANTINED
    assert not read_point(c, P("status")) & (1 << rm.StatusBit.OTHER_FAULT), "a bit of its own"
    link.publish("state", {"faults": ["CONFIG_NOT_APPLIED", "DETECTIONS_CAPPED", "CAMERA_LOST"]})
    assert read_point(c, P("status2")) == (1 << rm.StatusBit2.CONFIG_NOT_APPLIED) | (
        1 << rm.StatusBit2.DETECTIONS_CAPPED)
    assert read_point(c, P("status")) == 1 << rm.StatusBit.CAMERA_LOST
    link.publish("state", {"faults": ["STATE_STALE", "WRITES_UNLOCKED"]})
    assert read_point(c, P("status2")) == 0 and read_point(c, P("status")) == 0, \
        "the link's own bits are never set by a fault name"
    link.publish("state", {"faults": []})
    assert read_point(c, P("status2")) == 0


def test_every_fault_name_has_one_bit():
    assert set(rm.FAULT_BITS) >= {"CONFIG_QUARANTINED", "CONFIG_NOT_APPLIED", "HAZARD_UNMEASURED",
                                  "DETECTIONS_CAPPED", "CAMERA_LOST", "OTHER_FAULT"}
    assert len(set(rm.FAULT_BITS.values())) == len(rm.FAULT_BITS)
    assert all(b in rm.STATUS2_BIT_TEXT for b in rm.StatusBit2)
    assert max(rm.StatusBit2) < 16 and rm.fault_words(["no_such"]) == {
        "status": 1 << rm.StatusBit.OTHER_FAULT, "status2": 0}


def test_writing_back_what_was_read_pins_nothing(make_link, client, store, services):
    link, port = make_link()
    c = client(port)
    unlock(c)
    block = c.read_holding_registers(3, count=N_CONFIG, device_id=UNIT).registers
    before = files(store)
    assert not c.write_registers(3, block, device_id=UNIT).isError()
    assert files(store) == before and not services.calls
    block[1] = 70  # change one register in the block: only that key becomes an override
    assert not c.write_registers(4, block[1:], device_id=UNIT).isError()
    assert services.calls == [({"alarm.thresholds.warning_m": 7.0}, "modbus-tcp")]


def test_address_rules(make_link, client, store):
    link, port = make_link()
    c = client(port)
    unlock(c)
    before = files(store)
    voltage = rm.point(rm.HOLDING, "voltage_class_kv").address
    size = rm.TABLE_SIZE[rm.HOLDING]
    for write in (lambda: c.write_register(voltage, 220, device_id=UNIT),      # read-only
                  lambda: c.write_register(voltage + 1, 1, device_id=UNIT),
                  lambda: c.write_register(size, 1, device_id=UNIT),           # past the map
                  lambda: c.write_register(1, 0, device_id=UNIT),              # half of a u32
                  lambda: c.write_registers(0, [UNLOCK_CODE, 0, 0], device_id=UNIT),  # mixed
                  lambda: c.write_registers(2, [0, 46], device_id=UNIT)):
        rr = write()
        assert rr.isError() and rr.exception_code == 2, rr
    for read in (lambda: c.read_input_registers(rm.TABLE_SIZE[rm.INPUT], count=1, device_id=UNIT),
                 lambda: c.read_holding_registers(size - 4, count=5, device_id=UNIT)):
        rr = read()
        assert rr.isError() and rr.exception_code == 2, rr
    assert files(store) == before


def test_unlock_times_out(make_link, client, store):
    link, port = make_link(modbus=ModbusSection(unlock_code=UNLOCK_CODE, unlock_timeout_s=1.0))
    c = client(port)
    unlock(c)
    assert not c.write_register(3, 46, device_id=UNIT).isError()
    time.sleep(1.1)
    before = files(store)
    rr = c.write_register(3, 50, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 1
    assert files(store) == before and c.read_holding_registers(0, count=1, device_id=UNIT).registers == [0]


def test_writes_disabled_when_unlock_code_is_zero(make_link, client, store):
    link, port = make_link(modbus=ModbusSection(unlock_code=0))
    c = client(port)
    before = files(store)
    for code in (0x0001, 0xFFFF):
        rr = c.write_register(0, code, device_id=UNIT)
        assert rr.isError() and rr.exception_code == 1
    rr = c.write_register(3, 46, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 1
    assert not c.write_register(0, 0, device_id=UNIT).isError(), "locking is always allowed"
    assert files(store) == before


def test_wrong_codes_lock_the_unlock_register_out(make_link, client):
    link, port = make_link()
    c = client(port)
    codes = [c.write_register(0, 1000 + i, device_id=UNIT).exception_code for i in range(5)]
    assert codes == [3] * 5
    rr = c.write_register(0, UNLOCK_CODE, device_id=UNIT)
    assert rr.isError() and rr.exception_code == 6, "locked out: SERVER_DEVICE_BUSY"


def test_acknowledge(make_link, client):
    acks = []
    link, port = make_link(on_acknowledge=lambda seq, source: acks.append((seq, source)))
    publish_known(link)
    c = client(port)
    alarms = rm.point(rm.INPUT, "active_alarms")
    assert read_point(c, alarms) & (1 << rm.AlarmBit.UNACKNOWLEDGED)
    ack = rm.point(rm.HOLDING, "acknowledge")
    rr = c.write_registers(1, ack.encode(42), device_id=UNIT)
    assert rr.isError() and rr.exception_code == 3, "not issued yet"
    assert not c.write_registers(1, ack.encode(41), device_id=UNIT).isError()
    assert not read_point(c, alarms) & (1 << rm.AlarmBit.UNACKNOWLEDGED)
    assert read_point(c, ack) == 41 and acks == [(41, "modbus-tcp")]
    link.publish("alarm", {**UNIT_EVENT, "seq": 43, "level": 3, "previous_level": 2})
    assert read_point(c, alarms) & (1 << rm.AlarmBit.UNACKNOWLEDGED)
    assert read_point(c, rm.point(rm.INPUT, "unit_level")) == 3
    link.publish("alarm", {**UNIT_EVENT, "seq": 42})  # an older event replayed: ignored
    assert read_point(c, rm.point(rm.INPUT, "unit_level")) == 3


def test_events_behind_the_state_still_apply_and_tracks_clear(make_link, client):
    """The state may already name a newer seq (a config event, a backlog still being resent):
    an alarm event the registers have not applied yet is still applied."""
    link, port = make_link()
    c = client(port)
    link.publish("state", {**KNOWN_STATE, "last_event_seq": 50, "last_event_time": 1765432200.0})
    publish_known(link)  # events 40 and 41 arrive after it
    alarms = rm.point(rm.INPUT, "active_alarms")
    assert read_point(c, alarms) & (1 << rm.AlarmBit.MACHINERY)
    assert read_point(c, rm.point(rm.INPUT, "last_event_seq")) == 50
    link.publish("alarm", {**TRACK_EVENT, "seq": 51, "level": 0, "reason": "lost"})
    assert not read_point(c, alarms) & (1 << rm.AlarmBit.MACHINERY)
    link.publish("alarm", {**TRACK_EVENT, "seq": 52, "track_id": 18, "hazard_class": "kite"})
    assert read_point(c, alarms) & (1 << rm.AlarmBit.AIRBORNE)
    link.publish("state", {**KNOWN_STATE, "track_count": 0})
    assert not read_point(c, alarms) & (1 << rm.AlarmBit.AIRBORNE), "no track, no category"


def test_config_changed_elsewhere_shows_in_holding_registers(make_link, client, store):
    link, port = make_link()
    c = client(port)
    store.apply({"alarm.raise_s": 2.5}, source="zenoh")
    link.publish("config", {"source": "zenoh"})
    assert c.read_holding_registers(6, count=1, device_id=UNIT).registers == [25]


def test_unknown_unit_id_gets_an_exception_not_a_traceback(make_link, client, caplog):
    caplog.set_level(logging.DEBUG)
    link, port = make_link()
    c = client(port)
    for unit in (0, 2, 247, 255):
        rr = c.read_input_registers(0, count=2, device_id=unit)
        assert rr.isError() and rr.exception_code == 0x0B, (unit, rr)
        rr = c.write_register(0, UNLOCK_CODE, device_id=unit)
        assert rr.isError() and rr.exception_code == 0x0B
    assert not c.read_input_registers(0, count=2, device_id=UNIT).isError()
    no_tracebacks(caplog)


def test_unsupported_and_malformed_requests_over_raw_tcp(make_link, caplog):
    caplog.set_level(logging.DEBUG)
    link, port = make_link()
    cases = [  # pdu, expected answer: function code, exception code
        (bytes([1, 0, 0, 0, 8]), 0x81, 1),                      # read coils
        (bytes([8, 0, 4, 0, 0]), 0x88, 1),                      # diagnostics: force listen only
        (bytes([0x2B, 0x0E, 1, 0]), 0xAB, 1),                   # read device identification
        (bytes([0x17, 0, 0, 0, 1, 0, 3, 0, 1, 2, 0, 1]), 0x97, 1),  # read/write multiple
        (bytes([0x83, 2]), 0x83, 1),                            # an exception PDU as a request
        (bytes([3, 0, 0, 0, 0]), 0x83, 3),                      # count 0
        (bytes([4, 0, 0, 0, 126]), 0x84, 3),                    # count > 125
        (bytes([3, 0]), 0x83, 3),                               # too short
        (bytes([16, 0, 3, 0, 2, 3, 0, 46, 0]), 0x90, 3),        # byte count mismatch
    ]
    for i, (pdu, fc, code) in enumerate(cases):
        with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
            frame = mbap(100 + i, UNIT, pdu)
            s.sendall(frame)
            answer = read_answer(s)
        assert answer[:2] == frame[:2] and answer[6] == UNIT, (pdu, answer)
        assert (answer[7], answer[8]) == (fc, code), (pdu.hex(), answer.hex())
        assert expect(frame).codes == (code,)
    no_tracebacks(caplog)


def test_pipelined_requests_are_all_answered_in_order(make_link):
    link, port = make_link()
    frames = [mbap(500 + i, UNIT, struct.pack(">BHH", 4 if i % 2 else 3, 0, 1 + i)) for i in range(8)]
    frames.insert(3, mbap(600, 9, struct.pack(">BHH", 4, 0, 1)))      # another unit id
    frames.insert(5, mbap(601, UNIT, struct.pack(">BHH", 4, 0, 0)))   # count 0
    with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
        s.sendall(b"".join(frames))  # one segment
        answers = read_answers(s, len(frames))
    assert len(answers) == len(frames)
    for frame, answer in zip(frames, answers):
        want = expect(frame)
        assert answer[:2] == frame[:2] and answer[7] == want.fc, (frame.hex(), answer.hex())
        if want.kind == "ok":
            assert answer[8] == 2 * want.count
        else:
            assert answer[8] in want.codes


def test_start_stop_are_bounded_and_stop_is_idempotent(services):
    port = free_port()
    link = ModbusLink(ModbusTcpSection(True, "127.0.0.1", port, UNIT), None, ModbusSection())
    assert not link.publish("state", KNOWN_STATE), "not started: the link is down"
    t0 = time.monotonic()
    link.start(services)
    assert link.connected() and link.publish("state", KNOWN_STATE)
    link.stop()
    link.stop()
    assert time.monotonic() - t0 < 3.0
    assert not link.connected() and not link.publish("state", KNOWN_STATE)
    with socket.socket() as s:  # the port is free again
        s.bind(("127.0.0.1", port))
    with pytest.raises(RuntimeError):
        link.start(services)
    ModbusLink(None, None, ModbusSection()).stop()  # never started


def test_busy_port_is_retried_not_fatal(services, client, caplog):
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    port = blocker.getsockname()[1]
    link = ModbusLink(ModbusTcpSection(True, "127.0.0.1", port, UNIT), None, ModbusSection(),
                      retry_s=0.1)
    woken = []
    link.on_reconnect = lambda: woken.append(True)  # what the bus does
    try:
        link.start(services)
        assert not link.connected() and not woken
        assert any("cannot serve" in r.getMessage() for r in caplog.records)
        blocker.close()
        deadline = time.monotonic() + 3
        while not link.connected() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.connected() and woken == [True], "the bus is told to flush what we missed"
        assert not client(port).read_input_registers(0, count=1, device_id=UNIT).isError()
    finally:
        blocker.close()
        link.stop()
    no_tracebacks(caplog)


# -- mbpoll (Debian package mbpoll) --------------------------------------------------------------
def mbpoll(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["mbpoll", *args], capture_output=True, text=True, timeout=10)


@pytest.mark.skipif(shutil.which("mbpoll") is None,
                    reason="mbpoll not installed (Debian: apt-get install -y mbpoll)")
def test_mbpoll_reads_heartbeat_and_writes_a_threshold_after_unlock(make_link, store):
    link, port = make_link()
    for _ in range(3):
        link.publish("state", KNOWN_STATE)
        time.sleep(0.4)
    base = ["-m", "tcp", "-p", str(port), "-a", str(UNIT), "-1", "-o", "1"]
    r = mbpoll(*base, "-t", "3", "-r", "1", "-c", "1", "127.0.0.1")
    assert r.returncode == 0, r.stderr
    heartbeat = int(re.search(r"^\[1\]:\s+(\d+)", r.stdout, re.M).group(1))
    assert heartbeat >= 1
    r = mbpoll(*base, "-t", "3:float", "-B", "-r", "5", "127.0.0.1")
    assert r.returncode == 0 and float(re.search(r"^\[5\]:\s+(\S+)", r.stdout, re.M).group(1)) == 7.25
    r = mbpoll(*base, "-t", "4", "-r", "4", "127.0.0.1", "46")
    assert r.returncode != 0 and "Illegal function" in r.stderr, "locked"
    assert store.config.alarm.thresholds.alarm_m is None
    r = mbpoll(*base, "-t", "4", "-r", "1", "127.0.0.1", str(UNLOCK_CODE))
    assert r.returncode == 0, r.stderr
    r = mbpoll(*base, "-t", "4", "-r", "4", "127.0.0.1", "46")
    assert r.returncode == 0, r.stderr
    assert store.config.alarm.thresholds.alarm_m == pytest.approx(4.6)
    r = mbpoll(*base, "-t", "4", "-r", "4", "127.0.0.1", "20000")
    assert r.returncode != 0 and "Illegal data value" in r.stderr
    r = mbpoll(*base, "-t", "4", "-r", "4", "127.0.0.1")
    assert r.returncode == 0 and re.search(r"^\[4\]:\s+46$", r.stdout, re.M), r.stdout


# -- RTU over a pty pair -------------------------------------------------------------------------
def test_rtu_over_a_pty_serves_the_same_map(make_link, store, caplog):
    caplog.set_level(logging.DEBUG)
    with PtyLine() as line:
        link, port = make_link(rtu_port=line.server_port, rtu_unit=7)
        publish_known(link)
        c = ModbusSerialClient(line.client_port, framer=FramerType.RTU, baudrate=19200,
                               parity="N", stopbits=1, timeout=0.5, retries=0)
        assert c.connect()
        try:
            check_every_point(c, device_id=7)
            # unlocking TCP does not unlock RTU
            tcp = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
            tcp.connect()
            unlock(tcp)
            tcp.close()
            rr = c.write_register(3, 46, device_id=7)
            assert rr.isError() and rr.exception_code == 1
            unlock(c, device_id=7)
            assert not c.write_registers(3, [46, 66], device_id=7).isError()
            assert json.loads(store.audit_path.read_text().splitlines()[-1])["source"] == "modbus-rtu"
            assert store.config.alarm.thresholds.warning_m == pytest.approx(6.6)
            rr = c.write_register(3, 20000, device_id=7)
            assert rr.isError() and rr.exception_code == 3
            # another slave's address and broadcast: silence on a shared line
            for other in (1, 9):
                t0 = time.monotonic()
                with pytest.raises(ModbusException):
                    rr = c.read_input_registers(0, count=2, device_id=other)
                    raise AssertionError(f"unit {other} answered: {rr}")
                assert time.monotonic() - t0 < 2
            assert not c.read_input_registers(0, count=2, device_id=7).isError(), "still answering"
        finally:
            c.close()
            link.stop()
    no_tracebacks(caplog)


def rtu_frame(pdu: bytes, uid: int) -> bytes:
    from pymodbus.framer.rtu import FramerRTU
    frame = bytes([uid]) + pdu
    return frame + FramerRTU.compute_CRC(frame).to_bytes(2, "big")


def test_rtu_line_noise_and_other_slaves_get_no_answer(make_link, store, caplog):
    """Garbage, bad CRCs, unsupported function codes and requests for other slaves or broadcast
    never get an answer on the line; a proper request after them is answered (a master's usual
    retry may be needed once in a while: RTU resynchronises on the next clean frame)."""
    import serial

    with PtyLine() as line:
        link, _ = make_link(tcp=False, rtu_port=line.server_port, rtu_unit=7)
        before = files(store)
        good = rtu_frame(struct.pack(">BHH", 4, 0, 2), 7)
        rng = random.Random(7)
        with serial.Serial(line.client_port, 19200, timeout=0.2) as port:
            port.write(good)
            assert port.read(9)[:3] == bytes([7, 4, 4])
            retried = 0
            for group in range(25):
                for i in range(12):
                    junk = [bytes(rng.randrange(256) for _ in range(rng.randint(1, 30))),
                            rtu_frame(struct.pack(">BHH", 4, 0, 2), rng.choice([0, 1, 9, 200])),
                            rtu_frame(struct.pack(">BHH", 6, 0, UNLOCK_CODE), 0),  # broadcast
                            good[:-1] + bytes([good[-1] ^ 0x5A]),                   # bad CRC
                            rtu_frame(bytes([rng.choice([1, 8, 0x11, 0x2B, 0x83]), 0, 0, 0, 1]), 7),
                            ][i % 5]
                    port.write(junk)
                    time.sleep(0.004)
                port.timeout = 0.03
                assert port.read(256) == b"", "nothing on the line answers noise or other slaves"
                port.timeout = 0.2
                for attempt in range(2):  # a master's retry comes after its response timeout
                    port.write(good)
                    answer = port.read(9)
                    if answer[:3] == bytes([7, 4, 4]):
                        break
                    port.reset_input_buffer()
                else:
                    raise AssertionError(f"no answer to a retry after noise group {group}")
                retried += attempt > 0
            assert retried <= 20, retried
        assert files(store) == before
    no_tracebacks(caplog)


def test_a_failing_config_store_is_device_failure_without_traceback(tmp_path, caplog):
    class Broken:
        def get_config(self):
            return {}

        def set_config(self, changes, source):
            raise OSError(28, "No space left on device")

        def events_since(self, seq, limit=1000):
            return []

    port = free_port()
    link = ModbusLink(ModbusTcpSection(True, "127.0.0.1", port, UNIT), None,
                      ModbusSection(unlock_code=UNLOCK_CODE))
    link.start(Broken())
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    try:
        assert c.connect()
        unlock(c)
        rr = c.write_register(3, 46, device_id=UNIT)
        assert rr.isError() and rr.exception_code == 4
        assert any("No space left" in r.getMessage() for r in caplog.records)
        assert not c.read_holding_registers(3, count=1, device_id=UNIT).registers[0], "unchanged"
    finally:
        c.close()
        link.stop()
    no_tracebacks(caplog)


# -- bad input -----------------------------------------------------------------------------------
def random_frame(rng: random.Random) -> bytes:
    """One random or malformed Modbus/TCP request (never the unlock code)."""
    tid = rng.randrange(0x10000)
    uid = UNIT if rng.random() < 0.6 else rng.choice([0, 2, 7, 247, 255, rng.randrange(256)])
    address = rng.choice([rng.randrange(30), rng.randrange(0x10000), 0xFFFF, 0, 1, 2, 3, 13, 14, 23, 24])
    count = rng.choice([0, 1, 2, 3, 9, 14, 24, 25, 123, 124, 125, 126, 0xFFFF, rng.randrange(0x10000)])
    kind = rng.choices(["garbage", "random_pdu", "read", "write6", "write16", "bad_length",
                        "bad_pid", "exception_fc", "truncated", "extra"],
                       [8, 12, 16, 14, 14, 10, 5, 5, 8, 8])[0]

    def value(at: int) -> int:
        v = rng.choice([0, 1, 46, 1000, 1001, 0xFFFF, rng.randrange(0x10000)])
        return UNLOCK_CODE + 1 if at == 0 and v == UNLOCK_CODE else v

    def write16() -> bytes:
        n = rng.choice([1, 2, 3, count & 0x7F])
        byte_count = rng.choice([2 * n, 2 * n, 2 * n + 1, max(0, 2 * n - 1), rng.randrange(256)])
        body = b"".join(struct.pack(">H", value(address + i)) for i in range(n))
        return struct.pack(">BHHB", 16, address, rng.choice([n, n, count]), byte_count & 0xFF) + body

    def request() -> bytes:
        r = rng.random()
        if r < 0.4:
            return struct.pack(">BHH", rng.choice([3, 4]), address, count)
        if r < 0.7:
            return struct.pack(">BHH", 6, address, value(address))
        return write16()

    if kind == "garbage":
        frame = bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    elif kind == "random_pdu":
        pdu = bytes([rng.randrange(256)]) + bytes(rng.randrange(256) for _ in range(rng.randint(0, 20)))
        frame = mbap(tid, uid, pdu)
    elif kind == "read":
        frame = mbap(tid, uid, struct.pack(">BHH", rng.choice([3, 4]), address, count))
    elif kind == "write6":
        frame = mbap(tid, uid, struct.pack(">BHH", 6, address, value(address)))
    elif kind == "write16":
        frame = mbap(tid, uid, write16())
    elif kind == "bad_length":
        pdu = request()
        frame = mbap(tid, uid, pdu, length=rng.choice([0, 1, 2, len(pdu), len(pdu) + 2, 0xFFFF,
                                                        rng.randrange(300)]))
    elif kind == "bad_pid":
        frame = mbap(tid, uid, request(), pid=rng.randrange(1, 0x10000))
    elif kind == "exception_fc":
        frame = mbap(tid, uid, bytes([rng.randrange(0x80, 0x100)]) + request()[1:])
    elif kind == "truncated":
        full = mbap(tid, uid, request())
        frame = full[:rng.randrange(1, len(full))]
    else:
        frame = mbap(tid, uid, request()) + bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    if frame[7:8] == b"\x06" and frame[8:10] == b"\x00\x00" \
            and frame[10:12] == struct.pack(">H", UNLOCK_CODE):
        frame = frame[:10] + struct.pack(">H", UNLOCK_CODE + 1) + frame[12:]
    return frame


async def send_and_judge(port: int, frame: bytes, sem: asyncio.Semaphore) -> str | None:
    """Send one frame on its own connection; None when the answer is what the map says."""
    want = expect(frame)
    async with sem:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            writer.write(frame)
            await writer.drain()
            data = b""
            deadline = time.monotonic() + (2.0 if want.kind != "none" else 0.03)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    chunk = await asyncio.wait_for(reader.read(512), left)
                except asyncio.TimeoutError:
                    break
                if not chunk:
                    break
                data += chunk
                if len(data) >= 6 and len(data) >= 6 + struct.unpack(">H", data[4:6])[0]:
                    break
        finally:
            writer.close()
    if want.kind == "none":
        return None if not data else f"{frame.hex()}: expected no answer, got {data.hex()}"
    if len(data) < 9:
        return f"{frame.hex()}: expected {want}, got {data.hex() or 'nothing'}"
    tid, pid, length, uid, fc = struct.unpack(">HHHBB", data[:8])
    if (tid, pid, uid, length + 6) != (want.tid, 0, want.uid, len(data)) or fc != want.fc:
        return f"{frame.hex()}: expected {want}, got {data.hex()}"
    if want.kind == "exc" and data[8] not in want.codes:
        return f"{frame.hex()}: expected exception {want.codes}, got {data.hex()}"
    if want.kind == "ok" and want.count and data[8] != 2 * want.count:
        return f"{frame.hex()}: expected {want.count} registers, got {data.hex()}"
    return None


def fuzz(make_link, store, caplog, frames: int, batch: int = 500) -> None:
    caplog.set_level(logging.INFO)
    link, port = make_link()
    rng = random.Random(20261214)
    before = files(store)
    hr_before = link.registers(rm.HOLDING)
    judged = {"none": 0, "exc": 0, "ok": 0}
    failures: list[str] = []
    check = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)

    async def run_batch(chunk: list[bytes]) -> list[str | None]:
        sem = asyncio.Semaphore(32)
        return await asyncio.gather(*(send_and_judge(port, f, sem) for f in chunk))

    try:
        for start in range(0, frames, batch):
            chunk = [random_frame(rng) for _ in range(min(batch, frames - start))]
            for f in chunk:
                judged[expect(f).kind] += 1
            failures += [r for r in asyncio.run(run_batch(chunk)) if r]
            assert check.connect()  # after each batch the unit still answers a proper request
            rr = check.read_input_registers(0, count=rm.TABLE_SIZE[rm.INPUT], device_id=UNIT)
            assert not rr.isError() and rr.registers[rm.point(rm.INPUT, "map_version").address] == rm.MAP_VERSION
            assert not check.read_holding_registers(0, count=rm.TABLE_SIZE[rm.HOLDING],
                                                    device_id=UNIT).isError()
            check.close()
    finally:
        check.close()
    assert not failures, f"{len(failures)} wrong answers, e.g.:\n" + "\n".join(failures[:10])
    assert judged["none"] > frames / 10 and judged["exc"] > frames / 3 and judged["ok"] > 0, judged
    assert files(store) == before, "overrides.json and the audit log are byte-identical"
    assert link.registers(rm.HOLDING)[3:] == hr_before[3:]
    assert link.connected()
    no_tracebacks(caplog)
    noisy = [r for r in caplog.records if r.name.startswith("pymodbus")]
    assert len(noisy) < 100, f"{len(noisy)} pymodbus log lines for {frames} bad frames"


def test_10000_random_and_malformed_frames(make_link, store, caplog):
    """About 6 s here: each frame on its own connection, 32 at a time."""
    fuzz(make_link, store, caplog, 10000, batch=1000)


def test_rtu_serial_port_lost_and_back(make_link, tmp_path, caplog):
    """A USB adapter unplugged and plugged again (here: the pty behind a symlink replaced)."""
    link_path = tmp_path / "ttyRTU"
    first = PtyLine()
    link_path.symlink_to(first.server_port)
    try:
        link, port = make_link(rtu_port=str(link_path), rtu_unit=7, retry_s=0.1)
        tcp = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        assert tcp.connect()
        status = rm.point(rm.INPUT, "status")
        assert not read_point(tcp, status) & (1 << rm.StatusBit.LINK_DOWN)
        first.close()
        deadline = time.monotonic() + 3
        while link.transports()["modbus-rtu"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.transports() == {"modbus-tcp": True, "modbus-rtu": False}
        assert link.connected(), "TCP still serves the registers"
        assert read_point(tcp, status) & (1 << rm.StatusBit.LINK_DOWN), "and tells SCADA"
        tcp.close()
        with PtyLine() as second:
            link_path.unlink()
            link_path.symlink_to(second.server_port)
            deadline = time.monotonic() + 3
            while not link.transports()["modbus-rtu"] and time.monotonic() < deadline:
                time.sleep(0.05)
            assert link.transports() == {"modbus-tcp": True, "modbus-rtu": True}
            c = ModbusSerialClient(second.client_port, framer=FramerType.RTU, baudrate=19200,
                                   parity="N", stopbits=1, timeout=0.5, retries=1)
            assert c.connect()
            try:
                assert not c.read_input_registers(0, count=2, device_id=7).isError()
            finally:
                c.close()
            link.stop()
    finally:
        first.close()
    assert any("lost; reopening" in r.getMessage() for r in caplog.records)
    no_tracebacks(caplog)


def test_behind_the_bus(tmp_path, services, client):
    """The daemon's path: Bus (store first, fan out) -> ModbusLink -> registers."""
    from comms.bus import Bus
    from comms.outbox import Outbox

    outbox = Outbox(tmp_path / "outbox.db")
    port = free_port()
    link = ModbusLink(ModbusTcpSection(True, "127.0.0.1", port, UNIT), None,
                      services.store.config.links.modbus, voltage_kv=110)
    bus = Bus([link], outbox, tick_s=0.1, state_source=lambda: dict(KNOWN_STATE))
    try:
        bus.start(services)
        assert bus.publish("alarm", {"schema": "towerwatch.alarm/1", **TRACK_EVENT})
        assert bus.publish("alarm", {"schema": "towerwatch.alarm/1", **UNIT_EVENT})
        time.sleep(0.3)  # a few state ticks
        c = client(port)
        check_every_point(c)
        assert bus.status()["links"]["modbus"] == {"connected": True, "pending": 0}
    finally:
        bus.stop()
        outbox.close()
    assert not link.connected()


def test_write_access_belongs_to_the_master_that_unlocked(make_link, store):
    link, port = make_link()
    a = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    b = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0, source_address=("127.0.0.2", 0))
    try:
        assert a.connect() and b.connect()
        unlock(a)
        before = files(store)
        rr = b.write_register(3, 46, device_id=UNIT)
        assert rr.isError() and rr.exception_code == 1, "another master stays locked"
        assert files(store) == before
        assert b.read_holding_registers(0, count=1, device_id=UNIT).registers == [0]
        assert a.read_holding_registers(0, count=1, device_id=UNIT).registers[0] > 0
        status = b.read_input_registers(1, count=1, device_id=UNIT).registers[0]
        assert status & (1 << rm.StatusBit.WRITES_UNLOCKED)
        a.close()  # a new connection from the same master keeps its access
        a = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        assert a.connect()
        assert not a.write_register(3, 46, device_id=UNIT).isError()
    finally:
        a.close()
        b.close()

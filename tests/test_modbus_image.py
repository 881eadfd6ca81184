"""The register image on its own (comms/modbus/image.py): no socket, no pymodbus server."""
from __future__ import annotations

import comms.register_map as rm
from comms.modbus.image import RegisterImage


def read(image: RegisterImage, name: str) -> int:
    p = rm.point(rm.INPUT, name)
    regs = image.registers(rm.INPUT)[p.address:p.address + p.width]
    return regs[0] if p.width == 1 else (regs[0] << 16) | regs[1]  # 32-bit: high word first


def test_state_and_events_fill_the_input_registers() -> None:
    image = RegisterImage(voltage_kv=110.0, stale_after_s=None)
    image.apply_state({"unit_level": "WARNING", "faults": ["CAMERA_MOVED", "CONFIG_QUARANTINED"],
                       "track_count": 1, "comms": {"links": {"zenoh": {"connected": False}}}})
    assert read(image, "unit_level") == 2
    assert read(image, "status") == (1 << rm.StatusBit.CAMERA_MOVED) | (1 << rm.StatusBit.LINK_DOWN)
    assert read(image, "status2") == 1 << rm.StatusBit2.CONFIG_QUARANTINED
    image.apply_alarm({"seq": 5, "scope": "unit", "level": 3, "previous_level": 2, "time": 1.7e9})
    assert read(image, "unit_level") == 3 and read(image, "last_event_seq") == 5
    assert read(image, "active_alarms") & (1 << rm.AlarmBit.UNACKNOWLEDGED)


def test_link_bits_and_staleness_come_in_on_every_computation() -> None:
    image = RegisterImage(stale_after_s=5.0, link_bits=lambda now: 1 << rm.StatusBit.WRITES_UNLOCKED)
    bits = read(image, "status")
    assert bits & (1 << rm.StatusBit.STATE_STALE) and bits & (1 << rm.StatusBit.WRITES_UNLOCKED)
    image.apply_state({})
    assert not read(image, "status") & (1 << rm.StatusBit.STATE_STALE)
    before = read(image, "heartbeat")
    image.tick()
    assert read(image, "heartbeat") == before + 1

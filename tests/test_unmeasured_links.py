"""Issue 13 over the real links: a hazard in view that cannot be ranged makes `towerwatch run`
show WARNING, the HAZARD_UNMEASURED fault and the `hazard_unmeasured` state field to a Zenoh
subscriber, and the unit level and the status bit to a Modbus master.

The recording is the twin's excavator_pass with every truth box stretched to the bottom image
border (the machine runs off the bottom of the image): replayed with truth boxes and no depth at
all, the excavator has no height prior and no visible ground contact, so it cannot be ranged."""
from __future__ import annotations

import json

import pytest

from sim.scenario import load
from sim.twin import Twin

from conftest import wait_for
from test_daemon import _status2, first_state, stop_unit, towerwatch, unit_toml
from zenoh_helpers import Router, free_port, zconfig


@pytest.fixture(scope="module")
def cut_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "excavator_cut"
    Twin(load("excavator_pass"), seed=3, size=(320, 180)).write(out, frames=60, with_depth=False)
    lines = []
    for line in (out / "truth.jsonl").read_text().splitlines():
        row = json.loads(line)
        for obj in row.get("objects", []):
            if obj.get("box2d"):
                obj["box2d"][3] = 179.5                # cut by the bottom border
        lines.append(json.dumps(row))
    (out / "truth.jsonl").write_text("\n".join(lines) + "\n")
    return out


def test_unmeasured_hazard_on_zenoh_state_and_modbus(tmp_path, cut_recording):
    import zenoh
    from pymodbus.client import ModbusTcpClient

    import comms.register_map as rm

    mport = free_port()
    with Router() as router:
        watcher = zenoh.open(zconfig("client", connect=[router.endpoint]))
        states = watcher.declare_subscriber("towerwatch/**/state", zenoh.handlers.FifoChannel(1000))
        cfg = unit_toml(tmp_path, cut_recording, zport=router.port, mport=mport, realtime=True)
        p = towerwatch("run", "--config", str(cfg), "--oracle-boxes")
        client = ModbusTcpClient("127.0.0.1", port=mport, timeout=1, retries=0)
        level_p = rm.point(rm.INPUT, "unit_level")
        try:
            seen = first_state(p, states, lambda body: body.get("hazard_unmeasured"))
            assert p.poll() is None, p.stderr.read()[-2000:]
            assert seen is not None, "no Zenoh state with hazard_unmeasured"
            assert "HAZARD_UNMEASURED" in seen["faults"] and seen["unit_level_name"] == "WARNING"
            assert all(isinstance(t, int) for t in seen["hazard_unmeasured"])

            def modbus():
                try:
                    if not (client.connected or client.connect()):
                        return None
                    rr = client.read_input_registers(level_p.address, count=1, device_id=1)
                    return None if rr.isError() else int(rr.registers[0])
                except Exception:
                    return None
            assert wait_for(lambda: modbus() == 2, 15), "Modbus unit level WARNING"
            bit = 1 << rm.StatusBit2.HAZARD_UNMEASURED
            assert wait_for(lambda: (_status2(client) or 0) & bit, 15), "Modbus HAZARD_UNMEASURED bit"
        finally:
            client.close()
            stop_unit(p)
            states.undeclare()
            watcher.close()

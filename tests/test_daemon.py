"""`towerwatch run` as systemd runs it: start-up errors, SIGTERM, and a replayed breach reaching
Zenoh and Modbus through real links on 127.0.0.1."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.events import Level
from sim.scenario import load
from sim.twin import Twin

from conftest import CONFIG_DIR, wait_for
from zenoh_helpers import Router, free_port, zconfig

REPO = Path(__file__).resolve().parents[1]



def first_state(p, states, pred, timeout: float = 60):
    """The first Zenoh state message (parsed) for which ``pred`` holds while the unit ``p`` runs;
    None if the unit exits or ``timeout`` passes first."""
    deadline = time.monotonic() + timeout
    while p.poll() is None and time.monotonic() < deadline:
        s = states.try_recv()
        if s is None:
            time.sleep(0.05)
            continue
        body = json.loads(s.payload.to_bytes())
        if pred(body):
            return body
    return None


def stop_unit(p, timeout: float = 15) -> None:
    """SIGTERM a `towerwatch run` child and wait; kill it if it does not stop in time."""
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()

def unit_toml(tmp: Path, recording: Path, *, zport: int | None = None, mport: int | None = None,
              realtime: bool = False, models: str = "", extra: str = "") -> Path:
    site = CONFIG_DIR / "sites" / "span_110kv.toml"
    text = f"""[unit]
site = "{site}"
state_dir = "{tmp / 'state'}"
[source]
kind = "replay"
uri = "{recording}"
realtime = {str(realtime).lower()}
width = 320
height = 180
[models]
detector = "{models}"
depth = ""
[links.zenoh]
enabled = {str(zport is not None).lower()}
connect = ["tcp/127.0.0.1:{zport or 7447}"]
[links.modbus_tcp]
enabled = {str(mport is not None).lower()}
host = "127.0.0.1"
port = {mport or 502}
{extra}"""
    path = tmp / "unit.toml"
    path.write_text(text)
    return path


def towerwatch(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "firmware_host.cli", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "excavator_pass"
    Twin(load("excavator_pass"), seed=3, size=(320, 180)).write(out, frames=60, with_depth=True)
    return out


def test_corrupt_model_is_a_clear_start_up_error(tmp_path, short_recording):
    model = tmp_path / "det.onnx"
    model.write_bytes(b"this is not an onnx file")
    manifest = tmp_path / "det.json"
    manifest.write_text(json.dumps({
        "name": "det", "version": "1", "kind": "detector", "file": "det.onnx",
        "input": {"name": "images", "width": 64, "height": 64, "colour": "rgb", "scale": 1 / 255,
                  "letterbox": True},
        "output": {"name": "output0", "decoder": "yolov8"},
        "classes": [{"name": "mobile_crane", "hazard": "machine", "height_prior": False}]}))
    cfg = unit_toml(tmp_path, short_recording, models=str(manifest))
    p = towerwatch("run", "--config", str(cfg))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2
    assert "det.onnx" in err and "cannot load the ONNX model" in err
    assert "Traceback" not in err


def test_missing_site_file_is_named(tmp_path, short_recording):
    cfg = unit_toml(tmp_path, short_recording)
    cfg.write_text(cfg.read_text().replace("span_110kv.toml", "nowhere.toml"))
    p = towerwatch("run", "--config", str(cfg))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "nowhere.toml" in err and "not found" in err


def accepts(port: int) -> bool:
    """Whether something listens on 127.0.0.1:``port`` (the unit's Modbus server once it runs)."""
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_sigterm_stops_cleanly_and_keeps_events(tmp_path, short_recording):
    mport = free_port()
    cfg = unit_toml(tmp_path, short_recording, realtime=True, mport=mport)
    p = towerwatch("run", "--config", str(cfg), "--oracle-boxes", "--oracle-depth")
    try:   # running: its links are up, whatever start-up cost on this machine
        assert wait_for(lambda: p.poll() is not None or accepts(mport), 90, step=0.1)
        assert p.poll() is None
        time.sleep(1.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=10)
        assert p.returncode == 0
        assert time.monotonic() - t0 < 5.0
    finally:
        if p.poll() is None:
            p.kill()
    _, err = p.communicate()
    assert "unit stopped" in err


def test_sigterm_during_start_up_stops_cleanly(tmp_path, short_recording):
    """A SIGTERM while the unit is still being built (the outbox is made before the site's
    distance grids and the links) is a clean stop, not a kill by the default handler."""
    mport = free_port()
    cfg = unit_toml(tmp_path, short_recording, realtime=True, mport=mport)
    p = towerwatch("run", "--config", str(cfg), "--oracle-boxes", "--oracle-depth")
    try:
        assert wait_for(lambda: p.poll() is not None or (tmp_path / "state" / "outbox.sqlite").exists(), 60)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
        assert p.returncode == 0
    finally:
        if p.poll() is None:
            p.kill()
    _, err = p.communicate()
    assert "unit stopped" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("scenario,expect_alarm", [("crane_breach", True), ("birds_flyby", False)])
def test_replayed_scenario_on_zenoh_and_modbus(tmp_path, scenario, expect_alarm):
    import zenoh
    from pymodbus.client import ModbusTcpClient

    import comms.register_map as rm

    rec = tmp_path / scenario
    Twin(load(scenario), seed=4, size=(320, 180)).write(rec, with_depth=True)
    mport = free_port()
    with Router() as router:
        sub_session = zenoh.open(zconfig("client", connect=[router.endpoint]))
        alarms = sub_session.declare_subscriber("towerwatch/**/alarm", zenoh.handlers.FifoChannel(10000))
        snaps = sub_session.declare_subscriber("towerwatch/**/snapshot/*", zenoh.handlers.FifoChannel(1000))
        cfg = unit_toml(tmp_path, rec, zport=router.port, mport=mport)
        p = towerwatch("run", "--config", str(cfg), "--oracle-boxes", "--oracle-depth", "--exit-at-end")
        levels = set()
        client = ModbusTcpClient("127.0.0.1", port=mport, timeout=1)
        level_p = rm.point(rm.INPUT, "unit_level")
        deadline = time.monotonic() + 300
        while p.poll() is None and time.monotonic() < deadline:
            try:
                if client.connected or client.connect():
                    rr = client.read_input_registers(0, count=rm.TABLE_SIZE[rm.INPUT], device_id=1)
                    if not rr.isError():
                        levels.add(int(rm.get(list(rr.registers), level_p)))
            except Exception:  # the unit is starting or has just stopped
                client.close()
            time.sleep(0.2)
        client.close()
        p.wait(timeout=30)
        received = []
        while (s := alarms.try_recv()) is not None:
            received.append(json.loads(s.payload.to_bytes()))
        snapshots = []
        while (s := snaps.try_recv()) is not None:
            snapshots.append((str(s.key_expr), s.payload.to_bytes()))
        alarms.undeclare()
        snaps.undeclare()
        sub_session.close()
    assert p.returncode == 0
    unit = [e for e in received if e["scope"] == "unit"]
    if expect_alarm:
        assert any(e["level"] == "ALARM" for e in unit), unit
        assert 3 in levels, f"Modbus never showed ALARM: {levels}"
        assert unit[-1]["level"] != "ALARM", "the alarm clears once the crane retracts"
        seqs = [e["seq"] for e in received]
        assert seqs == sorted(set(seqs)), "each event once, in order"
        # each unit level change: a JPEG of the annotated frame on snapshot/{seq} and on disk
        assert {int(k.rsplit("/", 1)[1]) for k, _ in snapshots} == {e["seq"] for e in unit}
        assert all(jpg[:2] == b"\xff\xd8" for _, jpg in snapshots)
        on_disk = sorted((tmp_path / "state" / "snapshots").glob("*.jpg"))
        assert len(on_disk) == len(unit)
    else:
        assert not any(e["level"] == "ALARM" for e in unit)
        assert 3 not in levels


def test_camera_lost_is_a_published_fault_and_the_unit_recovers(tmp_path):
    """The OAK dies mid-run: state says CAMERA_LOST within 2 s, the camera comes back, frames
    are processed again; the daemon never exits."""
    import threading

    from comms.config_store import ConfigStore
    from fake_dai import FakeDai
    from firmware_host.unit.daemon import Daemon

    cfg = unit_toml(tmp_path, tmp_path, extra="")
    cfg.write_text(cfg.read_text().replace('kind = "replay"', 'kind = "depthai"').replace(f'uri = "{tmp_path}"', 'uri = ""'))
    fake = FakeDai(fps=20)
    daemon = Daemon(ConfigStore(cfg), oracle_boxes=True, dai_factory=lambda: fake, notify=lambda *a: True)
    runner = threading.Thread(target=daemon.run, daemon=True)
    runner.start()
    try:
        def frames() -> int:
            return daemon.state()["source"]["frames"]

        def wait(pred, timeout):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if pred():
                    return True
                time.sleep(0.05)
            return False

        assert wait(lambda: frames() > 5, 20)
        fake.kill("closed")
        t0 = time.monotonic()
        assert wait(lambda: "CAMERA_LOST" in daemon.state()["faults"], 5)
        assert time.monotonic() - t0 < 2.0
        before = frames()
        fake.plug()
        assert wait(lambda: "CAMERA_LOST" not in daemon.state()["faults"] and frames() > before + 5, 20)
        assert runner.is_alive()
    finally:
        daemon.stop_event.set()
        runner.join(timeout=10)
    assert not runner.is_alive()


def _status2(client, device_id: int = 1) -> int | None:
    import comms.register_map as rm

    p = rm.point(rm.INPUT, "status2")
    try:
        if not (client.connected or client.connect()):
            return None
        rr = client.read_input_registers(p.address, count=1, device_id=device_id)
    except Exception:  # the unit is still starting
        client.close()
        return None
    return None if rr.isError() else rr.registers[0]


def test_poisoned_overrides_let_the_unit_start_and_the_fault_shows_on_zenoh_and_modbus(
        tmp_path, short_recording):
    """Issue 15: a remote change the thresholds cannot use, already in overrides.json (written by
    older software, or valid before clearances.toml changed). The unit starts on the operator's
    file, sets the file aside with its reason and says CONFIG_QUARANTINED on Zenoh state and in
    Modbus 30025 until `towerwatch config clear-quarantine`, which ends the fault live."""
    import zenoh
    from pymodbus.client import ModbusTcpClient

    import comms.register_map as rm

    state = tmp_path / "state"
    state.mkdir()
    poisoned = b'{"alarm": {"clearance_rule": "no-such-rule", "raise_s": 2.0}}'
    (state / "overrides.json").write_bytes(poisoned)
    mport = free_port()
    quarantined = 1 << rm.StatusBit2.CONFIG_QUARANTINED
    with Router() as router:
        watcher = zenoh.open(zconfig("client", connect=[router.endpoint]))
        states = watcher.declare_subscriber("towerwatch/**/state", zenoh.handlers.FifoChannel(1000))
        cfg = unit_toml(tmp_path, short_recording, zport=router.port, mport=mport)
        p = towerwatch("run", "--config", str(cfg), "--oracle-boxes", "--oracle-depth")
        client = ModbusTcpClient("127.0.0.1", port=mport, timeout=1, retries=0)
        try:
            seen = first_state(p, states, lambda body: "CONFIG_QUARANTINED" in body.get("faults", []))
            assert p.poll() is None, "the unit must not refuse to start: " + p.stderr.read()[-2000:]
            assert seen is not None, "no Zenoh state with CONFIG_QUARANTINED"
            (q,) = seen["config"]["quarantined"]
            assert "alarm.clearance_rule" in q["reason"] and "unknown clearance rule" in q["reason"]
            assert seen["rule"]["id"] == "osha-1926.1408-A-200", "thresholds from the operator's file"
            (aside,) = state.glob("overrides.rejected-*.json")
            assert aside.read_bytes() == poisoned and not (state / "overrides.json").exists()
            assert wait_for(lambda: (_status2(client) or 0) & quarantined, 15), "Modbus 30025 bit 0"

            clear = subprocess.run([sys.executable, "-m", "firmware_host.cli", "config", "clear-quarantine",
                                    "--config", str(cfg)], cwd=REPO, capture_output=True, text=True,
                                   timeout=60)
            assert clear.returncode == 0 and aside.name in clear.stdout, clear.stderr
            assert wait_for(lambda: _status2(client) == 0, 15), "the fault ends once cleared, live"
            assert p.poll() is None
        finally:
            client.close()
            stop_unit(p)
            states.undeclare()
            watcher.close()
    assert p.returncode == 0
    assert (state / "rejected" / aside.name).read_bytes() == poisoned, "kept as evidence"


def test_a_saved_change_the_policy_fails_to_apply_is_config_not_applied(tmp_path, short_recording):
    """Over a real Modbus master: the write is saved (so it is acknowledged), the policy's apply
    still fails, and instead of a log line the unit shows CONFIG_NOT_APPLIED (state, 30025 bit 1)
    until a change applies."""
    import threading

    from pymodbus.client import ModbusTcpClient

    import comms.register_map as rm
    from comms.config_store import ConfigStore
    from firmware_host.unit.daemon import Daemon

    mport = free_port()
    cfg = unit_toml(tmp_path, short_recording, mport=mport,
                    extra="[links.modbus]\nunlock_code = 1234\n")
    daemon = Daemon(ConfigStore(cfg), oracle_boxes=True, oracle_depth=True, notify=lambda *a: True)
    apply_alarm = daemon.processor.set_alarm_config
    broken = [True]

    def flaky(alarm):
        if broken[0]:
            raise RuntimeError("policy refused at apply time")
        apply_alarm(alarm)
    daemon.processor.set_alarm_config = flaky
    runner = threading.Thread(target=daemon.run, daemon=True)
    runner.start()
    client = ModbusTcpClient("127.0.0.1", port=mport, timeout=1, retries=0)
    not_applied = 1 << rm.StatusBit2.CONFIG_NOT_APPLIED
    raise_time = rm.point(rm.HOLDING, "raise_time_ds").address
    try:
        assert wait_for(lambda: _status2(client) == 0, 20)
        assert not client.write_register(0, 1234, device_id=1).isError()
        assert not client.write_register(raise_time, 15, device_id=1).isError(), "saved: acknowledged"
        assert daemon.store.config.alarm.raise_s == 1.5
        assert "CONFIG_NOT_APPLIED" in daemon.state()["faults"]
        assert "policy refused" in daemon.state()["config"]["not_applied"][0]
        assert wait_for(lambda: (_status2(client) or 0) & not_applied, 10), "Modbus 30025 bit 1"
        broken[0] = False
        assert not client.write_register(raise_time, 10, device_id=1).isError()
        assert "CONFIG_NOT_APPLIED" not in daemon.state()["faults"]
        assert wait_for(lambda: _status2(client) == 0, 10)
        assert daemon.processor.policy.alarm.raise_s == 1.0, "applied this time"
    finally:
        client.close()
        daemon.stop_event.set()
        runner.join(timeout=15)
    assert not runner.is_alive()


def test_a_model_that_fails_at_run_time_is_model_failed_and_warning_on_modbus(tmp_path):
    """A model that starts raising mid-run (issue 13): the daemon keeps running, the unit goes to
    WARNING with MODEL_FAILED — read by a real Modbus master from the level register and the
    status bit — and returns to NONE once frames are processed again."""
    import threading

    from pymodbus.client import ModbusTcpClient

    import comms.register_map as rm
    from comms.config_store import ConfigStore
    from fake_dai import FakeDai
    from firmware_host.unit.daemon import Daemon

    mport = free_port()
    cfg = unit_toml(tmp_path, tmp_path, mport=mport)
    cfg.write_text(cfg.read_text().replace('kind = "replay"', 'kind = "depthai"').replace(f'uri = "{tmp_path}"', 'uri = ""'))
    fake = FakeDai(fps=20)
    daemon = Daemon(ConfigStore(cfg), oracle_boxes=True, dai_factory=lambda: fake, notify=lambda *a: True)
    runner = threading.Thread(target=daemon.run, daemon=True)
    runner.start()
    client = ModbusTcpClient("127.0.0.1", port=mport, timeout=1, retries=0)
    level_reg = rm.point(rm.INPUT, "unit_level").address
    status_reg = rm.point(rm.INPUT, "status").address

    def read(address):
        try:
            if not (client.connected or client.connect()):
                return None
            rr = client.read_input_registers(address, count=1, device_id=1)
        except Exception:
            client.close()
            return None
        return None if rr.isError() else rr.registers[0]

    perception = daemon.processor.perception
    working = perception.infer
    try:
        assert wait_for(lambda: daemon.state()["source"]["frames"] > 5, 20)
        assert read(level_reg) == 0

        def broken(*a, **kw):
            raise RuntimeError("onnxruntime: invalid output shape")

        perception.infer = broken   # raises on the daemon's model worker
        assert wait_for(lambda: read(level_reg) == int(Level.WARNING), 15), "WARNING on Modbus 30003"
        assert wait_for(lambda: (read(status_reg) or 0) & (1 << rm.StatusBit.MODEL_FAILED), 10)
        st = daemon.state()
        assert "MODEL_FAILED" in st["faults"] and st["unit_level_name"] == "WARNING"
        perception.infer = working
        assert wait_for(lambda: read(level_reg) == 0, 20), "cleared clear_s after frames resume"
        assert wait_for(lambda: not (read(status_reg) or 0) & (1 << rm.StatusBit.MODEL_FAILED), 10)
        assert runner.is_alive()
    finally:
        perception.infer = working
        client.close()
        daemon.stop_event.set()
        runner.join(timeout=10)
    assert not runner.is_alive()


def _replay_to_end(daemon) -> list[int]:
    """Run ``daemon`` until its replay ends; the frame numbers of its objects messages, in order."""
    seen = []
    publish = daemon.bus.publish

    def spy(topic, payload, **kw):
        if topic == "objects":
            seen.append(payload["seq"])
        return publish(topic, payload, **kw)

    daemon.bus.publish = spy
    daemon.exit_at_end = True
    assert daemon.run() == 0
    return seen


@pytest.mark.parametrize("overlap", [True, False])
def test_every_replayed_frame_is_stepped_in_order_and_the_workers_end_with_the_unit(tmp_path, short_recording,
                                                                                    overlap):
    """The two-stage loop (firmware_host/unit/pipelined.py) in the daemon, or the serial one when
    the operator's file says ``[models] overlap = false``: a recording replayed as fast as it goes
    reaches the end with every frame processed once, in capture order (the objects messages), and
    stopping ends the model workers."""
    import threading

    from comms.config_store import ConfigStore
    from firmware_host.unit.daemon import Daemon

    cfg = unit_toml(tmp_path, short_recording)
    if not overlap:
        cfg.write_text(cfg.read_text().replace('depth = ""\n', 'depth = ""\noverlap = false\n', 1))
    daemon = Daemon(ConfigStore(cfg), oracle_boxes=True, oracle_depth=True, notify=lambda *a: True)
    assert daemon.overlap is overlap
    seen = _replay_to_end(daemon)
    assert daemon.pipeline is not None and daemon.pipeline.overlap is overlap
    assert seen == list(range(1, 61))
    assert daemon.health.snapshot()["frames"] == 60
    assert not [t for t in threading.enumerate() if t.name.startswith("towerwatch-") and t.is_alive()]


def test_a_replay_that_ends_while_its_last_frame_waits_still_steps_it(tmp_path, short_recording):
    """The capture thread queues the last frame and then says the replay ended; a read that came
    just before that frame must not let the unit stop without it (it did: the two-stage loop
    dropped frame 60 of 60 now and then)."""
    from comms.config_store import ConfigStore
    from firmware_host.unit.daemon import Daemon

    daemon = Daemon(ConfigStore(unit_toml(tmp_path, short_recording)), oracle_boxes=True, oracle_depth=True,
                    notify=lambda *a: True)
    source = daemon.source

    class LateLastFrame:
        """The real replay, except that its last frame is seen one read late, after ``ended``."""

        def __init__(self):
            self.held = None

        def read(self, timeout=None):
            if self.held is not None:
                frame, self.held = self.held, None
                return frame
            frame = source.read(timeout=5.0)
            if frame is not None and frame.seq == 60:
                assert wait_for(lambda: source.status().ended, 10)
                self.held = frame
                return None
            return frame

        def __getattr__(self, name):
            return getattr(source, name)

    daemon.source = LateLastFrame()
    seen = _replay_to_end(daemon)
    assert seen == list(range(1, 61))

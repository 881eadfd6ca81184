"""firmware_host.unit.pipelined: the unit's step as two stages (the models of frame N+1 on a
worker while frame N finishes). Frames and alarms come out in the serial order with the serial
results, a failure on a worker is that frame's error, no frame is lost, and the workers end on
close within a bounded wait. Fake models, no files; speed is the bench's, never asserted here."""
from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from firmware_host.unit.pipelined import Lane, PipelinedStep
from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import load_clearance_text, thresholds_for
from pipeline.events import EventSequence
from pipeline.frame import Frame
from pipeline.perception import ClassPrior, HazardClass, Perception
from pipeline.site import load_site_text
from pipeline.unit import UnitStep
from pipeline.unit_config import AlarmSection

from conftest import CONFIG_DIR

SIZE = (640, 360)
FOOT = np.array([[-2.0, -6.0, 0.0], [-2.0, -6.0, 1.72]])   # a person 2 m off tower T1's corner


def frame_of(k: int) -> Frame:
    """Frame k; its image carries k (pixel 0,0) so that the fake models, like real ones, see
    only the image."""
    image = np.full((SIZE[1], SIZE[0], 3), 40, np.uint8)
    image[0, 0] = (k % 256, k // 256, 0)
    return Frame(k, 1000.0 + 0.1 * k, image)


def number(image) -> int:
    return int(image[0, 0, 0]) + 256 * int(image[0, 0, 1])


class Walker:
    """A person walking toward tower T1's foot and back, a little jitter per frame; raises on
    the frames in ``fail`` and waits on ``gate`` (when set) on the frames in ``hold``."""
    capped = 0

    def __init__(self, cam, fail=(), hold=(), gate: threading.Event | None = None, pause_s: float = 0.002):
        (self.u0, self.v_bottom), (_, self.v_top) = cam.project(FOOT)[0]
        self.fail, self.hold, self.gate, self.pause_s = set(fail), set(hold), gate, pause_s
        self.calls = []

    def detect(self, image):
        k = number(image)
        self.calls.append(k)
        time.sleep(self.pause_s)       # lets the other stage run meanwhile, as a model call does
        if k in self.hold and self.gate is not None:
            self.gate.wait(30)
        if k in self.fail:
            raise RuntimeError(f"onnxruntime: invalid output shape (frame {k})")
        shift = 30.0 * abs(((k % 40) - 20) / 20.0) + 0.37 * ((k * 7919) % 5)
        return [SimpleNamespace(box=(self.u0 - 1.5 + shift, self.v_top, self.u0 + 1.5 + shift, self.v_bottom),
                                class_name="person", hazard="person", score=0.9 - 0.01 * (k % 7),
                                height_m=None, height_log_sigma=None)]


class InverseDepth:
    """Relative inverse depth of the site's background (what anchoring fits), 1 % noise keyed
    by the frame; raises on the frames in ``fail``."""

    def __init__(self, background, fail=()):
        self.inv = (1.0 / background).astype(np.float32)
        self.fail = set(fail)

    def predict(self, image):
        k = number(image)
        time.sleep(0.002)
        if k in self.fail:
            raise RuntimeError(f"depth model failed (frame {k})")
        noise = np.random.default_rng(k).normal(1.0, 0.01, self.inv.shape).astype(np.float32)
        return SimpleNamespace(values=self.inv * noise, kind="relative_inverse")


def make_unit(det_fail=(), depth_fail=(), **walker) -> UnitStep:
    site = load_site_text((CONFIG_DIR / "sites" / "span_110kv.toml").read_text(), "span_110kv.toml")
    table = load_clearance_text((CONFIG_DIR / "clearances.toml").read_text())
    classes = {"person": HazardClass("person", "person", ClassPrior(1.72, 0.12), 0.3)}
    perception = Perception(site, SIZE, classes)
    perception.detector = Walker(perception.camera, fail=det_fail, **walker)
    perception.depth_model = InverseDepth(perception.background, fail=depth_fail)
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, table, site.voltage_kv, c), AlarmSection(),
                         EventSequence(1), site.site_id, site.unit_id)
    return UnitStep(perception, policy, classes)


def record(seq: int, out) -> str:
    """A frame's whole output but its timings, as text: equal text, equal results."""
    row = out.result.as_dict()
    row.pop("stage_ms")
    return json.dumps({"seq": seq, "result": row, "events": [e.to_dict() for e in out.events],
                       "levels": {str(k): int(v) for k, v in out.levels.items()},
                       "unit_level": int(out.unit_level)}, sort_keys=True)


def serial(unit: UnitStep, frames) -> list[str]:
    """The daemon's serial loop before pipelining: step, and a frame that raises is stepped blind."""
    out = []
    for f in frames:
        try:
            step = unit.step(f)
        except Exception:
            step = unit.blind(f)
        out.append(record(f.seq, step))
    return out


def pipelined(unit: UnitStep, frames, **kw) -> tuple[list[str], list[int]]:
    """The same through PipelinedStep, the daemon's rule for a failed frame applied to its
    error; also the seqs of the frames that came out with an error."""
    out, failed = [], []

    def take(done):
        if done.error is not None:
            failed.append(done.frame.seq)
            step = unit.blind(done.frame)
        else:
            step = done.output
        out.append(record(done.frame.seq, step))

    with PipelinedStep(unit, **kw) as pipe:
        for f in frames:
            for done in pipe.push(f):
                take(done)
            assert pipe.pending <= 1
        for done in pipe.drain():
            take(done)
        assert pipe.pending == 0
    return out, failed


N = 45


def test_the_pipelined_loop_gives_the_serial_results_in_the_serial_order():
    frames = [frame_of(k) for k in range(1, N + 1)]
    want = serial(make_unit(), frames)
    assert any(json.loads(r)["events"] for r in want), "the walk raises alarm events"
    assert sum(bool(json.loads(r)["result"]["anchor"]) for r in want) == N, "anchoring ran"
    for kw in ({}, {"overlap": False}, {"overlap": False, "models_side_by_side": True},
               {"overlap": True, "models_side_by_side": False}):
        got, failed = pipelined(make_unit(), frames, **kw)
        assert failed == []
        assert [json.loads(r)["seq"] for r in got] == list(range(1, N + 1)), kw
        assert got == want, kw


def test_a_model_that_raises_on_a_worker_fails_only_its_own_frame_and_no_frame_is_lost():
    """The detector raises on frames 1 (the motion reference frame), 9 and 10, the depth network
    (on its own worker) on frame 17: exactly those come out with their error, in place, and the
    daemon's blind step on each gives what the serial loop gave."""
    frames = [frame_of(k) for k in range(1, N + 1)]
    fails = {"det_fail": (1, 9, 10), "depth_fail": (17,)}
    want = serial(make_unit(**fails), frames)
    got, failed = pipelined(make_unit(**fails), frames)
    assert failed == [1, 9, 10, 17]
    assert [json.loads(r)["seq"] for r in got] == list(range(1, N + 1))
    assert got == want
    blind = json.loads(got[8])["result"]
    assert blind["faults"] == ["MODEL_FAILED"] and blind["objects"] == []


def test_a_failing_detector_still_waits_for_its_frames_depth_call():
    """No model call of a failed frame is left running into the next frame."""
    unit = make_unit(det_fail=(2,))
    depth_calls = []
    predict = unit.perception.depth_model.predict

    def slow_predict(image):
        time.sleep(0.05)
        out = predict(image)
        depth_calls.append(number(image))
        return out

    unit.perception.depth_model.predict = slow_predict
    lane = Lane("test-depth")
    try:
        with pytest.raises(RuntimeError, match="frame 2"):
            unit.infer(frame_of(2), lambda fn: lane.submit(fn).result)
        assert depth_calls == [2]
    finally:
        assert lane.close(5.0)


def test_close_ends_the_workers_and_a_hung_model_is_given_up_within_a_bounded_wait():
    gate = threading.Event()
    unit = make_unit(hold=(3,), gate=gate)
    pipe = PipelinedStep(unit)
    workers = [t for t in threading.enumerate() if t.name.startswith("towerwatch-")]
    assert {t.name for t in workers} == {"towerwatch-infer", "towerwatch-depth"}
    assert all(t.daemon for t in workers)   # a stuck model call cannot hold the process at exit
    try:
        assert pipe.push(frame_of(1)) == []
        first = pipe.push(frame_of(2))
        assert [d.frame.seq for d in first] == [1] and first[0].error is None
        assert [d.frame.seq for d in pipe.push(frame_of(3))] == [2]
        hung = pipe.drain(timeout=0.2)                 # frame 3's detector is stuck on the gate
        assert [d.frame.seq for d in hung] == [3]
        assert isinstance(hung[0].error, TimeoutError) and pipe.pending == 0
        assert pipe.close(timeout=0.2) is False        # still inside the model call: not ended
    finally:
        gate.set()
    assert pipe.close(timeout=10.0) is True            # the call returned; the workers end
    assert not any(t.is_alive() for t in workers)


def test_a_closed_lane_refuses_work_and_a_normal_close_leaves_no_thread():
    before = set(threading.enumerate())
    unit = make_unit()
    with PipelinedStep(unit) as pipe:
        for k in (1, 2, 3):
            pipe.push(frame_of(k))
        assert [d.frame.seq for d in pipe.drain()] == [3]
    assert set(threading.enumerate()) <= before
    lane = Lane("test-lane")
    assert lane.submit(lambda: 41 + 1).result(5) == 42
    assert lane.close(5.0)
    with pytest.raises(RuntimeError, match="closed"):
        lane.submit(lambda: None)


def test_replay_writes_the_same_results_and_events_overlapped_or_not(tmp_path):
    from comms.config_store import ConfigStore
    from firmware_host.commands.config import DEFAULT_CONFIG
    from firmware_host.commands.replay import replay
    from firmware_host.unit.models_loader import Models
    from firmware_host.unit.processing import UnitProcessor
    from sim.scenario import load
    from sim.twin import Twin
    from storage.recording import Recording

    rec_path = tmp_path / "rec"
    Twin(load("people_under_line"), seed=3, size=(320, 180)).write(rec_path, frames=24, with_depth=True)
    rec = Recording(rec_path)
    site = load_site_text(rec.site_text)
    rows = {}
    for overlap in (False, True):
        out = tmp_path / f"out-{overlap}"
        out.mkdir()
        store = ConfigStore(DEFAULT_CONFIG, state_dir=out / "state")
        proc = UnitProcessor(site, rec.size, store.config.alarm, Models(), oracle_boxes=True, oracle_depth=True)
        summary = replay(rec, proc, out, video=False, overlap=overlap)
        assert summary["frames"] == 24
        results = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
        for r in results:
            r.pop("stage_ms")
        rows[overlap] = (results, (out / "events.jsonl").read_text())
    assert [r["seq"] for r in rows[True][0]] == [e.seq for e in rec.frame_index]
    assert any(r["objects"] for r in rows[True][0])
    assert rows[True] == rows[False]

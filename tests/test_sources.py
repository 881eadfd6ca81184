"""Frame sources: queue and backoff, replay, OpenCV file/missing file, DepthAI over a fake
module (camera dies mid-run → CAMERA_LOST within 2 s → reconnect → frames resume)."""
from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_host.unit.sources import depthai as depthai_source
from firmware_host.unit.sources.depthai import DepthAISource
from firmware_host.unit.sources import make_source
from firmware_host.unit.sources.backoff import Backoff
from firmware_host.unit.sources.base import CAMERA_LOST, FrameQueue
from firmware_host.unit.sources.opencv import OpenCVSource
from firmware_host.unit.sources.replay import ReplaySource
from pipeline.frame import Frame
from pipeline.unit_config import SourceSection
from storage.recording import RecordingWriter
from fake_dai import FakeDai  # tests/ is on sys.path (rootdir conftest, no __init__)

FAST = dict(initial=0.05, maximum=0.2, jitter=0.0)


from conftest import wait_for  # noqa: E402


def drain(source, n: int, timeout: float = 5.0) -> list[Frame]:
    out: list[Frame] = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        f = source.read(0.1)
        if f is not None:
            out.append(f)
    return out


def make_recording(path: Path, n: int = 6, fps: float = 10.0) -> Path:
    with RecordingWriter(path, fps=fps, width=64, height=48) as w:
        for i in range(n):
            w.write(np.full((48, 64, 3), 20 * i, np.uint8), 1000.0 + i / fps)
    return path


def make_video(path: Path, n: int = 10) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((48, 64, 3), 20 * i, np.uint8))
    w.release()
    return path


# -- building blocks ------------------------------------------------------------------------

def test_backoff_is_exponential_bounded_and_jittered():
    b = Backoff(initial=0.5, maximum=4.0, factor=2.0, jitter=0.25, rng=lambda: 0.0)
    assert [b.next() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    b.reset()
    assert b.next() == 0.5
    j = Backoff(initial=1.0, maximum=8.0, jitter=0.25, rng=lambda: 1.0)
    assert [j.next() for _ in range(3)] == [0.75, 1.5, 3.0]
    with pytest.raises(ValueError):
        Backoff(initial=2.0, maximum=1.0)


def test_queue_drops_oldest_and_counts():
    q = FrameQueue(2)
    for i in range(5):
        q.put(Frame(i, float(i), np.zeros((1, 1, 3), np.uint8)))
    assert q.drops == 3
    assert [q.get(0).seq, q.get(0).seq] == [3, 4]
    t = time.monotonic()
    assert q.get(0.05) is None and time.monotonic() - t >= 0.04


# -- replay ---------------------------------------------------------------------------------

def test_replay_fast_delivers_every_frame_then_ends(tmp_path):
    rec = make_recording(tmp_path / "rec", n=12)
    with ReplaySource(rec, realtime=False, queue_size=2) as src:
        frames = drain(src, 12)
        assert wait_for(lambda: src.status().ended, 2)
        st = src.status()
    assert [f.seq for f in frames] == list(range(1, 13))
    assert frames[3].t_capture == pytest.approx(1000.3)
    assert st.drops == 0 and st.frames == 12 and st.fault is None and not st.connected


def test_replay_realtime_drops_oldest_when_consumer_is_slow(tmp_path):
    rec = make_recording(tmp_path / "rec", n=8, fps=40.0)
    src = ReplaySource(rec, realtime=True, speed=2.0, queue_size=2)
    src.start()
    try:
        assert wait_for(lambda: src.status().ended, 3)
        st = src.status()
        assert st.frames == 8 and st.drops == 6
        assert [src.read(0).seq, src.read(0).seq] == [7, 8]
    finally:
        src.stop()


def test_replay_loop_keeps_seq_and_time_increasing(tmp_path):
    rec = make_recording(tmp_path / "rec", n=3)
    with ReplaySource(rec, realtime=False, loop=True) as src:
        frames = drain(src, 7)
    assert [f.seq for f in frames] == [1, 2, 3, 4, 5, 6, 7]
    t = [f.t_capture for f in frames]
    assert all(b - a == pytest.approx(0.1) for a, b in zip(t, t[1:]))


def test_replay_missing_recording_is_camera_lost_and_stop_is_prompt(tmp_path):
    src = ReplaySource(tmp_path / "nope", realtime=False, backoff=Backoff(initial=5.0, maximum=5.0))
    src.start()
    st = wait_for(lambda: src.status() if src.status().fault else None, 2)
    assert st.fault == CAMERA_LOST and "no such recording" in st.error and st.attempts >= 1
    t = time.monotonic()
    src.stop()
    assert time.monotonic() - t < 1.0


# -- OpenCV ---------------------------------------------------------------------------------

def test_opencv_file_reads_all_frames_then_ends(tmp_path):
    video = make_video(tmp_path / "v.avi", n=10)
    with OpenCVSource(str(video), realtime=False) as src:
        frames = drain(src, 10)
        assert wait_for(lambda: src.status().ended, 2)
    assert len(frames) == 10
    assert [f.seq for f in frames] == list(range(1, 11))
    assert frames[0].image.shape == (48, 64, 3)
    assert abs(float(frames[5].image.mean()) - 100) < 8


def test_opencv_file_loop_and_realtime_pacing(tmp_path):
    video = make_video(tmp_path / "v.avi", n=4)
    with OpenCVSource(str(video), fps=50, realtime=True, loop=True, queue_size=16) as src:
        t = time.monotonic()
        frames = drain(src, 10)
        elapsed = time.monotonic() - t
    assert len(frames) == 10 and elapsed >= 0.15
    assert abs(float(frames[4].image.mean()) - float(frames[0].image.mean())) < 8


def test_opencv_missing_file_is_lost_then_recovers_when_it_appears(tmp_path):
    path = tmp_path / "later.avi"
    with OpenCVSource(str(path), realtime=False, backoff=Backoff(**FAST)) as src:
        st = wait_for(lambda: src.status() if src.status().fault else None, 2)
        assert st.fault == CAMERA_LOST and not st.connected and "no such file" in st.error
        make_video(tmp_path / "tmp.avi", n=5)
        os.rename(tmp_path / "tmp.avi", path)
        frames = drain(src, 5)
        assert len(frames) == 5
        assert src.status().fault is None


# -- DepthAI over the fake module -----------------------------------------------------------

def dai_source(fake: FakeDai, **kw) -> DepthAISource:
    kw.setdefault("backoff", Backoff(**FAST))
    return DepthAISource(size=(64, 48), fps=30, dai_factory=lambda: fake, poll_s=0.05,
                         temperature_every_s=0.05, **kw)


def test_depthai_builds_pipeline_and_delivers_frames_with_temperature():
    fake = FakeDai(fps=60)
    with dai_source(fake, socket="CAM_A") as src:
        frames = drain(src, 5)
        assert wait_for(lambda: src.status().temperature_c == 47.5, 1)
        st = src.status()
    assert len(frames) == 5 and [f.seq for f in frames] == [1, 2, 3, 4, 5]
    assert fake.requests == [{"size": (64, 48), "type": "BGR888i", "fps": 30.0, "socket": "CAM_A"}]
    assert st.connected and st.fault is None and st.reconnects == 0
    assert abs(frames[-1].t_capture - time.time()) < 2.0
    assert fake.stops == 1 and fake.closes == 1     # stop() tears the pipeline and device down


@pytest.mark.parametrize("mode", ["closed", "error", "hang"])
def test_depthai_camera_dies_mid_run_then_reconnects(mode, tmp_path):
    """Must-show: the camera dies → CAMERA_LOST within 2 s → it reconnects → frames resume."""
    fake = FakeDai.from_recording(make_recording(tmp_path / "rec", n=6), fps=30)
    with dai_source(fake, stall_timeout=1.0) as src:
        first = drain(src, 5)
        assert len(first) == 5
        assert [round(float(f.image.mean()) / 20) for f in first] == [0, 1, 2, 3, 4]
        fake.kill(mode)                              # queue closes / XLink error / silence
        t_kill = time.monotonic()
        assert wait_for(lambda: src.status().fault == CAMERA_LOST, 2.0)
        assert time.monotonic() - t_kill <= 2.0
        st = src.status()
        assert not st.connected and st.temperature_c is None
        time.sleep(0.3)                               # a few failed re-opens while unplugged
        assert src.status().attempts >= 1
        while src.read(0) is not None:
            pass
        frames_before = src.status().frames
        fake.plug()
        resumed = drain(src, 3, timeout=3.0)
        st = src.status()
    assert len(resumed) == 3 and resumed[0].seq > frames_before - 1
    assert st.fault is None and st.connected and st.reconnects == 1
    assert st.frames > frames_before
    assert len(fake.pipelines) >= 2 and fake.pipelines[0].state == "stopped"


def test_depthai_open_failures_back_off_exponentially():
    fake = FakeDai(fps=60)
    fake.fail_opens(4)
    delays: list[float] = []
    src = dai_source(fake, backoff=Backoff(initial=0.01, maximum=0.04, jitter=0.0),
                     sleep=delays.append)
    with src:
        assert len(drain(src, 2)) == 2
    assert delays[:4] == [0.01, 0.02, 0.04, 0.04]
    assert fake.opens >= 5


def test_depthai_privacy_env_and_default_factory(monkeypatch):
    env: dict[str, str] = {"DEPTHAI_TELEMETRY": "1"}
    depthai_source.set_privacy_env(env)
    assert env["DEPTHAI_TELEMETRY"] == "1"          # the operator's explicit choice wins
    assert env["DEPTHAI_DISABLE_FEEDBACK"] == "1"
    monkeypatch.delenv("DEPTHAI_TELEMETRY", raising=False)
    sentinel = object()
    monkeypatch.setattr(depthai_source.importlib, "import_module",
                        lambda name: sentinel if name == "depthai" else None)
    assert depthai_source.default_dai_factory() is sentinel
    assert os.environ["DEPTHAI_TELEMETRY"] == "0"


# -- factory --------------------------------------------------------------------------------

def test_make_source_for_each_kind(tmp_path):
    rec = make_recording(tmp_path / "rec", n=2)
    s = make_source(SourceSection(kind="replay", uri=str(rec), realtime=False))
    assert isinstance(s, ReplaySource) and not s.realtime
    s = make_source(SourceSection(kind="opencv", uri="rtsp://10.0.0.9/stream", fps=10))
    assert isinstance(s, OpenCVSource) and s.fps == 10
    fake = FakeDai()
    s = make_source(SourceSection(kind="depthai", width=640, height=400), dai_factory=lambda: fake)
    assert isinstance(s, DepthAISource) and s.size == (640, 400) and s.device is None
    with pytest.raises(ValueError):
        make_source(SourceSection(kind="replay", uri=""))

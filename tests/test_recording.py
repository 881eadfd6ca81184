"""Recording folder format: writer, reader, damage handling, real-time pacing."""
from __future__ import annotations

import json
import os
import re

import cv2
import numpy as np
import pytest

from storage import recording as rec
from storage.recording import FrameProblem, Recording, RecordingError, RecordingWriter

W, H = 64, 48
T0 = 1_700_000_000.25
SITE_TEXT = '# site\r\nname = "span-7"\n\n[camera]\nfx = 800.0\n'


def image(i: int) -> np.ndarray:
    """A smooth, distinct test image per frame (JPEG keeps it within a few levels)."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([(x * 4 + i * 10) % 256, (y * 5 + i * 20) % 256,
                    np.full_like(x, (i * 37) % 256)], axis=-1)
    return img.astype(np.uint8)


def make(path, n=5, *, fps=10.0, depth=False, masks=False, truth=False, unit=0.01, close=True):
    writer = RecordingWriter(path, fps=fps, width=W, height=H, site_text=SITE_TEXT,
                             source={"kind": "test", "seed": 3}, depth_unit_m=unit)
    for i in range(n):
        kw = {}
        if depth:
            kw["depth"] = np.full((H, W), 10.0 + i, dtype=np.float32)
        if masks:
            kw["mask"] = np.full((H, W), i + 1, dtype=np.uint16)
        if truth:
            kw["truth"] = {"objects": [{"id": i + 1, "class": "crane"}]}
        writer.write(image(i), T0 + i / fps, **kw)
    if close:
        writer.close()
    return writer


def seqs(r: Recording, **kw) -> list[int]:
    return [f.seq for f in r.frames(**kw)]


def test_round_trip_images_times_meta_site(tmp_path):
    make(tmp_path / "r", n=5)
    r = Recording(tmp_path / "r")
    assert r.warnings == [] and r.problems == []
    assert len(r) == 5 and r.fps == 10.0 and r.size == (W, H) and r.finished
    assert r.site_text == SITE_TEXT
    assert r.meta["format"] == "towerwatch-recording" and r.meta["version"] == 1
    assert r.meta["frame_count"] == 5 and r.meta["source"] == {"kind": "test", "seed": 3}
    assert r.meta["has_depth"] is False and r.meta["depth_unit_m"] == 0.01
    assert r.meta["created"].endswith("+00:00")
    frames = list(r.frames())
    assert [f.seq for f in frames] == [1, 2, 3, 4, 5]
    assert [f.t_capture for f in frames] == [T0 + i / 10.0 for i in range(5)]
    for i, f in enumerate(frames):
        assert f.image.dtype == np.uint8 and f.image.shape == (H, W, 3)
        errors = [np.abs(f.image.astype(int) - image(j).astype(int)).mean() for j in range(5)]
        assert errors[i] < 6 and int(np.argmin(errors)) == i
        assert f.source == str(tmp_path / "r") and f.depth is None and f.mask is None
    index = [json.loads(line) for line in (tmp_path / "r" / "frames.jsonl").read_text().splitlines()]
    assert index[0] == {"seq": 1, "t": T0, "file": "frames/000001.jpg"}


def test_depth_round_trip_cm_nan_inf(tmp_path):
    depth = np.full((H, W), 123.456, dtype=np.float32)
    depth[0, 0] = np.nan
    depth[0, 1] = np.inf
    depth[0, 2] = 1e6
    depth[0, 3] = 0.001
    depth[0, 4] = 0.0
    depth[1, :] = np.linspace(1.0, 655.0, W)
    with RecordingWriter(tmp_path / "r", fps=5, width=W, height=H, depth_unit_m=0.01) as w:
        w.write(image(0), T0, depth=depth)
    raw = cv2.imread(str(tmp_path / "r" / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[5, 5] == 12346
    assert list(raw[0, :5]) == [0, 65535, 65535, 1, 0]
    r = Recording(tmp_path / "r")
    assert r.has_depth and r.depth_unit_m == 0.01
    got = next(r.frames(with_depth=True)).depth
    assert got.dtype == np.float32
    assert np.isnan(got[0, 0]) and np.isposinf(got[0, 1]) and np.isposinf(got[0, 2])
    assert got[0, 3] == pytest.approx(0.01) and np.isnan(got[0, 4])
    assert np.abs(got[1] - depth[1]).max() <= 0.005 + 1e-4
    assert got[5, 5] == pytest.approx(123.46, abs=1e-4)


def test_masks_exact_and_truth(tmp_path):
    mask = np.zeros((H, W), dtype=np.int32)
    mask[10:20, 5:15] = 7
    mask[30:, 40:] = 300
    mask[0, 0] = 65535
    truth = {"objects": [{"id": 7, "class": "mobile_crane", "box2d": [5, 10, 15, 20],
                          "distances": {"phase_a": np.float64(12.5)},
                          "box3d": {"center": np.array([1.0, 2.0, 3.0]), "size": [9, 3, 4],
                                    "yaw_deg": 30.0}}],
             "nearest": None}
    with RecordingWriter(tmp_path / "r", fps=5, width=W, height=H) as w:
        w.write(image(0), T0, mask=mask, truth=truth)
        with pytest.raises(ValueError, match="frame 2: masks missing, but in this recording every frame"):
            w.write(image(1), T0 + 0.2)
        with pytest.raises(ValueError, match="frame 2: depth given, but in this recording no frame"):
            w.write(image(1), T0 + 0.2, mask=mask, depth=np.ones((H, W), np.float32))
        w.write(image(1), T0 + 0.2, mask=np.zeros((H, W), np.uint8))
    r = Recording(tmp_path / "r")
    assert r.meta["has_masks"] and r.meta["has_truth"] and not r.meta["has_depth"]
    f1, f2 = list(r.frames(with_masks=True))
    assert f1.mask.dtype == np.uint16 and np.array_equal(f1.mask, mask.astype(np.uint16))
    assert f1.truth["seq"] == 1 and f1.truth["nearest"] is None
    obj = f1.truth["objects"][0]
    assert obj["distances"] == {"phase_a": 12.5} and obj["box3d"]["center"] == [1.0, 2.0, 3.0]
    assert r.truth_by_seq == {1: f1.truth}
    assert not f2.mask.any() and f2.truth is None and r.problems == []
    assert next(r.frames(with_truth=False)).truth is None


def test_writer_rejects_bad_frames_with_clear_errors(tmp_path):
    with RecordingWriter(tmp_path / "r", fps=5, width=W, height=H) as w:
        with pytest.raises(ValueError, match=r"image is 64x40 \(width x height\), recording is 64x48"):
            w.write(np.zeros((40, W, 3), np.uint8), T0)
        with pytest.raises(ValueError, match="dtype is float32"):
            w.write(np.zeros((H, W, 3), np.float32), T0)
        with pytest.raises(ValueError, match="expected \\(height, width, 3\\)"):
            w.write(np.zeros((H, W), np.uint8), T0)
        with pytest.raises(ValueError, match="depth shape"):
            w.write(image(0), T0, depth=np.ones((H, W + 1), np.float32))
        with pytest.raises(ValueError, match="depth dtype"):
            w.write(image(0), T0, depth=np.ones((H, W), np.uint16))
        with pytest.raises(ValueError, match="mask ids must be 0..65535"):
            w.write(image(0), T0, mask=np.full((H, W), 70000, np.int32))
        with pytest.raises(ValueError, match="t_capture"):
            w.write(image(0), float("nan"))
        with pytest.raises(ValueError, match="strict JSON"):
            w.write(image(0), T0, truth={"objects": [], "d": float("inf")})
        assert w.write(image(0), T0) == 1
        assert w.write(image(1), T0 + 1, seq=5) == 5
        assert w.write(image(2), T0 + 2) == 6
        with pytest.raises(ValueError, match="not greater than the previous seq 6"):
            w.write(image(3), T0 + 3, seq=6)
    r = Recording(tmp_path / "r")
    assert [e.seq for e in r.frame_index] == [1, 5, 6] and r.problems == []
    assert sorted(os.listdir(tmp_path / "r" / "frames")) == ["000001.jpg", "000005.jpg", "000006.jpg"]
    with pytest.raises(ValueError, match="closed"):
        w.write(image(0), T0 + 9)


def test_writer_refuses_non_empty_folders(tmp_path):
    make(tmp_path / "r", n=3)
    with pytest.raises(FileExistsError, match="already holds a recording; pass overwrite=True"):
        RecordingWriter(tmp_path / "r", fps=5, width=W, height=H)
    assert len(Recording(tmp_path / "r")) == 3
    (tmp_path / "r" / "notes.txt").write_text("keep me")
    with RecordingWriter(tmp_path / "r", fps=5, width=W, height=H, overwrite=True) as w:
        w.write(image(0), T0)
    r = Recording(tmp_path / "r")
    assert len(r) == 1 and r.site_text is None and r.fps == 5.0
    assert os.listdir(tmp_path / "r" / "frames") == ["000001.jpg"]
    assert (tmp_path / "r" / "notes.txt").read_text() == "keep me"

    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.pdf").write_bytes(b"x")
    with pytest.raises(FileExistsError, match="holds no recording"):
        RecordingWriter(other, fps=5, width=W, height=H, overwrite=True)
    assert os.listdir(other) == ["thesis.pdf"]
    (tmp_path / "empty").mkdir()
    RecordingWriter(tmp_path / "empty", fps=5, width=W, height=H).close()


def test_meta_written_last_and_atomically(tmp_path, monkeypatch):
    calls = []
    real_replace, real_fsync = os.replace, os.fsync
    monkeypatch.setattr(rec.os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(rec.os, "replace",
                        lambda a, b: (calls.append(("replace", os.path.basename(a),
                                                    os.path.basename(b))), real_replace(a, b))[1])
    w = make(tmp_path / "r", n=2, close=False)
    assert not (tmp_path / "r" / "meta.json").exists()
    assert len((tmp_path / "r" / "frames.jsonl").read_text().splitlines()) == 2
    w.close()
    w.close()
    assert calls.count(("replace", "meta.json.tmp", "meta.json")) == 1
    assert calls.index(("replace", "meta.json.tmp", "meta.json")) > calls.index("fsync")
    assert sorted(os.listdir(tmp_path / "r")) == ["frames", "frames.jsonl", "meta.json", "site.toml"]
    assert json.loads((tmp_path / "r" / "meta.json").read_text())["frame_count"] == 2


def test_exception_in_with_block_leaves_unfinished_recording(tmp_path):
    with pytest.raises(RuntimeError):
        with RecordingWriter(tmp_path / "r", fps=5, width=W, height=H) as w:
            w.write(image(0), T0)
            raise RuntimeError("renderer crashed")
    assert not (tmp_path / "r" / "meta.json").exists()
    assert len(Recording(tmp_path / "r")) == 1


def test_unfinished_recording_readable_with_warning(tmp_path):
    make(tmp_path / "r", n=4, fps=8.0, depth=True, truth=True, close=False)
    r = Recording(tmp_path / "r")
    assert not r.finished and r.meta == {}
    assert any("meta.json missing" in w and "unfinished" in w for w in r.warnings)
    assert r.fps == pytest.approx(8.0) and r.size == (W, H) and len(r) == 4
    assert r.has_depth and r.has_truth and r.depth_unit_m is None
    assert any("depth unit unknown" in w for w in r.warnings)
    frames = list(r.frames(with_depth=True))
    assert [f.seq for f in frames] == [1, 2, 3, 4]
    assert all(f.depth is None for f in frames) and frames[0].truth["objects"][0]["id"] == 1
    assert r.problems == []


def test_damaged_meta_reads_as_unfinished(tmp_path):
    make(tmp_path / "r", n=3)
    (tmp_path / "r" / "meta.json").write_text('{"format": "towerwatch-rec')
    r = Recording(tmp_path / "r")
    assert not r.finished and len(r) == 3 and r.fps == pytest.approx(10.0)
    assert any(w.startswith("meta.json unreadable") for w in r.warnings)


def test_unreadable_folders_raise_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="no such recording folder"):
        Recording(tmp_path / "nope")
    (tmp_path / "bare").mkdir()
    with pytest.raises(RecordingError, match="frames.jsonl: missing"):
        Recording(tmp_path / "bare")
    make(tmp_path / "v2", n=1)
    meta = json.loads((tmp_path / "v2" / "meta.json").read_text())
    (tmp_path / "v2" / "meta.json").write_text(json.dumps({**meta, "version": 2}))
    with pytest.raises(RecordingError, match="meta.json: version 2 is not supported"):
        Recording(tmp_path / "v2")


def _index_lines(path) -> list[str]:
    return (path / "frames.jsonl").read_text().splitlines()


def _set_index(path, lines) -> None:
    (path / "frames.jsonl").write_text("\n".join(lines) + "\n")


def damage_bad_json(p):
    lines = _index_lines(p)
    lines[2] = lines[2][:-5]
    _set_index(p, lines)
    return 3, "frames.jsonl", r"line 3: not valid JSON"


def damage_not_utf8(p):
    lines = _index_lines(p)
    data = ("\n".join(lines[:2]) + "\n").encode() + b'{"seq": 3, "t": 1.0, "file": "\xff"}\n' + \
        ("\n".join(lines[3:]) + "\n").encode()
    (p / "frames.jsonl").write_bytes(data)
    return 3, "frames.jsonl", r"line 3: not valid JSON \('utf-8' codec"


def damage_torn_last_line(p):
    data = (p / "frames.jsonl").read_bytes()
    (p / "frames.jsonl").write_bytes(data[:-12])
    return 5, "frames.jsonl", r"line 5: not valid JSON"


def damage_missing_key(p):
    lines = _index_lines(p)
    lines[2] = json.dumps({"seq": 3, "file": "frames/000003.jpg"})
    _set_index(p, lines)
    return 3, "frames.jsonl", r"line 3: t is None, expected finite epoch seconds"


def damage_invalid_seq(p):
    lines = _index_lines(p)
    lines[2] = json.dumps({"seq": "3", "t": T0, "file": "frames/000003.jpg"})
    _set_index(p, lines)
    return 3, "frames.jsonl", r"line 3: seq is '3', expected a positive integer"


def damage_escaping_file(p):
    lines = _index_lines(p)
    lines[2] = json.dumps({"seq": 3, "t": T0, "file": "../../etc/passwd"})
    _set_index(p, lines)
    return 3, "frames.jsonl", r"line 3: file '../../etc/passwd' lies outside"


def damage_missing_file(p):
    (p / "frames" / "000003.jpg").unlink()
    return 3, "frames/000003.jpg", r"missing \(listed at frames.jsonl line 3\)"


def damage_truncated_jpeg(p):
    data = (p / "frames" / "000003.jpg").read_bytes()
    (p / "frames" / "000003.jpg").write_bytes(data[: len(data) * 2 // 3])
    return 3, "frames/000003.jpg", r"truncated JPEG: no FFD9"


def damage_undecodable(p):
    (p / "frames" / "000003.jpg").write_bytes(b"this is not an image at all")
    return 3, "frames/000003.jpg", r"cannot be decoded as an image"


def damage_wrong_size(p):
    ok, jpg = cv2.imencode(".jpg", np.zeros((H // 2, W, 3), np.uint8))
    (p / "frames" / "000003.jpg").write_bytes(jpg.tobytes())
    return 3, "frames/000003.jpg", r"image is 64x24, recording is 64x48"


def damage_duplicate_seq(p):
    lines = _index_lines(p)
    lines.insert(3, lines[2])
    _set_index(p, lines)
    return None, "frames.jsonl", r"line 4: duplicate seq 3 \(first at line 3\)"


def damage_non_increasing_seq(p):
    lines = _index_lines(p)
    lines[3], lines[4] = lines[4], lines[3]
    _set_index(p, lines)
    return 4, "frames.jsonl", r"line 5: seq 4 is not greater than the previous seq 5"


@pytest.mark.parametrize("damage", [
    damage_bad_json, damage_not_utf8, damage_torn_last_line, damage_missing_key, damage_invalid_seq, damage_escaping_file,
    damage_missing_file, damage_truncated_jpeg, damage_undecodable, damage_wrong_size,
    damage_duplicate_seq, damage_non_increasing_seq,
], ids=lambda f: f.__name__.removeprefix("damage_"))
def test_damaged_frame_entry_is_counted_and_skipped(tmp_path, damage):
    p = tmp_path / "r"
    make(p, n=5)
    lost, file, reason = damage(p)
    r = Recording(p)
    got = seqs(r)
    expected = [s for s in [1, 2, 3, 4, 5] if s != lost]
    assert got == expected
    assert len(r.problems) == 1, r.problems
    problem = r.problems[0]
    assert isinstance(problem, FrameProblem) and problem.file == file
    assert re.search(reason, problem.reason), problem
    assert file in str(problem)
    assert seqs(r) == expected and len(r.problems) == 1


def test_truth_damage_is_counted(tmp_path):
    p = tmp_path / "r"
    make(p, n=4, truth=True)
    lines = (p / "truth.jsonl").read_text().splitlines()
    lines[1] = "{not json"
    lines[2] = json.dumps({"objects": []})
    (p / "truth.jsonl").write_text("\n".join(lines) + "\n")
    r = Recording(p)
    reasons = [(pr.file, pr.reason) for pr in r.problems]
    assert reasons[0][0] == "truth.jsonl" and reasons[0][1].startswith("line 2: not valid JSON")
    assert reasons[1] == ("truth.jsonl", "line 3: seq is None, expected a positive integer")
    frames = list(r.frames())
    assert [f.seq for f in frames] == [1, 2, 3, 4]
    assert [f.truth is not None for f in frames] == [True, False, False, True]


@pytest.mark.parametrize("kind", ["depth", "mask"])
def test_unreadable_side_png_keeps_frame(tmp_path, kind):
    p = tmp_path / "r"
    make(p, n=3, depth=True, masks=True)
    folder, name = ("depth", "depth/000002.png") if kind == "depth" else ("masks", "masks/000002.png")
    data = (p / name).read_bytes()
    (p / name).write_bytes(data[:20])
    (p / folder / "000003.png").unlink()
    r = Recording(p)
    frames = list(r.frames(with_depth=True, with_masks=True))
    assert [f.seq for f in frames] == [1, 2, 3]
    side = [f.depth if kind == "depth" else f.mask for f in frames]
    assert side[0] is not None and side[1] is None and side[2] is None
    assert [(pr.seq, pr.file) for pr in r.problems] == [(2, name), (3, f"{folder}/000003.png")]
    assert "cannot be decoded as a PNG" in r.problems[0].reason
    assert r.problems[1].reason == "missing"


class FakeClock:
    def __init__(self):
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_realtime_pacing_with_fake_clock(tmp_path, speed):
    times = [0.0, 0.1, 0.3, 0.35, 1.35]
    with RecordingWriter(tmp_path / "r", fps=10, width=W, height=H) as w:
        for i, t in enumerate(times):
            w.write(image(i), T0 + t)
    r = Recording(tmp_path / "r")
    clock = FakeClock()
    got = [f.seq for f in r.frames(realtime=True, speed=speed, clock=clock, sleep=clock.sleep)]
    assert got == [1, 2, 3, 4, 5]
    expected = [(b - a) / speed for a, b in zip(times, times[1:])]
    assert clock.sleeps == pytest.approx(expected, abs=1e-6)

    clock = FakeClock()
    for f in r.frames(realtime=True, speed=speed, clock=clock, sleep=clock.sleep):
        clock.now += 0.04
    assert sum(clock.sleeps) == pytest.approx(1.35 / speed - 0.04 * 4, abs=1e-6)


def test_not_realtime_never_sleeps_and_slicing(tmp_path):
    make(tmp_path / "r", n=5)
    r = Recording(tmp_path / "r")

    def no_sleep(s):
        raise AssertionError("slept")

    assert seqs(r, sleep=no_sleep) == [1, 2, 3, 4, 5]
    assert seqs(r, start=1, stop=3) == [2, 3]
    with pytest.raises(ValueError, match="speed"):
        r.frames(realtime=True, speed=0)


def test_read_frame_random_access(tmp_path):
    make(tmp_path / "r", n=5, depth=True, truth=True)
    (tmp_path / "r" / "frames" / "000004.jpg").unlink()
    r = Recording(tmp_path / "r")
    f = r.read_frame(3, with_depth=True)
    assert f.seq == 3 and f.t_capture == T0 + 0.2 and f.truth["objects"][0]["id"] == 3
    assert f.depth[0, 0] == pytest.approx(12.0)
    assert r.read_frame(4) is None and r.problems[0].file == "frames/000004.jpg"
    with pytest.raises(KeyError, match="seq 9"):
        r.read_frame(9)

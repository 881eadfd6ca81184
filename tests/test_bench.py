"""`towerwatch bench`: the figures it must report, on a recording with and without depth/, and
the naive baseline never crashing for want of depth. Speed itself is never asserted here."""
from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest

from firmware_host.commands import bench
from firmware_host.commands.bench_pipeline import capture_to_bus_latency, naive_baseline_fps, pipeline_figures
from pipeline.frame import Frame
from pipeline.site import load_site_text
from storage.recording import Recording
from sim.scenario import load
from sim.twin import Twin

SIZE = (320, 180)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """crane_breach's first frames, with depth/, and the same recording without depth/ (as a
    unit's own recordings are)."""
    root = tmp_path_factory.mktemp("bench")
    with_depth = root / "with_depth"
    Twin(load("crane_breach"), seed=3, size=SIZE).write(with_depth, frames=14, with_depth=True)
    no_depth = root / "no_depth"
    shutil.copytree(with_depth, no_depth)
    shutil.rmtree(no_depth / "depth")
    meta = json.loads((no_depth / "meta.json").read_text())
    meta["has_depth"] = False
    meta.pop("depth_unit_m", None)
    (no_depth / "meta.json").write_text(json.dumps(meta))
    assert not Recording(no_depth).has_depth
    return with_depth, no_depth


KEYS = ("fps", "outside_inference_share", "stages_ms", "speedup_vs_baseline", "latency_ms", "peak_rss_mb")


def _bench_json(recording, capsys) -> dict:
    p = argparse.ArgumentParser()
    bench.register(p.add_subparsers())
    args = p.parse_args(["bench", "--recording", str(recording), "--frames", "8", "--repeat", "1", "--json"])
    assert args.func(args) == 0
    return json.loads(capsys.readouterr().out)


def _check_figures(r: dict) -> None:
    for k in KEYS:
        assert k in r, k
    assert r["frames"] > 0
    assert r["fps"] > 0
    assert 0.0 <= r["outside_inference_share"] <= 1.0
    assert {"objects", "total"} <= set(r["stages_ms"])
    # the objects stage by the frame's number of objects: every frame of every pass counted once
    by_count = r["objects_ms_by_count"]
    overlapped = [p for p in r["passes"] if p["mode"] == "overlapped"]
    assert sum(v["frames"] for v in by_count.values()) == sum(p["frames"] for p in overlapped)
    assert all(int(k) >= 0 and v["median"] >= 0 for k, v in by_count.items())
    cpu = r["objects_cpu_ms_by_count"]     # the same frames, by the stage's own thread CPU time
    assert {k: v["frames"] for k, v in cpu.items()} == {k: v["frames"] for k, v in by_count.items()}
    assert all(v["median"] >= 0 for v in cpu.values())
    assert "objects_cpu" in r["stages_ms"] and "objects_cpu" in r["serial"]["stages_ms"]
    lat = r["latency_ms"]
    assert lat["n"] > 0 and lat["p50"] is not None and lat["p99"] >= lat["p50"] > 0
    assert r["peak_rss_mb"] > 0
    # the unit's own peak, pass by pass, inside the bench process's
    assert 0 < r["loop_peak_rss_mb"] <= r["peak_rss_mb"] + 1e-6
    assert r["loop_peak_rss_mb"] == pytest.approx(max(p["peak_rss_mb"] for p in r["passes"]))
    assert r["rss_end_mb"]["anon"] > 10 and r["rss_end_mb"]["file"] > 10
    assert r["rss_end_mb"]["anon"] + r["rss_end_mb"]["file"] <= r["peak_rss_mb"] + 1
    # the overlapped loop's figures on top, the serial loop's beside them, every pass with its load
    ser = r["serial"]
    for k in ("fps", "outside_inference_share", "stages_ms", "speedup_vs_baseline", "latency_ms"):
        assert k in ser, k
    assert ser["fps"] > 0 and 0.0 <= ser["outside_inference_share"] <= 1.0
    assert {"objects", "total"} <= set(ser["stages_ms"])
    assert [p["mode"] for p in r["passes"]] == ["serial", "overlapped"]
    assert all(p["frames"] == r["frames"] for p in r["passes"])
    assert r["identical_to_serial"] is True, "the overlapped loop's results differ from the serial loop's"


def test_bench_json_without_depth_uses_the_anchored_model_depth(recordings, capsys):
    _, no_depth = recordings
    r = _bench_json(no_depth, capsys)
    _check_figures(r)
    assert r["inputs"].startswith("bundled models (twdet-s.int8.json, twdepth-s.fp32.json")
    assert r["baseline"]["depth_input"] == "depth model, anchored"
    assert r["baseline"]["frames"] > 0 and r["baseline"]["fps"] > 0
    assert r["speedup_vs_baseline"] > 0
    assert {"detect", "depth", "anchor"} <= set(r["stages_ms"])


def test_a_users_config_is_not_called_the_bundled_models(recordings, tmp_path):
    _, no_depth = recordings
    from firmware_host.commands.config import DEFAULT_CONFIG
    models = DEFAULT_CONFIG.parent.parent / "models"
    text = DEFAULT_CONFIG.read_text().replace('"../models/', f'"{models}/')
    cfg = tmp_path / "site-unit.toml"
    cfg.write_text(text)
    r = pipeline_figures(str(no_depth), 4, str(cfg), latency=False)
    assert r["inputs"].startswith("the config's models (twdet-s.int8.json") and str(cfg) in r["inputs"]


def test_bench_json_with_depth(recordings, capsys):
    with_depth, _ = recordings
    _check_figures(_bench_json(with_depth, capsys))


def test_no_models_and_no_depth_is_reported_not_a_crash(recordings, tmp_path):
    _, no_depth = recordings
    cfg = tmp_path / "unit.toml"
    from firmware_host.commands.config import DEFAULT_CONFIG
    text = DEFAULT_CONFIG.read_text()
    text = text.replace('detector = "../models/twdet-s.int8.json"', 'detector = ""')
    text = text.replace('depth = "../models/twdepth-s.fp32.json"', 'depth = ""')
    assert 'detector = ""' in text and 'depth = ""' in text
    cfg.write_text(text)
    # the bundled config refers to files next to it; keep only keys that need none
    r = pipeline_figures(str(no_depth), 6, str(cfg), latency=False, rounds=2)
    assert r["frames"] > 0
    assert [p["mode"] for p in r["passes"]] == ["serial", "overlapped", "serial", "overlapped"]
    assert r["identical_to_serial"] is True
    assert "no depth" in r["inputs"] and "bundled" not in r["inputs"]
    assert r["baseline"]["fps"] is None and r["speedup_vs_baseline"] is None


def test_naive_baseline_skips_frames_without_depth(recordings):
    with_depth, _ = recordings
    rec = Recording(with_depth)
    site = load_site_text(rec.site_text)
    frames = list(rec.frames(with_depth=True, stop=2))
    bare = [Frame(seq=f.seq, t_capture=f.t_capture, image=f.image) for f in frames]
    assert naive_baseline_fps(site, rec.size, bare) == 0.0          # no depth at all: not measured
    assert naive_baseline_fps(site, rec.size, [np.zeros(3)]) == 0.0  # wrong size: skipped
    assert naive_baseline_fps(site, rec.size, bare + frames) > 0.0   # depth maps, frames or arrays
    assert naive_baseline_fps(site, rec.size, [f.depth for f in frames]) > 0.0


def test_latency_counts_every_frame_it_processed(recordings, tmp_path):
    from comms.config_store import ConfigStore
    from firmware_host.commands.config import DEFAULT_CONFIG
    from firmware_host.unit.models_loader import Models
    from firmware_host.unit.processing import UnitProcessor

    with_depth, _ = recordings
    rec = Recording(with_depth)
    site = load_site_text(rec.site_text)
    store = ConfigStore(DEFAULT_CONFIG, state_dir=tmp_path / "state")
    proc = UnitProcessor(site, rec.size, store.config.alarm, Models(), oracle_boxes=True, oracle_depth=True)
    seqs = [e.seq for e in rec.frame_index][:6]
    lat = capture_to_bus_latency(rec, proc, seqs, tmp_path / "lat", speed=50.0)
    assert lat["frames"] + lat["dropped"] == len(seqs) - 1   # the first frame is the warm-up
    assert lat["n"] == lat["frames"] > 0
    assert lat["p99"] >= lat["p50"] > 0


@pytest.mark.slow
def test_bench_renders_its_own_recording(capsys):
    p = argparse.ArgumentParser()
    bench.register(p.add_subparsers())
    args = p.parse_args(["bench", "--frames", "20", "--repeat", "1", "--json"])
    assert args.func(args) == 0
    _check_figures(json.loads(capsys.readouterr().out))

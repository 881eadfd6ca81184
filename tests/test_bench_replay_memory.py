"""`towerwatch replay` keeps memory flat: nothing per frame (images, depth, results) is held
once the frame is written out, whatever the recording's length (issue 14)."""
from __future__ import annotations

import tracemalloc

from comms.config_store import ConfigStore
from firmware_host.commands.config import DEFAULT_CONFIG
from firmware_host.unit.models_loader import Models
from firmware_host.unit.processing import UnitProcessor
from firmware_host.commands.replay import replay
from pipeline.site import load_site_text
from storage.recording import Recording
from sim.scenario import load
from sim.twin import Twin


def test_replay_memory_does_not_grow_with_frames(tmp_path):
    rec_dir = tmp_path / "rec"
    Twin(load("crane_breach"), seed=5, size=(320, 180)).write(rec_dir, frames=45, with_depth=True)
    rec = Recording(rec_dir)
    store = ConfigStore(DEFAULT_CONFIG, state_dir=tmp_path / "state")
    proc = UnitProcessor(load_site_text(rec.site_text), rec.size, store.config.alarm, Models(),
                         oracle_boxes=True, oracle_depth=True)
    # built on first use (the first hazard in view), once: not growth
    proc.perception.site.distances, proc.perception.site.nominal_distances
    seen: dict[int, int] = {}
    calls = []

    def progress(i, n):          # the eval command's hook must keep working
        calls.append((i, n))
        if i in (10, 45):
            seen[i] = tracemalloc.get_traced_memory()[0]

    out = tmp_path / "out"
    out.mkdir()
    tracemalloc.start()
    try:
        summary = replay(rec, proc, out, video=True, progress=progress)
    finally:
        tracemalloc.stop()
    assert summary["frames"] == 45
    assert calls[-1] == (45, 45) and len(calls) == 45
    # one frame's arrays at this size are ~0.9 MB (image, depth, metric depth); holding them
    # for 35 frames would add > 30 MB
    assert seen[45] - seen[10] < 2 * 2 ** 20, (seen[45] - seen[10]) / 2 ** 20

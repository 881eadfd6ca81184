"""Long run: memory and file descriptors stay flat over many replayed frames.
Slow; the one-hour figure comes from `towerwatch bench --soak-frames 36000`."""
from __future__ import annotations

import pytest

from firmware_host.commands.bench_pipeline import soak
from sim.scenario import load
from sim.twin import Twin


@pytest.mark.slow
def test_long_replay_keeps_memory_and_fds_flat(tmp_path):
    rec = tmp_path / "excavator_pass"
    Twin(load("excavator_pass"), seed=8, size=(320, 180)).write(rec, with_depth=True)
    result = soak(str(rec), frames=6000, config=None, sample_every=500)
    print(result)
    assert result["frames"] == 6000 and result["loop"] == "serial"
    assert result["rss_growth_mb"] < 20.0
    first, last = result["fds_first_last"]
    assert last <= first + 2


@pytest.mark.slow
def test_long_run_on_the_bundled_models_keeps_memory_and_fds_flat(tmp_path):
    rec = tmp_path / "crane_breach"
    Twin(load("crane_breach"), seed=8, size=(320, 180)).write(rec, with_depth=False)
    result = soak(str(rec), frames=1500, config=None, sample_every=250, models=True)
    print(result)
    assert result["inputs"] == "the config's models"
    assert result["loop"] == "overlapped"      # the loop `towerwatch run` uses by default
    assert result["frames"] == 1500
    assert result["rss_growth_mb"] < 20.0
    first, last = result["fds_first_last"]
    assert last <= first + 2

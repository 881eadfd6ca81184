"""The INT8 depth model's calibration frames from the bundled scenarios (models/train/all.py)."""
from __future__ import annotations

import numpy as np

from models.train.all import CALIB_SCENE_SEED, MODELS_DIR, scene_calibration
from sim.scenario import list_scenarios

DEPTH_MANIFEST = MODELS_DIR / "twdepth-s.fp32.json"


def test_scene_calibration_is_every_bundled_scenario_preprocessed_as_the_depth_manifest_says():
    names = [n for n, _ in list_scenarios()]
    got = scene_calibration(DEPTH_MANIFEST, frames=2, size=(320, 180))
    assert len(got) == 2 * len(names) and len(names) >= 14
    assert all(t.shape == (1, 3, 216, 384) and t.dtype == np.float32 for t in got)
    assert all(0.0 <= float(t.min()) and float(t.max()) <= 1.0 for t in got)
    # the first and last frame of a scenario differ, and so do the scenarios' first frames
    assert all(not np.array_equal(got[2 * i], got[2 * i + 1]) for i in range(len(names)) if names[i] != "empty_day")
    firsts = [got[2 * i].tobytes() for i in range(len(names))]
    assert len(set(firsts)) == len(names)
    # a seed of its own, and the same frames each time it is drawn
    assert CALIB_SCENE_SEED not in (1, 2, 3, 4, 5, 7, 8, 31, 32) and not 2101 <= CALIB_SCENE_SEED <= 2114
    again = scene_calibration(DEPTH_MANIFEST, frames=2, size=(320, 180))
    assert all(np.array_equal(a, b) for a, b in zip(got, again))

"""Shared test fixtures: paths to the repo, bundled config and the KITTI samples."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "config"
SITES_DIR = CONFIG_DIR / "sites"


def kitti_root() -> Path:
    env = os.environ.get("TOWERWATCH_KITTI")
    return Path(env) if env else REPO.parent / "shared" / "data" / "kitti"


@pytest.fixture
def site_110_text() -> str:
    return (SITES_DIR / "span_110kv.toml").read_text()


def wait_for(pred, timeout: float, step: float = 0.01):
    """Poll ``pred`` until it returns something truthy or ``timeout`` s pass; its last value."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step)
    return pred()

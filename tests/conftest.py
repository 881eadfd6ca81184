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


@pytest.fixture(scope="session", autouse=True)
def compiled_loops():
    """numba compiles the geometry loops once, here, and caches them beside their source, so a
    unit started in a subprocess loads them (about 1 s) instead of compiling them (17-45 s) under
    a test's timeout."""
    from pipeline.perception import compile_loops
    from pipeline.site import load_site_text

    path = SITES_DIR / "span_110kv.toml"
    compile_loops(load_site_text(path.read_text(), str(path)))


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


def random_span_distances(rng):
    """A random span for the distance tests: one planar conductor with a random envelope (and sag
    band when it has one), a non-planar wiggly wire, a tower and a keep-out. Returns
    (SiteDistances, p1, p2, envelope polylines, wiggly wire)."""
    import numpy as np

    from pipeline.catenary import Catenary
    from pipeline.distance import SiteDistances, conductor_envelope_polylines
    from pipeline.structures import KeepOut, Prism, Tower

    p1 = rng.uniform([-50, -50, 20], [50, 50, 60])
    p2 = p1 + np.r_[rng.uniform(-300, 300, 2), rng.uniform(-15, 15)]
    c1, c2 = sorted(rng.uniform(300, 3000, 2))
    polys = conductor_envelope_polylines(p1, p2, c1, c2, n_curves=int(rng.integers(1, 6)))
    band = (Catenary(p1, p2, c1), Catenary(p1, p2, c2)) if c1 < c2 and len(polys) > 1 else None
    tower = Tower.default_body("T", p1 - [0, 0, p1[2]], p1[2] + 2.0, heading_deg=float(rng.uniform(0, 90)))
    keep = KeepOut("K", Prism(np.array([[0, 0], [12, 1], [14, 9], [5, 14], [-2, 8]]) + p2[:2], 0.0, 8.0))
    wiggly = np.column_stack([np.linspace(0, 50, 40), 5 * np.sin(np.linspace(0, 6, 40)),
                              np.full(40, 30.0)]) + p1 * [1, 1, 0]
    sd = SiteDistances(conductors=[("A", polys, band), ("W", wiggly)], towers=[tower], keepouts=[keep])
    return sd, p1, p2, polys, wiggly

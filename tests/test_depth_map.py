"""MetricDepth: a window converted on demand holds the same values as the whole map, and
lifting reads the same pixels from it as from the converted map."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.anchoring import anchor
from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.depth_map import MetricDepth
from pipeline.lifting import lift


def network_output(seed: int = 0) -> np.ndarray:
    """float32 relative inverse depth with NaNs, zeros and negatives sprinkled in."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.5, 3.0, (90, 120)).astype(np.float32)
    r[rng.random(r.shape) < 0.02] = np.nan
    r[rng.random(r.shape) < 0.02] = -1.0
    r[rng.random(r.shape) < 0.02] = 0.0
    return r


@pytest.mark.parametrize("kind", ["inverse", "metric"])
def test_every_window_holds_the_whole_maps_values(kind: str) -> None:
    r = network_output()
    a, b = 0.011, -0.004          # some pixels map to a non-positive inverse depth: NaN
    whole = (MetricDepth.inverse(r, a, b) if kind == "inverse" else MetricDepth.metric(r)).full()
    rng = np.random.default_rng(1)
    for _ in range(50):
        r0, c0 = int(rng.integers(0, 89)), int(rng.integers(0, 119))
        r1, c1 = int(rng.integers(r0 + 1, 91)), int(rng.integers(c0 + 1, 121))
        fresh = MetricDepth.inverse(r, a, b) if kind == "inverse" else MetricDepth.metric(r)
        np.testing.assert_array_equal(fresh.window(r0, r1, c0, c1), whole[r0:r1, c0:c1])
    assert whole.dtype == np.float64
    assert np.isnan(whole[np.isnan(r)]).all()
    assert not (whole[np.isfinite(whole)] <= 0).any()


def test_inverse_depth_is_one_over_the_fitted_line() -> None:
    r = np.array([[1.0, 2.0], [0.0, np.nan]], dtype=np.float32)
    d = MetricDepth.inverse(r, 0.5, -0.25).full()
    np.testing.assert_allclose(d[0], [4.0, 1 / 0.75])
    assert np.isnan(d[1]).all()             # 1 / −0.25 and NaN are no depth


def test_lifting_a_window_reads_what_the_whole_map_reads() -> None:
    cam = Camera(Intrinsics(120, 90, 100.0, 100.0, 59.5, 44.5), Pose((0.0, -30.0, 6.0), 0.0, -8.0, 0.0))
    bg = np.repeat(np.linspace(80.0, 20.0, 90)[:, None], 120, axis=1)
    inv = (2.0 / bg).astype(np.float32)
    inv[30:60, 40:80] = 2 / 12.0 + np.float32(0.001) * np.arange(40, dtype=np.float32)
    res = anchor(inv, bg, [(40, 30, 79, 59)])
    assert res.ok and res.a == pytest.approx(0.5, rel=1e-3)
    box = (39.6, 29.5, 80.2, 60.4)
    lazy, whole = lift(box, res.depth, cam, bg), lift(box, res.metric_depth, cam, bg)
    assert lazy.ok and lazy.n_foreground == whole.n_foreground == 30 * 40
    np.testing.assert_array_equal(lazy.points, whole.points)
    np.testing.assert_array_equal(lazy.depth, whole.depth)


def test_a_map_of_the_wrong_size_is_refused_by_name() -> None:
    cam = Camera(Intrinsics(120, 90, 100.0, 100.0, 59.5, 44.5), Pose((0.0, -30.0, 6.0), 0.0, -8.0, 0.0))
    res = lift((10, 10, 20, 20), MetricDepth.inverse(np.ones((45, 60), np.float32), 0.1, 0.0), cam)
    assert not res.ok and "depth map (45, 60)" in res.reason
    with pytest.raises(ValueError, match="unknown depth kind"):
        MetricDepth(np.ones((2, 2)), "disparity")

"""Lifting: foreground pixels in front of the known background and in the dominant depth mode
become site-frame points; farthest-point sampling is deterministic and covers the object."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.lifting import base_column, dominant_mode, farthest_point_sampling, lift

CAM = Camera(Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5), Pose((5.0, -20.0, 8.0), 10.0, -6.0, 0.5))
BOX = (100.0, 60.0, 220.0, 200.0)
OBJ = (slice(80, 181), slice(120, 201))


def scene(smear: bool = True, seed: int = 0):
    """Background 60 m (with 1 % noise), an object at ~20 m inside BOX with a 3-pixel smear of
    interpolated depths along its left and right edges."""
    rng = np.random.default_rng(seed)
    bg = np.full((240, 320), 60.0)
    depth = bg * (1 + 0.01 * rng.standard_normal(bg.shape))
    obj = 20.0 + 0.5 * rng.random((101, 81))
    depth[OBJ] = obj
    truth = np.zeros(bg.shape, bool)
    truth[OBJ] = True
    if smear:
        for k, t in enumerate((0.25, 0.5, 0.75)):
            depth[80:181, 117 + k] = 60.0 + (20.0 - 60.0) * (k + 1) / 4
            depth[80:181, 203 - k] = 60.0 + (20.0 - 60.0) * t
    return depth, bg, truth


def full_mask(res) -> np.ndarray:
    m = np.zeros((240, 320), bool)
    c0, r0 = res.origin
    m[r0:r0 + res.mask.shape[0], c0:c0 + res.mask.shape[1]] = res.mask
    return m


def test_keeps_the_object_and_rejects_background_and_smear():
    depth, bg, truth = scene()
    res = lift(BOX, depth, CAM, bg, n_points=256)
    assert res.ok and len(res.points) == 256 and res.n_foreground == truth.sum()
    m = full_mask(res)
    assert np.array_equal(m, truth)
    assert np.all((res.depth >= 20.0) & (res.depth <= 20.5))
    uv, z = CAM.project(res.points)
    np.testing.assert_allclose(uv, res.uv, atol=1e-6)
    np.testing.assert_allclose(z, res.depth, rtol=1e-9)
    assert np.all(depth[res.uv[:, 1].astype(int), res.uv[:, 0].astype(int)] == res.depth)


def test_base_column_is_where_the_chassis_stands_not_the_box_centre():
    """A machine whose boom reaches up and out to the right: its box's centre lies over the boom,
    its chassis (the bottom rows) at the left."""
    bg = np.full((240, 320), 60.0)
    depth = bg.copy()
    depth[170:201, 100:141] = 20.0                     # chassis: columns 100-140, rows 170-200
    for k in range(120):                               # a boom rising to the box's top right
        r, c = 170 - k, 120 + k // 1
        depth[r - 1:r + 1, c:c + 2] = 20.0
    box = (100.0, 50.0, 241.0, 200.0)
    res = lift(box, depth, CAM, bg, n_points=64)
    assert res.ok
    assert base_column(res) == pytest.approx(120.0, abs=1.0)
    assert abs(0.5 * (box[0] + box[2]) - 120.0) > 40


def test_base_column_needs_pixels_in_the_bottom_band():
    bg = np.full((240, 320), 60.0)
    depth = bg.copy()
    depth[60:70, 150:160] = 20.0                       # only at the box's top
    res = lift((100.0, 60.0, 220.0, 200.0), depth, CAM, bg, n_points=64)
    assert res.ok and math.isnan(base_column(res))
    assert math.isnan(base_column(lift((0.0, 0.0, -1.0, -1.0), depth, CAM, bg)))


def test_depth_mode_alone_separates_object_without_a_site_model():
    depth, _, truth = scene()
    res = lift(BOX, depth, CAM, None, n_points=64)
    m = full_mask(res)
    assert (m & truth).sum() == truth.sum() and (m & ~truth).sum() == 0


def test_background_mode_dominant_without_margin_test_but_not_with_it():
    depth, bg, truth = scene(smear=False)
    wide = (40.0, 20.0, 300.0, 230.0)
    blind = lift(wide, depth, CAM, None, n_points=16)
    assert np.all(blind.depth > 50), "without a site model the larger background mode wins"
    res = lift(wide, depth, CAM, bg, n_points=16)
    assert np.array_equal(full_mask(res), truth)


def test_object_against_sky_is_kept():
    depth, bg, truth = scene(smear=False)
    bg[:] = np.nan
    depth[~truth] = np.nan
    res = lift(BOX, depth, CAM, bg, n_points=32)
    assert np.array_equal(full_mask(res), truth)


def test_extended_object_keeps_its_whole_depth_range():
    depth, bg, truth = scene(smear=False)
    depth[OBJ] = np.linspace(15.0, 35.0, 101)[:, None] * np.ones((1, 81))
    res = lift(BOX, depth, CAM, bg, n_points=64)
    assert np.array_equal(full_mask(res), truth)
    assert res.depth.min() < 16.0 and res.depth.max() > 34.0


@pytest.mark.parametrize("case, reason", [
    ("behind", "in front of the background"), ("nan", "no finite depth"),
    ("outside", "no pixel centre"), ("shape", "does not match"), ("bgshape", "does not match"),
    ("nanbox", "non-finite"), ("inverted", "no pixel centre"), ("tiny", "no pixel centre"),
])
def test_bad_inputs_give_an_empty_result_with_a_reason(case, reason):
    depth, bg, _ = scene()
    box, bgr = BOX, bg
    if case == "behind":
        depth = bg * 1.5
    elif case == "nan":
        depth = np.full_like(bg, np.nan)
    elif case == "outside":
        box = (400.0, 10.0, 500.0, 50.0)
    elif case == "shape":
        depth = depth[:100]
    elif case == "bgshape":
        bgr = bg[:, :100]
    elif case == "nanbox":
        box = (np.nan, 0.0, 10.0, 10.0)
    elif case == "inverted":
        box = (200.0, 100.0, 150.0, 50.0)
    elif case == "tiny":
        box = (150.2, 100.2, 150.8, 100.8)
    res = lift(box, depth, CAM, bgr)
    assert not res.ok and reason in res.reason
    assert res.points.shape == (0, 3) and res.uv.shape == (0, 2) and res.depth.shape == (0,)


def test_one_pixel_box_is_defined():
    depth, bg, _ = scene()
    res = lift((150.0, 100.0, 150.0, 100.0), depth, CAM, bg)
    assert res.ok and len(res.points) == 1 and res.mask.shape == (1, 1)


def test_fps_is_deterministic_and_covers_better_than_random():
    rng = np.random.default_rng(2)
    pts = rng.random((4000, 3)) * (10.0, 4.0, 2.0)
    a = farthest_point_sampling(pts, 64)
    b = farthest_point_sampling(pts.copy(), 64)
    assert np.array_equal(a, b) and len(np.unique(a)) == 64

    def covering_radius(idx):
        d = np.linalg.norm(pts[:, None, :] - pts[idx][None, :, :], axis=2)
        return d.min(axis=1).max()

    rand = [covering_radius(rng.choice(4000, 64, replace=False)) for _ in range(5)]
    assert covering_radius(a) < 0.75 * min(rand)
    extremes = {int(np.argmin(pts[:, 0])), int(np.argmax(pts[:, 0]))}
    assert np.linalg.norm(pts[list(extremes)][:, None] - pts[a][None], axis=2).min(axis=1).max() < 1.0


def test_fps_edge_cases():
    pts = np.array([[0.0, 0, 0], [np.nan, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    assert sorted(farthest_point_sampling(pts, 10).tolist()) == [0, 2, 3]
    two = farthest_point_sampling(pts, 2).tolist()
    assert 1 not in two and set(two) == {0, 3}
    assert farthest_point_sampling(pts, 0).size == 0
    assert farthest_point_sampling(np.empty((0, 3)), 5).size == 0


def test_dominant_mode_picks_the_bigger_cluster():
    d = np.concatenate([np.full(300, 10.0), np.full(100, 30.0), np.linspace(10.5, 29.5, 10)])
    m = dominant_mode(d)
    assert m[:300].all() and not m[300:400].any() and m[400:].sum() <= 1
    assert dominant_mode(np.empty(0)).size == 0


def test_large_objects_are_thinned_on_a_grid_and_still_covered():
    depth = np.full((240, 320), 60.0)
    bg = depth.copy()
    depth[10:230, 20:300] = 25.0
    res = lift((20.0, 10.0, 299.0, 229.0), depth, CAM, bg, n_points=128)
    assert res.n_foreground == 220 * 280 and len(res.points) == 128
    u, v = res.uv[:, 0], res.uv[:, 1]
    assert u.min() < 30 and u.max() > 288 and v.min() < 20 and v.max() > 218
    assert len(np.unique(u)) > 20 and len(np.unique(v)) > 20


def test_background_pixels_read_between_object_and_background_go_to_the_background():
    """A car at 20 m in front of a tower's foot at 30 m: the tower pixels in its box read
    20.5-29 m (in front of the background by more than the margin, and joined to the object's
    depth mode). Each goes to the nearer of the two known depths."""
    from pipeline.lifting import nearer_to_object
    depth, bg, truth = scene(smear=False)
    tower = (slice(80, 181), slice(141, 201))          # the right three quarters of the object's box
    bg[tower] = 30.0
    depth[tower] = np.linspace(20.5, 29.0, 60)[None, :] * np.ones((101, 1))   # no gap to the object
    res = lift(BOX, depth, CAM, bg, n_points=2000, split_background=True)
    assert res.ok and res.depth.max() < 26.0          # nearer the object's own depth than the tower's 30 m
    assert lift(BOX, depth, CAM, bg, n_points=2000).depth.max() > 28.0   # machines: not split
    own = nearer_to_object(np.array([20.0, 20.2, 20.4, 24.0, 27.0, 40.0]),
                           np.array([30.0, 30.0, 30.0, 30.0, 30.0, np.nan]))
    assert own.tolist() == [True, True, True, True, False, True]   # sky (NaN background): the object's


def _fps_reference(pts: np.ndarray, n: int) -> np.ndarray:
    """The greedy order written out with numpy arrays: what the compiled loop must reproduce."""
    c = pts.mean(axis=0)
    i = int(np.argmax(((pts - c) ** 2).sum(axis=1)))
    chosen, d = [i], ((pts - pts[i]) ** 2).sum(axis=1)
    for _ in range(1, n):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, ((pts - pts[i]) ** 2).sum(axis=1))
    return np.array(chosen)


def test_fps_matches_the_greedy_order_pick_for_pick():
    rng = np.random.default_rng(5)
    # a lifted object's shape: a dense face, a thin boom, repeated pixels (ties)
    face = rng.random((1500, 3)) * (6.0, 0.3, 3.0)
    boom = np.linspace(0.0, 1.0, 300)[:, None] * (20.0, 2.0, 25.0)
    pts = np.vstack([face, boom, face[:50]]) + (100.0, 250.0, 30.0)
    assert np.array_equal(farthest_point_sampling(pts, 128), _fps_reference(pts, 128))


def _dominant_mode_reference(d, bin_rel=0.02, keep_frac=0.05, gap_bins=1):
    """``dominant_mode`` as numpy arrays (before it was one compiled pass)."""
    import math

    ld = np.log(d)
    width = math.log1p(bin_rel)
    k = np.floor((ld - float(ld.min())) / width).astype(np.intp)
    smooth = np.convolve(np.pad(np.bincount(k).astype(float), 1), [0.25, 0.5, 0.25], mode="valid")
    peak = int(np.argmax(smooth))
    strong = smooth >= keep_frac * smooth[peak]

    def walk(step):
        i, last, weak = peak, peak, 0
        while 0 <= i + step < len(strong):
            i += step
            if strong[i]:
                last, weak = i, 0
            else:
                weak += 1
                if weak > gap_bins:
                    break
        return last

    return (k >= walk(-1)) & (k <= walk(+1))


def test_dominant_mode_agrees_with_the_array_form():
    from pipeline.lifting import dominant_mode

    rng = np.random.default_rng(17)
    for trial in range(60):
        parts = [rng.normal(rng.uniform(10, 300), rng.uniform(0.1, 20), int(rng.integers(1, 400)))
                 for _ in range(int(rng.integers(1, 4)))]
        d = np.abs(np.concatenate(parts)) + 0.5
        kw = {"bin_rel": float(rng.choice([0.01, 0.02, 0.05])), "keep_frac": float(rng.choice([0.05, 0.2])),
              "gap_bins": int(rng.integers(0, 3))}
        assert np.array_equal(dominant_mode(d, **kw), _dominant_mode_reference(d, **kw))
    assert dominant_mode(np.array([7.0])).tolist() == [True]
    assert dominant_mode(np.empty(0)).shape == (0,)


def test_foreground_mode_is_foreground_then_dominant_mode():
    """The one compiled call gives the pixels, in order, that the foreground test and then the
    dominant depth mode keep, on crops with sky, NaN, zeros, a background and two depth modes."""
    from pipeline.lifting import _foreground, _foreground_mode, dominant_mode

    rng = np.random.default_rng(11)
    for trial in range(60):
        h, w = rng.integers(1, 40, size=2)
        crop = np.where(rng.random((h, w)) < 0.6, rng.normal(80.0, 1.5, (h, w)), rng.normal(120.0, 3.0, (h, w)))
        crop[rng.random((h, w)) < 0.1] = np.nan
        crop[rng.random((h, w)) < 0.05] = 0.0
        bg = rng.uniform(90.0, 200.0, (h, w))
        bg[rng.random((h, w)) < 0.2] = np.nan
        use_bg = bool(trial % 2)
        b = bg if use_bg else crop
        rows, cols, n_depth = _foreground(crop, b, use_bg, 0.3, 0.05)
        r2, c2, z2, n2 = _foreground_mode(crop, b, use_bg, 0.3, 0.05, math.log1p(0.02), 0.05, 1)
        assert n2 == n_depth
        if rows.size:
            keep = dominant_mode(crop[rows, cols], 0.02, 0.05)
            rows, cols = rows[keep], cols[keep]
        assert np.array_equal(r2, rows) and np.array_equal(c2, cols)
        assert np.array_equal(z2, crop[rows, cols])

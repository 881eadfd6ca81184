"""Scene anchoring: site background depth, robust scale/shift fit with its quality verdict, and
camera-motion detection in degrees."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.anchoring import (CameraMotionDetector, anchor, background_depth, background_samples, box_mask)
from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.site import load_site_text

SIZE = (320, 180)


@pytest.fixture(scope="module")
def site(request):
    from conftest import SITES_DIR

    return load_site_text((SITES_DIR / "span_110kv.toml").read_text())


@pytest.fixture(scope="module")
def bg(site):
    return background_depth(site, size=SIZE)


def small_camera(site) -> Camera:
    return Camera(site.camera.intrinsics.scaled(*SIZE), site.camera.pose)


def test_background_depth_is_the_ground_and_nan_for_sky(site, bg):
    assert bg.shape == (SIZE[1], SIZE[0])
    cam = small_camera(site)
    rows = np.arange(SIZE[1])
    sky = np.isnan(bg[:, SIZE[0] // 2])
    assert sky[0] and not sky[-1]
    assert np.all(np.diff(sky.astype(int)) <= 0), "sky only above the ground"
    v, u = np.nonzero(np.isfinite(bg))
    pick = np.random.default_rng(0).choice(len(v), 300, replace=False)
    uv = np.stack([u[pick], v[pick]], axis=1).astype(float)
    pts = cam.unproject(uv, bg[v[pick], u[pick]])
    np.testing.assert_allclose(pts[:, 2], site.ground.height(pts[:, 0], pts[:, 1]), atol=1e-6)
    assert np.nanmax(bg[rows[-1]]) < np.nanmin(bg[rows[-1] - 40]), "nearer toward the image bottom"


def test_towers_occlude_the_ground_when_included(site, bg):
    with_towers = background_depth(site, size=SIZE, include_towers=True)
    cam = small_camera(site)
    t1 = site.towers[0]
    uv, depth = cam.project(np.array([[t1.position[0], t1.position[1], 15.0]]))
    u, v = np.round(uv[0]).astype(int)
    assert np.isnan(bg[v, u]) or bg[v, u] > depth[0] + 5
    assert with_towers[v, u] == pytest.approx(depth[0], abs=5.0)
    assert np.all((with_towers <= bg) | np.isnan(bg))


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_background_depth_cast_in_blocks_of_rows_is_the_whole_frame_cast_at_once(site_file, monkeypatch):
    """The background is cast a block of image rows at a time (bounded temporaries at start-up);
    the blocks, down to a row and a few pixels, give the map of one cast over the whole frame, on
    the plane site and on the heightmap site (whose bisection stops at 0.5 mm along the ray)."""
    import pipeline.anchoring as anchoring
    from conftest import SITES_DIR

    site = load_site_text((SITES_DIR / site_file).read_text())
    size = (320, 180)
    monkeypatch.setattr(anchoring, "BACKGROUND_CHUNK_PX", 10 ** 9)
    whole = [background_depth(site, size=size, include_towers=t) for t in (False, True)]
    for chunk in (1, 320, 5000):
        monkeypatch.setattr(anchoring, "BACKGROUND_CHUNK_PX", chunk)
        for ref, t in zip(whole, (False, True)):
            got = background_depth(site, size=size, include_towers=t)
            assert np.array_equal(np.isnan(got), np.isnan(ref))
            assert np.isfinite(ref).mean() > 0.3
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-3, equal_nan=True)


def synthetic_relative(bg, a=2.5, b=-0.004, noise=0.01, outliers=0.2, seed=0):
    """Relative inverse depth r with 1/z = a·r + b on the background, relative noise, a share
    of wild outliers, and sky (where bg is NaN) at r = 0."""
    rng = np.random.default_rng(seed)
    inv = 1.0 / bg * (1 + noise * rng.standard_normal(bg.shape))
    r = (inv - b) / a
    wild = rng.random(bg.shape) < outliers
    r[wild] = rng.uniform(np.nanmin(r), np.nanmax(r), wild.sum())
    return np.where(np.isfinite(bg), r, 0.0)


def test_anchor_recovers_scale_and_shift_despite_noise_and_outliers(bg):
    r = synthetic_relative(bg)
    res = anchor(r, bg)
    assert res.ok, res.reason
    assert res.a == pytest.approx(2.5, rel=0.02) and res.b == pytest.approx(-0.004, abs=2e-4)
    assert res.residual < 0.03 and 0.7 < res.inlier_fraction < 0.9
    clean = np.isfinite(bg) & (np.abs(res.metric_depth / bg - 1) < 0.05)
    assert clean.mean() > 0.5 * np.isfinite(bg).mean()


def test_detections_are_excluded_from_the_fit(bg):
    r = synthetic_relative(bg, outliers=0.0, noise=0.005)
    h, w = bg.shape
    boxes = [(0, h // 2, w - 1, h - 1)]
    r_obj = r.copy()
    r_obj[box_mask(bg.shape, boxes)] *= 3.0
    fooled = anchor(r_obj, bg, max_samples=8000)
    res = anchor(r_obj, bg, boxes, box_margin_px=2, max_samples=8000)
    assert res.ok and res.a == pytest.approx(2.5, rel=0.01)
    assert abs(fooled.a - 2.5) > 0.05 or not fooled.ok
    assert res.n_samples < fooled.n_samples
    inside = box_mask(bg.shape, boxes)
    expected = 1.0 / (2.5 * r_obj[inside] - 0.004)
    assert np.nanmedian(res.metric_depth[inside] / expected) == pytest.approx(1.0, abs=0.01)


def test_garbage_flat_nan_and_wrong_sense_are_refused(bg):
    rng = np.random.default_rng(3)
    garbage = anchor(rng.random(bg.shape), bg, max_samples=5000)
    assert not garbage.ok and ("residual" in garbage.reason or "inlier" in garbage.reason
                               or "slope" in garbage.reason)
    flat = anchor(np.ones_like(bg), bg)
    assert not flat.ok and "flat" in flat.reason
    nan = anchor(np.full_like(bg, np.nan), bg)
    assert not nan.ok and "only 0 background pixels" in nan.reason
    assert np.isnan(nan.metric_depth).all() and nan.metric_depth.shape == bg.shape
    depth_not_inverse = anchor(np.where(np.isfinite(bg), bg, 0.0), bg, max_samples=5000)
    assert not depth_not_inverse.ok
    shape = anchor(np.ones((10, 10)), bg)
    assert not shape.ok and "differ in size" in shape.reason
    everything_boxed = anchor(synthetic_relative(bg), bg, [(0, 0, SIZE[0], SIZE[1])])
    assert not everything_boxed.ok and "background pixels" in everything_boxed.reason


def test_metric_models_get_the_residual_check_only(bg):
    rng = np.random.default_rng(4)
    good = np.where(np.isfinite(bg), bg * (1 + 0.02 * rng.standard_normal(bg.shape)), 500.0)
    res = anchor(good, bg, metric=True)
    assert res.ok and (res.a, res.b) == (1.0, 0.0)
    assert res.residual == pytest.approx(0.02, rel=0.25)
    np.testing.assert_array_equal(res.metric_depth, good)
    biased = anchor(good * 1.3, bg, metric=True)
    assert not biased.ok and "residual" in biased.reason


def test_kept_background_samples_give_the_same_fit(bg):
    """``samples=background_samples(bg)`` (the unit keeps them per camera, issue 14) gives the
    anchor of a full scan bit for bit: fitted, metric, refused."""
    samples = background_samples(bg)
    assert samples.size == int((np.isfinite(bg) & (bg > 0)).sum())
    rng = np.random.default_rng(9)
    metric = np.where(np.isfinite(bg), bg * (1 + 0.02 * rng.standard_normal(bg.shape)), 500.0)
    h, w = bg.shape
    for rel, kw in ((synthetic_relative(bg), {}), (metric, {"metric": True}), (np.ones_like(bg), {}),
                    (synthetic_relative(bg), {"exclude_boxes": [(0, h // 3, w // 2, h - 1)]})):
        a, b = anchor(rel, bg, **kw), anchor(rel, bg, samples=samples, **kw)
        assert (a.ok, a.reason, a.n_samples) == (b.ok, b.reason, b.n_samples)
        for x, y in ((a.a, b.a), (a.b, b.b), (a.residual, b.residual), (a.inlier_fraction, b.inlier_fraction)):
            assert x == y or (math.isnan(x) and math.isnan(y))
        np.testing.assert_array_equal(a.metric_depth, b.metric_depth)


# ---- camera motion ---------------------------------------------------------------------------

K_INTR = Intrinsics(640, 360, 500.0, 500.0, 319.5, 179.5)
MOTION_CAM = Camera(K_INTR, Pose((0.0, 0.0, 10.0), 0.0, -5.0))


def texture(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((360, 640), np.float32)
    for sigma, weight in ((1.5, 0.5), (4.0, 1.0), (12.0, 1.0)):
        img += weight * cv2.GaussianBlur(rng.standard_normal((360, 640)).astype(np.float32), (0, 0), sigma)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def rotated_view(img, axis, deg) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, float) * math.radians(deg))
    K = K_INTR.K
    H = K @ R @ np.linalg.inv(K)
    return cv2.warpPerspective(img, H, (640, 360), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("axis", [(0, 1, 0), (1, 0, 0), (0, 0, 1)])
def test_one_degree_rotation_is_measured(axis):
    ref = texture()
    det = CameraMotionDetector(ref, MOTION_CAM)
    res = det.check(cv2.cvtColor(rotated_view(ref, axis, 1.0), cv2.COLOR_GRAY2BGR))
    assert res.ok, res.reason
    assert res.angle_deg == pytest.approx(1.0, abs=0.1)
    assert res.moved
    if axis == (0, 0, 1):
        assert abs(res.roll_deg) == pytest.approx(1.0, abs=0.1)
    else:
        assert np.hypot(*res.shift_px) == pytest.approx(500 * math.tan(math.radians(1)), rel=0.15)


def test_noise_only_is_not_movement():
    ref = texture()
    noisy = np.clip(ref + np.random.default_rng(5).normal(0, 4, ref.shape), 0, 255).astype(np.uint8)
    res = CameraMotionDetector(ref, MOTION_CAM).check(noisy)
    assert res.ok and not res.moved
    assert res.angle_deg < 0.05 and res.n_tracked > 50


def test_small_sway_below_threshold_and_lost_view():
    ref = texture()
    det = CameraMotionDetector(ref, MOTION_CAM, threshold_deg=0.3)
    sway = det.check(rotated_view(ref, (0, 1, 0), 0.15))
    assert sway.ok and not sway.moved and sway.angle_deg == pytest.approx(0.15, abs=0.05)
    covered = det.check(np.zeros_like(ref))
    assert covered.moved and not covered.ok and "landmarks lost" in covered.reason
    other = det.check(texture(seed=9))
    assert other.moved
    resized = det.check(np.zeros((100, 100), np.uint8))
    assert resized.moved and not resized.ok and "differs" in resized.reason


@pytest.mark.parametrize("reference", [np.full((360, 640), 128, np.uint8), np.zeros(50),
                                       np.zeros((4, 4)), np.full((360, 640), np.nan)])
def test_unusable_reference_is_reported_not_raised(reference):
    det = CameraMotionDetector(reference, MOTION_CAM)
    res = det.check(texture())
    assert not res.ok and not res.moved and "landmarks" in res.reason


def test_a_moving_object_does_not_fake_or_hide_rotation():
    ref = texture()
    cur = rotated_view(ref, (0, 1, 0), 1.0)
    patch = texture(seed=7)[100:260, 200:400]
    ref_obj, cur_obj = ref.copy(), cur.copy()
    ref_obj[100:260, 200:400] = patch
    cur_obj[100:260, 230:430] = patch
    res = CameraMotionDetector(ref_obj, MOTION_CAM).check(cur_obj)
    assert res.ok and res.angle_deg == pytest.approx(1.0, abs=0.1)
    still = ref.copy()
    still[100:260, 200:400] = patch
    moved_patch = ref.copy()
    moved_patch[100:260, 230:430] = patch
    assert CameraMotionDetector(still, MOTION_CAM).check(moved_patch).angle_deg < 0.1
    mask = np.ones_like(ref)
    mask[:, :320] = 0
    masked = CameraMotionDetector(ref, MOTION_CAM, mask=mask)
    assert len(masked.landmarks) > 20 and masked.landmarks[:, 0, 0].min() >= 320


def test_samples_are_the_first_usable_background_pixels_in_a_fixed_random_order(bg):
    """The anchor samples the first ``max_samples`` background pixels, in the camera's fixed
    random order, that are usable this frame: never a pixel inside a box, never a non-finite
    output, and spread over the whole background rather than the image's top rows."""
    from pipeline.anchoring import _usable_first

    order = background_samples(bg)
    assert not np.array_equal(order, np.sort(order)), "a random order, not pixel order"
    np.testing.assert_array_equal(order, background_samples(bg))       # the same every time
    h, w = bg.shape
    rel = synthetic_relative(bg)
    rel[: h // 2, : w // 4] = np.nan
    box = (w // 2, h // 2, w - 1, h - 1)
    excluded = box_mask(bg.shape, [box], 0.0)
    picked = _usable_first(rel, order, excluded, False, 500)
    usable = order[np.isfinite(rel.ravel()[order]) & ~excluded.ravel()[order]]
    np.testing.assert_array_equal(picked, usable[:500])
    rows, cols = np.divmod(picked, w)
    assert not excluded.ravel()[picked].any() and np.isfinite(rel.ravel()[picked]).all()
    assert rows.max() - rows.min() > 0.3 * h and cols.max() - cols.min() > 0.5 * w
    assert anchor(rel, bg, [box], box_margin_px=0.0, max_samples=500).n_samples == 500

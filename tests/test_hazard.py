"""3D boxes and hazard distances with σ from the depth uncertainty."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.box3d import fit_box, highest_point
from pipeline.hazard import measure, scale_along_rays, scale_copies
from pipeline.site import load_site_text

from conftest import SITES_DIR


@pytest.fixture(scope="module")
def site():
    return load_site_text((SITES_DIR / "span_110kv.toml").read_text())


def test_box_fits_a_rotated_block():
    rng = np.random.default_rng(0)
    local = rng.uniform([-5, -1.25, 0], [5, 1.25, 3.5], (2000, 3))
    yaw = np.radians(30)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    pts = local.copy()
    pts[:, :2] = local[:, :2] @ R.T + [20, 50]
    box = fit_box(pts, ground_z=0.0)
    assert box.size == pytest.approx([10, 2.5, 3.5], abs=0.1)
    assert box.yaw_deg % 180 == pytest.approx(30, abs=1.0)
    assert box.center == pytest.approx([20, 50, 1.75], abs=0.1)
    c = box.corners()
    assert c.shape == (8, 3) and c[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert highest_point(pts)[2] == pytest.approx(pts[:, 2].max())


def test_box_of_too_few_points_is_none():
    assert fit_box(np.zeros((2, 3))) is None
    assert fit_box(np.full((5, 3), np.nan)) is None
    assert highest_point(np.empty((0, 3))) is None


def test_scaled_copies_are_each_factor_s_scale_along_rays_in_order():
    rng = np.random.default_rng(3)
    p, c = rng.normal(50.0, 20.0, (37, 3)), np.array([1.0, -90.0, 10.0])
    fs = [0.97, 1.03, 0.9, 1.1, 0.5]
    got = scale_copies(p, c, fs)
    assert got.shape == (len(fs) * 37, 3)
    for k, f in enumerate(fs):
        assert np.array_equal(got[k * 37:(k + 1) * 37], scale_along_rays(p, c, f))
    assert scale_copies(np.empty((0, 3)), c, fs).shape == (0, 3)


def test_scale_along_rays_keeps_direction():
    c = np.array([1.0, 2.0, 3.0])
    p = np.array([[11.0, 2.0, 3.0]])
    assert scale_along_rays(p, c, 1.5)[0] == pytest.approx([16.0, 2.0, 3.0])


def test_sigma_grows_with_depth_sigma_and_d_low_errs_safe(site):
    cam = site.camera
    a = site.conductor("A")
    loosest, _ = a.envelope_extremes()
    target = loosest.points(np.array([60.0]))[0] - np.array([0.0, 0.0, 4.0])  # 4 m under the hottest sag
    depth = float(cam.world_to_camera(target[None])[0, 2])
    exact = measure(site.distances, target[None], cam.pose.centre, depth, 0.0)
    assert exact.by_id("A").distance_m == pytest.approx(4.0, abs=0.02)
    assert exact.by_id("A").sigma_m == pytest.approx(0.05)  # the floor
    loose = measure(site.distances, target[None], cam.pose.centre, depth, 0.05 * depth)
    tight = measure(site.distances, target[None], cam.pose.centre, depth, 0.01 * depth)
    assert loose.by_id("A").sigma_m > tight.by_id("A").sigma_m > 0.05
    d = loose.by_id("A").distance_m
    assert loose.by_id("A").d_low_m == pytest.approx(
        max(0.0, min(_least_over_interval(site, target, 0.05 * depth, np.arange(-2.0, 2.01, 0.5)), d - 0.1)))
    assert loose.nearest.element_id in {"A", "B", "C", "OPGW"}


def _least_over_interval(site, target, sigma_z, steps, element="A"):
    """The point's least distance to ``element`` over depths z + m·σ_z (m in ``steps``), each
    measured on its own, exactly."""
    cam = site.camera
    depth = float(cam.world_to_camera(target[None])[0, 2])
    return min(site.distances.query(scale_along_rays(target[None], cam.pose.centre, (depth + m * sigma_z) / depth))
               .by_id(element).distance for m in steps)


def test_d_low_is_the_least_distance_over_the_depth_interval_not_a_straight_line(site):
    """A far object with a depth σ of 30 % (cues that disagree): its distance to the line falls
    as it moves nearer the camera and stops falling beyond 1 σ, so the straight line d − 2σ
    through the ±1 σ readings puts it at the wire; the interval puts d_low at its true least
    distance there."""
    cam = site.camera
    c = np.asarray(cam.pose.centre, float)
    far = np.array([-30.0, 360.0, 0.5])
    z_far = float(cam.world_to_camera(far[None])[0, 2])
    big = 0.3 * z_far
    f = measure(site.distances, far[None], c, z_far, big)
    n = f.nearest
    line = max(0.0, n.distance_m - 2.0 * n.sigma_m)
    least = _least_over_interval(site, far, big, np.linspace(-2.0, 2.0, 161), n.element_id)
    assert least - 1e-6 <= n.d_low_m <= least + 0.25 * big * np.linalg.norm(far - c) / z_far
    assert n.d_low_m > line + 5.0
    assert n.alarm_sigma_m < n.sigma_m


def test_d_low_lies_under_every_distance_in_the_depth_interval(site):
    """Random points and depth σ: no depth in z ± 2σ (sampled finely) puts the point nearer an
    element than d_low, less what the 0.5 σ sampling can miss (a quarter σ along the ray)."""
    cam = site.camera
    c = np.asarray(cam.pose.centre, float)
    rng = np.random.default_rng(12)
    fine = np.linspace(-2.0, 2.0, 81)
    for _ in range(25):
        p = np.array([rng.uniform(-20, 20), rng.uniform(10, 300), rng.uniform(0, 20)])
        depth = float(cam.world_to_camera(p[None])[0, 2])
        s = rng.uniform(0.01, 0.3) * depth
        m = measure(site.distances, p[None], c, depth, s)
        slack = 0.25 * s * np.linalg.norm(p - c) / depth + 1e-6
        for e in m.elements:
            if e.kind in ("conductor", "tower"):
                assert _least_over_interval(site, p, s, fine, e.element_id) >= e.d_low_m - slack


def test_sigma_covers_the_distance_at_the_perturbed_depth(site):
    """Moving the object by its depth σ never takes the true distance below d − σ."""
    cam = site.camera
    rng = np.random.default_rng(4)
    for _ in range(20):
        p = np.array([rng.uniform(-20, 20), rng.uniform(10, 120), rng.uniform(0, 15)])
        depth = float(cam.world_to_camera(p[None])[0, 2])
        s = 0.03 * depth
        m = measure(site.distances, p[None], cam.pose.centre, depth, s)
        for f in (1 - 0.03, 1 + 0.03):
            moved = site.distances.query(scale_along_rays(p[None], cam.pose.centre, f))
            for e in moved.elements:
                c = m.by_id(e.element_id)
                assert e.distance >= c.distance_m - c.sigma_m - 1e-6


def test_undefined_inputs_give_defined_results(site):
    c = site.camera.pose.centre
    empty = measure(site.distances, np.empty((0, 3)), c, 50.0, 1.0)
    assert empty.nearest is None
    nan_depth = measure(site.distances, np.array([[0, 50, 2.0]]), c, float("nan"), 1.0)
    assert nan_depth.nearest.d_low_m == 0.0  # unknown range: treated as at the line
    inf_sigma = measure(site.distances, np.array([[0, 50, 2.0]]), c, 60.0, float("inf"))
    assert inf_sigma.nearest.d_low_m == 0.0


def test_keepouts_are_reported_but_do_not_drive_the_nearest(site):
    cam = site.camera
    near_zone = np.array([[-12.0, 0.0, 1.0]])  # 2 m west of the T1 foundation zone
    depth = float(cam.world_to_camera(near_zone)[0, 2])
    m = measure(site.distances, near_zone, cam.pose.centre, depth, 0.0)
    assert m.nearest_keepout.distance_m == pytest.approx(2.0, abs=1e-6)
    assert m.nearest.kind in ("conductor", "tower")


def test_back_extent_measures_the_hidden_back_of_a_thin_member(site):
    """A member seen face-on with a structure behind it: its unseen back is nearer."""
    cam = site.camera
    t2 = site.towers[1]
    centre = np.array([t2.position[0], t2.position[1], t2.position[2] + 8.0])
    ray = (centre - cam.pose.centre) / np.linalg.norm(centre - cam.pose.centre)
    face = site.distances.query(centre[None] - 20 * ray).by_id("T2").distance
    front = centre - (20 - face + 3.0) * ray  # 3 m in front of the tower's near face
    depth = float(cam.world_to_camera(front[None])[0, 2])
    plain = measure(site.distances, front[None], cam.pose.centre, depth, 0.0)
    deep = measure(site.distances, front[None], cam.pose.centre, depth, 0.0, back_extent_m=0.8)
    assert plain.by_id("T2").distance_m == pytest.approx(3.0, abs=0.3)
    assert deep.by_id("T2").distance_m == pytest.approx(plain.by_id("T2").distance_m - 0.8, abs=0.1)


def test_candidates_are_the_points_near_each_nearest_point():
    """hazard._candidates (a compiled mask, issue 14) against the array form: every point within
    the reach of an element's nearest point, at most ``limit`` nearest of them, and those points."""
    from pipeline.distance import DistanceReport, ElementDistance
    from pipeline.hazard import _candidates

    rng = np.random.default_rng(31)
    for trial in range(30):
        n = int(rng.choice([1, 5, 300, 2000]))
        pts = rng.normal(0.0, rng.choice([0.5, 5.0]), (n, 3))
        at = sorted(set(rng.integers(n, size=int(rng.integers(1, 4))).tolist()))
        rep = DistanceReport([ElementDistance(f"e{i}", "conductor", 1.0, int(i), pts[i], pts[i], 0.0, 0.0)
                              for i in at] + [ElementDistance("far", "tower", np.inf, -1, pts[0], pts[0], 0.0, 0.0)])
        reach, limit = float(rng.uniform(0.2, 6.0)), int(rng.choice([4, 256]))
        keep = np.zeros(n, dtype=bool)
        for i in at:
            d2 = ((pts - pts[i]) ** 2).sum(axis=1)
            close = np.flatnonzero(d2 <= reach * reach)
            if len(close) > limit:
                close = close[np.argsort(d2[close], kind="stable")[:limit]]
            keep[close] = True
            keep[i] = True
        assert np.array_equal(_candidates(pts, rep, reach, limit), pts[keep])
        # the same set with the nearest points first, in row order, then the rest in row order
        first = _candidates(pts, rep, reach, limit, nearest_first=True)
        rest = keep.copy()
        rest[at] = False
        assert np.array_equal(first, np.concatenate([pts[at], pts[rest]]))
    assert _candidates(pts, DistanceReport([]), 1.0).shape == (0, 3)


def test_candidate_mask_keeps_the_nearest_points_ties_in_row_order():
    """The σ and push-back queries measure only the points around each element's nearest point:
    within the reach, at most ``limit`` of them, the nearest first and ties in row order, as a
    stable sort by distance takes them. Points on a grid give many exact ties."""
    from pipeline.hazard import _near_mask

    def reference(pts, at, reach2, limit):
        keep = np.zeros(len(pts), dtype=bool)
        for a in at:
            d2 = np.sum((pts - pts[a]) ** 2, axis=1)
            close = np.flatnonzero(d2 <= reach2)
            keep[close[np.argsort(d2[close], kind="mergesort")[:limit]]] = True
            keep[a] = True
        return keep

    rng = np.random.default_rng(4)
    for trial in range(40):
        grid = rng.integers(0, 6, size=(rng.integers(5, 400), 3)).astype(float)
        pts = grid if trial % 2 else grid + rng.normal(0, 0.3, grid.shape)
        at = np.unique(rng.integers(0, len(pts), size=rng.integers(1, 5)))
        reach2, limit = float(rng.uniform(1, 40)), int(rng.integers(1, 60))
        got = _near_mask(np.ascontiguousarray(pts), at.astype(np.int64), reach2, limit)
        np.testing.assert_array_equal(got, reference(pts, at, reach2, limit))


def test_compiled_ray_moves_equal_the_numpy_formulas():
    """``scale_along_rays`` and ``push_back`` give numpy's figures bit for bit: the shifted and
    pushed copies are what the σ and back-extent queries measure."""
    from pipeline.hazard import push_back

    rng = np.random.default_rng(3)
    c = np.array([12.0, -4.0, 31.5])
    for n in (0, 1, 7, 500):
        p = c + rng.normal(0.0, 80.0, (n, 3))
        if n:
            p[0] = c                                  # a point at the centre: the 1 µm floor
        for f in (0.1, 0.93, 1.0, 1.07):
            assert np.array_equal(scale_along_rays(p, c, f), c + (p - c) * f)
        rel = p - c
        want = c + rel * (1.0 + 2.5 / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-6))
        assert np.array_equal(push_back(p, c, 2.5), want)

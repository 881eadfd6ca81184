import numpy as np
import pytest

from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.ground import HeightmapGround, PlaneGround, fit_ground_plane


def _camera(position=(0.0, -300.0, 60.0), yaw=0.0, pitch=-12.0) -> Camera:
    return Camera(Intrinsics(640, 360, 500.0, 500.0, 319.5, 179.5), Pose(position, yaw, pitch, 1.5))


def _random_rays(cam: Camera, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [639, 359], size=(n, 2))
    return cam.rays(uv)


# ---- plane -----------------------------------------------------------------------------------

def test_plane_height_and_normal():
    g = PlaneGround(point=(10.0, 20.0, 5.0), normal=(0.1, -0.2, 1.0))
    x, y = np.meshgrid(np.linspace(-50, 50, 7), np.linspace(-30, 80, 5))
    z = g.height(x, y)
    assert z.shape == x.shape
    pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    assert np.allclose(pts @ g.normal + g.d, 0.0, atol=1e-12)
    assert g.height(10.0, 20.0) == pytest.approx(5.0)
    n = g.normal_at(x, y)
    assert n.shape == x.shape + (3,)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0) and np.all(n[..., 2] > 0)
    assert g.kind == "plane"


def test_downward_normal_is_flipped_and_vertical_rejected():
    assert PlaneGround(normal=(0, 0, -2.0)).normal[2] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        PlaneGround(normal=(1.0, 0, 0))


def test_plane_intersection_of_camera_rays():
    g = PlaneGround(point=(0.0, 0.0, 2.0), normal=(0.05, 0.02, 1.0))
    cam = _camera()
    origin, dirs = _random_rays(cam, 500)
    hits = g.intersect(origin, dirs)
    down = np.isfinite(hits).all(axis=1)
    assert down.sum() > 100
    assert np.allclose(hits[down] @ g.normal + g.d, 0.0, atol=1e-9)
    t = (hits[down] - origin) @ np.eye(3)
    along = np.cross(t, dirs[down])
    assert np.abs(along).max() < 1e-7
    assert np.all(np.einsum("ij,ij->i", t, dirs[down]) > 0)


def test_plane_misses_are_nan():
    g = PlaneGround(point=(0, 0, 0))
    origin = np.array([0.0, 0.0, 10.0])
    dirs = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [0, 0, 0]])
    hits = g.intersect(origin, dirs)
    assert np.isnan(hits[[0, 1, 3]]).all()
    assert np.allclose(hits[2], [0, 0, 0])


def test_plane_per_ray_origins_and_from_normal_d():
    g = PlaneGround.from_normal_d((0, 0, 2.0), -6.0)
    assert g.height(3.0, 4.0) == pytest.approx(3.0)
    origins = np.array([[0, 0, 10.0], [5, 5, 1.0]])
    hits = g.intersect(origins, np.array([[0, 0, -1.0], [0, 0, -1.0]]))
    assert np.isfinite(hits[0]).all() and hits[0][2] == pytest.approx(3.0)
    assert np.isnan(hits[1]).all()


# ---- heightmap -------------------------------------------------------------------------------

def _tilted():
    xs, ys = np.arange(-500.0, 501.0, 10.0), np.arange(-500.0, 801.0, 5.0)
    X, Y = np.meshgrid(xs, ys)
    return HeightmapGround((-500.0, -500.0), (10.0, 5.0), 3.0 + 0.04 * X - 0.03 * Y)


def test_bilinear_is_exact_on_linear_and_bilinear_surfaces():
    rng = np.random.default_rng(1)
    x = rng.uniform(-500, 500, 1000)
    y = rng.uniform(-500, 800, 1000)
    assert np.allclose(_tilted().height(x, y), 3.0 + 0.04 * x - 0.03 * y, atol=1e-9)
    xs, ys = np.arange(0.0, 31.0, 3.0), np.arange(0.0, 21.0, 2.0)
    X, Y = np.meshgrid(xs, ys)
    g = HeightmapGround((0.0, 0.0), (3.0, 2.0), 0.01 * X * Y - X + 2 * Y)
    x, y = rng.uniform(0, 30, 200), rng.uniform(0, 20, 200)
    assert np.allclose(g.height(x, y), 0.01 * x * y - x + 2 * y, atol=1e-9)
    assert g.kind == "heightmap"


def test_heightmap_row_orientation_and_clamping():
    h = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    g = HeightmapGround((100.0, 200.0), 5.0, h)
    assert g.height(105.0, 200.0) == pytest.approx(1.0)
    assert g.height(100.0, 205.0) == pytest.approx(10.0)
    assert g.height(-1e4, 1e4) == pytest.approx(10.0)
    assert g.height(1e4, 0.0) == pytest.approx(2.0)
    assert np.allclose(g.normal_at(1e4, 1e4), [0, 0, 1])


def test_heightmap_normal_on_tilted_plane():
    n = _tilted().normal_at(np.array([0.0, 13.0]), np.array([2.0, -7.0]))
    expect = np.array([-0.04, 0.03, 1.0]) / np.linalg.norm([-0.04, 0.03, 1.0])
    assert np.allclose(n, expect)


def test_heightmap_matches_plane_for_camera_rays():
    g = _tilted()
    plane = PlaneGround(point=(0, 0, 3.0), normal=(-0.04, 0.03, 1.0))
    origin, dirs = _random_rays(_camera(), 400, seed=2)
    hits = g.intersect(origin, dirs)
    ref = plane.intersect(origin, dirs)
    x0, x1, y0, y1 = g.extent
    inside = (np.isfinite(ref).all(axis=1) & (ref[:, 0] > x0) & (ref[:, 0] < x1)
              & (ref[:, 1] > y0) & (ref[:, 1] < y1)
              & (np.linalg.norm(ref - origin, axis=1) < 5000))
    assert inside.sum() > 100 and (~inside).sum() > 20
    assert np.abs(hits[inside] - ref[inside]).max() < 0.01
    assert np.isnan(hits[~inside]).all()


def _peak():
    """Pyramid z = 40 − 0.1|x| − 0.15|y − 100| (nodes on its ridges, so bilinear is exact)."""
    xs, ys = np.arange(-600.0, 601.0, 4.0), np.arange(-400.0, 601.0, 4.0)
    X, Y = np.meshgrid(xs, ys)
    return HeightmapGround((-600.0, -400.0), 4.0, 40.0 - 0.1 * np.abs(X) - 0.15 * np.abs(Y - 100.0))


def _peak_hit(origin, dirs):
    """First point with z ≤ 40 − 0.1|x| − 0.15|y−100|: the entry into an intersection of four
    half-spaces z ≤ plane_k (a convex set), i.e. the latest entry if before the earliest exit."""
    t_enter = np.zeros(len(dirs))
    t_exit = np.full(len(dirs), np.inf)
    o = origin
    for sx in (1, -1):
        for sy in (1, -1):
            n = np.array([0.1 * sx, 0.15 * sy, 1.0])
            c = -40.0 - 0.15 * sy * 100.0
            f0 = o @ n + c
            rate = dirs @ n
            with np.errstate(divide="ignore"):
                t = -f0 / rate
            if f0 > 0:
                t_enter = np.where(rate < 0, np.maximum(t_enter, t), np.inf)
            else:
                t_exit = np.where(rate > 0, np.minimum(t_exit, t), t_exit)
    t = np.where(t_enter <= t_exit, t_enter, np.nan)
    return o + t[:, None] * dirs


def test_heightmap_peak_matches_analytic_intersection():
    g = _peak()
    origin, dirs = _random_rays(_camera(position=(30.0, -250.0, 60.0), yaw=5.0, pitch=-6.0), 500,
                                seed=3)
    ref = _peak_hit(origin, dirs)
    hits = g.intersect(origin, dirs)
    x0, x1, y0, y1 = g.extent
    inside = (np.isfinite(ref).all(axis=1) & (ref[:, 0] > x0 + 1) & (ref[:, 0] < x1 - 1)
              & (ref[:, 1] > y0 + 1) & (ref[:, 1] < y1 - 1))
    assert inside.sum() > 100 and (~inside).sum() > 20
    assert np.abs(hits[inside] - ref[inside]).max() < 0.01
    assert np.isnan(hits[~inside]).all()
    assert np.abs(hits[inside, 2] - g.height(hits[inside, 0], hits[inside, 1])).max() < 1e-3


def test_heightmap_ray_past_the_peak_hits_the_far_slope():
    g = _peak()
    origin = np.array([0.0, -300.0, 35.0])
    far = np.array([0.0, 400.0, 0.0])
    d = (far - origin) / np.linalg.norm(far - origin)
    hit = g.intersect(origin, d[None])[0]
    ref = _peak_hit(origin, d[None])[0]
    assert np.isfinite(hit).all()
    assert np.allclose(hit, ref, atol=0.01)
    assert hit[1] < 100.0


def test_heightmap_misses_are_nan():
    g = _peak()
    origin = np.array([0.0, -300.0, 60.0])
    dirs = np.array([[0, 0.2, 1.0], [0, 1.0, 0.0], [0, 0, 0], [1.0, 0, -0.0001], [0, 0.01, -1.0]])
    hits = g.intersect(origin, dirs)
    assert np.isnan(hits[:4]).all()
    assert np.isfinite(hits[4]).all()
    assert np.isnan(g.intersect(origin, dirs[4:], max_range=10.0)).all()
    assert np.isnan(g.intersect((0.0, 100.0, 0.0), dirs[4:])).all()
    assert np.isnan(g.intersect((0.0, -1e4, 60.0), np.array([[0, 1.0, -0.01]]))).all()
    assert g.intersect(origin, np.zeros((0, 3))).shape == (0, 3)


def test_heightmap_vertical_ray_from_above_outside_origin():
    g = _peak()
    hits = g.intersect(np.array([[20.0, 100.0, 500.0], [-700.0, 100.0, 500.0]]),
                       np.array([[0, 0, -1.0], [0.7, 0, -0.5]]))
    assert np.allclose(hits[0], [20.0, 100.0, 38.0], atol=1e-3)
    assert np.isfinite(hits[1]).all()
    ref = _peak_hit(np.array([-700.0, 100.0, 500.0]), np.array([[0.7, 0, -0.5]]) / np.hypot(0.7, 0.5))
    assert np.allclose(hits[1], ref[0], atol=0.01)


# ---- RANSAC ----------------------------------------------------------------------------------

def test_ransac_recovers_noisy_plane_with_outliers():
    rng = np.random.default_rng(7)
    n_true = np.array([0.03, -0.05, 1.0])
    n_true /= np.linalg.norm(n_true)
    d_true = -1.7
    n_in, n_out = 1400, 600
    xy = rng.uniform(-40, 40, size=(n_in, 2))
    z = -(n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1] + d_true) / n_true[2]
    inl = np.column_stack([xy, z + rng.normal(0, 0.03, n_in)])
    out = rng.uniform([-40, -40, 0], [40, 40, 15], size=(n_out, 3))
    out[:, 2] += -(n_true[0] * out[:, 0] + n_true[1] * out[:, 1] + d_true) / n_true[2] + 0.5
    pts = np.vstack([inl, out])
    pts[5] = np.nan
    perm = rng.permutation(len(pts))
    pts = pts[perm]
    truth = perm < n_in
    n, d, mask = fit_ground_plane(pts)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert n[2] > 0
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 0.2
    assert d == pytest.approx(d_true, abs=0.02)
    assert mask.shape == (len(pts),)
    assert not mask[~np.isfinite(pts).all(axis=1)].any()
    assert (mask & truth).sum() / truth.sum() > 0.98
    assert (mask & ~truth).sum() < 0.03 * (~truth).sum()


def test_ransac_is_deterministic_and_rejects_degenerate_input():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 10, (200, 2)), rng.normal(0, 0.02, 200)])
    a = fit_ground_plane(pts, seed=3)
    b = fit_ground_plane(pts, seed=3)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[2], b[2])
    with pytest.raises(ValueError):
        fit_ground_plane(pts[:2])
    line = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(ValueError):
        fit_ground_plane(line)


def _plane_reference(g: PlaneGround, origin, dirs) -> np.ndarray:
    """The plane intersection as numpy arrays (before it was one compiled loop)."""
    from pipeline.ground import _rays

    o, u, ok = _rays(origin, dirs)
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = u @ g.normal
        t = -(o @ g.normal + g.d) / denom
    hit = ok & (np.abs(denom) > 1e-12) & (t >= 0)
    out = np.full(o.shape, np.nan)
    out[hit] = o[hit] + t[hit, None] * u[hit]
    return out


def test_plane_intersection_agrees_with_the_array_form():
    rng = np.random.default_rng(12)
    g = PlaneGround(point=(3.0, -2.0, 1.5), normal=(0.05, -0.02, 1.0))
    dirs = rng.normal(0.0, 1.0, (400, 3))
    dirs[::7, 2] = 0.0                                      # parallel-ish and sideways rays
    dirs[5] = 0.0                                           # no direction
    dirs[9] = np.nan
    for origin in (np.array([1.0, 2.0, 30.0]), rng.normal(0.0, 20.0, (400, 3))):
        if origin.ndim == 2:
            origin[11] = np.inf
        got, ref = g.intersect(origin, dirs), _plane_reference(g, origin, dirs)
        assert np.array_equal(np.isnan(got), np.isnan(ref))
        np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-12, atol=1e-9)
        assert np.isfinite(ref).sum() > 100
    with pytest.raises(ValueError):
        g.intersect(np.zeros((3, 3)), np.ones((4, 3)))
    assert g.intersect(np.zeros(3), np.empty((0, 3))).shape == (0, 3)


def test_heightmap_height_of_a_nan_position_is_nan():
    """A position with a NaN coordinate (a cloud with no finite point, a ray that missed) has no
    ground height: NaN, as a plane gives, beside the right heights of the others."""
    X, Y = np.meshgrid(np.arange(20.0), np.arange(10.0))
    g = HeightmapGround((0.0, 0.0), (5.0, 5.0), 1.0 + 0.1 * X + 0.2 * Y)
    z = g.height(np.array([10.0, np.nan, 10.0]), np.array([5.0, 5.0, np.nan]))
    assert z[0] == pytest.approx(g.height(10.0, 5.0)) and np.isnan(z[1]) and np.isnan(z[2])
    assert np.isnan(PlaneGround().height(np.array([np.nan]), np.array([0.0]))[0])

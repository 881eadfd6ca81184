"""Camera model: OpenCV-compatible projection, exact inverses, rays, pose conversions."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.camera import Camera, Intrinsics, Pose, angles_from_rotation, rotation_from_angles

LENSES = {
    "none": (),
    "barrel5": (-0.21, 0.06, 0.0008, -0.0006, -0.01),
    "rational8": (0.12, -0.05, 0.0005, 0.0003, 0.01, 0.35, -0.04, 0.02),
}


def camera(dist=()) -> Camera:
    return Camera(Intrinsics(1280, 720, 1010.0, 1005.0, 641.3, 358.2, dist), Pose((12.0, -40.0, 9.5), 17.0, -4.0, 1.5))


def points_in_view(cam: Camera, n=2000, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [1279, 719], (n, 2))
    depth = rng.uniform(5, 400, n)
    return cam.unproject(uv, depth)


@pytest.mark.parametrize("lens", LENSES)
def test_projection_matches_opencv(lens):
    cam = camera(LENSES[lens])
    pts = points_in_view(cam)
    uv, z = cam.project(pts)
    rvec, tvec = cam.pose.rvec_tvec()
    ref, _ = cv2.projectPoints(pts, rvec, tvec, cam.intrinsics.K, cam.intrinsics.dist_array)
    assert np.max(np.abs(uv - ref.reshape(-1, 2))) < 1e-6
    assert np.all(z > 0)


@pytest.mark.parametrize("lens", LENSES)
def test_project_unproject_round_trip(lens):
    cam = camera(LENSES[lens])
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [1279, 719], (5000, 2))
    depth = rng.uniform(2, 600, 5000)
    pts = cam.unproject(uv, depth)
    uv2, z2 = cam.project(pts)
    assert np.max(np.abs(uv2 - uv)) < 1e-6
    assert np.max(np.abs(z2 - depth)) < 1e-6
    pts2 = cam.unproject(uv2, z2)
    assert np.max(np.abs(pts2 - pts)) < 1e-6


def test_rays_pass_through_their_points():
    cam = camera(LENSES["barrel5"])
    pts = points_in_view(cam)
    uv, _ = cam.project(pts)
    origin, dirs = cam.rays(uv)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    t = np.einsum("ij,ij->i", pts - origin, dirs)
    assert np.max(np.linalg.norm(origin + dirs * t[:, None] - pts, axis=1)) < 1e-6


def test_points_behind_the_camera_are_not_projected():
    cam = camera()
    behind = cam.camera_to_world(np.array([[1.0, 0.0, -5.0], [0.0, 0.0, 0.0]]))
    uv, z = cam.project(behind)
    assert np.all(np.isnan(uv)) and np.all(z <= 0)


def test_angles_mean_what_the_site_file_says():
    # yaw 90 looks east, pitch +10 looks up, roll 0 keeps the image's x axis horizontal
    R = rotation_from_angles(90.0, 10.0, 0.0)
    forward, right, down = R[:, 2], R[:, 0], R[:, 1]
    assert forward == pytest.approx([np.cos(np.radians(10)), 0.0, np.sin(np.radians(10))], abs=1e-12)
    assert right[2] == pytest.approx(0.0, abs=1e-12) and right[1] < 0  # looking east, right is south
    assert down[2] < 0
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("angles", [(0, 0, 0), (17, -4, 1.5), (271.2, 12.0, -7.0), (359.9, -45, 30)])
def test_angle_and_rvec_round_trips(angles):
    R = rotation_from_angles(*angles)
    back = angles_from_rotation(R)
    assert np.allclose(rotation_from_angles(*back), R, atol=1e-12)
    pose = Pose((1.0, 2.0, 3.0), *angles)
    again = Pose.from_rvec_tvec(*pose.rvec_tvec())
    assert np.allclose(again.R_cw, pose.R_cw, atol=1e-12)
    assert np.allclose(again.centre, pose.centre, atol=1e-9)


def test_scaled_intrinsics_project_consistently():
    cam = camera()
    half = Camera(cam.intrinsics.scaled(640, 360), cam.pose)
    pts = points_in_view(cam, 100)
    uv_full, _ = cam.project(pts)
    uv_half, _ = half.project(pts)
    # pixel centres: (u + 0.5) scales by the size ratio
    assert np.allclose((uv_full + 0.5) * 0.5 - 0.5, uv_half, atol=1e-9)


@pytest.mark.parametrize("lens", LENSES)
def test_unproject_pixels_is_unproject_of_whole_pixels(lens):
    """The lens table (issue 14) gives ``unproject``'s points (to rounding), and without a table
    (a frame too large to tabulate) the same again."""
    import pipeline.camera as camera_module

    cam = camera(LENSES[lens])
    rng = np.random.default_rng(3)
    cols, rows = rng.integers(0, 1280, 500), rng.integers(0, 720, 500)
    depth = rng.uniform(2.0, 600.0, 500)
    ref = cam.unproject(np.stack([cols, rows], axis=1).astype(float), depth)
    np.testing.assert_allclose(cam.unproject_pixels(cols, rows, depth), ref, rtol=1e-13, atol=1e-9)
    big = Camera(cam.intrinsics, cam.pose)
    old = camera_module.PIXEL_TABLE_MAX_PX
    camera_module.PIXEL_TABLE_MAX_PX = 1280 * 720 - 1
    try:
        assert np.array_equal(big.unproject_pixels(cols, rows, depth), ref)    # unproject itself
        assert big._pixel_normalised is None
    finally:
        camera_module.PIXEL_TABLE_MAX_PX = old


@pytest.mark.parametrize("lens", LENSES)
def test_unproject_ray_is_unproject_of_one_pixel(lens):
    """One pixel at several depths (the reach pivots) gives ``unproject``'s points exactly."""
    cam = camera(LENSES[lens])
    rng = np.random.default_rng(4)
    for u, v in rng.uniform([-20, -20], [1300, 740], (50, 2)):
        depth = rng.uniform(0.5, 600.0, 3)
        ref = cam.unproject(np.repeat([[u, v]], 3, axis=0), depth)
        assert np.array_equal(cam.unproject_ray(u, v, depth), ref)
    assert cam.unproject_ray(640.0, 360.0, np.array([])).shape == (0, 3)

"""KITTI formats and geometry against real camera + LiDAR data (shared/data/kitti, not in git)."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.ground import fit_ground_plane
from pipeline.kitti import (box3d_corners, parse_calib, parse_labels, parse_velodyne)


def _kitti_root() -> Path:
    env = os.environ.get("TOWERWATCH_KITTI")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared/data/kitti"


TRAINING = _kitti_root() / "training"
FRAMES = sorted(p.stem for p in (TRAINING / "calib").glob("*.txt")) if TRAINING.is_dir() else []
needs_data = pytest.mark.skipif(
    not FRAMES, reason=f"KITTI samples not found at {TRAINING} (set TOWERWATCH_KITTI to the folder "
                       f"holding training/)")


class Frame:
    def __init__(self, frame_id: str):
        self.id = frame_id
        self.calib = parse_calib((TRAINING / "calib" / f"{frame_id}.txt").read_text())
        self.objects = parse_labels((TRAINING / "label_2" / f"{frame_id}.txt").read_text())
        self.velo = parse_velodyne((TRAINING / "velodyne" / f"{frame_id}.bin").read_bytes())
        image = cv2.imread(str(TRAINING / "image_2" / f"{frame_id}.png"))
        assert image is not None, f"cannot read image_2/{frame_id}.png"
        self.height, self.width = image.shape[:2]
        self.rect = self.calib.velo_to_rect(self.velo)
        self.uv, self.depth = self.calib.project_rect(self.rect)

    def in_box(self, box: tuple[float, float, float, float]) -> np.ndarray:
        x1, y1, x2, y2 = box
        u, v = self.uv[:, 0], self.uv[:, 1]
        return (self.depth > 1.0) & (u >= x1) & (u <= x2) & (v >= y1) & (v <= y2)

    @property
    def labelled(self):
        return [o for o in self.objects if not o.is_dontcare]


@pytest.fixture(scope="module", params=FRAMES or ["none"])
def frame(request) -> Frame:
    if not FRAMES:
        pytest.skip(f"KITTI samples not found at {TRAINING}")
    return Frame(request.param)


CALIB_TEXT = """P0: 7 0 6 0 0 7 1 0 0 0 1 0
P1: 7 0 6 -3 0 7 1 0 0 0 1 0
P2: 700 0 600 45 0 700 180 -0.3 0 0 1 0.005
P3: 7 0 6 -3 0 7 1 2 0 0 1 0.003
R0_rect: 0 -1 0 1 0 0 0 0 1
Tr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27
Tr_imu_to_velo: 1 0 0 -0.8 0 1 0 0.3 0 0 1 -0.8
"""


def test_parse_calib_shapes_values_and_chain() -> None:
    cal = parse_calib(CALIB_TEXT)
    assert cal.P2.shape == (3, 4) and cal.R0_rect.shape == (3, 3)
    assert cal.Tr_velo_to_cam.shape == (3, 4) and cal.Tr_imu_to_velo.shape == (3, 4)
    assert cal.P2[0, 3] == 45 and cal.P2[2, 3] == 0.005
    rect = cal.velo_to_rect(np.array([[10.0, 2.0, -1.0, 0.5]]))
    np.testing.assert_allclose(rect, [[-(1.0 - 0.08), -2.0, 10.0 - 0.27]])
    uv, depth = cal.project_rect(np.array([[0.0, 0.0, 10.0], [1.0, 1.0, -5.0]]))
    np.testing.assert_allclose(uv[0], [(600 * 10 + 45) / 10.005, (180 * 10 - 0.3) / 10.005])
    assert depth[0] == pytest.approx(10.005)
    assert np.isnan(uv[1]).all()


def test_parse_calib_rejects_bad_lines() -> None:
    with pytest.raises(ValueError, match="missing Tr_velo_to_cam"):
        parse_calib(CALIB_TEXT.replace("Tr_velo_to_cam", "Tr_other"))
    with pytest.raises(ValueError, match=r"line 3 \(P2\): expected 12 values, got 11"):
        parse_calib(CALIB_TEXT.replace("0 0 1 0.005", "0 0 1"))
    with pytest.raises(ValueError, match=r"line 5 \(R0_rect\): expected a number, got 'x'"):
        parse_calib(CALIB_TEXT.replace("R0_rect: 0 -1", "R0_rect: x -1"))


def test_parse_labels_keeps_and_flags_dontcare() -> None:
    text = ("Car 0.00 0 -1.58 587.0 173.3 614.1 200.1 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n"
            "DontCare -1 -1 -10 503.9 169.7 590.7 190.0 -1 -1 -1 -1000 -1000 -1000 -10\n"
            "\n"
            "Pedestrian 0.5 2 0.2 1.0 2.0 3.0 4.0 1.8 0.5 0.9 1.0 1.6 8.0 0.1 0.87\n")
    objs = parse_labels(text)
    assert [o.type for o in objs] == ["Car", "DontCare", "Pedestrian"]
    assert [o.is_dontcare for o in objs] == [False, True, False]
    car = objs[0]
    assert car.box2d == (587.0, 173.3, 614.1, 200.1)
    assert (car.h, car.w, car.l) == (1.65, 1.67, 3.64)
    assert car.location == (-0.65, 1.71, 46.70) and car.rotation_y == -1.59
    assert car.score is None and objs[2].score == 0.87
    assert objs[2].occluded == 2 and objs[2].truncated == 0.5
    with pytest.raises(ValueError, match="label line 2: expected 15 or 16 fields, got 4"):
        parse_labels(text.splitlines()[0] + "\nCar 0 0 1\n")


def test_parse_velodyne_records_and_bad_length() -> None:
    pts = np.array([[1.0, 2.0, 3.0, 0.5], [-4.0, 5.5, -0.25, 0.0]], dtype="<f4")
    out = parse_velodyne(pts.tobytes())
    assert out.dtype == np.float32 and out.shape == (2, 4)
    np.testing.assert_array_equal(out, pts)
    with pytest.raises(ValueError, match="not a whole number"):
        parse_velodyne(pts.tobytes()[:-4])


def test_box3d_corners_geometry() -> None:
    obj = parse_labels("Car 0 0 0 0 0 10 10 1.5 2.0 4.0 1.0 1.6 20.0 0.5235987755982988")[0]
    c = box3d_corners(obj)
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[:4, 1], 1.6)
    np.testing.assert_allclose(c[4:, 1], 0.1)
    np.testing.assert_allclose(c[:4].mean(axis=0), obj.location, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[0] - c[1]), 2.0)
    np.testing.assert_allclose(np.linalg.norm(c[1] - c[2]), 4.0)
    length_axis = c[0] - c[3]
    assert np.degrees(np.arctan2(-length_axis[2], length_axis[0])) == pytest.approx(30.0)


@needs_data
def test_real_files_parse(frame: Frame) -> None:
    assert frame.velo.ndim == 2 and frame.velo.shape[1] == 4 and len(frame.velo) > 50_000
    assert np.all(np.isfinite(frame.velo))
    assert frame.calib.P2[2, 2] == 1.0 and frame.calib.P2[0, 0] > 500
    np.testing.assert_allclose(frame.calib.R0_rect @ frame.calib.R0_rect.T, np.eye(3), atol=1e-5)
    assert frame.labelled, "every sample frame has at least one labelled object"
    for o in frame.labelled:
        assert o.h > 0 and o.w > 0 and o.l > 0 and o.location[2] > 0


@needs_data
def test_lidar_in_camera_cone_lands_inside_image(frame: Frame) -> None:
    """Points ahead (depth > 10 m) within the lens's horizontal field of view project into the
    image: a wrong transform chain (a transposed or inverted matrix) scatters them."""
    K = frame.calib.K2
    half = min(K[0, 2], frame.width - K[0, 2]) / K[0, 0]
    x, z = frame.rect[:, 0], frame.rect[:, 2]
    cone = (frame.depth > 10.0) & (np.abs(x / z) < 0.9 * half)
    u, v = frame.uv[cone, 0], frame.uv[cone, 1]
    inside = (u >= 0) & (u < frame.width) & (v >= 0) & (v < frame.height)
    assert cone.sum() > 2000
    assert inside.mean() > 0.98


@needs_data
def test_labelled_boxes_match_lidar_and_image(frame: Frame) -> None:
    """Each labelled 3D box: its projected corners cover the labelled 2D box, and the LiDAR points
    seen through the 2D box start at the box's front face and surround its centre depth."""
    for o in frame.labelled:
        corners_uv, corner_depth = frame.calib.project_rect(box3d_corners(o))
        proj = (*corners_uv.min(axis=0), *corners_uv.max(axis=0))
        assert _iou(proj, o.box2d) > 0.7, (frame.id, o.type, proj, o.box2d)
        d = frame.depth[frame.in_box(o.box2d)]
        assert len(d) > 30, (frame.id, o.type)
        front = float(np.percentile(d, 25))
        assert corner_depth.min() - 0.5 < front < o.location[2] + 0.5, (frame.id, o.type, front)
        if o.type == "Car":
            assert abs(float(np.median(d)) - o.location[2]) < 1.5, (frame.id, o.type)


@needs_data
def test_nearer_objects_have_smaller_lidar_depth() -> None:
    """Across the labelled objects of all frames, one more than 2 m nearer than another by its
    label also shows nearer LiDAR returns through its 2D box."""
    pairs = []
    for frame_id in FRAMES:
        f = Frame(frame_id)
        pairs += [(o.location[2], float(np.percentile(f.depth[f.in_box(o.box2d)], 25)))
                  for o in f.labelled]
    assert len(pairs) >= 3
    compared = 0
    for za, la in pairs:
        for zb, lb in pairs:
            if zb - za > 2.0:
                compared += 1
                assert la < lb, pairs
    assert compared >= 2


@needs_data
def test_box_bottoms_lie_on_lidar_ground_plane(frame: Frame) -> None:
    """The labels' bottom centres sit on the road: within 0.3 m of a RANSAC plane fitted to the
    LiDAR returns within 40 m ahead (rect frame, y down), with the camera about 1.65 m above it."""
    x, z = frame.rect[:, 0], frame.rect[:, 2]
    near = (z > 2.0) & (z < 40.0) & (np.abs(x) < 20.0)
    normal, d, inliers = fit_ground_plane(frame.rect[near], iterations=300, threshold=0.15, seed=1)
    assert inliers.mean() > 0.3
    assert abs(normal[1]) > 0.99
    assert 1.4 < abs(d) < 1.9
    for o in frame.labelled:
        dist = abs(float(np.asarray(o.location) @ normal + d))
        assert dist < 0.3, (frame.id, o.type, dist)


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0

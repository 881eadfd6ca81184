"""Ground-aligned oriented 3D box and key points of an object's refined point cloud."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from .finite import finite_points
from .selection import middle


@dataclass(frozen=True)
class Box3D:
    """centre (x, y, z) of the box, size (l, w, h) with l along yaw, yaw in degrees counter-clockwise
    from east about +z (the recording format's convention)."""

    center: np.ndarray
    size: np.ndarray
    yaw_deg: float

    def corners(self) -> np.ndarray:
        """The 8 corners (8, 3): bottom face first, counter-clockwise."""
        l, w, h = self.size
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        local = np.array([[l, w], [-l, w], [-l, -w], [l, -w]]) / 2.0
        xy = local @ np.array([[c, s], [-s, c]]) + self.center[:2]
        z0, z1 = self.center[2] - h / 2, self.center[2] + h / 2
        return np.vstack([np.column_stack([xy, np.full(4, z0)]), np.column_stack([xy, np.full(4, z1)])])

    def as_dict(self) -> dict:
        return {"center": [float(v) for v in self.center], "size": [float(v) for v in self.size],
                "yaw_deg": float(self.yaw_deg)}


def fit_box(points: np.ndarray, ground_z: float | None = None, min_size: float = 0.2) -> Box3D | None:
    """Minimum-area rectangle of the points' footprint, extruded from the ground (or the lowest
    point) to the highest point. None for fewer than 3 finite points."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    p = finite_points(p)
    if len(p) < 3:
        return None
    return _extrude(p[:, :2].astype(np.float32), float(p[:, 2].min()), float(p[:, 2].max()), ground_z, min_size)


def _extrude(xy: np.ndarray, z_min: float, z_max: float, ground_z: float | None, min_size: float) -> Box3D:
    """The box over the minimum-area rectangle of ``xy`` (float32), from the ground (or z_min) to z_max."""
    (cx, cy), (a, b), angle = cv2.minAreaRect(xy)
    if a < b:
        a, b, angle = b, a, angle + 90.0
    z_bottom = z_min if ground_z is None else min(float(ground_z), z_min)
    h = max(z_max - z_bottom, min_size)
    return Box3D(np.array([cx, cy, z_bottom + h / 2]), np.array([max(a, min_size), max(b, min_size), h]),
                 float(angle % 180.0))


def fit_on_ground(points: np.ndarray, ground, min_size: float = 0.2) -> tuple[Box3D | None, np.ndarray | None]:
    """``fit_box(points, ground_z=ground.height at footprint_centre(points))`` and
    ``highest_point(points)``, the figures of those three calls, from one compiled pass over the
    cloud (its finite rows, their z range and highest row, the footprint's medians): an object's
    box cost more in the calls around ``cv2.minAreaRect`` than in it."""
    p = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3))
    n, cx, cy, z_min, z_max, top = _cloud_summary(p)
    ground_z = float(ground.height(np.array([cx]), np.array([cy]))[0])
    top_point = None if n == 0 else p[top].copy()
    if n < 3:
        return None, top_point
    finite = p if n == len(p) else finite_points(p)
    return _extrude(finite[:, :2].astype(np.float32), z_min, z_max, ground_z, min_size), top_point


def highest_point(points: np.ndarray) -> np.ndarray | None:
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    p = finite_points(p)
    return None if len(p) == 0 else p[int(np.argmax(p[:, 2]))].copy()


def footprint_centre(points: np.ndarray) -> tuple[float, float]:
    """Median x and y of a cloud (N, 3), each over its non-NaN values (NaN when there are
    none): ``np.nanmedian(points, axis=0)[:2]``, without numpy's per-call overhead, which
    cost more than the medians themselves on a few hundred points an object."""
    x, y = _median_xy(np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3)))
    return float(x), float(y)


@njit(cache=True, nogil=True)
def _median_xy(p):
    out = np.empty(2)
    buf = np.empty(p.shape[0])
    for col in range(2):
        n = 0
        for i in range(p.shape[0]):
            v = p[i, col]
            if not np.isnan(v):
                buf[n] = v
                n += 1
        if n == 0:
            out[col] = np.nan
            continue
        out[col] = middle(buf, n, n // 2, n % 2 == 0)
    return out[0], out[1]


@njit(cache=True, nogil=True)
def _cloud_summary(p):
    """(finite rows, median x, median y — each over its non-NaN values —, the finite rows'
    least and greatest z, the row of the first greatest)."""
    cx, cy = _median_xy(p)
    n, top = 0, -1
    z_min, z_max = np.inf, -np.inf
    for i in range(p.shape[0]):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            n += 1
            z_min = min(z_min, z)
            if z > z_max:
                z_max, top = z, i
    return n, cx, cy, z_min, z_max, top

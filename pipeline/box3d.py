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
    (cx, cy), (a, b), angle = cv2.minAreaRect(p[:, :2].astype(np.float32))
    if a < b:
        a, b, angle = b, a, angle + 90.0
    z_top = float(p[:, 2].max())
    z_bottom = float(p[:, 2].min()) if ground_z is None else min(float(ground_z), float(p[:, 2].min()))
    h = max(z_top - z_bottom, min_size)
    return Box3D(np.array([cx, cy, z_bottom + h / 2]), np.array([max(a, min_size), max(b, min_size), h]),
                 float(angle % 180.0))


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

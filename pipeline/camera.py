"""Pinhole camera with OpenCV distortion, placed in the site frame (x east, y north, z up, m).

Camera frame is OpenCV's: x right, y down, z forward. Depth means camera-frame z (planar depth),
the convention of z-buffers and of depth networks.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit


UNDISTORT_ITERATIONS = 60
UNDISTORT_TOL = 1e-14


@dataclass(frozen=True)
class Intrinsics:
    """Image size, focal lengths and principal point in pixels, OpenCV distortion coefficients
    (k1, k2, p1, p2[, k3[, k4, k5, k6]]); an empty tuple means no distortion."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @cached_property
    def dist_array(self) -> np.ndarray:
        """Distortion as the 8-vector OpenCV accepts (zeros where not given); read-only, made
        once per lens (every unprojection reads it)."""
        d = np.zeros(8)
        d[: len(self.dist)] = self.dist
        d.flags.writeable = False
        return d

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same lens at another output size (a resized image: focal lengths and principal
        point scale, distortion coefficients stay)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist)

    @cached_property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0 for c in self.dist)

    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted coordinates -> normalised distorted ones (OpenCV model)."""
        if not self.has_distortion:
            return xn, yn
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist_array
        r2 = xn * xn + yn * yn
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def undistort(self, xd: np.ndarray, yd: np.ndarray, iterations: int = UNDISTORT_ITERATIONS,
                  tol: float = UNDISTORT_TOL) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of ``distort`` by fixed-point iteration (converges for lens models of
        surveillance cameras; each point stops once it moved less than ``tol``)."""
        if not self.has_distortion:
            return xd, yd
        xd, yd = np.asarray(xd, dtype=float), np.asarray(yd, dtype=float)
        if xd.shape != yd.shape:
            xd, yd = np.broadcast_arrays(xd, yd)
        x, y = _undistort(np.ascontiguousarray(xd).reshape(-1), np.ascontiguousarray(yd).reshape(-1),
                          self.dist_array, iterations, tol)
        return x.reshape(xd.shape), y.reshape(yd.shape)


@njit(cache=True, nogil=True)
def _ray_points(u, v, z, fx, fy, cx, cy, dist, distorted):
    """Camera-frame points of pixel (u, v) at planar depths z: ``unproject_camera``'s
    arithmetic for one pixel, its lens inverted once."""
    xd, yd = np.empty(1), np.empty(1)
    xd[0], yd[0] = (u - cx) / fx, (v - cy) / fy
    if distorted:
        xd, yd = _undistort(xd, yd, dist, UNDISTORT_ITERATIONS, UNDISTORT_TOL)
    out = np.empty((z.shape[0], 3))
    for i in range(z.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = xd[0] * z[i], yd[0] * z[i], z[i]
    return out


@njit(cache=True, nogil=True)
def _unproject_table(table, cols, rows, z, R_wc, centre):
    """Site-frame points of pixels (cols, rows) at planar depths z, from the table of their
    normalised coordinates: ``unproject``'s arithmetic in one loop."""
    n = z.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        x, y, d = table[rows[i], cols[i], 0] * z[i], table[rows[i], cols[i], 1] * z[i], z[i]
        for j in range(3):
            out[i, j] = x * R_wc[0, j] + y * R_wc[1, j] + d * R_wc[2, j] + centre[j]
    return out


@njit(cache=True, nogil=True)
def _undistort(xd, yd, dist, iterations, tol):
    k1, k2, p1, p2, k3, k4, k5, k6 = dist[0], dist[1], dist[2], dist[3], dist[4], dist[5], dist[6], dist[7]
    x, y = xd.copy(), yd.copy()
    for i in range(len(xd)):
        xi, yi = xd[i], yd[i]
        for _ in range(iterations):
            r2 = xi * xi + yi * yi
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            dx = 2 * p1 * xi * yi + p2 * (r2 + 2 * xi * xi)
            dy = p1 * (r2 + 2 * yi * yi) + 2 * p2 * xi * yi
            x_new = (xd[i] - dx) / radial
            y_new = (yd[i] - dy) / radial
            step = max(abs(x_new - xi), abs(y_new - yi))
            xi, yi = x_new, y_new
            if step < tol:
                break
        x[i], y[i] = xi, yi
    return x, y


def rotation_from_angles(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Camera-to-site rotation (columns: camera x right, y down, z forward in site axes).

    yaw: azimuth of the optical axis, degrees clockwise from north (east = 90);
    pitch: elevation of the optical axis, degrees, positive up; roll: about the optical axis,
    degrees, positive turns the image clockwise as seen by the camera.
    """
    yaw, pitch, roll = np.radians([yaw_deg, pitch_deg, roll_deg])
    forward = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
    right0 = np.array([np.cos(yaw), -np.sin(yaw), 0.0])
    down0 = np.cross(forward, right0)
    right = np.cos(roll) * right0 + np.sin(roll) * down0
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def angles_from_rotation(R_cw: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``rotation_from_angles``: (yaw, pitch, roll) in degrees."""
    forward = R_cw[:, 2]
    right = R_cw[:, 0]
    pitch = np.degrees(np.arcsin(np.clip(forward[2], -1.0, 1.0)))
    yaw = np.degrees(np.arctan2(forward[0], forward[1])) % 360.0
    yr = np.radians(yaw)
    right0 = np.array([np.cos(yr), -np.sin(yr), 0.0])
    down0 = np.cross(forward, right0)
    roll = np.degrees(np.arctan2(right @ down0, right @ right0))
    return float(yaw), float(pitch), float(roll)


@dataclass(frozen=True)
class Pose:
    """Camera centre in the site frame and its orientation angles (see rotation_from_angles)."""

    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float = 0.0
    R_cw: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "R_cw",
                           rotation_from_angles(self.yaw_deg, self.pitch_deg, self.roll_deg))

    @property
    def R_wc(self) -> np.ndarray:
        return self.R_cw.T

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.position, dtype=float)

    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's world-to-camera (rvec, tvec)."""
        import cv2

        rvec, _ = cv2.Rodrigues(self.R_wc)
        return rvec.reshape(3), -self.R_wc @ self.centre

    @classmethod
    def from_rvec_tvec(cls, rvec: np.ndarray, tvec: np.ndarray) -> "Pose":
        import cv2

        R_wc, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))
        centre = -R_wc.T @ np.asarray(tvec, dtype=float).reshape(3)
        yaw, pitch, roll = angles_from_rotation(R_wc.T)
        return cls(tuple(float(c) for c in centre), yaw, pitch, roll)


PIXEL_TABLE_MAX_PX = 2_100_000
"""Up to 1920×1080: a 33 MB table of every pixel's undistorted ray (``Camera.unproject_pixels``)."""


@dataclass(frozen=True)
class Camera:
    """Intrinsics + pose; all methods take and return arrays of points (vectorised)."""

    intrinsics: Intrinsics
    pose: Pose

    @property
    def size(self) -> tuple[int, int]:
        return self.intrinsics.width, self.intrinsics.height

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        return (p - self.pose.centre) @ self.pose.R_cw

    def camera_to_world(self, points_cam: np.ndarray) -> np.ndarray:
        return np.asarray(points_cam, dtype=float) @ self.pose.R_wc + self.pose.centre

    def project_camera(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> pixels (N, 2) and depth (N,). Points at or behind the
        camera plane get NaN pixels."""
        pc = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 1e-9, pc[:, 0] / z, np.nan)
            yn = np.where(z > 1e-9, pc[:, 1] / z, np.nan)
        xd, yd = self.intrinsics.distort(xn, yn)
        k = self.intrinsics
        uv = np.stack([k.fx * xd + k.cx, k.fy * yd + k.cy], axis=1)
        return uv, z

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site-frame points (N, 3) -> pixels (N, 2) and depth (N,)."""
        return self.project_camera(self.world_to_camera(points))

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised image coordinates (N, 2), i.e. x/z, y/z."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        k = self.intrinsics
        xd = (uv[:, 0] - k.cx) / k.fx
        yd = (uv[:, 1] - k.cy) / k.fy
        x, y = k.undistort(xd, yd)
        return np.stack([x, y], axis=1)

    def unproject_camera(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with planar depth (N,) -> camera-frame points (N, 3)."""
        xy = self.normalised(uv)
        z = np.asarray(depth, dtype=float).reshape(-1)
        return np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with planar depth (N,) -> site-frame points (N, 3)."""
        return self.camera_to_world(self.unproject_camera(uv, depth))

    def unproject_ray(self, u: float, v: float, depth: np.ndarray) -> np.ndarray:
        """``unproject`` of one pixel at planar depths (N,) -> (N, 3): the same points, without
        building an array per step (an articulated object's reach pivots, every frame)."""
        k = self.intrinsics
        z = np.ascontiguousarray(np.asarray(depth, dtype=float).reshape(-1))
        return self.camera_to_world(_ray_points(float(u), float(v), z, k.fx, k.fy, k.cx, k.cy, k.dist_array,
                                                k.has_distortion))

    def unproject_pixels(self, cols: np.ndarray, rows: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """``unproject`` of whole pixel centres (integer ``cols``, ``rows``): the same points (to
        rounding), with the lens inverted once per camera rather than once per point and frame
        (lifting unprojects every foreground pixel of every object)."""
        table = self._pixel_normalised
        if table is None:
            return self.unproject(np.stack([cols, rows], axis=1).astype(float), depth)
        z = np.ascontiguousarray(np.asarray(depth, dtype=float).reshape(-1))
        return _unproject_table(table, np.asarray(cols, dtype=np.intp).reshape(-1),
                                np.asarray(rows, dtype=np.intp).reshape(-1), z, self.pose.R_wc, self.pose.centre)

    @cached_property
    def _pixel_normalised(self) -> np.ndarray | None:
        """(H, W, 2): ``normalised`` of every pixel centre; None above PIXEL_TABLE_MAX_PX pixels,
        where the table would cost more memory than it saves time."""
        w, h = self.size
        if w * h > PIXEL_TABLE_MAX_PX:
            return None
        return self.normalised(self.pixel_grid()).reshape(h, w, 2)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> ray origin (3,) and unit directions (N, 3) in the site frame."""
        xy = self.normalised(uv)
        d_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        return self.pose.centre.copy(), d_cam @ self.pose.R_wc

    def pixel_grid(self, step: int = 1) -> np.ndarray:
        """Pixel centres of the whole image (H/step * W/step, 2), row-major."""
        w, h = self.size
        us, vs = np.meshgrid(np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float))
        return np.stack([us.ravel(), vs.ravel()], axis=1)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        w, h = self.size
        u, v = uv[:, 0], uv[:, 1]
        return (u >= -0.5 + margin) & (u <= w - 0.5 - margin) & (v >= -0.5 + margin) & (v <= h - 0.5 - margin)

    def with_pose(self, pose: Pose) -> "Camera":
        return Camera(self.intrinsics, pose)

"""KITTI object-benchmark formats: calibration, labels and Velodyne scans, parsed from text/bytes.

KITTI is real camera + LiDAR data that nobody on this project produced, so it checks our
geometry (projection, ground contact, depth) against the world rather than against our own twin.
Frames: Velodyne (x forward, y left, z up); rectified camera 0 ("rect", x right, y down,
z forward), in which labels are given; image_2 is the left colour camera, projected with P2.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MATRIX_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
                  "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}
_REQUIRED = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam")


@dataclass(frozen=True)
class KittiCalib:
    """One frame's calibration (``calib/NNNNNN.txt``)."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None

    @property
    def K2(self) -> np.ndarray:
        """Intrinsic matrix of image_2 (the left 3x3 block of P2)."""
        return self.P2[:, :3].copy()

    def velo_to_rect(self, points_velo: np.ndarray) -> np.ndarray:
        """Velodyne points (N, 3) or (N, 4 with reflectance) -> rect camera frame (N, 3)."""
        p = np.asarray(points_velo, dtype=float)[:, :3]
        cam = p @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        return cam @ self.R0_rect.T

    def project_rect(self, points_rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rect-frame points (N, 3) -> image_2 pixels (N, 2) and planar depth (N,) in camera 2's
        frame (rect z plus P2's few-millimetre z offset). Points at or behind the camera get NaN
        pixels."""
        p = np.asarray(points_rect, dtype=float).reshape(-1, 3)
        h = p @ self.P2[:, :3].T + self.P2[:, 3]
        w = h[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.where((w > 1e-6)[:, None], h[:, :2] / w[:, None], np.nan)
        return uv, w


@dataclass(frozen=True)
class KittiObject:
    """One label line. ``location`` is the bottom centre of the 3D box in the rect frame;
    ``dims`` are (h, w, l) in metres; ``rotation_y`` is the yaw about the rect y axis.
    ``score`` is present only in detection-result files."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    box2d: tuple[float, float, float, float]
    dims: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    @property
    def is_dontcare(self) -> bool:
        """DontCare regions mark unlabelled objects: no valid 3D box, only a 2D area to ignore."""
        return self.type == "DontCare"

    @property
    def h(self) -> float:
        return self.dims[0]

    @property
    def w(self) -> float:
        return self.dims[1]

    @property
    def l(self) -> float:  # noqa: E741 - KITTI's own name for length
        return self.dims[2]


def _floats(values: list[str], where: str) -> list[float]:
    try:
        return [float(v) for v in values]
    except ValueError:
        bad = next(v for v in values if not _is_float(v))
        raise ValueError(f"{where}: expected a number, got {bad!r}") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def parse_calib(text: str) -> KittiCalib:
    """Parse a calibration file: one ``NAME: v1 v2 ...`` matrix per line, row-major."""
    mats: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        name, sep, rest = line.partition(":")
        name = name.strip()
        if not sep:
            raise ValueError(f"calib line {lineno}: expected 'NAME: values', got {line.strip()!r}")
        if name not in _MATRIX_SHAPES:
            continue
        shape = _MATRIX_SHAPES[name]
        values = _floats(rest.split(), f"calib line {lineno} ({name})")
        if len(values) != shape[0] * shape[1]:
            raise ValueError(f"calib line {lineno} ({name}): expected {shape[0] * shape[1]} "
                             f"values, got {len(values)}")
        mats[name] = np.array(values).reshape(shape)
    missing = [k for k in _REQUIRED if k not in mats]
    if missing:
        raise ValueError("calib: missing " + ", ".join(missing))
    return KittiCalib(**mats)


def parse_labels(text: str) -> list[KittiObject]:
    """Parse a label file (15 fields a line, 16 with a detection score). DontCare lines are
    kept; check ``is_dontcare``."""
    objects = []
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (15, 16):
            raise ValueError(f"label line {lineno}: expected 15 or 16 fields, got {len(fields)}")
        v = _floats(fields[1:], f"label line {lineno}")
        objects.append(KittiObject(
            type=fields[0], truncated=v[0], occluded=int(v[1]), alpha=v[2],
            box2d=(v[3], v[4], v[5], v[6]), dims=(v[7], v[8], v[9]),
            location=(v[10], v[11], v[12]), rotation_y=v[13],
            score=v[14] if len(v) == 15 else None))
    return objects


def parse_velodyne(data: bytes) -> np.ndarray:
    """Parse a Velodyne scan: little-endian float32 (x, y, z, reflectance) records -> (N, 4)."""
    if len(data) % 16:
        raise ValueError(f"velodyne: {len(data)} bytes is not a whole number of 16-byte points")
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)


def box3d_corners(obj: KittiObject) -> np.ndarray:
    """The 8 corners (8, 3) of a labelled 3D box in the rect frame: the four bottom corners
    (y = location y) first, then the four top ones above them, both in the same order."""
    h, w, l = obj.dims
    x = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
    y = np.array([0, 0, 0, 0, -h, -h, -h, -h], dtype=float)
    z = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
    c, s = np.cos(obj.rotation_y), np.sin(obj.rotation_y)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.stack([x, y, z], axis=1) @ R.T + np.asarray(obj.location, dtype=float)

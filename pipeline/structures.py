"""Solid site structures for clearance: vertical prisms, towers built from prisms, keep-out volumes.

Distances are exact Euclidean distances to the solid (0 inside). A prism is the product of a
polygon and a z interval, so its distance splits into a horizontal part (to the polygon region)
and a vertical part (to the interval), combined in quadrature.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_CHUNK_ELEMS = 1 << 20


def _polygon_distance(xy: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) from 2-D points to a closed polygon region and the closest region point
    (N, 2); points inside (even-odd crossing rule) are their own closest point."""
    a = poly
    e = np.roll(poly, -1, axis=0) - poly
    e2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
    d = np.empty(len(xy))
    closest = np.empty_like(xy)
    chunk = max(1, _CHUNK_ELEMS // len(poly))
    for s in range(0, len(xy), chunk):
        p = xy[s:s + chunk]
        rx = p[:, None, 0] - a[:, 0]
        ry = p[:, None, 1] - a[:, 1]
        t = np.clip((rx * e[:, 0] + ry * e[:, 1]) / e2, 0.0, 1.0)
        dx, dy = rx - t * e[:, 0], ry - t * e[:, 1]
        d2 = dx * dx + dy * dy
        k = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        tk = t[rows, k][:, None]
        q = a[k] + tk * e[k]
        straddle = (a[:, 1] > p[:, None, 1]) != (a[:, 1] + e[:, 1] > p[:, None, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[:, 0] + (p[:, None, 1] - a[:, 1]) * e[:, 0] / e[:, 1]
        inside = (np.count_nonzero(straddle & (p[:, None, 0] < x_cross), axis=1) % 2) == 1
        d[s:s + chunk] = np.where(inside, 0.0, np.sqrt(d2[rows, k]))
        closest[s:s + chunk] = np.where(inside[:, None], p, q)
    return d, closest


@dataclass(frozen=True, eq=False)
class Prism:
    """Vertical extrusion of a simple polygon (K, 2), convex or not, between z_min and z_max."""

    footprint: np.ndarray
    z_min: float
    z_max: float

    def __post_init__(self) -> None:
        fp = np.array(self.footprint, dtype=float).reshape(-1, 2)
        if len(fp) > 1 and np.array_equal(fp[0], fp[-1]):
            fp = fp[:-1]
        if len(fp) < 3 or not np.all(np.isfinite(fp)):
            raise ValueError("a prism footprint needs at least 3 finite vertices")
        z0, z1 = float(self.z_min), float(self.z_max)
        if not (math.isfinite(z0) and math.isfinite(z1) and z0 <= z1):
            raise ValueError(f"need finite z_min <= z_max, got {self.z_min}, {self.z_max}")
        fp.flags.writeable = False
        object.__setattr__(self, "footprint", fp)
        object.__setattr__(self, "z_min", z0)
        object.__setattr__(self, "z_max", z1)

    def distance(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) from points (N, 3) to the solid (0 inside) and the closest solid point
        (N, 3). Non-finite points give NaN."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        dh, cxy = _polygon_distance(p[:, :2], self.footprint)
        cz = np.clip(p[:, 2], self.z_min, self.z_max)
        d = np.hypot(dh, p[:, 2] - cz)
        closest = np.column_stack([cxy, cz])
        bad = ~np.all(np.isfinite(p), axis=1)
        d[bad] = np.nan
        closest[bad] = np.nan
        return d, closest

    def contains(self, points) -> np.ndarray:
        """Whether each point (N, 3) lies in the solid (boundary included)."""
        return self.distance(points)[0] == 0.0


def _min_over(prisms, points) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    best = np.full(len(p), np.inf)
    closest = np.full((len(p), 3), np.nan)
    for prism in prisms:
        d, c = prism.distance(p)
        better = d < best
        best[better] = d[better]
        closest[better] = c[better]
    best[~np.all(np.isfinite(p), axis=1)] = np.nan
    return best, closest


@dataclass(frozen=True, eq=False)
class Tower:
    """A transmission tower: id, base position (x, y, z_base), height above base, and its body as
    prisms in the site frame (used for distances)."""

    id: str
    position: tuple[float, float, float]
    height: float
    body: list[Prism] = field(repr=False)

    def __post_init__(self) -> None:
        pos = tuple(float(v) for v in np.asarray(self.position, dtype=float).reshape(3))
        if not all(math.isfinite(v) for v in pos):
            raise ValueError("tower position must be finite")
        if not (math.isfinite(float(self.height)) and float(self.height) > 0):
            raise ValueError(f"tower height must be positive, got {self.height}")
        if not self.body:
            raise ValueError(f"tower {self.id!r} has no body prisms")
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "body", list(self.body))

    @classmethod
    def default_body(cls, id: str, position, height: float, base_width: float = 8.0,
                     top_width: float = 2.0, heading_deg: float = 0.0,
                     sections: int = 4) -> "Tower":
        """Tower with a stack of `sections` square prisms tapering from base_width to top_width.

        Each section is as wide as the taper at its lower end, so the stack encloses the tapered
        body and distances err toward safety. heading_deg turns the square counter-clockwise
        about +z (seen from above, like the site loader's explicit bodies); 0 aligns its sides
        with x and y.
        """
        if sections < 1 or base_width <= 0 or top_width <= 0:
            raise ValueError("need sections >= 1 and positive widths")
        x, y, z = (float(v) for v in np.asarray(position, dtype=float).reshape(3))
        th = math.radians(heading_deg)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        unit = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) @ rot.T
        body = []
        for k in range(sections):
            width = base_width + (top_width - base_width) * k / sections
            body.append(Prism(unit * width + (x, y), z + height * k / sections,
                              z + height * (k + 1) / sections))
        return cls(id, (x, y, z), height, body)

    @property
    def top(self) -> float:
        return self.position[2] + self.height

    def distance(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) to the nearest body prism and the closest body point (N, 3)."""
        return _min_over(self.body, points)


@dataclass(frozen=True, eq=False)
class KeepOut:
    """A named volume that must stay clear (e.g. a substation fence or a road corridor)."""

    name: str
    prism: Prism

    def distance(self, points) -> tuple[np.ndarray, np.ndarray]:
        return self.prism.distance(points)

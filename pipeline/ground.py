"""Site ground models (a plane or a DEM heightmap) and ray casting onto them.

Both models share `kind`, `height(x, y)`, `normal_at(x, y)` and `intersect(origin, dirs)`: the
ray casts give ground-contact depth of objects and the predicted depth of background pixels for
scene anchoring. Rays that do not hit come back as NaN rows, never as exceptions.
"""
from __future__ import annotations

import numpy as np
from numba import njit


def _rays(origin, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcast origin (3,) or (N, 3) against dirs (N, 3); unit directions and a validity mask."""
    d = np.asarray(dirs, dtype=float).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origin, dtype=float).reshape(-1, 3), d.shape)
    norm = np.linalg.norm(d, axis=1)
    ok = np.all(np.isfinite(o), axis=1) & np.isfinite(norm) & (norm > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = d / norm[:, None]
    return o, u, ok


class PlaneGround:
    """Flat ground n·p + d = 0 through `point` with upward `normal` (need not be unit length)."""

    kind = "plane"

    def __init__(self, point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0)) -> None:
        p = np.asarray(point, dtype=float).reshape(3)
        n = np.asarray(normal, dtype=float).reshape(3)
        length = np.linalg.norm(n)
        if not (np.all(np.isfinite(p)) and np.isfinite(length) and length > 0):
            raise ValueError("plane point and normal must be finite, normal non-zero")
        n = n / length
        if n[2] < 0:
            n = -n
        if n[2] < 1e-6:
            raise ValueError("a ground plane cannot be vertical")
        self.point = p
        self.normal = n
        self.d = float(-n @ p)

    @classmethod
    def from_normal_d(cls, normal, d: float) -> "PlaneGround":
        """The plane n·p + d = 0, e.g. as returned by fit_ground_plane."""
        n = np.asarray(normal, dtype=float).reshape(3)
        return cls(point=-float(d) * n / float(n @ n), normal=n)

    def __repr__(self) -> str:
        return f"PlaneGround(point={self.point.tolist()}, normal={self.normal.tolist()})"

    def height(self, x, y):
        """Ground z at (x, y); arrays broadcast."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        n = self.normal
        return -(n[0] * x + n[1] * y + self.d) / n[2]

    def normal_at(self, x, y) -> np.ndarray:
        """Upward unit normal (..., 3) at (x, y): the same everywhere."""
        shape = np.broadcast_shapes(np.shape(x), np.shape(y))
        return np.broadcast_to(self.normal, shape + (3,)).copy()

    def intersect(self, origin, dirs) -> np.ndarray:
        """First ground point (N, 3) along each ray; NaN rows for rays parallel to the plane or
        pointing away from it."""
        d = np.ascontiguousarray(np.asarray(dirs, dtype=float).reshape(-1, 3))
        o = np.ascontiguousarray(np.asarray(origin, dtype=float).reshape(-1, 3))
        if len(o) != 1 and len(o) != len(d):
            o = np.ascontiguousarray(np.broadcast_to(o, d.shape))     # numpy's error for a bad shape
        return _plane_hits(o, d, self.normal, self.d)


@njit(cache=True, nogil=True)
def _plane_hits(o, d, normal, off):
    """``PlaneGround.intersect`` as one loop: a ground cue casts three or four rays, where the
    array form cost twenty numpy calls a ray set. ``o``: one origin (1, 3) or one per ray."""
    n = d.shape[0]
    out = np.full((n, 3), np.nan)
    n0, n1, n2 = normal[0], normal[1], normal[2]
    for i in range(n):
        r = i if o.shape[0] > 1 else 0
        ox, oy, oz = o[r, 0], o[r, 1], o[r, 2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        if not (np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz) and np.isfinite(norm) and norm > 0):
            continue
        ux, uy, uz = dx / norm, dy / norm, dz / norm
        denom = ux * n0 + uy * n1 + uz * n2
        if not abs(denom) > 1e-12:
            continue
        t = -((ox * n0 + oy * n1 + oz * n2) + off) / denom
        if t >= 0:
            out[i, 0] = ox + t * ux
            out[i, 1] = oy + t * uy
            out[i, 2] = oz + t * uz
    return out


class HeightmapGround:
    """DEM grid: heights[j, i] is the ground z at x = x0 + i·dx, y = y0 + j·dy (rows along +y).

    `height` interpolates bilinearly and clamps (x, y) to the grid, so outside the grid the ground
    continues flat at the edge heights. `intersect` only reports hits inside the grid.
    """

    kind = "heightmap"

    def __init__(self, origin_xy, spacing, heights) -> None:
        h = np.array(heights, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2:
            raise ValueError(f"heights must be a 2-D grid of at least 2x2, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("heights must be finite (fill DEM voids before loading)")
        sp = np.broadcast_to(np.asarray(spacing, dtype=float), (2,))
        if not np.all(sp > 0):
            raise ValueError("grid spacing must be positive")
        h.flags.writeable = False
        self.heights = h
        self.origin_xy = tuple(float(v) for v in np.asarray(origin_xy, dtype=float).reshape(2))
        self.spacing = (float(sp[0]), float(sp[1]))
        ny, nx = h.shape
        x0, y0 = self.origin_xy
        self.extent = (x0, x0 + (nx - 1) * sp[0], y0, y0 + (ny - 1) * sp[1])
        self.z_range = (float(h.min()), float(h.max()))

    def __repr__(self) -> str:
        ny, nx = self.heights.shape
        return (f"HeightmapGround(origin_xy={self.origin_xy}, spacing={self.spacing}, "
                f"heights=<{ny}x{nx}>)")

    def _cell(self, x, y):
        ny, nx = self.heights.shape
        fx = np.clip((x - self.origin_xy[0]) / self.spacing[0], 0.0, nx - 1)
        fy = np.clip((y - self.origin_xy[1]) / self.spacing[1], 0.0, ny - 1)
        i = np.minimum(fx.astype(np.intp), nx - 2)
        j = np.minimum(fy.astype(np.intp), ny - 2)
        return i, j, fx - i, fy - j

    def height(self, x, y):
        """Bilinear ground z at (x, y), clamped to the grid edge; arrays broadcast. NaN where x or
        y is NaN (as a plane answers), not an index error."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        unknown = np.isnan(x) | np.isnan(y)
        if unknown.any():
            z = self.height(np.where(unknown, self.origin_xy[0], x), np.where(unknown, self.origin_xy[1], y))
            return np.where(unknown, np.nan, z)
        i, j, tx, ty = self._cell(x, y)
        h = self.heights
        return ((1 - ty) * ((1 - tx) * h[j, i] + tx * h[j, i + 1])
                + ty * ((1 - tx) * h[j + 1, i] + tx * h[j + 1, i + 1]))

    def normal_at(self, x, y) -> np.ndarray:
        """Upward unit normal (..., 3) of the bilinear surface (flat outside the grid)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        i, j, tx, ty = self._cell(x, y)
        h = self.heights
        dx, dy = self.spacing
        gx = ((1 - ty) * (h[j, i + 1] - h[j, i]) + ty * (h[j + 1, i + 1] - h[j + 1, i])) / dx
        gy = ((1 - tx) * (h[j + 1, i] - h[j, i]) + tx * (h[j + 1, i + 1] - h[j, i + 1])) / dy
        x0, x1, y0, y1 = self.extent
        gx = np.where((x < x0) | (x > x1), 0.0, gx)
        gy = np.where((y < y0) | (y > y1), 0.0, gy)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def _above(self, o, u, t):
        """Ray height above ground at parameters t (rows of o, u broadcast against t)."""
        p = o[..., None, :] + t[..., None] * u[..., None, :] if t.ndim == 2 else o + t[:, None] * u
        return p[..., 2] - self.height(p[..., 0], p[..., 1])

    def intersect(self, origin, dirs, max_range: float = 5000.0, block: int = 64) -> np.ndarray:
        """First ground point (N, 3) along each ray within max_range metres.

        Marches at min(dx, dy)/2 inside the part of the ray that can reach the grid's z range,
        then bisects the bracketing step to under 1 mm. NaN rows: no hit within max_range, the
        hit would lie outside the grid, or the ray starts (or enters the grid) below ground.
        """
        o, u, ok = _rays(origin, dirs)
        n = len(u)
        out = np.full((n, 3), np.nan)
        if n == 0:
            return out
        x0, x1, y0, y1 = self.extent
        zmin, zmax = self.z_range
        t_in = np.zeros(n)
        t_out = np.full(n, float(max_range))
        with np.errstate(invalid="ignore", divide="ignore"):
            for ax, lo, hi in ((0, x0, x1), (1, y0, y1)):
                par = u[:, ax] == 0
                ok &= ~par | ((o[:, ax] >= lo) & (o[:, ax] <= hi))
                ta, tb = (lo - o[:, ax]) / u[:, ax], (hi - o[:, ax]) / u[:, ax]
                t_in = np.where(par, t_in, np.maximum(t_in, np.minimum(ta, tb)))
                t_out = np.where(par, t_out, np.minimum(t_out, np.maximum(ta, tb)))
            uz, oz = u[:, 2], o[:, 2]
            down = uz < 0
            tz_in = np.where(down, (zmax - oz) / uz, 0.0)
            tz_out = np.where(down, (zmin - oz) / uz, np.where(uz > 0, (zmax - oz) / uz, np.inf))
        ok &= ~((uz >= 0) & (oz > zmax))
        ok &= t_in <= t_out
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return out
        o, u, t_in, t_out = o[idx], u[idx], t_in[idx], t_out[idx]
        f_in = self._above(o, u, t_in)
        t_start = np.maximum(t_in, tz_in[idx])
        t_end = np.minimum(t_out, tz_out[idx])
        live = (f_in >= 0) & (t_start <= t_end)
        step = min(self.spacing) / 2.0
        lo_t = np.full(len(idx), np.nan)
        hi_t = np.full(len(idx), np.nan)
        act = np.flatnonzero(live)
        k0 = 0
        ks = np.arange(block, dtype=float)
        while act.size:
            ts, te = t_start[act], t_end[act]
            T = np.minimum(ts[:, None] + (k0 + ks) * step, te[:, None])
            below = self._above(o[act], u[act], T) <= 0
            got = below.any(axis=1)
            first = np.argmax(below, axis=1)
            g = act[got]
            kf = k0 + first[got]
            hi_t[g] = T[got, first[got]]
            lo_t[g] = np.where(kf == 0, hi_t[g], np.maximum(ts[got] + (kf - 1) * step, ts[got]))
            act = act[~got & (T[:, -1] < te)]
            k0 += block
        hit = np.flatnonzero(np.isfinite(hi_t))
        if hit.size == 0:
            return out
        lo, hi = lo_t[hit], hi_t[hit]
        oh, uh = o[hit], u[hit]
        while np.max(hi - lo) > 5e-4:
            mid = 0.5 * (lo + hi)
            under = self._above(oh, uh, mid) <= 0
            hi = np.where(under, mid, hi)
            lo = np.where(under, lo, mid)
        t = 0.5 * (lo + hi)
        out[idx[hit]] = oh + t[:, None] * uh
        return out


def fit_ground_plane(points, iterations: int = 200, threshold: float = 0.15, seed: int = 0):
    """RANSAC plane fit with least-squares refinement on the inliers.

    Returns (normal (3,), d, inlier_mask (N,)) for the plane normal·p + d = 0, the normal unit
    length and pointing up (n_z ≥ 0). Non-finite rows are never inliers. Deterministic per seed.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    finite = np.all(np.isfinite(pts), axis=1)
    P = pts[finite]
    if len(P) < 3:
        raise ValueError("need at least 3 finite points to fit a plane")
    centre = P.mean(axis=0)
    Q = P - centre
    rng = np.random.default_rng(seed)
    tri = Q[rng.integers(0, len(Q), size=(max(1, int(iterations)), 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(nrm, axis=1)
    scale = np.ptp(Q, axis=0).max() if len(Q) else 0.0
    good = length > 1e-9 * max(scale, 1e-12) ** 2
    if not good.any():
        raise ValueError("points are collinear or coincident: no plane")
    nrm = nrm[good] / length[good, None]
    off = -np.einsum("ij,ij->i", nrm, tri[good, 0])
    counts = np.empty(len(nrm), dtype=np.int64)
    chunk = max(1, (1 << 21) // len(Q))
    for s in range(0, len(nrm), chunk):
        res = np.abs(Q @ nrm[s:s + chunk].T + off[s:s + chunk])
        counts[s:s + chunk] = (res < threshold).sum(axis=0)
    best = int(np.argmax(counts))
    n, d = nrm[best], off[best]
    inl = np.abs(Q @ n + d) < threshold
    for _ in range(5):
        if inl.sum() < 3:
            break
        c = Q[inl].mean(axis=0)
        R = Q[inl] - c
        _, vecs = np.linalg.eigh(R.T @ R)
        n = vecs[:, 0]
        d = -float(n @ c)
        new = np.abs(Q @ n + d) < threshold
        if np.array_equal(new, inl):
            break
        inl = new
    if n[2] < 0:
        n, d = -n, -d
    mask = np.zeros(len(pts), dtype=bool)
    mask[finite] = inl
    return n.copy(), float(d - n @ centre), mask

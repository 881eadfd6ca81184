"""Clearance of object points to the site's conductors, towers and keep-out volumes.

Conductors are sampled polylines (several per phase for a sag envelope); the point-to-segment
search is exact and vectorised, pruned by a tree of bounding boxes over spatially sorted
segments so that large point clouds against thousands of segments stay fast and memory-bounded.

``SiteDistances.query`` does not run that search over every point. The site is static, so at
start-up each element gets a cheap bound: a conductor whose curves hang in one vertical plane
(every catenary does) is kept as graphs z(s) over the span, which give, per point, a lower bound
(the offset from the plane and the vertical gap over the curves' steepest slope) and an upper
bound (the curve point straight above or below); towers and keep-outs are packed into one array
of prism edges. Only the points whose lower bound does not exceed the best upper bound are
measured exactly, so the result is the exact query's (``query_exact``, kept as the reference).
All conductors, and all solids, are bounded and refined together (``_ConductorIndex``,
``_SolidIndex``): an object's cloud is small, so per-element call overhead, not arithmetic, was
the cost. An element the bounds do not fit (a polyline off any vertical plane, a solid of other
shapes) keeps the exact search.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline.catenary import Catenary
from pipeline.structures import KeepOut, Tower

_BLOCK = 16
_BOUND_ELEMS = 1 << 20

ElementKind = Literal["conductor", "tower", "keepout"]


class _SegmentSet:
    """Segments a→b prepared for repeated nearest-segment queries.

    Re-centred for precision, sorted along their principal axis, and grouped in a tree of
    axis-aligned boxes: leaves hold _BLOCK segments (the last padded with copies of a segment),
    each upper node _BLOCK children (padded with empty boxes). A query walks the tree
    level by level for a chunk of points at once, keeping only boxes that could hold a segment
    nearer than a point already known to lie on some segment.
    """

    def __init__(self, a, b) -> None:
        a = np.asarray(a, dtype=float).reshape(-1, 3)
        b = np.asarray(b, dtype=float).reshape(-1, 3)
        if a.shape != b.shape:
            raise ValueError(f"segment ends differ in shape: {a.shape} vs {b.shape}")
        if len(a) == 0:
            raise ValueError("need at least one segment")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ValueError("segment ends must be finite")
        m = len(a)
        self.centre = 0.5 * (a.mean(axis=0) + b.mean(axis=0))
        a, b = a - self.centre, b - self.centre
        order = np.arange(m)
        if m > _BLOCK:
            mid = 0.5 * (a + b)
            mid = mid - mid.mean(axis=0)
            axis = np.linalg.eigh(mid.T @ mid)[1][:, -1]
            order = np.argsort(mid @ axis, kind="stable")
        n = -(-m // _BLOCK)
        slot = np.concatenate([order, np.full(n * _BLOCK - m, order[-1])]).reshape(n, _BLOCK)
        ab = b - a
        ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
        self.index, self.a, self.ab, self.ab2 = slot, a[slot], ab[slot], ab2[slot]
        self.n_leaves = n
        ends = np.concatenate([self.a, self.a + self.ab], axis=1)
        lo, hi, rep = ends.min(axis=1), ends.max(axis=1), self.a[:, _BLOCK // 2]
        levels = []
        while n > 1:
            extra = -n % _BLOCK
            kids = [np.concatenate([arr, np.full((extra, 3), fill)]).reshape(-1, _BLOCK, 3)
                    for arr, fill in ((lo, np.inf), (hi, -np.inf), (rep, np.inf))]
            levels.append(kids)
            lo, hi = kids[0].min(axis=1), kids[1].max(axis=1)
            rep = kids[2][:, 0]
            n = len(lo)
        self.levels = levels[::-1]

    def _descend(self, q: np.ndarray, ub_overall: float = math.nan):
        """Walk the tree for the points q; returns candidate (point row, leaf block) pairs and
        their squared segment distances (pairs, _BLOCK). Per-point pruning by default; with a
        finite-or-inf ub_overall, pruning against the best distance over all points instead."""
        n = len(q)
        overall = not math.isnan(ub_overall)
        pp = np.arange(n)
        nodes = np.zeros(n, dtype=np.intp)
        ub = np.full(n, np.inf)
        for lo, hi, rep in self.levels:
            c = q[pp][:, None, :]
            gap = np.maximum(np.maximum(lo[nodes] - c, c - hi[nodes]), 0.0)
            lb2 = np.einsum("pkj,pkj->pk", gap, gap)
            r = c - rep[nodes]
            ub2 = np.einsum("pkj,pkj->pk", r, r).min(axis=1)
            if overall:
                ub_overall = min(ub_overall, float(ub2.min(initial=np.inf)))
                bound = ub_overall * (1 + 1e-9) + 1e-12
            else:
                starts = np.flatnonzero(np.r_[True, pp[1:] != pp[:-1]])
                owner = pp[starts]
                ub[owner] = np.minimum(ub[owner], np.minimum.reduceat(ub2, starts))
                bound = ub[pp, None] * (1 + 1e-9) + 1e-12
            rows, cols = np.nonzero(lb2 <= bound)
            pp, nodes = pp[rows], nodes[rows] * _BLOCK + cols
        r = q[pp][:, None, :] - self.a[nodes]
        ab = self.ab[nodes]
        t = np.clip(np.einsum("pkj,pkj->pk", r, ab) / self.ab2[nodes], 0.0, 1.0)
        r -= t[..., None] * ab
        return pp, nodes, np.einsum("pkj,pkj->pk", r, r)

    def _nearest(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(leaf block, lane) of the nearest segment for each re-centred finite point of q."""
        pp, nodes, d2 = self._descend(q)
        lane = np.argmin(d2, axis=1)
        dmin = d2[np.arange(len(pp)), lane]
        starts = np.flatnonzero(np.r_[True, pp[1:] != pp[:-1]])
        counts = np.diff(np.r_[starts, len(pp)])
        hit = np.flatnonzero(dmin == np.repeat(np.minimum.reduceat(dmin, starts), counts))
        hit = hit[np.r_[True, pp[hit][1:] != pp[hit][:-1]]]
        return nodes[hit], lane[hit]

    def _chunk(self) -> int:
        return max(64, _BOUND_ELEMS // (_BLOCK * self.n_leaves))

    def closest_pair(self, points) -> tuple[int, float, np.ndarray]:
        """The point nearest to any segment: (row in points, distance, closest segment point);
        (−1, inf, NaN) when no point is finite. Prunes with the best distance found so far over
        all points, so far points cost little."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        if idx.size == 0:
            return -1, math.inf, np.full(3, np.nan)
        q = p[idx] - self.centre
        reps = self.levels[0][2][0] if self.levels else self.a[0, _BLOCK // 2][None]
        diff = q[:, None, :] - reps
        bound = float(np.einsum("ikj,ikj->ik", diff, diff).min())
        best = (math.inf, -1, 0, 0)
        chunk = self._chunk()
        for s in range(0, len(q), chunk):
            rows = np.arange(s, min(s + chunk, len(q)))
            pp, nodes, d2 = self._descend(q[rows], min(bound, best[0]))
            if len(pp) == 0:
                continue
            k = int(np.argmin(d2))
            i, lane = divmod(k, _BLOCK)
            if d2[i, lane] < best[0]:
                best = (float(d2[i, lane]), int(rows[pp[i]]), int(nodes[i]), int(lane))
        _, row, blk, lane = best
        a, ab = self.a[blk, lane], self.ab[blk, lane]
        t = min(max(float((q[row] - a) @ ab) / self.ab2[blk, lane], 0.0), 1.0)
        c = a + t * ab
        return int(idx[row]), float(np.linalg.norm(q[row] - c)), c + self.centre

    def query(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance (N,), original segment index (N,), closest point (N, 3)); NaN / −1 rows
        for non-finite points."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        n = len(p)
        d = np.full(n, np.nan)
        seg = np.full(n, -1, dtype=np.intp)
        closest = np.full((n, 3), np.nan)
        idx = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        if idx.size == 0:
            return d, seg, closest
        q = p[idx] - self.centre
        chunk = self._chunk()
        parts = [self._nearest(q[s:s + chunk]) for s in range(0, len(q), chunk)]
        blk = np.concatenate([x[0] for x in parts])
        lane = np.concatenate([x[1] for x in parts])
        a, ab = self.a[blk, lane], self.ab[blk, lane]
        t = np.clip(np.einsum("ij,ij->i", q - a, ab) / self.ab2[blk, lane], 0.0, 1.0)
        c = a + t[:, None] * ab
        d[idx] = np.linalg.norm(q - c, axis=1)
        seg[idx] = self.index[blk, lane]
        closest[idx] = c + self.centre
        return d, seg, closest


def point_segment_distance(points, a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance from each point (N, 3) to the nearest of the segments a[i]→b[i] (M, 3).

    Returns (d (N,), seg_index (N,), closest (N, 3)). Non-finite points give NaN, −1, NaN.
    Work is chunked over points, so memory stays bounded (well under 200 MB) for any N and M.
    """
    return _SegmentSet(a, b).query(points)


def _polyline_segments(polyline) -> tuple[np.ndarray, np.ndarray]:
    poly = np.asarray(polyline, dtype=float).reshape(-1, 3)
    if len(poly) == 0:
        raise ValueError("empty polyline")
    if len(poly) == 1:
        return poly, poly
    return poly[:-1], poly[1:]


def polyline_distance(points, polyline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """point_segment_distance to the segments polyline[i]→polyline[i+1] (seg_index = i)."""
    a, b = _polyline_segments(polyline)
    return point_segment_distance(points, a, b)


def conductor_envelope_polylines(p1, p2, c_min: float, c_max: float, n_curves: int = 5,
                                 max_spacing: float = 0.5) -> list[np.ndarray]:
    """Sampled catenaries through p1, p2 for n_curves values of C from c_min to c_max inclusive.

    The values are evenly spaced in 1/C, i.e. in sag, so the curves spread evenly through the
    sag envelope; with one curve, c_min (largest sag) is used.
    """
    if not (0 < c_min <= c_max and math.isfinite(c_max)):
        raise ValueError(f"need 0 < c_min <= c_max, got {c_min}, {c_max}")
    if n_curves < 1:
        raise ValueError("n_curves must be at least 1")
    cs = 1.0 / np.linspace(1.0 / c_min, 1.0 / c_max, int(n_curves))
    return [Catenary(p1, p2, float(c)).sample(max_spacing) for c in cs]


@dataclass
class ElementDistance:
    """Nearest approach of an object's points to one site element.

    horizontal and vertical split the closest pair (vertical = element z − object z, positive
    when the element is above the object). With no finite object points: distance and
    horizontal are inf, point_index is −1 and the points and vertical are NaN.
    """

    element_id: str
    kind: ElementKind
    distance: float
    point_index: int
    point_object: np.ndarray
    point_element: np.ndarray
    horizontal: float
    vertical: float


@dataclass
class DistanceReport:
    """One ElementDistance per site element, in the order the site lists them."""

    elements: list[ElementDistance] = field(default_factory=list)

    @property
    def nearest(self) -> ElementDistance | None:
        if not self.elements:
            return None
        return min(self.elements, key=lambda e: e.distance)

    @property
    def min_distance(self) -> float:
        e = self.nearest
        return math.inf if e is None else e.distance

    def by_id(self, element_id: str) -> ElementDistance:
        for e in self.elements:
            if e.element_id == element_id:
                return e
        raise KeyError(f"no site element {element_id!r}")


def band_distance(points: np.ndarray, loose: Catenary, tight: Catenary) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the inside of a sag envelope: the vertical sheet between the most-sagged
    (``loose``) and least-sagged (``tight``) curve through the same attachment points.

    Only points whose projection onto the sheet falls between the two curves get a finite
    distance (their horizontal offset from the sheet); the rest are nearer to a boundary curve,
    which the polyline query covers. Together they give the exact worst case over the envelope.
    """
    p1 = np.asarray(loose.p1, dtype=float)
    u = (np.asarray(loose.p2, dtype=float) - p1)[:2]
    u = u / np.linalg.norm(u)
    rel = points[:, :2] - p1[:2]
    s = rel @ u
    offset = rel[:, 0] * -u[1] + rel[:, 1] * u[0]
    inside = (s >= 0) & (s <= loose.span)
    s_c = np.clip(s, 0.0, loose.span)
    z = points[:, 2]
    inside &= (z >= loose.z_at(s_c)) & (z <= tight.z_at(s_c))
    d = np.where(inside, np.abs(offset), np.inf)
    closest = np.column_stack([p1[0] + s_c * u[0], p1[1] + s_c * u[1], z])
    return d, closest


def _aabb_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)


def _nearest_solid(element, q: np.ndarray) -> tuple[int, float, np.ndarray]:
    """The point of ``q`` nearest a tower or keep-out, exactly, evaluating only the points whose
    distance to the element's bounding box (a lower bound) does not exceed the best found."""
    prisms = element.body if hasattr(element, "body") else [element.prism]
    lo = np.array([min(p.footprint[:, 0].min() for p in prisms), min(p.footprint[:, 1].min() for p in prisms),
                   min(p.z_min for p in prisms)])
    hi = np.array([max(p.footprint[:, 0].max() for p in prisms), max(p.footprint[:, 1].max() for p in prisms),
                   max(p.z_max for p in prisms)])
    lb = _aabb_distance(q, lo, hi)
    i0 = int(np.argmin(lb))
    d0, _ = element.distance(q[i0:i0 + 1])
    cand = np.flatnonzero(lb <= d0[0] + 1e-9)
    d, closest = element.distance(q[cand])
    j = int(np.argmin(d))
    return int(cand[j]), float(d[j]), closest[j].copy()


_PLANE_TOL = 1e-4      # m: how far off its vertical plane a conductor vertex may lie for the bound
_SOLID_CHUNK = 1 << 18


def _wedge_distance(ds, dz, k):
    """In-plane distance from points (ds, dz) behind a curve's end vertex (ds < 0, measured from
    the vertex, positive into the span) to the wedge |dz'| ≤ m·ds' that holds the curve, whose
    steepest slope m gives k = 1/√(1 + m²): a lower bound on the distance to the curve. The
    vertex is on the curve, so √(ds² + dz²) bounds from above; behind the vertex the two meet."""
    m = np.sqrt(np.maximum(1.0 / (k * k) - 1.0, 0.0))
    out = np.full(np.broadcast(ds, dz, k).shape, np.inf)
    for sign in (1.0, -1.0):
        t = np.maximum((ds + sign * m * dz) * k, 0.0)            # along the edge (1, ±m)·k
        out = np.minimum(out, np.hypot(ds - t * k, dz - sign * m * t * k))
    return out


class _PlanarConductor:
    """Bounds on the distance to a conductor's polylines when all of them lie in one vertical
    plane as graphs z(s) over the horizontal coordinate s along the span.

    For a point at offset w from the plane and (s, z) in it, and a graph f of steepest slope m
    over [a, b]: the graph lies inside the double cone |z' − f(s)| ≤ m·|s' − s|, so its in-plane
    distance is at least |z − f(s)| / √(1 + m²) (and at least the distance to its bounding
    box); the point (s, f(s)) lies on it, so the distance is at most |z − f(s)|. With w in
    quadrature both hold in 3-D. ``None`` from ``build`` when the polylines are not such graphs.
    """

    def __init__(self, origin, u, curves, slack):
        self.origin, self.u, self.curves, self.slack = origin, u, curves, slack

    @classmethod
    def build(cls, polylines) -> "_PlanarConductor | None":
        polys = [np.asarray(p, dtype=float).reshape(-1, 3) for p in polylines]
        if not polys or any(len(p) < 2 for p in polys):
            return None
        allv = np.concatenate(polys)
        first = polys[0]
        horiz = (first[-1] - first[0])[:2]
        span = float(np.hypot(*horiz))
        if span < 1e-3:
            return None
        u = horiz / span
        origin = first[0, :2].copy()
        rel = allv[:, :2] - origin
        off = np.abs(rel[:, 0] * -u[1] + rel[:, 1] * u[0])
        if not np.all(np.isfinite(off)) or off.max() > _PLANE_TOL:
            return None
        curves = []
        for p in polys:
            sp = (p[:, :2] - origin) @ u
            if sp[-1] < sp[0]:
                p, sp = p[::-1], sp[::-1]
            ds = np.diff(sp)
            if np.any(ds <= 1e-9):
                return None          # not a graph over s (vertical or doubling back)
            z = p[:, 2].copy()
            m = float(np.max(np.abs(np.diff(z)) / ds))
            curves.append((sp, z, 1.0 / math.sqrt(1.0 + m * m), float(z.min()), float(z.max()), p))
        # off-plane vertices make the planar figures wrong by at most their offset (twice:
        # once in each bound); a little more for rounding
        return cls(origin, u, curves, 2.0 * float(off.max()) + 1e-6)

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds (N,) of each point's distance to the polylines."""
        rel = q[:, :2] - self.origin
        s = rel @ self.u
        w2 = (rel[:, 0] * -self.u[1] + rel[:, 1] * self.u[0]) ** 2
        z = q[:, 2]
        lo2 = np.full(len(q), np.inf)
        up2 = np.full(len(q), np.inf)
        for sp, zc, k, zmin, zmax, _ in self.curves:
            a, b = sp[0], sp[-1]
            inside = (s >= a) & (s <= b)
            gap = np.abs(z - np.interp(s, sp, zc))
            box = np.hypot(np.maximum(np.maximum(a - s, s - b), 0.0),
                           np.maximum(np.maximum(zmin - z, z - zmax), 0.0))
            lb = np.where(inside, np.maximum(gap * k, box), box)
            up = np.where(inside, gap * gap, np.inf)
            beyond = ~inside
            if beyond.any():
                # beyond an end: the wedge from below, the end vertex from above (_wedge_distance)
                left = s[beyond] < a
                ds = np.where(left, s[beyond] - a, b - s[beyond])      # < 0: outside, along s
                dz = z[beyond] - np.where(left, zc[0], zc[-1])
                lb[beyond] = np.maximum(lb[beyond], _wedge_distance(ds, dz, k))
                up[beyond] = ds * ds + dz * dz
            np.minimum(lo2, lb * lb, out=lo2)
            np.minimum(up2, up, out=up2)
        return np.sqrt(w2 + lo2) - self.slack, np.sqrt(w2 + up2) + self.slack


def _prism_fields(edges, q: np.ndarray):
    """Per point of q (N, 3) and prism of ``edges`` (a _PackedSolid or _SolidIndex: footprint
    edges a, e, e2, inv_slope, prism starts, z_lo, z_hi): the distance (0 inside), and the edge
    parameters t, squared edge distances and footprint insideness it came from. The same
    operations as ``Prism.distance``, so the same figures."""
    a, e = edges.a, edges.e
    rx = q[:, None, 0] - a[:, 0]
    ry = q[:, None, 1] - a[:, 1]
    t = np.clip((rx * e[:, 0] + ry * e[:, 1]) / edges.e2, 0.0, 1.0)
    dx, dy = rx - t * e[:, 0], ry - t * e[:, 1]
    d2 = dx * dx + dy * dy
    straddle = (a[:, 1] > q[:, None, 1]) != (a[:, 1] + e[:, 1] > q[:, None, 1])
    with np.errstate(invalid="ignore"):
        x_cross = a[:, 0] + ry * edges.inv_slope
    crossing = straddle & (q[:, None, 0] < x_cross)
    inside = (np.add.reduceat(crossing.astype(np.int32), edges.starts, axis=1) % 2) == 1
    dh = np.where(inside, 0.0, np.sqrt(np.minimum.reduceat(d2, edges.starts, axis=1)))
    z = q[:, 2:3]
    dz = np.maximum(np.maximum(edges.z_lo - z, z - edges.z_hi), 0.0)
    return np.hypot(dh, dz), t, d2, inside


class _PackedSolid:
    """A tower's or keep-out's prisms as one array of footprint edges, for a vectorised distance
    over all prisms at once: the same formula as ``Prism.distance`` (the same operations, so the
    same figures), the nearest prism winning ties by its order as ``Tower.distance`` does."""

    def __init__(self, element) -> None:
        prisms = element.body if hasattr(element, "body") else [element.prism]
        self.element = element
        a, e, starts, n = [], [], [], 0
        for pr in prisms:
            fp = np.asarray(pr.footprint, dtype=float)
            a.append(fp)
            e.append(np.roll(fp, -1, axis=0) - fp)
            starts.append(n)
            n += len(fp)
        self.a = np.concatenate(a)
        self.e = np.concatenate(e)
        self.e2 = np.maximum(np.einsum("ij,ij->i", self.e, self.e), 1e-300)
        self.starts = np.asarray(starts, dtype=np.intp)
        self.z_lo = np.array([pr.z_min for pr in prisms])
        self.z_hi = np.array([pr.z_max for pr in prisms])
        self.lo = np.array([self.a[:, 0].min(), self.a[:, 1].min(), self.z_lo.min()])
        self.hi = np.array([self.a[:, 0].max(), self.a[:, 1].max(), self.z_hi.max()])
        with np.errstate(divide="ignore", invalid="ignore"):
            self.inv_slope = self.e[:, 0] / self.e[:, 1]

    def _distance(self, p: np.ndarray) -> np.ndarray:
        """Distance (N,) to the nearest prism (0 inside)."""
        out = np.empty(len(p))
        chunk = max(1, _SOLID_CHUNK // len(self.a))
        for c in range(0, len(p), chunk):
            out[c:c + chunk] = _prism_fields(self, p[c:c + chunk])[0].min(axis=1)
        return out

    def _closest(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Distance and closest solid point for one point (1, 3), as ``Prism.distance``."""
        return self._closest_many(p)[0]

    def _closest_many(self, p: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """``_closest`` of each row of p (m, 3): the figures are per point."""
        d, t, d2, inside = _prism_fields(self, p)
        out = []
        for r in range(len(p)):
            j = int(np.argmin(d[r]))
            z = float(p[r, 2])
            cz = min(max(z, self.z_lo[j]), self.z_hi[j])
            if inside[r, j]:
                cxy = p[r, :2]
            else:
                lo = self.starts[j]
                hi = self.starts[j + 1] if j + 1 < len(self.starts) else len(self.a)
                k = lo + int(np.argmin(d2[r, lo:hi]))
                cxy = self.a[k] + t[r, k] * self.e[k]
            out.append((float(d[r, j]), np.array([cxy[0], cxy[1], cz])))
        return out

    def nearest(self, q: np.ndarray) -> tuple[int, float, np.ndarray]:
        """(row of q, distance, closest element point) of the point of q nearest the solid."""
        cand = np.arange(len(q))
        if len(q) > 64:
            lb = _aabb_distance(q, self.lo, self.hi)
            i0 = int(np.argmin(lb))
            d0 = float(self._distance(q[i0:i0 + 1])[0])
            cand = np.flatnonzero(lb <= d0 + 1e-9)
        d = self._distance(q[cand])
        k = int(cand[int(np.argmin(d))])
        dist, closest = self._closest(q[k:k + 1])
        return k, dist, closest


_GRID = 256            # uniform nodes per conductor for the vectorised bounds
_KEY_STRIDE = 1.0e7    # m: spacing of the curves' keys in one sorted array (spans are km)
_REFINE_PAIRS = 1 << 17
_INDEX_CHUNK = 4096
_UPPER_ROWS = 8        # points per conductor, lowest bound first, whose upper bound is taken


class _ConductorIndex:
    """Every planar conductor of a site at once, so that one query costs a few dozen array
    operations whatever the number of elements.

    Each curve is also tabulated on a uniform grid of ``_GRID`` nodes over the span, with the
    largest gap between that table and the polyline (found exactly at the polyline's vertices
    and the nodes, where two piecewise-linear functions differ most) added to the bounds. The
    bounds are those of ``_PlanarConductor``; the survivors are then measured exactly, against
    only the segments that lie within the best distance along the span."""

    def __init__(self, planars: list[_PlanarConductor], bands: list) -> None:
        C = len(planars)
        K = max(len(pc.curves) for pc in planars)
        self.C, self.K = C, K
        self.origin = np.array([pc.origin for pc in planars])
        self.u = np.array([pc.u for pc in planars])
        self.slack = np.array([pc.slack for pc in planars])
        self.a = np.empty(C)
        self.b = np.empty(C)
        self.step = np.empty(C)
        F = np.empty((C, _GRID, K))
        self.dev = np.zeros((C, K))
        self.k = np.empty((C, K))
        self.ends = np.empty((C, K, 4))     # per curve: first s, its z, last s, its z
        self.zmin = np.empty((C, K))
        self.zmax = np.empty((C, K))
        keys, seg_a, seg_ab = [], [], []
        self.curve_of = np.full((C, K), -1, dtype=np.intp)
        vstart, vend, n_v, gid = [], [], 0, 0
        for c, pc in enumerate(planars):
            a = max(cv[0][0] for cv in pc.curves)
            b = min(cv[0][-1] for cv in pc.curves)
            self.a[c], self.b[c] = a, b
            grid = np.linspace(a, b, _GRID)
            self.step[c] = (b - a) / (_GRID - 1)
            for j in range(K):
                sp, z, kk, zmin, zmax, poly = pc.curves[min(j, len(pc.curves) - 1)]
                F[c, :, j] = np.interp(grid, sp, z)
                at = sp[(sp >= a) & (sp <= b)]
                self.dev[c, j] = float(np.max(np.abs(np.interp(at, grid, F[c, :, j]) - np.interp(at, sp, z)),
                                              initial=0.0)) + 1e-9
                self.k[c, j], self.zmin[c, j], self.zmax[c, j] = kk, zmin, zmax
                self.ends[c, j] = sp[0], z[0], sp[-1], z[-1]
                if j < len(pc.curves):
                    self.curve_of[c, j] = gid
                    keys.append(sp + gid * _KEY_STRIDE)
                    seg_a.append(poly)
                    seg_ab.append(np.vstack([np.diff(poly, axis=0), np.zeros((1, 3))]))
                    vstart.append(n_v)
                    vend.append(n_v + len(sp) - 1)
                    n_v += len(sp)
                    gid += 1
        self.F = F
        # the curves' lower and upper envelopes on the same grid (a cheaper first bound): the
        # table of a minimum lies below the minimum of the tables, that of a maximum above
        self.F_lo, self.F_hi = F.min(axis=2), F.max(axis=2)
        self.dev_env = self.dev.max(axis=1)
        self.k_env = self.k.min(axis=1)
        self.zmin_env, self.zmax_env = self.zmin.min(axis=1), self.zmax.max(axis=1)
        self.keys = np.concatenate(keys)
        self.seg_a = np.concatenate(seg_a)
        self.seg_ab = np.concatenate(seg_ab)
        # per segment |dz/ds| (0 for each curve's closing dummy), and per curve whether its
        # slopes only rise along s (a convex graph, as every catenary: the steepest slope over a
        # stretch is then at one of its ends) and its steepest slope
        ds = np.diff(self.keys)
        dz = self.seg_ab[:-1, 2]
        slope = np.zeros(len(self.keys))
        real_seg = np.zeros(len(self.keys), dtype=bool)
        for v0, v1 in zip(vstart, vend):
            real_seg[v0:v1] = True
        with np.errstate(divide="ignore", invalid="ignore"):
            slope[:-1] = np.where(real_seg[:-1], dz / ds, 0.0)
        self.seg_slope = np.abs(slope)
        self.convex = np.array([bool(np.all(np.diff(slope[v0:v1]) >= 0.0)) for v0, v1 in zip(vstart, vend)])
        self.max_slope = np.array([float(self.seg_slope[v0:v1].max(initial=0.0)) for v0, v1 in zip(vstart, vend)])
        self.seg_ab2 = np.maximum(np.einsum("ij,ij->i", self.seg_ab, self.seg_ab), 1e-300)
        self.vstart = np.asarray(vstart, dtype=np.intp)
        self.vend = np.asarray(vend, dtype=np.intp)
        self.cidx = np.arange(C)[None, :]
        self.perp = np.column_stack([-self.u[:, 1], self.u[:, 0]])
        self.ou = np.einsum("cj,cj->c", self.origin, self.u)
        self.operp = np.einsum("cj,cj->c", self.origin, self.perp)
        # the envelope's sheet, exactly as band_distance measures it
        self.has_band = np.array([bd is not None for bd in bands])
        ref = [bd if bd is not None else (None, None) for bd in bands]
        self.b_p1 = np.array([np.asarray(l.p1, float) if l is not None else np.zeros(3) for l, _ in ref])
        bu = []
        for l, _ in ref:
            if l is None:
                bu.append(np.array([1.0, 0.0]))
                continue
            v = (np.asarray(l.p2, dtype=float) - np.asarray(l.p1, dtype=float))[:2]
            bu.append(v / np.linalg.norm(v))
        self.b_u = np.array(bu)
        self.b_span = np.array([l.span if l is not None else 0.0 for l, _ in ref])
        self.b_C = np.array([[l.C, t.C] if l is not None else [1.0, 1.0] for l, t in ref])
        self.b_s0 = np.array([[l.s0, t.s0] if l is not None else [0.0, 0.0] for l, t in ref])
        # the sheet's height range (inf/−inf without one): the loose curve's lowest point to the
        # higher attachment (both curves are convex, so neither rises above its ends)
        self.b_zlo = np.array([min(l.z_at(min(max(l.s0, 0.0), l.span)), l.p1[2], l.p2[2]) if l is not None
                               else np.inf for l, _ in ref])
        self.b_zhi = np.array([max(l.p1[2], l.p2[2]) if l is not None else -np.inf for l, _ in ref])

    def _z_at(self, s: np.ndarray, which: int) -> np.ndarray:
        C, s0 = self.b_C[:, which], self.b_s0[:, which]
        return self.b_p1[:, 2] + 2.0 * C * np.sinh((s / 2.0 - s0) / C) * np.sinh(s / (2.0 * C))

    def _bounds(self, q: np.ndarray):
        """Per (point, conductor): a lower bound on the polyline distance (from the curves'
        envelopes), s along the span, the offset w from the conductor's vertical plane and w²."""
        s = q[:, :2] @ self.u.T - self.ou
        w = q[:, :2] @ self.perp.T - self.operp
        w2 = w * w
        z = q[:, 2:3]
        t = np.clip((s - self.a) / self.step, 0.0, _GRID - 1.000001)
        i = t.astype(np.intp)
        fr = t - i
        lo0 = self.F_lo[self.cidx, i]
        hi0 = self.F_hi[self.cidx, i]
        gap = np.maximum(np.maximum(lo0 + fr * (self.F_lo[self.cidx, i + 1] - lo0) - self.dev_env - z,
                                    z - hi0 - fr * (self.F_hi[self.cidx, i + 1] - hi0) - self.dev_env), 0.0)
        out_s = np.maximum(np.maximum(self.a - s, s - self.b), 0.0)
        box = np.hypot(out_s, np.maximum(np.maximum(self.zmin_env - z, z - self.zmax_env), 0.0))
        lb = np.where(out_s > 0, box, np.maximum(gap * self.k_env, box))
        return np.sqrt(w2 + lb * lb) - self.slack, s, w, w2

    def _survivors(self, q: np.ndarray, rows: np.ndarray, cs: np.ndarray, best: np.ndarray,
                   s: np.ndarray, w2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (point, conductor) pairs (rows, cs) that passed the first bound, less those beyond
        the table's ends that the wedge bound (``_wedge``, too dear to run on every point) puts
        farther than their conductor's best upper bound ``best``."""
        beyond = np.flatnonzero((s[rows, cs] < self.a[cs]) | (s[rows, cs] > self.b[cs]))
        if beyond.size == 0:
            return rows, cs
        r, c = rows[beyond], cs[beyond]
        lo = np.sqrt(w2[r, c] + self._wedge(s[r, c], q[r, 2], c)[0] ** 2) - self.slack[c]
        keep = np.ones(len(rows), dtype=bool)
        keep[beyond[lo > best[beyond]]] = False
        return rows[keep], cs[keep]

    def _wedge(self, s: np.ndarray, z: np.ndarray, cs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For in-plane points (s, z) beyond the table's ends of conductors cs: (lower, upper)
        bounds on the in-plane distance to its curves. Beyond its end vertex a curve lies in the
        wedge its steepest slope m opens from the vertex into the span (_PlanarConductor.bounds);
        the vertex is on it. A point over a curve's own first or last stretch (between that
        curve's end and the table's) gets no lower bound from it."""
        e = self.ends[cs]                                          # (n, K, 4)
        left = (s < self.a[cs])[:, None]
        s_end = np.where(left, e[..., 0], e[..., 2])
        z_end = np.where(left, e[..., 1], e[..., 3])
        ds = np.where(left, s[:, None] - s_end, s_end - s[:, None])      # < 0: beyond the vertex
        dz = z[:, None] - z_end
        wedge = np.where(ds < 0, _wedge_distance(ds, dz, self.k[cs]), 0.0)
        return wedge.min(axis=1), np.sqrt(ds * ds + dz * dz).min(axis=1)

    def _sheet(self, q: np.ndarray, s: np.ndarray, w: np.ndarray, reach: np.ndarray):
        """The exact sheet distance (inf outside it, as band_distance measures it) for the
        pairs whose offset from the sheet's plane, a lower bound, is within ``reach``; and the
        sheet's closest s. The sheet hangs in the conductor's plane (checked at start-up)."""
        d_band = np.full(s.shape, np.inf)
        z = q[:, 2:3]
        rows, cs = np.nonzero((np.abs(w) <= reach) & (z >= self.b_zlo) & (z <= self.b_zhi))
        if rows.size:
            b = s[rows, cs]
            s_c = np.clip(b, 0.0, self.b_span[cs])
            z = q[rows, 2]
            C, s0, z1 = self.b_C[cs], self.b_s0[cs], self.b_p1[cs, 2]
            z_lo = z1 + 2.0 * C[:, 0] * np.sinh((s_c / 2.0 - s0[:, 0]) / C[:, 0]) * np.sinh(s_c / (2.0 * C[:, 0]))
            z_hi = z1 + 2.0 * C[:, 1] * np.sinh((s_c / 2.0 - s0[:, 1]) / C[:, 1]) * np.sinh(s_c / (2.0 * C[:, 1]))
            inside = (b >= 0) & (b <= self.b_span[cs]) & (z >= z_lo) & (z <= z_hi)
            d_band[rows[inside], cs[inside]] = np.abs(w[rows[inside], cs[inside]])
        return d_band, np.clip(s, 0.0, self.b_span)

    def _upper(self, q: np.ndarray, rows: np.ndarray, s: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """Per conductor, an upper bound on the polyline distance of the points rows (m, C), or
        per group and conductor for rows (G, m, C): the curve points straight above or below them."""
        c = np.broadcast_to(self.cidx, rows.shape)
        ss, ww = s[rows, c], w2[rows, c]
        inside = (ss >= self.a) & (ss <= self.b)
        t = np.clip((ss - self.a) / self.step, 0.0, _GRID - 1.000001)
        i = t.astype(np.intp)
        fr = (t - i)[..., None]
        f0 = self.F[c, i]
        f = f0 + fr * (self.F[c, i + 1] - f0)
        gap = (np.abs(q[rows, 2][..., None] - f) + self.dev).min(axis=-1)
        up = np.where(inside, np.sqrt(ww + gap * gap), np.inf) + self.slack
        beyond = np.nonzero(~inside)
        if beyond[0].size:
            cb = c[beyond]
            up[beyond] = np.sqrt(ww[beyond] + self._wedge(ss[beyond], q[rows[beyond], 2], cb)[1] ** 2) + self.slack[cb]
        return up.min(axis=-2)

    def query(self, q: np.ndarray):
        """Per conductor: (row, distance, closest point) — the exact query's figures — or None
        for every conductor when the refinement would be too large (the caller's tree search)."""
        n = len(q)
        parts = [self._bounds(q[c0:c0 + _INDEX_CHUNK]) for c0 in range(0, n, _INDEX_CHUNK)]
        lo, s, w, w2 = (np.concatenate([p[i] for p in parts]) if len(parts) > 1 else parts[0][i]
                        for i in range(4))
        m = min(_UPPER_ROWS, n)
        rows = np.argpartition(lo, m - 1, axis=0)[:m] if m < n else np.broadcast_to(np.arange(n)[:, None], lo.shape)
        best = self._upper(q, rows, s, w2)
        d_band, sc = self._sheet(q, s, w, best)
        best = np.minimum(best, d_band.min(axis=0))
        rows, cs = np.nonzero(lo <= best)
        rows, cs = self._survivors(q, rows, cs, best[cs], s, w2)
        pr, first, counts = self._windows(q, rows, cs, best[cs], s, w2)
        total = int(counts.sum())
        if total > _REFINE_PAIRS:
            return None
        owner = np.repeat(np.arange(len(pr)), counts)
        seg = first[owner] + np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        prow = rows[pr][owner]
        pc = cs[pr][owner]
        rel = q[prow] - self.seg_a[seg]
        ab = self.seg_ab[seg]
        t = np.clip(np.einsum("ij,ij->i", rel, ab) / self.seg_ab2[seg], 0.0, 1.0)
        rel -= t[:, None] * ab
        d2 = np.einsum("ij,ij->i", rel, rel)
        order = np.lexsort((d2, pc))
        cc, at = np.unique(pc[order], return_index=True)
        out: list = [None] * self.C
        for c, k in zip(cc.tolist(), order[at].tolist()):
            out[c] = (int(prow[k]), math.sqrt(float(d2[k])), self.seg_a[seg[k]] + t[k] * ab[k])
        jb = np.argmin(d_band, axis=0)
        for c in range(self.C):
            j = int(jb[c])
            db = float(d_band[j, c])
            if out[c] is None or db < out[c][1]:
                if not math.isfinite(db):
                    return None        # nothing measured (cannot happen with finite bounds)
                u = self.b_u[c]
                p1 = self.b_p1[c]
                out[c] = (j, db, np.array([p1[0] + sc[j, c] * u[0], p1[1] + sc[j, c] * u[1], q[j, 2]]))
        return out


    def _windows(self, q: np.ndarray, rows: np.ndarray, cs: np.ndarray, best: np.ndarray,
                 s: np.ndarray, w2: np.ndarray):
        """The segments each surviving (point, conductor) pair (rows, cs; ``best``: that pair's
        upper bound) must be measured against, per curve: (survivor of each window, first segment,
        segment count). A segment can hold a nearer point only within reach r = best + slack, so
        within h = √(r² − w²) along the span (w: the offset from the plane); and since the
        curve's slope is at most m over that stretch (at its ends for a convex curve), a curve
        g below or above the point at s must come up at that slope: the reach along the span is
        δ ≤ (g·m + √(g²m² − (1 + m²)(g² − h²))) / (1 + m²), none when the root is imaginary
        (the curve cannot come within r), and h when g ≤ m·h (it may level with the point)."""
        r = best + self.slack[cs]
        half = np.sqrt(np.maximum(r * r - w2[rows, cs], 0.0)) + self.slack[cs]
        gids = self.curve_of[cs]                                   # (m, K), −1 for padding
        pr, pj = np.nonzero(gids >= 0)
        g = gids[pr, pj]
        c = cs[pr]
        sp = s[rows[pr], c]
        h = half[pr]
        key = g * _KEY_STRIDE
        lo_v = np.clip(np.searchsorted(self.keys, sp - h + key, side="right") - 1, self.vstart[g], self.vend[g] - 1)
        hi_v = np.clip(np.searchsorted(self.keys, sp + h + key, side="right") - 1, self.vstart[g], self.vend[g] - 1)
        m = np.where(self.convex[g], np.maximum(self.seg_slope[lo_v], self.seg_slope[hi_v]), self.max_slope[g])
        # the curve's height at s, from its table (within dev of the polyline); none off the table
        inside = (sp >= self.a[c]) & (sp <= self.b[c])
        t = np.clip((sp - self.a[c]) / self.step[c], 0.0, _GRID - 1.000001)
        i = t.astype(np.intp)
        f0 = self.F[c, i, pj]
        f = f0 + (t - i) * (self.F[c, i + 1, pj] - f0)
        gap = np.where(inside, np.maximum(np.abs(q[rows[pr], 2] - f) - self.dev[c, pj] - self.slack[c], 0.0), 0.0)
        m2 = 1.0 + m * m
        disc = gap * gap * m * m - m2 * (gap * gap - h * h)
        reach = np.where(gap <= m * h, h, (gap * m + np.sqrt(np.maximum(disc, 0.0))) / m2 + self.slack[c])
        reach = np.minimum(reach, h)
        first = np.searchsorted(self.keys, sp - reach + key, side="right") - 1
        last = np.searchsorted(self.keys, sp + reach + key, side="right") - 1
        first = np.clip(first, self.vstart[g], self.vend[g] - 1)
        last = np.clip(last, self.vstart[g], self.vend[g] - 1)
        counts = np.where((gap > m * h) & (disc < 0.0), 0, np.maximum(last - first + 1, 0))
        return pr, first, counts

    def _chunked_bounds(self, q: np.ndarray):
        parts = [self._bounds(q[c0:c0 + _INDEX_CHUNK]) for c0 in range(0, len(q), _INDEX_CHUNK)]
        return tuple(np.concatenate([p[i] for p in parts]) if len(parts) > 1 else parts[0][i]
                     for i in range(4))

    def query_many(self, q: np.ndarray, starts: np.ndarray) -> list:
        """``query`` of each group of rows ``q[starts[g]:starts[g + 1]]`` (none empty), all in one
        pass: the same figures as one ``query`` per group, bit for bit. Every step is per point
        or per (point, segment) pair, or a reduction within a group in the order ``query`` takes
        it (ties go to the same point); the refinement limit and its fallback are per group."""
        n, G, C = len(q), len(starts), self.C
        ends = np.append(starts[1:], n)
        sizes = ends - starts
        gid = np.repeat(np.arange(G), sizes)
        # The bounds of a group as query computes them: numpy's matrix product takes another
        # path for a lone row, and query slices a large group into chunks, so such groups are
        # bounded on their own; the rest together (the product is the same row by row).
        alone = (sizes == 1) | (sizes > _INDEX_CHUNK)
        if alone.any():
            parts = [self._chunked_bounds(q[a:b]) for a, b in zip(starts.tolist(), ends.tolist())]
            if not alone.all():
                rest = np.flatnonzero(~alone)
                sel = np.concatenate([np.arange(starts[g], ends[g]) for g in rest])
                together = self._bounds(q[sel])
                at = np.concatenate([[0], np.cumsum(sizes[rest])])
                for j, g in enumerate(rest.tolist()):
                    parts[g] = tuple(x[at[j]:at[j + 1]] for x in together)
            lo, s, w, w2 = (np.concatenate([p[i] for p in parts]) for i in range(4))
        else:
            lo, s, w, w2 = self._bounds(q)
        rows = np.empty((G, _UPPER_ROWS, C), dtype=np.intp)
        for g, (a, m) in enumerate(zip(starts.tolist(), sizes.tolist())):
            k = min(_UPPER_ROWS, m)
            sel = (np.argpartition(lo[a:a + m], k - 1, axis=0)[:k] if k < m
                   else np.broadcast_to(np.arange(m)[:, None], (m, C)))
            rows[g, :k] = sel + a
            rows[g, k:] = sel[:1] + a          # padding: a repeated row leaves the minimum alone
        best = self._upper(q, rows, s, w2)                         # (G, C)
        d_band, sc = self._sheet(q, s, w, best[gid])
        best = np.minimum(best, np.minimum.reduceat(d_band, starts, axis=0))
        rows, cs = np.nonzero(lo <= best[gid])
        rows, cs = self._survivors(q, rows, cs, best[gid[rows], cs], s, w2)
        rg = gid[rows]
        pr, first, counts = self._windows(q, rows, cs, best[rg, cs], s, w2)
        failed = np.bincount(rg[pr], weights=counts, minlength=G) > _REFINE_PAIRS
        if failed.any():
            counts = np.where(failed[rg[pr]], 0, counts)
        total = int(counts.sum())
        owner = np.repeat(np.arange(len(pr)), counts)
        seg = first[owner] + np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        prow = rows[pr][owner]
        pc = cs[pr][owner]
        rel = q[prow] - self.seg_a[seg]
        ab = self.seg_ab[seg]
        t = np.clip(np.einsum("ij,ij->i", rel, ab) / self.seg_ab2[seg], 0.0, 1.0)
        rel -= t[:, None] * ab
        d2 = np.einsum("ij,ij->i", rel, rel)
        key = gid[prow] * C + pc
        order = np.lexsort((d2, key))
        kk, at = np.unique(key[order], return_index=True)
        out: list = [[None] * C for _ in range(G)]
        for kc, k in zip(kk.tolist(), order[at].tolist()):
            gg, c = divmod(kc, C)
            out[gg][c] = (int(prow[k]) - int(starts[gg]), math.sqrt(float(d2[k])),
                          self.seg_a[seg[k]] + t[k] * ab[k])
        for gg, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
            if failed[gg]:
                out[gg] = None
                continue
            jb = np.argmin(d_band[a:b], axis=0)
            for c in range(C):
                j = int(jb[c])
                db = float(d_band[a + j, c])
                if out[gg][c] is None or db < out[gg][c][1]:
                    if not math.isfinite(db):
                        out[gg] = None
                        break
                    u = self.b_u[c]
                    p1 = self.b_p1[c]
                    out[gg][c] = (j, db, np.array([p1[0] + sc[a + j, c] * u[0], p1[1] + sc[a + j, c] * u[1],
                                                   q[a + j, 2]]))
        return out

class _SolidIndex:
    """Every packable tower and keep-out at once: one array of footprint edges, reduced to
    prisms and then to elements."""

    def __init__(self, packed: list[_PackedSolid]) -> None:
        self.packed = packed
        self.a = np.concatenate([p.a for p in packed])
        self.e = np.concatenate([p.e for p in packed])
        self.e2 = np.concatenate([p.e2 for p in packed])
        self.inv_slope = np.concatenate([p.inv_slope for p in packed])
        starts, elem_starts, n_e, n_p = [], [], 0, 0
        for p in packed:
            elem_starts.append(n_p)
            starts.extend((p.starts + n_e).tolist())
            n_e += len(p.a)
            n_p += len(p.starts)
        self.starts = np.asarray(starts, dtype=np.intp)
        self.elem_starts = np.asarray(elem_starts, dtype=np.intp)
        self.z_lo = np.concatenate([p.z_lo for p in packed])
        self.z_hi = np.concatenate([p.z_hi for p in packed])
        self.lo = np.array([p.lo for p in packed])
        self.hi = np.array([p.hi for p in packed])

    def _distance(self, q: np.ndarray) -> np.ndarray:
        return np.minimum.reduceat(_prism_fields(self, q)[0], self.elem_starts, axis=1)

    def query(self, q: np.ndarray) -> list[tuple[int, float, np.ndarray]]:
        # a point farther from an element's bounding box than the best point found near it
        # cannot be nearest to that element (query_many, with every point in one group)
        return self.query_many(q, np.zeros(1, dtype=np.intp))[0]

    def query_many(self, q: np.ndarray, starts: np.ndarray) -> list[list[tuple[int, float, np.ndarray]]]:
        """``query`` of each group of rows ``q[starts[g]:starts[g + 1]]`` (none empty) in one pass,
        the same figures bit for bit: the distances are per point, and each group's nearest row
        is its first minimum in row order, as ``query`` takes it."""
        n, G = len(q), len(starts)
        ends = np.append(starts[1:], n)
        gid = np.repeat(np.arange(G), ends - starts)
        gap = np.maximum(np.maximum(self.lo - q[:, None, :], q[:, None, :] - self.hi), 0.0)
        lb = np.sqrt(np.einsum("nej,nej->ne", gap, gap))
        firsts = [np.unique(np.argmin(lb[a:b], axis=0)) + a for a, b in zip(starts.tolist(), ends.tolist())]
        d_first = self._distance(q[np.concatenate(firsts)])
        at = np.cumsum([0] + [len(f) for f in firsts[:-1]])
        ub = np.minimum.reduceat(d_first, at, axis=0)               # (G, E)
        cand = np.flatnonzero(np.any(lb <= ub[gid] + 1e-9, axis=1))
        chunk = max(1, _SOLID_CHUNK // len(self.a))
        d = np.concatenate([self._distance(q[cand[c0:c0 + chunk]]) for c0 in range(0, len(cand), chunk)])
        bounds = np.searchsorted(cand, np.append(starts, n))
        arg = np.empty((G, len(self.packed)), dtype=np.intp)
        for g in range(G):
            a, b = bounds[g], bounds[g + 1]
            arg[g] = cand[a + np.argmin(d[a:b], axis=0)]
        # every group's nearest point of every element at once, over all the edges: the same
        # formulas as _PackedSolid._closest (hence its figures), one array pass instead of one
        # per element
        E = len(self.packed)
        rows = arg.reshape(-1)
        d, t, d2, inside = _prism_fields(self, q[rows])
        out: list[list[tuple[int, float, np.ndarray]]] = [[] for _ in range(G)]
        n_prisms = len(self.z_lo)
        for r, row in enumerate(rows.tolist()):
            g, e = divmod(r, E)
            p0 = int(self.elem_starts[e])
            p1 = int(self.elem_starts[e + 1]) if e + 1 < E else n_prisms
            j = p0 + int(np.argmin(d[r, p0:p1]))
            z = float(q[row, 2])
            cz = min(max(z, self.z_lo[j]), self.z_hi[j])
            if inside[r, j]:
                cxy = q[row, :2]
            else:
                lo = self.starts[j]
                hi = self.starts[j + 1] if j + 1 < n_prisms else len(self.a)
                k = lo + int(np.argmin(d2[r, lo:hi]))
                cxy = self.a[k] + t[r, k] * self.e[k]
            out[g].append((row - int(starts[g]), float(d[r, j]), np.array([cxy[0], cxy[1], cz])))
        return out


def _same_plane(band, origin: np.ndarray, u: np.ndarray) -> bool:
    """Whether a sheet's extreme curves start at ``origin`` and run along ``u`` (to 1 µm over
    the span), so the conductor's s and offset are the sheet's."""
    p1, p2 = (np.asarray(c, dtype=float) for c in (band[0].p1, band[0].p2))
    ok = all(np.allclose(np.asarray(t.p1, float)[:2], p1[:2], atol=1e-9)
             and np.allclose(np.asarray(t.p2, float)[:2], p2[:2], atol=1e-9) for t in band)
    v = (p2 - p1)[:2]
    return ok and np.allclose(p1[:2], origin, atol=1e-9) and \
        abs(float(v[0] * -u[1] + v[1] * u[0])) <= 1e-6 and float(v @ u) > 0


def _packable(element) -> bool:
    """Towers and keep-outs made of ``Prism``s (what ``_PackedSolid`` reproduces)."""
    from pipeline.structures import Prism

    prisms = getattr(element, "body", None)
    if prisms is None:
        prisms = [getattr(element, "prism", None)]
    return bool(prisms) and all(type(pr) is Prism for pr in prisms)


def _culled_closest_pair(sset: _SegmentSet, bound: _PlanarConductor, q: np.ndarray,
                         d_band: np.ndarray | None) -> tuple[int, float, np.ndarray]:
    """``sset.closest_pair(q)`` measured only over the points whose lower bound does not exceed
    the best upper bound (over the polylines and, exactly, the envelope's sheet): the nearest
    point is always among them. (−1, inf, NaN) when the sheet is nearer than any polyline can be."""
    lo, up = bound.bounds(q)
    best = float(up.min())
    if d_band is not None:
        best = min(best, float(d_band.min()))
    keep = np.flatnonzero(lo <= best)
    if keep.size == 0:
        return -1, math.inf, np.full(3, np.nan)
    k, dist, elem = sset.closest_pair(q[keep])
    return int(keep[k]), dist, elem


class SiteDistances:
    """Distance queries against a site's conductors (the worst case over each phase's sag
    envelope), towers and keep-out volumes. Element ids must be unique.

    A conductor is ``(id, polylines)`` or ``(id, polylines, (loose, tight))``: the sampled curves,
    and optionally the envelope's extreme catenaries so points inside the envelope's sheet are
    measured exactly rather than to the nearest sampled curve.
    """

    def __init__(self, conductors=(), towers=(), keepouts=(), *, fast: bool = True) -> None:
        self._elements: list[tuple[str, ElementKind, object]] = []
        self._bands: dict[str, tuple[Catenary, Catenary]] = {}
        self._fast: dict[str, object] = {}     # element id -> its start-up bound (see query)
        for entry in conductors:
            cid, polylines = entry[0], entry[1]
            if len(entry) > 2 and entry[2] is not None:
                self._bands[str(cid)] = entry[2]
            if isinstance(polylines, np.ndarray) and polylines.ndim == 2:
                polylines = [polylines]
            segs = [_polyline_segments(p) for p in polylines]
            if not segs:
                raise ValueError(f"conductor {cid!r} has no polylines")
            sset = _SegmentSet(np.concatenate([s[0] for s in segs]),
                               np.concatenate([s[1] for s in segs]))
            self._elements.append((str(cid), "conductor", sset))
            planar = _PlanarConductor.build(polylines) if fast else None
            if planar is not None:
                self._fast[str(cid)] = planar
        for tower in towers:
            self._elements.append((tower.id, "tower", tower))
        for keepout in keepouts:
            self._elements.append((keepout.name, "keepout", keepout))
        ids = [e[0] for e in self._elements]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"duplicate site element ids: {dupes}")
        if fast:
            for eid, kind, element in self._elements:
                if kind != "conductor" and _packable(element):
                    self._fast[eid] = _PackedSolid(element)
        # all elements with a start-up bound, measured together (see _ConductorIndex, _SolidIndex)
        wires = [eid for eid, kind, _ in self._elements if kind == "conductor" and eid in self._fast
                 and (eid not in self._bands or _same_plane(self._bands[eid], self._fast[eid].origin,
                                                            self._fast[eid].u))]
        solids = [eid for eid, kind, _ in self._elements if kind != "conductor" and eid in self._fast]
        self._wire_index = (wires, _ConductorIndex([self._fast[e] for e in wires],
                                                   [self._bands.get(e) for e in wires])) if wires else None
        self._solid_index = (solids, _SolidIndex([self._fast[e] for e in solids])) if solids else None

    @property
    def element_ids(self) -> list[str]:
        return [e[0] for e in self._elements]

    def query(self, points) -> DistanceReport:
        """Nearest approach of the points (N, 3) to every element; non-finite points are ignored.

        The same figures as ``query_exact`` (up to which of two equally near points is named),
        found by measuring exactly only the points the start-up bounds cannot rule out."""
        return self._query(points, fast=True)

    def query_exact(self, points) -> DistanceReport:
        """The reference: every point through the exact per-element search."""
        return self._query(points, fast=False)

    def query_many(self, point_sets) -> list[DistanceReport]:
        """``[query(p) for p in point_sets]``, the same figures bit for bit, in one pass over the
        site: the start-up bounds and the exact refinement run over all the sets' points at
        once, reduced per set. A frame's objects and their shifted copies (hazard.measure_many)
        are many small clouds, where the per-query overhead, not the arithmetic, was the cost."""
        sets = [np.asarray(p, dtype=float).reshape(-1, 3) for p in point_sets]
        idxs = [np.flatnonzero(np.all(np.isfinite(p), axis=1)) for p in sets]
        qs = [p[i] for p, i in zip(sets, idxs)]
        live = [g for g, i in enumerate(idxs) if i.size]
        done: list[dict[str, tuple[int, float, np.ndarray]]] = [{} for _ in sets]
        if live:
            q = np.concatenate([qs[g] for g in live])
            starts = np.cumsum([0] + [len(qs[g]) for g in live[:-1]]).astype(np.intp)
            for index in (self._wire_index, self._solid_index):
                if index is None:
                    continue
                for g, found in zip(live, index[1].query_many(q, starts)):
                    if found is not None:
                        done[g].update(zip(index[0], found))
        return [self._report(q, i, d, fast=True) for q, i, d in zip(qs, idxs, done)]

    def _query(self, points, fast: bool) -> DistanceReport:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        q = p[idx]
        done: dict[str, tuple[int, float, np.ndarray]] = {}
        if fast and idx.size:
            for index in (self._wire_index, self._solid_index):
                if index is not None:
                    found = index[1].query(q)
                    if found is not None:
                        done.update(zip(index[0], found))
        return self._report(q, idx, done, fast)

    def _report(self, q: np.ndarray, idx: np.ndarray, done: dict, fast: bool) -> DistanceReport:
        """The report of the finite points q (rows idx of the query), given the elements the
        indexes measured (``done``); the others by their own search."""
        report = DistanceReport()
        for eid, kind, element in self._elements:
            if idx.size == 0:
                nan3 = np.full(3, np.nan)
                report.elements.append(ElementDistance(eid, kind, math.inf, -1, nan3, nan3.copy(),
                                                       math.inf, math.nan))
                continue
            bound = self._fast.get(eid) if fast else None
            if eid in done:
                k, dist, elem = done[eid]
            elif kind == "conductor":
                d_band = closest = None
                if eid in self._bands:
                    d_band, closest = band_distance(q, *self._bands[eid])
                if bound is None:
                    k, dist, elem = element.closest_pair(q)
                else:
                    k, dist, elem = _culled_closest_pair(element, bound, q, d_band)
                if d_band is not None:
                    j = int(np.argmin(d_band))
                    if d_band[j] < dist:
                        k, dist, elem = j, float(d_band[j]), closest[j].copy()
            elif bound is not None:
                k, dist, elem = bound.nearest(q)
            else:
                k, dist, elem = _nearest_solid(element, q)
            obj = q[k].copy()
            report.elements.append(ElementDistance(
                eid, kind, dist, int(idx[k]), obj, elem,
                float(np.hypot(*(elem[:2] - obj[:2]))), float(elem[2] - obj[2])))
        return report

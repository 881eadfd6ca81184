"""Clearance of object points to the site's conductors, towers and keep-out volumes.

Conductors are sampled polylines (several per phase for a sag envelope); the point-to-segment
search is exact and vectorised, pruned by a tree of bounding boxes over spatially sorted
segments so that large point clouds against thousands of segments stay fast and memory-bounded.

``SiteDistances.query`` does not run that search over every point. The site is static, so at
start-up each element is packed for a compiled branch-and-bound search (pipeline/distance_kernels.py):
a conductor whose curves hang in one vertical plane as graphs over the span (every catenary
does) is kept as its curves' vertices sorted along the span, so a point is measured only against
the segments within the best distance found so far; towers and keep-outs are packed into one
array of prism edges with a bounding box per prism. The figures are the exact query's
(``query_exact``, the tree search, kept as the reference). An element these do not fit (a
polyline off any vertical plane, a solid of other shapes) keeps the exact search.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline.catenary import Catenary
from pipeline.distance_kernels import fill_plane_bounds, solids_nearest, wires_nearest
from pipeline.finite import finite_rows
from pipeline.structures import KeepOut, Tower

_BLOCK = 16
# the conductors' in-plane bound grids (_ConductorIndex._plane_grids): cells of this size, this far
# beyond the curves, at most this many cells a conductor (a longer or taller span gets larger cells)
GRID_CELL_M = 0.5
GRID_MARGIN_M = 20.0
GRID_MAX_CELLS = 250_000
# the grids of the last few conductor sets, by content: a process that loads the same site again
# (a config reload, the tests) does not rebuild them (a few tenths of a second each)
_PLANE_GRIDS: dict[bytes, tuple] = {}
_PLANE_GRIDS_KEPT = 8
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
        idx = finite_rows(p)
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
        idx = finite_rows(p)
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


class _PackedSolid:
    """A tower's or keep-out's prisms as arrays of footprint edges: what ``_SolidIndex`` packs.
    The nearest prism wins ties by its order, as ``Tower.distance`` takes it."""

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
        self.z_lo = np.array([pr.z_min for pr in prisms], dtype=float)
        self.z_hi = np.array([pr.z_max for pr in prisms], dtype=float)
        ends = np.append(self.starts[1:], len(self.a))
        self.p_lo = np.array([[self.a[s:t, 0].min(), self.a[s:t, 1].min(), z]
                              for s, t, z in zip(self.starts, ends, self.z_lo)])
        self.p_hi = np.array([[self.a[s:t, 0].max(), self.a[s:t, 1].max(), z]
                              for s, t, z in zip(self.starts, ends, self.z_hi)])
        self.lo = self.p_lo.min(axis=0)
        self.hi = self.p_hi.max(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.inv_slope = self.e[:, 0] / self.e[:, 1]


def _groups(q: np.ndarray, starts: np.ndarray, ends: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernels' arguments: contiguous points, and each group's first row and end (int64);
    ``ends`` by default each next group's start, the last group's the end of ``q``."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    starts = np.asarray(starts, dtype=np.int64)
    if ends is None:
        ends = np.append(starts[1:], len(q)).astype(np.int64)
    return q, starts, np.asarray(ends, dtype=np.int64)


def _finite_sets(point_sets) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray | None]:
    """Each point set (N, 3) as its finite rows, with their indices in the set, and all of them
    concatenated when every row was finite (None otherwise): a frame's sets are checked in one
    pass, which settles the usual case, not one pass a set."""
    sets = [np.asarray(p, dtype=float).reshape(-1, 3) for p in point_sets]
    whole = np.concatenate(sets) if sets else None
    if whole is not None and np.isfinite(whole).all():
        return sets, [np.arange(len(p)) for p in sets], whole
    idxs = [finite_rows(p) for p in sets]
    return [p if len(i) == len(p) else p[i] for p, i in zip(sets, idxs)], idxs, None


def _unpack(rows: np.ndarray, d: np.ndarray, p: np.ndarray) -> list[list[tuple[int, float, np.ndarray]]]:
    return [[(int(r), float(x), pt.copy()) for r, x, pt in zip(rg, dg, pg)]
            for rg, dg, pg in zip(rows.tolist(), d, p)]


class _ConductorIndex:
    """Every planar conductor of a site for the compiled search (``distance_kernels``): each
    curve's vertices sorted along the span, its segments, their height ranges, and the
    envelope's sheet where the conductor has one (measured exactly as ``band_distance``)."""

    def __init__(self, planars: list[_PlanarConductor], bands: list) -> None:
        C = len(planars)
        self.C = C
        self.origin = np.array([pc.origin for pc in planars], dtype=float)
        self.u = np.array([pc.u for pc in planars], dtype=float)
        # a point's offset from the plane less the slack (twice the vertices' largest offset)
        # bounds its offset from every segment
        self.woff = np.array([pc.slack for pc in planars], dtype=float)
        cstart, cend, smin, smax, zmin, zmax, vstart, vend, vs, verts = ([] for _ in range(10))
        n_c = n_v = 0
        for pc in planars:
            cstart.append(n_c)
            for sp, z, _, zlo, zhi, poly in pc.curves:
                smin.append(sp[0])
                smax.append(sp[-1])
                zmin.append(zlo)
                zmax.append(zhi)
                vstart.append(n_v)
                n_v += len(sp)
                vend.append(n_v)
                vs.append(sp)
                verts.append(poly)
                n_c += 1
            cend.append(n_c)
        i64 = lambda v: np.asarray(v, dtype=np.int64)     # noqa: E731
        f64 = lambda v: np.asarray(v, dtype=np.float64)   # noqa: E731
        self.smin, self.smax, self.zmin, self.zmax = map(f64, (smin, smax, zmin, zmax))
        self.curve_start, self.curve_end, self.vstart, self.vend = map(i64, (cstart, cend, vstart, vend))
        self.vs = np.concatenate(vs)
        self.seg_a = np.ascontiguousarray(np.concatenate(verts), dtype=float)
        self.seg_ab = np.zeros_like(self.seg_a)
        self.seg_ab[:-1] = np.diff(self.seg_a, axis=0)      # across two curves: never used
        self.seg_ab2 = np.maximum(np.einsum("ij,ij->i", self.seg_ab, self.seg_ab), 1e-300)
        z_next = np.append(self.seg_a[1:, 2], self.seg_a[-1, 2])
        self.seg_zlo = np.minimum(self.seg_a[:, 2], z_next)
        self.seg_zhi = np.maximum(self.seg_a[:, 2], z_next)
        self._blocks()
        self._plane_grids()
        ref = [bd if bd is not None else (None, None) for bd in bands]
        self.has_band = np.array([bd is not None for bd in bands])
        self.b_p1 = np.array([np.asarray(l.p1, float) if l is not None else np.zeros(3) for l, _ in ref])
        bu = []
        for l, _ in ref:
            v = (np.asarray(l.p2, dtype=float) - np.asarray(l.p1, dtype=float))[:2] if l is not None else np.array([1.0, 0.0])
            bu.append(v / np.linalg.norm(v))
        self.b_u = np.array(bu)
        self.b_span = f64([l.span if l is not None else 0.0 for l, _ in ref])
        self.b_C = np.array([[l.C, t.C] if l is not None else [1.0, 1.0] for l, t in ref], dtype=float)
        self.b_s0 = np.array([[l.s0, t.s0] if l is not None else [0.0, 0.0] for l, t in ref], dtype=float)
        # the sheet's height range: the loose curve's lowest point to the higher attachment
        # (both curves are convex, so neither rises above its ends)
        self.b_zlo = f64([min(l.z_at(min(max(l.s0, 0.0), l.span)), l.p1[2], l.p2[2]) if l is not None
                          else np.inf for l, _ in ref])
        self.b_zhi = f64([max(l.p1[2], l.p2[2]) if l is not None else -np.inf for l, _ in ref])

    def _blocks(self) -> None:
        """Each curve's segments in runs of _BLOCK, with the span and height ranges
        that bound them, so that the search passes over a run no point of it can win."""
        first, slo, shi, zlo, zhi, bstart, bend = ([] for _ in range(7))
        for lo, end in zip(self.vstart.tolist(), self.vend.tolist()):
            bstart.append(len(first))
            for b0 in range(lo, end - 1, _BLOCK):
                b1 = min(b0 + _BLOCK, end - 1)            # segments b0 .. b1 - 1
                first.append(b0)
                slo.append(self.vs[b0])
                shi.append(self.vs[b1])
                zlo.append(self.seg_zlo[b0:b1].min())
                zhi.append(self.seg_zhi[b0:b1].max())
            bend.append(len(first))
        self.block_start, self.block_end, self.block_seg = (np.asarray(v, dtype=np.int64) for v in (bstart, bend, first))
        self.block_slo, self.block_shi, self.block_zlo, self.block_zhi = (
            np.asarray(v, dtype=np.float64) for v in (slo, shi, zlo, zhi))

    def _plane_grids(self) -> None:
        """Per conductor, a grid over its vertical plane (span coordinate × height, GRID_MARGIN_M
        beyond its curves) of lower bounds on the in-plane distance to its curves
        (``fill_plane_bounds``): a point's offset from the plane in quadrature with its cell's bound
        bounds its distance, so the search measures exactly only the points near the nearest."""
        key = hashlib.sha1(b"".join(np.ascontiguousarray(a).tobytes() for a in (
            self.origin, self.u, self.woff, self.vs, self.seg_a, self.curve_start, self.curve_end, self.vend,
            self.block_start, self.block_end, self.block_seg,
            np.array([GRID_CELL_M, GRID_MARGIN_M, GRID_MAX_CELLS], dtype=float)))).digest()
        if key not in _PLANE_GRIDS:
            _PLANE_GRIDS[key] = self._build_plane_grids()
            while len(_PLANE_GRIDS) > _PLANE_GRIDS_KEPT:
                _PLANE_GRIDS.pop(next(iter(_PLANE_GRIDS)))
        (self.g_s0, self.g_z0, self.g_ns, self.g_nz, self.g_off, self.g_cell, self.grid) = _PLANE_GRIDS[key]

    def _build_plane_grids(self) -> tuple:
        s0, z0, ns, nz, off, parts = [], [], [], [], [], []
        spans = []
        for c in range(self.C):
            k0, k1 = int(self.curve_start[c]), int(self.curve_end[c])
            lo_s, hi_s = self.smin[k0:k1].min() - GRID_MARGIN_M, self.smax[k0:k1].max() + GRID_MARGIN_M
            lo_z, hi_z = self.zmin[k0:k1].min() - GRID_MARGIN_M, self.zmax[k0:k1].max() + GRID_MARGIN_M
            spans.append((k0, k1, lo_s, lo_z, hi_s - lo_s, hi_z - lo_z))
        cell = max([GRID_CELL_M] + [math.sqrt(ds * dz / GRID_MAX_CELLS) for *_, ds, dz in spans])
        n = 0
        for c, (k0, k1, lo_s, lo_z, ds, dz) in enumerate(spans):
            g = np.empty((max(int(math.ceil(ds / cell)), 1), max(int(math.ceil(dz / cell)), 1)), dtype=np.float32)
            fill_plane_bounds(g, lo_s, lo_z, cell, self.origin[c], self.u[c], float(self.woff[c]), k0, k1,
                              self.smin, self.smax, self.zmin, self.zmax, self.vend, self.vs, self.seg_a,
                              self.seg_ab, self.seg_ab2, self.seg_zlo, self.seg_zhi, self.block_start,
                              self.block_end, self.block_seg, self.block_slo, self.block_shi, self.block_zlo,
                              self.block_zhi)
            s0.append(lo_s)
            z0.append(lo_z)
            ns.append(g.shape[0])
            nz.append(g.shape[1])
            off.append(n)
            parts.append(g.reshape(-1))
            n += g.size
        return (np.asarray(s0, dtype=np.float64), np.asarray(z0, dtype=np.float64),
                *(np.asarray(v, dtype=np.int64) for v in (ns, nz, off)), float(cell), np.concatenate(parts))

    def query(self, q: np.ndarray) -> list[tuple[int, float, np.ndarray]]:
        """Per conductor: (row, distance, closest point), the exact query's figures."""
        return self.query_many(q, np.zeros(1, dtype=np.int64))[0]

    def query_many(self, q: np.ndarray, starts: np.ndarray) -> list[list[tuple[int, float, np.ndarray]]]:
        """``query`` of each group of rows ``q[starts[g]:starts[g + 1]]`` (none empty)."""
        return _unpack(*self.arrays(q, starts))

    def arrays(self, q: np.ndarray, starts: np.ndarray, ends: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``query_many`` as (groups, conductors) arrays: row in the group, distance, and
        (groups, conductors, 3) the closest point."""
        q, starts, ends = _groups(q, starts, ends)
        G = len(starts)
        rows = np.empty((G, self.C), dtype=np.int64)
        d = np.empty((G, self.C))
        p = np.empty((G, self.C, 3))
        wires_nearest(q, starts, ends, self.origin, self.u, self.woff, self.curve_start, self.curve_end,
                      self.smin, self.smax, self.zmin, self.zmax, self.vstart, self.vend, self.vs,
                      self.seg_a, self.seg_ab, self.seg_ab2, self.seg_zlo, self.seg_zhi,
                      self.block_start, self.block_end, self.block_seg, self.block_slo, self.block_shi,
                      self.block_zlo, self.block_zhi, self.has_band, self.b_p1, self.b_u, self.b_span, self.b_C, self.b_s0,
                      self.b_zlo, self.b_zhi, self.g_s0, self.g_z0, self.g_ns, self.g_nz, self.g_off, self.g_cell,
                      self.grid, rows, d, p)
        return rows, d, p


class _SolidIndex:
    """Every packable tower and keep-out for the compiled search: one array of footprint edges,
    prism and element ranges into it, and a bounding box per prism and per element."""

    def __init__(self, packed: list[_PackedSolid]) -> None:
        self.packed = packed
        self.a = np.ascontiguousarray(np.concatenate([p.a for p in packed]))
        self.e = np.ascontiguousarray(np.concatenate([p.e for p in packed]))
        self.e2 = np.concatenate([p.e2 for p in packed])
        self.inv_slope = np.concatenate([p.inv_slope for p in packed])
        pstart, estart, n_e, n_p = [], [], 0, 0
        for p in packed:
            estart.append(n_p)
            pstart.extend((p.starts + n_e).tolist())
            n_e += len(p.a)
            n_p += len(p.starts)
        self.pstart = np.asarray(pstart + [n_e], dtype=np.int64)
        self.estart = np.asarray(estart + [n_p], dtype=np.int64)
        self.z_lo = np.concatenate([p.z_lo for p in packed])
        self.z_hi = np.concatenate([p.z_hi for p in packed])
        self.p_lo = np.concatenate([p.p_lo for p in packed])
        self.p_hi = np.concatenate([p.p_hi for p in packed])
        self.lo = np.array([p.lo for p in packed])
        self.hi = np.array([p.hi for p in packed])

    def query(self, q: np.ndarray) -> list[tuple[int, float, np.ndarray]]:
        return self.query_many(q, np.zeros(1, dtype=np.int64))[0]

    def query_many(self, q: np.ndarray, starts: np.ndarray) -> list[list[tuple[int, float, np.ndarray]]]:
        """``query`` of each group of rows ``q[starts[g]:starts[g + 1]]`` (none empty): per solid,
        the group's nearest row (its first minimum in row order), distance and closest point."""
        return _unpack(*self.arrays(q, starts))

    def arrays(self, q: np.ndarray, starts: np.ndarray, ends: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``query_many`` as (groups, solids) arrays, as ``_ConductorIndex.arrays``."""
        q, starts, ends = _groups(q, starts, ends)
        G, S = len(starts), len(self.packed)
        rows = np.empty((G, S), dtype=np.int64)
        d = np.empty((G, S))
        p = np.empty((G, S, 3))
        solids_nearest(q, starts, ends, self.a, self.e, self.e2, self.inv_slope, self.pstart, self.z_lo,
                       self.z_hi, self.p_lo, self.p_hi, self.estart, self.lo, self.hi, rows, d, p)
        return rows, d, p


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
        # where the two indexes hold every element, their columns in element order (query_many_arrays)
        column = {eid: j for j, (eid, _, _) in enumerate(self._elements)}
        self._columns = (np.array([column[e] for e in wires], dtype=np.intp),
                         np.array([column[e] for e in solids], dtype=np.intp)) \
            if len(wires) + len(solids) == len(self._elements) else None
        # read per object every frame (hazard.measure_many, perception): listed once here
        self._ids = tuple(e[0] for e in self._elements)
        self._kinds = tuple(e[1] for e in self._elements)

    @property
    def element_ids(self) -> list[str]:
        return list(self._ids)

    @property
    def element_kinds(self) -> list[str]:
        return list(self._kinds)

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
        qs, idxs, whole = _finite_sets(point_sets)
        if self._columns is not None:
            rows, d, p = self._arrays(qs, whole)
            return [self.report_from_arrays(q, i, r, dd, pp) for q, i, r, dd, pp in zip(qs, idxs, rows, d, p)]
        live = [g for g, i in enumerate(idxs) if i.size]
        done: list[dict[str, tuple[int, float, np.ndarray]]] = [{} for _ in qs]
        if live:
            q = whole if whole is not None else np.concatenate([qs[g] for g in live])
            starts = np.cumsum([0] + [len(qs[g]) for g in live[:-1]]).astype(np.intp)
            for index in (self._wire_index, self._solid_index):
                if index is None:
                    continue
                for g, found in zip(live, index[1].query_many(q, starts)):
                    if found is not None:
                        done[g].update(zip(index[0], found))
        return [self._report(q, i, d, fast=True) for q, i, d in zip(qs, idxs, done)]

    @property
    def indexed(self) -> bool:
        """Whether every element has a start-up index, so ``query_many_arrays`` answers."""
        return self._columns is not None

    def query_many_arrays(self, point_sets) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """``query_many`` as arrays, for a caller that needs the figures and not the report
        objects (hazard.measure_many's shifted and pushed copies): per set the indices of its
        finite rows, and (sets, elements) arrays — in ``element_ids`` order — of the nearest of
        those rows (an index into them; −1 for a set with none), the distance (inf) and the
        element's closest point (sets, elements, 3; NaN). The same figures as ``query_many``.
        Only where ``indexed``."""
        if self._columns is None:
            raise ValueError("query_many_arrays needs every site element indexed (SiteDistances.indexed)")
        qs, idxs, whole = _finite_sets(point_sets)
        return (idxs, *self._arrays(qs, whole))

    def _arrays(self, qs: list[np.ndarray], whole: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``query_many_arrays``' figures for sets of finite points (every element indexed);
        ``whole``: the sets already concatenated, where the caller has them."""
        G, E = len(qs), len(self._elements)
        rows = np.full((G, E), -1, dtype=np.int64)
        d = np.full((G, E), math.inf)
        p = np.full((G, E, 3), math.nan)
        sizes = [len(q) for q in qs]
        live = [g for g, n in enumerate(sizes) if n]
        if live:
            q = whole if whole is not None else np.concatenate([qs[g] for g in live])
            ends = np.cumsum([sizes[g] for g in live], dtype=np.int64)
            starts = ends - np.asarray([sizes[g] for g in live], dtype=np.int64)
            for index, cols in zip((self._wire_index, self._solid_index), self._columns):
                if index is not None:
                    r, dd, pp = index[1].arrays(q, starts, ends)
                    at = (slice(None), cols) if len(live) == G else np.ix_(live, cols)
                    rows[at], d[at], p[at] = r, dd, pp
        return rows, d, p

    def report_from_arrays(self, q: np.ndarray, idx: np.ndarray, rows: np.ndarray, d: np.ndarray,
                           p: np.ndarray) -> DistanceReport:
        """One set's ``query_many`` report from its row of ``query_many_arrays`` (``q``: the
        set's finite rows, ``idx`` their indices in it): the same figures, built from a few
        array operations instead of some for each element."""
        if idx.size == 0 or (rows < 0).any():
            done = {eid: (int(k), float(x), pt.copy()) for (eid, _, _), k, x, pt in zip(self._elements, rows, d, p)
                    if k >= 0}
            return self._report(q, idx, done, fast=True)
        obj = q[rows]
        horizontal = np.hypot(p[:, 0] - obj[:, 0], p[:, 1] - obj[:, 1]).tolist()
        vertical = (p[:, 2] - obj[:, 2]).tolist()
        report = DistanceReport()
        report.elements = [ElementDistance(eid, kind, dist, k, o, e, h, v) for (eid, kind, _), dist, k, o, e, h, v
                           in zip(self._elements, d.tolist(), idx[rows].tolist(), obj, p, horizontal, vertical)]
        return report

    def _query(self, points, fast: bool) -> DistanceReport:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = finite_rows(p)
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
            else:
                k, dist, elem = _nearest_solid(element, q)
            obj = q[k].copy()
            (ox, oy, oz), (ex, ey, ez) = obj.tolist(), elem.tolist()
            report.elements.append(ElementDistance(
                eid, kind, dist, int(idx[k]), obj, elem, float(np.hypot(ex - ox, ey - oy)), ez - oz))
        return report

"""Ground truth of one frame: per actor its class, visible 2-D box (from the rendered mask), 3-D
oriented box, key points, and the true minimum distance from its geometry to every conductor and
tower, with the overall nearest.

Distances are to the conductors as they hang in the scene (the curves the renderer drew; the
site's sag envelope is a margin for the estimators, not where the wire is). The actor's geometry
is sampled densely (vertices, and every face and line at <= 0.25 m spacing within 8 m of an
element, wider farther away with the sampling error kept under 2 mm) after pruning by exact bounds: a face whose centroid distance minus its radius exceeds the best vertex distance
cannot hold the minimum, so only faces near the nearest approach are sampled.
"""
from __future__ import annotations

import math

import numpy as np

from pipeline.distance import SiteDistances

from .actors import GROUP, Geometry
from .mesh import heading_rotation

SPACING = 0.25
PRUNE_EDGE = 4.0
TOLERANCE = 0.002


def sample_spacing(distance: float) -> float:
    """Sample spacing on faces and lines for an element about ``distance`` away: 0.25 m up to
    8 m; beyond, wider such that the sampling error (about spacing² / (4·distance) at a
    minimum inside a face or edge) stays under TOLERANCE."""
    return float(np.clip(math.sqrt(4.0 * max(distance, 0.0) * TOLERANCE), SPACING, 2.0))


def sample_faces(tris: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Points on triangles (M, 3, 3) on a barycentric grid with edge steps <= spacing."""
    if len(tris) == 0:
        return np.zeros((0, 3))
    e = np.linalg.norm(tris - np.roll(tris, -1, axis=1), axis=2).max(axis=1)
    n = np.maximum(1, np.ceil(e / spacing)).astype(int)
    out = []
    for k in np.unique(n):
        t = tris[n == k]
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        m = (i + j) <= k
        a = (i[m] / k)[None, :, None]
        b = (j[m] / k)[None, :, None]
        p = t[:, None, 0] + a * (t[:, None, 1] - t[:, None, 0]) + b * (t[:, None, 2] - t[:, None, 0])
        out.append(p.reshape(-1, 3))
    return np.concatenate(out)


def sample_segments(a: np.ndarray, b: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    if len(a) == 0:
        return np.zeros((0, 3))
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing)).astype(int)
    rep = np.repeat(np.arange(len(a)), n + 1)
    start = np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    t = (np.arange(len(rep)) - start) / n[rep]
    return a[rep] + t[:, None] * (b[rep] - a[rep])


class Clearance:
    """Exact-to-the-sampling distances from actor geometry to the scene's conductors and towers."""

    def __init__(self, site, curves: dict) -> None:
        self.ids = [c.id for c in site.conductors] + [t.id for t in site.towers]
        self.kinds = {c.id: "conductor" for c in site.conductors}
        self.kinds.update({t.id: "tower" for t in site.towers})
        self.exact = [SiteDistances(conductors=[(c.id, curves[c.id].sample(0.25))]) for c in site.conductors]
        self.exact += [SiteDistances(towers=[t]) for t in site.towers]
        self.keepouts = list(site.keepouts)
        self.exact += [SiteDistances(keepouts=[k]) for k in self.keepouts]
        self.ids += [k.name for k in self.keepouts]
        self._coarse = []
        for c in site.conductors:
            poly = curves[c.id].sample(8.0)
            # chord error of 8 m chords on the catenary, plus margin
            slack = 64.0 / (8.0 * curves[c.id].C) + 2e-3
            self._coarse.append((poly[:-1], poly[1:], slack))
        self.towers = list(site.towers)

    def _coarse_distance(self, pts: np.ndarray, k: int) -> np.ndarray:
        """Distance from points to conductor k's coarse polyline (within its slack of exact)."""
        a, b, _ = self._coarse[k]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        diag = float(np.linalg.norm(hi - lo))
        # segments whose bounding box can come within reach of the points' box
        slo, shi = np.minimum(a, b), np.maximum(a, b)
        gap = np.linalg.norm(np.maximum(0, np.maximum(slo - hi, lo - shi)), axis=1)
        near = gap <= gap.min() + diag + 1e-6
        return _brute_segments(pts, a[near], b[near])

    def _per_point(self, pts: np.ndarray) -> list[np.ndarray]:
        out = []
        for k, (_, _, slack) in enumerate(self._coarse):
            out.append((self._coarse_distance(pts, k), slack))
        for t in self.towers:
            d, _ = t.distance(pts)
            out.append((d, 0.0))
        for k in self.keepouts:
            d, _ = k.distance(pts)
            out.append((d, 0.0))
        return out

    def samples(self, geom: Geometry) -> list[np.ndarray]:
        """Per element (in ``ids`` order) the sample points that can hold its minimum."""
        m, ln = geom.mesh, geom.lines
        tris = bisect_long(m.vertices[m.faces], PRUNE_EDGE) if m.n_faces else np.zeros((0, 3, 3))
        verts = [geom.mesh.vertices]
        if ln.n:
            a, b = _split(ln.a, ln.b, PRUNE_EDGE)
        else:
            a = b = np.zeros((0, 3))
        verts += [a, b]
        V = np.concatenate(verts)
        if len(V) == 0:
            return [V for _ in self.ids]
        cen = tris.mean(axis=1) if len(tris) else np.zeros((0, 3))
        rad = np.linalg.norm(tris - cen[:, None], axis=2).max(axis=1) if len(tris) else np.zeros(0)
        lm = 0.5 * (a + b)
        lr = 0.5 * np.linalg.norm(b - a, axis=1)
        probe = np.concatenate([V, cen, lm])
        nv, nc = len(V), len(cen)
        out = []
        for d, slack in self._per_point(probe):
            ub = float(np.min(d[:nv])) + slack
            kt = d[nv:nv + nc] - rad - slack <= ub
            kl = d[nv + nc:] - lr - slack <= ub
            kv = d[:nv] <= ub + 3.0
            sp = sample_spacing(ub)
            out.append(np.concatenate([V[kv], sample_faces(tris[kt], sp), sample_segments(a[kl], b[kl], sp)]))
        return out

    def distances(self, geom: Geometry) -> dict:
        per = self.samples(geom)
        # conductors: only samples that the coarse polyline puts within twice its slack of the
        # best can hold the exact minimum; query those against the fine polyline
        for k, (_, _, slack) in enumerate(self._coarse):
            p = per[k]
            if len(p) > 3000:
                dc = self._coarse_distance(p, k)
                per[k] = p[dc <= dc.min() + 2.0 * slack + 1e-9]
        elements = [sd.query(p).elements[0] for sd, p in zip(self.exact, per)]
        dist = {e.element_id: round(float(e.distance), 4) for e in elements}
        n = min(elements, key=lambda e: e.distance) if elements else None
        nearest = None
        if n is not None and math.isfinite(n.distance):
            nearest = {"element": n.element_id, "kind": n.kind, "distance": round(float(n.distance), 4),
                       "horizontal": round(float(n.horizontal), 4), "vertical": round(float(n.vertical), 4),
                       "point_object": [round(float(v), 4) for v in n.point_object],
                       "point_element": [round(float(v), 4) for v in n.point_element]}
        return {"distances": dist, "nearest": nearest}


def bisect_long(tris: np.ndarray, max_edge: float) -> np.ndarray:
    """Splits triangles (M, 3, 3) in two across their longest edge until no edge is longer than
    max_edge (count grows with length, not area, so long thin beams stay cheap)."""
    done = []
    t = tris
    for _ in range(64):
        e = np.linalg.norm(t - np.roll(t, -1, axis=1), axis=2)      # edge i: corner i -> i+1
        k = np.argmax(e, axis=1)
        big = e[np.arange(len(t)), k] > max_edge
        done.append(t[~big])
        t = t[big]
        if len(t) == 0:
            break
        k = k[big]
        r = np.arange(len(t))
        a = t[r, k]
        b = t[r, (k + 1) % 3]
        c = t[r, (k + 2) % 3]
        m = 0.5 * (a + b)
        t = np.concatenate([np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
    done.append(t)
    return np.concatenate(done)


def _brute_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points (N, 3) to the nearest of few segments (M small), brute force."""
    out = np.empty(len(p))
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    step = max(1, (1 << 18) // max(len(a), 1))
    for s in range(0, len(p), step):
        q = p[s:s + step, None, :] - a[None]
        t = np.clip(np.einsum("nmk,mk->nm", q, ab) / ab2, 0.0, 1.0)
        r = q - t[..., None] * ab
        out[s:s + step] = np.sqrt(np.einsum("nmk,nmk->nm", r, r).min(axis=1))
    return out


def _split(a: np.ndarray, b: np.ndarray, max_len: float) -> tuple[np.ndarray, np.ndarray]:
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / max_len)).astype(int)
    rep = np.repeat(np.arange(len(a)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    k = (np.arange(len(rep)) - start)[:, None]
    d = (b - a)[rep]
    return a[rep] + d * (k / n[rep][:, None]), a[rep] + d * ((k + 1) / n[rep][:, None])


def box3d(geom: Geometry, heading_deg: float) -> dict:
    """Oriented box around the whole geometry, axes along the actor's heading: centre (site
    frame), size [l, w, h] (l along the heading), and yaw_deg as docs/recording.md defines it:
    the heading counter-clockwise from east (compass heading h gives 90 - h)."""
    pts = [geom.mesh.vertices]
    if geom.lines.n:
        pts += [geom.lines.a, geom.lines.b]
    P = np.concatenate(pts)
    R = heading_rotation(heading_deg)
    local = P @ R
    lo, hi = local.min(axis=0), local.max(axis=0)
    c = R @ (0.5 * (lo + hi))
    return {"center": [round(float(v), 4) for v in c], "size": [round(float(v), 4) for v in hi - lo],
            "yaw_deg": round((90.0 - float(heading_deg)) % 360.0, 4)}


def mask_box(ids: np.ndarray, ident: int) -> tuple[list[int] | None, int, bool]:
    """Pixel-inclusive extents [x1, y1, x2, y2] of the actor's visible mask, pixel count, and
    whether the mask touches the image border (truncated)."""
    ys, xs = np.nonzero(ids == ident)
    if ys.size == 0:
        return None, 0, False
    h, w = ids.shape
    box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
    trunc = box[0] == 0 or box[1] == 0 or box[2] == w - 1 or box[3] == h - 1
    return box, int(ys.size), bool(trunc)


def object_truth(ident: int, cls: str, geom: Geometry, heading_deg: float, clearance: dict,
                 ids: np.ndarray | None) -> dict:
    obj = {"id": int(ident), "class": cls, "group": GROUP.get(cls, "other")}
    if ids is not None:
        b, n, trunc = mask_box(ids, ident)
        obj.update({"visible": b is not None, "box2d": b, "pixels": n, "truncated": trunc})
    obj["box3d"] = box3d(geom, heading_deg)
    obj["keypoints"] = {k: [round(float(v), 4) for v in p] for k, p in sorted(geom.keypoints.items())}
    obj.update(clearance)
    return obj

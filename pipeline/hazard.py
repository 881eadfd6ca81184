"""Hazard distance of one object to every site element, with its uncertainty.

The object's range is the least certain part of a monocular measurement, so σ of each distance
comes from moving the whole object along its viewing rays by ±σ_z (its fused depth σ) and seeing
how much the distance changes. Alarms use d_low, the least distance the object could have
anywhere in its depth interval z ± k·σ_z (sampled every ``INTERVAL_STEP_SIGMA``·σ_z). Until
2026-12-24 it was d − k·σ, a straight line through the larger of the two ±σ_z changes: right where
the distance changes linearly with depth, too low where it does not (a distance that stops falling
beyond σ_z, or falls on one side only; a far object with a σ_z of tens of metres read d_low 0
wherever it stood), and too high where it falls faster beyond σ_z.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit

from .distance import DistanceReport, ElementDistance, SiteDistances
from .finite import finite_or_none, finite_points
from .selection import select

ALARM_KINDS = ("conductor", "tower")

SIGMA_STEPS = (-1.0, 1.0)
"""The depth shifts (in σ_z) the reported σ is taken from; ``interval_steps`` always holds them."""

INTERVAL_STEP_SIGMA = 0.5
"""The depth interval z ± k·σ_z of d_low is sampled at this step (in σ_z), and at ±1 σ_z for the
reported σ. Not fitted: between two samples the object moves by about half its depth σ, so a
minimum between them is missed by at most a quarter of σ_z."""


@dataclass(frozen=True)
class ElementClearance:
    element_id: str
    kind: str
    distance_m: float
    sigma_m: float
    d_low_m: float
    point_object: np.ndarray
    point_element: np.ndarray
    horizontal_m: float
    vertical_m: float
    nominal_m: float = float("nan")
    sigma_low_m: float = float("nan")
    """The σ that d_low stands k of below d (``(d − d_low) / k`` before the floor at 0): what the
    tracker filters and the alarm policy acts on. NaN: the same as ``sigma_m``."""

    @property
    def alarm_sigma_m(self) -> float:
        return self.sigma_low_m if math.isfinite(self.sigma_low_m) else self.sigma_m

    def as_dict(self) -> dict:
        return {"element": self.element_id, "kind": self.kind, "distance_m": finite_or_none(self.distance_m),
                "nominal_m": finite_or_none(self.nominal_m),
                "sigma_m": finite_or_none(self.sigma_m), "sigma_low_m": finite_or_none(self.sigma_low_m),
                "d_low_m": finite_or_none(self.d_low_m),
                "point_object": [finite_or_none(v) for v in self.point_object],
                "point_element": [finite_or_none(v) for v in self.point_element],
                "horizontal_m": finite_or_none(self.horizontal_m), "vertical_m": finite_or_none(self.vertical_m)}


@dataclass(frozen=True)
class HazardMeasurement:
    """Per-element clearances; ``nearest`` is the conductor or tower with the smallest d_low.

    Keep-out volumes are measured and reported but are not clearance elements: the clearance
    rules are for energised lines. A keep-out's own rule is its ``on_enter`` level (site file),
    which perception applies when an object's d_low to the volume is 0 (inside, or possibly
    inside given σ) and the alarm policy raises as a floor (docs/alarms.md §2.11).
    ``nearest_keepout`` gives their closest approach."""

    elements: tuple[ElementClearance, ...] = field(default=())

    def _nearest_of(self, kinds: tuple[str, ...]) -> ElementClearance | None:
        finite = [e for e in self.elements if e.kind in kinds and np.isfinite(e.d_low_m)]
        return min(finite, key=lambda e: e.d_low_m) if finite else None

    @cached_property
    def nearest(self) -> ElementClearance | None:
        return self._nearest_of(ALARM_KINDS)

    @cached_property
    def nearest_keepout(self) -> ElementClearance | None:
        return self._nearest_of(("keepout",))

    def by_id(self, element_id: str) -> ElementClearance:
        for e in self.elements:
            if e.element_id == element_id:
                return e
        raise KeyError(element_id)


def scale_along_rays(points: np.ndarray, centre: np.ndarray, factor: float) -> np.ndarray:
    """Move points along their rays from the camera centre: planar depth times ``factor``
    (``centre + (points - centre) * factor``, in one compiled pass)."""
    return scale_copies(points, centre, [float(factor)])


def scale_copies(points: np.ndarray, centre: np.ndarray, factors) -> np.ndarray:
    """``scale_along_rays`` of ``points`` by each of ``factors``, stacked in that order
    (len(factors) × N rows), in one compiled pass."""
    return _scale_copies(_rows3(points), _rows3(centre).reshape(3), np.asarray(factors, dtype=np.float64))


@njit(cache=True, nogil=True)
def _scale_copies(p, c, fs):
    n = p.shape[0]
    out = np.empty((fs.shape[0] * n, 3))
    for k in range(fs.shape[0]):
        f = fs[k]
        for i in range(n):
            for j in range(3):
                out[k * n + i, j] = c[j] + (p[i, j] - c[j]) * f
    return out


def _rows3(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1, 3))


@dataclass(frozen=True)
class MeasureRequest:
    """One object's clearance query (the arguments of ``measure``)."""

    points: np.ndarray
    camera_centre: np.ndarray
    depth_m: float
    depth_sigma_m: float
    k_sigma: float = 2.0
    min_sigma_m: float = 0.05
    footprint_m: float = 0.0
    back_extent_m: float = 0.0


def measure(distances: SiteDistances, points: np.ndarray, camera_centre: np.ndarray,
            depth_m: float, depth_sigma_m: float, k_sigma: float = 2.0,
            min_sigma_m: float = 0.05, footprint_m: float = 0.0,
            nominal: SiteDistances | None = None, back_extent_m: float = 0.0) -> HazardMeasurement:
    """Clearance of ``points`` (the object's refined cloud plus its box corners, site frame) to
    every element. ``depth_m``/``depth_sigma_m``: the object's fused planar depth and its σ.

    σ per element = the larger distance change when the object moves to depth ± σ (a linear
    estimate fails when the object could pass the conductor within that range), floored at
    ``min_sigma_m`` for the calibration and geometry errors a depth σ does not carry, and combined
    with ``footprint_m``: the size of one pixel at the object's range, since an object's true
    nearest point can lie between the pixel centres it was sampled at.

    ``distance_m`` is to the sag envelope's worst case (what alarms use); with ``nominal`` given,
    ``nominal_m`` is the distance to each wire's nominal curve, the measurement to score against
    a wire whose actual sag is known (the twin's truth).

    ``back_extent_m``: how far the object may reach behind the surface the camera sees. The
    visible points around each element's nearest approach are also measured pushed back by this
    along their rays (a point's pushed copy is at most this much nearer than the point itself, so
    only points near the nearest approach can matter)."""
    request = MeasureRequest(points, camera_centre, depth_m, depth_sigma_m, k_sigma, min_sigma_m,
                             footprint_m, back_extent_m)
    return measure_many(distances, [request], nominal)[0][0]


def measure_many(distances: SiteDistances, requests: list[MeasureRequest],
                 nominal: SiteDistances | None = None,
                 extra: list[np.ndarray] = ()) -> tuple[list[HazardMeasurement], list[list[float]]]:
    """``measure`` of every request (a frame's objects), the same figures, in three passes over
    the site whatever the number of objects: (1) every cloud, and the ``extra`` point sets the
    caller wants measured against ``distances`` (returned second: each set's distance to every
    element, in ``distances.element_ids`` order, inf where it has no finite point); (2) every
    pushed-back copy; (3) every cloud's σ-shifted copies, and its candidates against ``nominal``.
    Each pass is one ``SiteDistances.query_many``: the queries were small, so their number, not
    their points, was the cost."""
    pts, centres = [], []
    for r in requests:
        p = np.asarray(r.points, dtype=float).reshape(-1, 3)
        pts.append(finite_points(p))
        centres.append(np.asarray(r.camera_centre, dtype=float))
    n = len(pts)
    if distances.indexed:       # reports for the clouds; the extra sets need only distances
        idxs, rows, dist, close = distances.query_many_arrays(pts + list(extra))
        base = [distances.report_from_arrays(pts[i], idxs[i], rows[i], dist[i], close[i]) for i in range(n)]
        extra_d = dist[n:].tolist()
    else:
        first = distances.query_many(pts + list(extra))
        base, extra_d = first[:n], [[e.distance for e in rep.elements] for rep in first[n:]]
    # the copies below need distances, not report objects: as arrays where the site is indexed
    arrays = distances.indexed and (nominal is None or nominal.indexed)
    pushing = [i for i, r in enumerate(requests) if r.back_extent_m > 0 and len(pts[i])]
    pushed = {i: push_back(_candidates(pts[i], base[i], reach_m=2.0 * requests[i].back_extent_m + 1.0),
                           centres[i], requests[i].back_extent_m) for i in pushing}
    if arrays and pushing:
        idxs, rows, dist, close = distances.query_many_arrays([pushed[i] for i in pushing])
        for j, i in enumerate(pushing):
            offset = len(pts[i])
            base[i] = _merge_arrays(base[i], pushed[i], idxs[j], rows[j], dist[j], close[j], offset)
            pts[i] = np.vstack([pts[i], pushed[i]])
    elif pushing:
        for i, rep in zip(pushing, distances.query_many([pushed[i] for i in pushing])):
            pts[i] = np.vstack([pts[i], pushed[i]])
            base[i] = _merge(base[i], rep, offset=len(pts[i]) - len(pushed[i]))
    out: list[HazardMeasurement | None] = [None] * len(requests)
    shifted, cands, n_sets = [], {}, {}
    for i, r in enumerate(requests):
        depth_m, s = r.depth_m, r.depth_sigma_m
        if len(pts[i]) == 0 or not np.isfinite(depth_m) or depth_m <= 0:
            out[i] = HazardMeasurement(tuple(_clearance(e, np.inf, r.k_sigma) for e in base[i].elements))
            continue
        sig = float(s) if np.isfinite(s) and s >= 0 else np.inf
        if np.isinf(sig):
            out[i] = HazardMeasurement(tuple(_clearance(e, np.inf, r.k_sigma) for e in base[i].elements))
            continue
        steps = interval_steps(r.k_sigma)
        cand = _candidates(pts[i], base[i], reach_m=sig * 1.5 * max(1.0, abs(steps[-1])) + 2.0, nearest_first=True)
        cands[i] = cand
        # ±1 σ_z each on its own (the reported σ); the rest count only through their least
        # distance (d_low), so they go as one set: the search's bound then prunes across them
        order_m = [*SIGMA_STEPS, *(m for m in steps if m not in SIGMA_STEPS)]
        copies = scale_copies(cand, centres[i], [max(depth_m + m * sig, 0.1 * depth_m) / depth_m for m in order_m])
        n_c = len(cand)
        sets = [copies[:n_c], copies[n_c:2 * n_c]] + ([copies[2 * n_c:]] if len(order_m) > 2 else [])
        n_sets[i] = len(sets)
        shifted += sets
    order = list(cands)
    moved, nominal_d = _distances(distances, shifted, arrays), _distances(nominal, [cands[i] for i in order], arrays)
    first = 0
    for j, i in enumerate(order):
        r = requests[i]
        near, far, *rest = moved[first:first + n_sets[i]]
        first += n_sets[i]
        at_nominal = dict(zip(nominal.element_ids, nominal_d[j])) if nominal is not None else {}
        elements = base[i].elements
        d = [e.distance for e in elements]
        lows = _interval_sigmas(d, [near, far, *rest], r)
        out[i] = HazardMeasurement(tuple(
            _clearance(e, s, r.k_sigma, at_nominal.get(e.element_id, float("nan")), low)
            for e, s, low in zip(elements, _shift_sigmas(d, near, far, r), lows)))
    return out, extra_d


def interval_steps(k_sigma: float) -> tuple[float, ...]:
    """The depth shifts (in σ_z) an object's cloud is measured at: ±1 for σ, and every
    ``INTERVAL_STEP_SIGMA`` out to ±k for d_low, ending at ±k exactly."""
    k = float(k_sigma) if math.isfinite(k_sigma) and k_sigma > 0 else 0.0
    n = int(math.floor(k / INTERVAL_STEP_SIGMA + 1e-9))
    ms = {1.0, k} | {j * INTERVAL_STEP_SIGMA for j in range(1, n + 1)}
    ms.discard(0.0)
    return tuple(sorted({-m for m in ms} | ms))


def _interval_sigmas(d: list[float], at: list[list[float]], r: MeasureRequest) -> list[float]:
    """Per element, the σ that puts d − k·σ at the least distance over the sampled depth
    interval (d itself included), floored at ``r.min_sigma_m`` and combined with the pixel
    footprint like ``_shift_sigmas``. NaN where the distance or k is not finite."""
    k = float(r.k_sigma)
    out = []
    for n, e in enumerate(d):
        vals = [row[n] for row in at if not math.isnan(row[n])]
        if not (math.isfinite(e) and math.isfinite(k) and k > 0):
            out.append(float("nan"))
            continue
        low = min([e, *vals])
        dev = (e - low) / k if math.isfinite(low) else math.inf
        out.append(float(np.hypot(max(dev, r.min_sigma_m), r.footprint_m)))
    return out


def _shift_sigmas(d: list[float], near: list[float], far: list[float], r: MeasureRequest) -> list[float]:
    """Per element, the larger change of its distance ``d`` when the object moves to depth
    − σ (``near``) or + σ (``far``), floored at ``r.min_sigma_m`` and combined with the pixel
    footprint: as arrays where every figure is finite (numpy's maximum and Python's max pick
    the same value then), else one element at a time as Python's max takes NaN and ∞."""
    if (math.isfinite(r.min_sigma_m) and all(map(math.isfinite, d)) and all(map(math.isfinite, near))
            and all(map(math.isfinite, far))):
        a, dn, df = np.array(d), np.array(near), np.array(far)
        dev = np.maximum(np.maximum(np.abs(dn - a), np.abs(df - a)), r.min_sigma_m)
        return np.hypot(dev, r.footprint_m).tolist()
    return [float(np.hypot(max(abs(x - e), abs(y - e), r.min_sigma_m), r.footprint_m))
            for e, x, y in zip(d, near, far)]


def _distances(distances: SiteDistances | None, point_sets: list[np.ndarray], arrays: bool) -> list[list[float]]:
    """Per point set, its distance to each element of ``distances`` (element order)."""
    if distances is None or not point_sets:
        return []
    if arrays:
        return distances.query_many_arrays(point_sets)[2].tolist()
    return [[e.distance for e in rep.elements] for rep in distances.query_many(point_sets)]


def push_back(points: np.ndarray, centre: np.ndarray, extent: float) -> np.ndarray:
    """Points moved ``extent`` metres further along their viewing rays from ``centre``: each
    point's offset from ``centre`` times 1 + extent / its length (at least 1 µm), in one
    compiled pass with numpy's rounding."""
    return _push_back(_rows3(points), _rows3(centre).reshape(3), float(extent))


@njit(cache=True, nogil=True)
def _push_back(p, c, extent):
    out = np.empty_like(p)
    for i in range(p.shape[0]):
        rx, ry, rz = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
        k = 1.0 + extent / max(math.sqrt(rx * rx + ry * ry + rz * rz), 1e-6)
        out[i, 0], out[i, 1], out[i, 2] = c[0] + rx * k, c[1] + ry * k, c[2] + rz * k
    return out


def _merge(a: DistanceReport, b: DistanceReport, offset: int) -> DistanceReport:
    """Per element the nearer of two reports; ``b``'s point indices shift by ``offset``."""
    out = DistanceReport()
    for ea, eb in zip(a.elements, b.elements):
        if eb.distance < ea.distance:
            eb = ElementDistance(eb.element_id, eb.kind, eb.distance, eb.point_index + offset,
                                 eb.point_object, eb.point_element, eb.horizontal, eb.vertical)
            out.elements.append(eb)
        else:
            out.elements.append(ea)
    return out


def _merge_arrays(a: DistanceReport, points: np.ndarray, idx: np.ndarray, rows: np.ndarray, dist: np.ndarray,
                  close: np.ndarray, offset: int) -> DistanceReport:
    """``_merge(a, query_many([points])[0], offset)`` from ``query_many_arrays``' row of
    ``points``: the report object is built only for the elements the points come nearer to."""
    nearer = [j for j, (ea, d) in enumerate(zip(a.elements, dist.tolist())) if d < ea.distance]
    if not nearer:
        return a
    at = np.asarray(nearer)
    ks = idx[rows[at]]
    obj, elem = points[ks], close[at]
    horizontal = np.hypot(elem[:, 0] - obj[:, 0], elem[:, 1] - obj[:, 1]).tolist()
    vertical = (elem[:, 2] - obj[:, 2]).tolist()
    out = DistanceReport(list(a.elements))
    for n, (j, k) in enumerate(zip(nearer, ks.tolist())):
        ea = a.elements[j]
        out.elements[j] = ElementDistance(ea.element_id, ea.kind, float(dist[j]), k + offset, obj[n], elem[n],
                                          horizontal[n], vertical[n])
    return out


def _candidates(pts: np.ndarray, base: DistanceReport, reach_m: float, limit: int = 256,
                nearest_first: bool = False) -> np.ndarray:
    """The object points around each element's nearest approach: where the nearest point can be
    once the object moves by its depth σ (a small rigid scaling), so the σ and nominal-curve
    queries need not run over the whole cloud. ``nearest_first``: the elements' nearest points
    lead, in row order, then the rest in row order; for a caller that needs only distances,
    whose search then starts from a tight bound (the set, and so each distance, is the same)."""
    at = sorted({e.point_index for e in base.elements if e.point_index >= 0})
    if not at:
        return pts[np.zeros(len(pts), dtype=bool)]
    # one pass from every distinct nearest point (elements often share one)
    at = np.asarray(at, dtype=np.int64)
    p = np.ascontiguousarray(pts, dtype=np.float64)
    return _gather(p, at, _near_mask(p, at, float(reach_m) * float(reach_m), int(limit)), bool(nearest_first))


@njit(cache=True, nogil=True)
def _gather(pts, at, mask, nearest_first):
    """``pts[mask]``; with ``nearest_first`` the rows ``at`` (sorted, in ``mask``) first, then
    the rest of the mask, each in row order. One compiled copy instead of three numpy calls."""
    n = 0
    for i in range(mask.shape[0]):
        n += mask[i]
    out = np.empty((n, 3))
    k = 0
    if nearest_first:
        for r in range(at.shape[0]):
            mask[at[r]] = False
            for j in range(3):
                out[k, j] = pts[at[r], j]
            k += 1
    for i in range(pts.shape[0]):
        if mask[i]:
            for j in range(3):
                out[k, j] = pts[i, j]
            k += 1
    return out


@njit(cache=True, nogil=True)
def _near_mask(pts, at, reach2, limit):
    """Mask of the points within sqrt(reach2) of any point pts[at[r]], at most ``limit``
    nearest (ties by row order) from each, and the points at[r] themselves. One pass over the
    points per row ``at[r]``; the squared distances are summed in numpy's order."""
    n = pts.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    d2 = np.empty(n)
    close = np.empty(n, dtype=np.int64)
    vals = np.empty(n)
    for r in range(at.shape[0]):
        ax, ay, az = pts[at[r], 0], pts[at[r], 1], pts[at[r], 2]
        m = 0
        for j in range(n):
            dx, dy, dz = pts[j, 0] - ax, pts[j, 1] - ay, pts[j, 2] - az
            d2[j] = dx * dx + dy * dy + dz * dz
            if d2[j] <= reach2:
                close[m] = j
                m += 1
        if m <= limit:
            for t in range(m):
                keep[close[t]] = True
        else:
            # the first ``limit`` of a stable sort by distance, by selection: every point nearer
            # than the limit-th distance, then the ties at it in row order
            for t in range(m):
                vals[t] = d2[close[t]]
            kth = select(vals, m, limit - 1)
            room = limit
            for t in range(m):
                if d2[close[t]] < kth:
                    keep[close[t]] = True
                    room -= 1
            for t in range(m):
                if room == 0:
                    break
                if d2[close[t]] == kth:
                    keep[close[t]] = True
                    room -= 1
        keep[at[r]] = True
    return keep


def _clearance(e, sigma: float, k_sigma: float, nominal_m: float = float("nan"),
               sigma_low: float = float("nan")) -> ElementClearance:
    """One element's clearance: d_low is k of ``sigma_low`` (the depth interval's) below the
    distance where that is known, else k of ``sigma``."""
    s = sigma_low if math.isfinite(sigma_low) else sigma
    d_low = max(e.distance - k_sigma * s, 0.0) if math.isfinite(s) else (0.0 if math.isfinite(e.distance) else math.inf)
    return ElementClearance(e.element_id, e.kind, e.distance, sigma, d_low, e.point_object,
                            e.point_element, e.horizontal, e.vertical, nominal_m, sigma_low)

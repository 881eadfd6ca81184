"""The batched site queries (issue 14): ``SiteDistances.query_many`` and ``hazard.measure_many``
give the figures of one query per set, bit for bit, so batching a frame's objects changes
nothing but speed. (The culled query against the exact one: tests/test_distance.py.)"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import random_span_distances
from pipeline.distance import DistanceReport, SiteDistances
from pipeline.hazard import HazardMeasurement, MeasureRequest, measure, measure_many
from pipeline.site import load_site_text

SITES = Path(__file__).resolve().parents[1] / "config" / "sites"


def _identical(a: DistanceReport, b: DistanceReport) -> None:
    assert [e.element_id for e in a.elements] == [e.element_id for e in b.elements]
    for x, y in zip(a.elements, b.elements):
        assert (x.kind, x.point_index) == (y.kind, y.point_index), x.element_id
        for u, v in ((x.distance, y.distance), (x.horizontal, y.horizontal), (x.vertical, y.vertical)):
            assert u == v or (np.isnan(u) and np.isnan(v)), (x.element_id, u, v)
        assert np.array_equal(x.point_object, y.point_object, equal_nan=True), x.element_id
        assert np.array_equal(x.point_element, y.point_element, equal_nan=True), x.element_id


def _groups(rng, lo, hi, near):
    """Point sets of every size the pipeline makes (none, one point, a few, a cloud, more than
    one bounds chunk), around the elements and anywhere, some with non-finite rows."""
    sets = []
    for _ in range(int(rng.integers(1, 7))):
        n = int(rng.choice([0, 1, 2, 3, 8, 9, 40, 300, 1200]))
        if rng.random() < 0.5:
            c = near[rng.integers(len(near))]
        else:
            c = rng.uniform(lo, hi)
        pts = c + rng.normal(0.0, rng.choice([0.05, 0.5, 3.0, 20.0]), (n, 3))
        if n > 3 and rng.random() < 0.3:
            pts[rng.integers(n)] = np.nan
        sets.append(pts)
    return sets


def _check_site(sd: SiteDistances, lo, hi, near, rng, trials: int) -> None:
    for trial in range(trials):
        sets = _groups(rng, lo, hi, near)
        if trial % 8 == 0:
            sets.append(rng.uniform(lo, hi, (4097 + int(rng.integers(0, 3)), 3)))
        many = sd.query_many(sets)
        assert len(many) == len(sets)
        for pts, report in zip(sets, many):
            _identical(report, sd.query(pts))


def _example_site(site_file: str):
    """An example site, the box its random points come from, and the points they cluster near
    (its wires' envelope curves and its towers)."""
    site = load_site_text((SITES / site_file).read_text(), site_file)
    curves = np.concatenate([np.concatenate(c.envelope_polylines()) for c in site.conductors])
    near = np.vstack([curves, np.array([t.position for t in site.towers])])
    return site, curves.min(axis=0) - [60, 60, 30], curves.max(axis=0) + [60, 60, 20], near


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_query_many_is_query_per_set_on_example_sites(site_file):
    site, lo, hi, near = _example_site(site_file)
    rng = np.random.default_rng(1414)
    for sd in (site.distances, site.nominal_distances):
        _check_site(sd, lo, hi, near, rng, trials=25)
    assert site.distances.query_many([]) == []


def test_query_many_on_random_sites_with_fallbacks():
    """Non-planar wires (their own search) beside planar ones (the compiled search): still one
    query's figures per set."""
    rng = np.random.default_rng(7)
    for trial in range(6):
        sd, p1, p2, polys, wiggly = random_span_distances(rng)
        lo = np.minimum(p1, p2) - [40, 40, 30]
        hi = np.maximum(p1, p2) + [40, 40, 20]
        near = np.vstack([polys[0], wiggly])
        _check_site(sd, lo, hi, near, rng, trials=12)


def _same_measurement(a: HazardMeasurement, b: HazardMeasurement) -> None:
    assert len(a.elements) == len(b.elements)
    for x, y in zip(a.elements, b.elements):
        assert (x.element_id, x.kind) == (y.element_id, y.kind)
        for u, v in ((x.distance_m, y.distance_m), (x.sigma_m, y.sigma_m), (x.d_low_m, y.d_low_m),
                     (x.sigma_low_m, y.sigma_low_m),
                     (x.nominal_m, y.nominal_m), (x.horizontal_m, y.horizontal_m), (x.vertical_m, y.vertical_m)):
            assert u == v or (np.isnan(u) and np.isnan(v)), (x.element_id, u, v)
        assert np.array_equal(x.point_object, y.point_object, equal_nan=True)
        assert np.array_equal(x.point_element, y.point_element, equal_nan=True)


def _measure_one_query_at_a_time(distances, r: MeasureRequest, nominal) -> HazardMeasurement:
    """hazard.measure as it was before batching (one SiteDistances.query per step): the reference."""
    from pipeline.hazard import _candidates, _clearance, _merge, push_back, scale_along_rays

    pts = np.asarray(r.points, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    centre = np.asarray(r.camera_centre, dtype=float)
    base = distances.query(pts)
    if r.back_extent_m > 0 and len(pts):
        pushed = push_back(_candidates(pts, base, reach_m=2.0 * r.back_extent_m + 1.0), centre, r.back_extent_m)
        pts = np.vstack([pts, pushed])
        base = _merge(base, distances.query(pushed), offset=len(pts) - len(pushed))
    sig = float(r.depth_sigma_m) if np.isfinite(r.depth_sigma_m) and r.depth_sigma_m >= 0 else np.inf
    if len(pts) == 0 or not np.isfinite(r.depth_m) or r.depth_m <= 0 or np.isinf(sig):
        return HazardMeasurement(tuple(_clearance(e, np.inf, r.k_sigma) for e in base.elements))
    assert r.k_sigma == 2.0                     # the steps below are k = 2's
    steps = [m for m in np.arange(-2.0, 2.01, 0.5) if m != 0.0]
    cand = _candidates(pts, base, reach_m=sig * 1.5 * 2.0 + 2.0)
    at = {m: distances.query(scale_along_rays(cand, centre, max(r.depth_m + m * sig, 0.1 * r.depth_m) / r.depth_m))
          for m in steps}
    nominal_d = {e.element_id: e.distance for e in nominal.query(cand).elements} if nominal is not None else {}
    out = []
    for n, e in enumerate(base.elements):
        en, ef = at[-1.0].elements[n], at[1.0].elements[n]
        s = float(np.hypot(max(abs(en.distance - e.distance), abs(ef.distance - e.distance), r.min_sigma_m),
                           r.footprint_m))
        low = min([e.distance] + [at[m].elements[n].distance for m in steps])
        s_low = float(np.hypot(max((e.distance - low) / 2.0, r.min_sigma_m), r.footprint_m))
        out.append(_clearance(e, s, r.k_sigma, nominal_d.get(e.element_id, float("nan")), s_low))
    return HazardMeasurement(tuple(out))


def test_measure_many_is_measure_per_object():
    site = load_site_text((SITES / "span_110kv.toml").read_text())
    centre = site.camera.pose.centre
    rng = np.random.default_rng(21)
    wire = np.concatenate(site.conductor("A").envelope_polylines())
    for trial in range(12):
        requests = []
        for _ in range(int(rng.integers(1, 5))):
            n = int(rng.choice([0, 1, 5, 200, 900]))
            c = wire[rng.integers(len(wire))] + rng.normal(0.0, 6.0, 3)
            pts = c + rng.normal(0.0, rng.choice([0.3, 2.0]), (n, 3))
            depth = float(np.linalg.norm(c - centre)) if rng.random() < 0.9 else float("nan")
            sigma = float(rng.choice([0.0, 0.5, 3.0, np.inf]))
            requests.append(MeasureRequest(pts, centre, depth, sigma, k_sigma=2.0,
                                           footprint_m=float(rng.uniform(0, 0.1)),
                                           back_extent_m=float(rng.choice([0.0, 0.5, 2.0]))))
        extra = [rng.normal(c, 1.0, (3, 3)) for c in wire[rng.integers(len(wire), size=2)]]
        extra[0][1] = np.nan                        # a pivot that missed the ground; one set with none
        extra.append(np.full((2, 3), np.nan))
        for nominal in (site.nominal_distances, None):
            many, extra_d = measure_many(site.distances, requests, nominal, extra=extra)
            for r, m in zip(requests, many):
                _same_measurement(m, _measure_one_query_at_a_time(site.distances, r, nominal))
                _same_measurement(m, measure(site.distances, r.points, r.camera_centre, r.depth_m,
                                             r.depth_sigma_m, r.k_sigma, r.min_sigma_m, r.footprint_m,
                                             nominal, r.back_extent_m))
            assert len(extra_d) == len(extra)
            for pts, d in zip(extra, extra_d):
                assert d == [e.distance for e in site.distances.query(pts).elements]


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_query_many_arrays_are_query_many_figures(site_file):
    """The array form the σ and pushed-back copies use (issue 14): per set and element the row,
    distance and closest point of ``query_many``'s report."""
    site, lo, hi, near = _example_site(site_file)
    rng = np.random.default_rng(77)
    for sd in (site.distances, site.nominal_distances):
        assert sd.indexed
        for _ in range(10):
            sets = _groups(rng, lo, hi, near)
            idxs, rows, dist, close = sd.query_many_arrays(sets)
            for g, report in enumerate(sd.query_many(sets)):
                for j, e in enumerate(report.elements):
                    assert dist[g, j] == e.distance
                    assert (int(idxs[g][rows[g, j]]) if rows[g, j] >= 0 else -1) == e.point_index
                    assert np.array_equal(close[g, j], e.point_element, equal_nan=True)


def test_measure_many_without_indexes_gives_the_same_figures(monkeypatch):
    """A site element without a start-up index sends measure_many down the report path: the
    same measurement as the array path."""
    site = load_site_text((SITES / "span_220kv.toml").read_text())
    centre = site.camera.pose.centre
    rng = np.random.default_rng(8)
    wire = np.concatenate(site.conductors[0].envelope_polylines())
    requests = [MeasureRequest(c + rng.normal(0.0, 1.5, (300, 3)), centre, float(np.linalg.norm(c - centre)),
                               2.0, k_sigma=2.0, footprint_m=0.05, back_extent_m=1.0)
                for c in wire[rng.integers(len(wire), size=3)] + rng.normal(0.0, 5.0, (3, 3))]
    fast, _ = measure_many(site.distances, requests, site.nominal_distances)
    monkeypatch.setattr(SiteDistances, "indexed", property(lambda self: False))
    slow, _ = measure_many(site.distances, requests, site.nominal_distances)
    for a, b in zip(fast, slow):
        _same_measurement(a, b)
    sd = random_span_distances(rng)[0]          # a non-planar wire: searched on its own, no arrays
    assert not sd.indexed
    with pytest.raises(ValueError, match="indexed"):
        sd.query_many_arrays([wire[:3]])


def test_shift_sigmas_arrays_equal_the_element_loop():
    """The σ of each element from its shifted copies: the array form (every figure finite)
    gives exactly the loop's figures; with NaN or ∞ among them the loop's rules hold."""
    import math

    from pipeline.hazard import _shift_sigmas

    rng = np.random.default_rng(5)
    r = MeasureRequest(np.zeros((1, 3)), np.zeros(3), 100.0, 5.0, footprint_m=0.21)

    def loop(d, near, far, req):
        return [float(np.hypot(max(abs(x - e), abs(y - e), req.min_sigma_m), req.footprint_m))
                for e, x, y in zip(d, near, far)]

    for _ in range(200):
        d = rng.uniform(0.0, 40.0, 7)
        near, far = d + rng.normal(0.0, 0.5, 7), d + rng.normal(0.0, 0.5, 7)
        near[rng.integers(7)] = d[0]                       # no change at all: the floor holds
        args = (d.tolist(), near.tolist(), far.tolist())
        assert _shift_sigmas(*args, r) == loop(*args, r)
    d, near, far = [3.0, math.inf, 5.0], [2.5, math.inf, math.nan], [3.5, 9.0, 5.1]
    got, want = _shift_sigmas(d, near, far, r), loop(d, near, far, r)
    assert got[0] == want[0] and all(math.isnan(g) == math.isnan(w) for g, w in zip(got, want))
    odd = MeasureRequest(np.zeros((1, 3)), np.zeros(3), 100.0, 5.0, min_sigma_m=math.nan, footprint_m=0.21)
    assert _shift_sigmas([3.0, 4.0], [2.9, 4.0], [3.1, 4.4], odd) == loop([3.0, 4.0], [2.9, 4.0], [3.1, 4.4], odd)

import math
import tracemalloc

import numpy as np
import pytest

from conftest import random_span_distances
from pipeline.catenary import Catenary
from pipeline.distance import (DistanceReport, ElementDistance, SiteDistances,
                               conductor_envelope_polylines, point_segment_distance,
                               polyline_distance)
from pipeline.structures import KeepOut, Prism, Tower

P1 = np.array([20.0, -10.0, 32.0])
P2 = np.array([20.0 + 240.0, -10.0 + 180.0, 51.0])


def _brute_segments(points, a, b):
    ab = b - a
    r = points[:, None, :] - a[None]
    t = np.clip(np.einsum("nmk,mk->nm", r, ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-300),
                0, 1)
    return np.linalg.norm(r - t[..., None] * ab, axis=-1)


def _dense_catenary_distance(cat: Catenary, points):
    """Reference: 10 cm search along the span, then 1 mm sampling around the best sample."""
    s = np.arange(0.0, cat.span + 0.1, 0.1)
    s[-1] = cat.span
    curve = cat.points(s)
    best = np.empty(len(points))
    for i in range(0, len(points), 100):
        blk = points[i:i + 100]
        d = np.linalg.norm(blk[:, None, :] - curve[None], axis=-1)
        s_best = s[np.argmin(d, axis=1)]
        fine = np.clip(s_best[:, None] + np.arange(-0.2, 0.2001, 0.001), 0.0, cat.span)
        pts = cat.points(fine.ravel()).reshape(fine.shape + (3,))
        best[i:i + 100] = np.linalg.norm(pts - blk[:, None, :], axis=-1).min(axis=1)
    return best


def _points_around(cat: Catenary, n, seed):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-30.0, cat.span + 30.0, n)
    base = cat.points(np.clip(s, 0, cat.span))
    u = (cat.p2[:2] - cat.p1[:2]) / cat.span
    side = np.array([-u[1], u[0]])
    pts = base.copy()
    pts[:, :2] += (s - np.clip(s, 0, cat.span))[:, None] * u
    pts[:, :2] += rng.uniform(-25, 25, n)[:, None] * side
    pts[:, 2] += rng.uniform(-30, 25, n)
    return pts


# ---- point to segment ------------------------------------------------------------------------

def test_conductor_distance_matches_dense_reference():
    cat = Catenary(P1, P2, 1200.0)
    assert cat.span == pytest.approx(300.0)
    pts = _points_around(cat, 500, seed=0)
    ref = _dense_catenary_distance(cat, pts)
    d, seg, closest = polyline_distance(pts, cat.sample(0.5))
    assert np.abs(d - ref).max() < 0.01
    assert np.allclose(np.linalg.norm(pts - closest, axis=1), d, atol=1e-9)
    s_closest = np.hypot(*(closest[:, :2] - P1[:2]).T)
    assert np.abs(closest[:, 2] - cat.z_at(s_closest)).max() < 0.01
    assert seg.min() >= 0 and seg.max() < len(cat.sample(0.5)) - 1

    site = SiteDistances(conductors=[("A", [cat.sample(0.5)])])
    e = site.query(pts).by_id("A")
    assert e.distance == pytest.approx(ref.min(), abs=0.01)
    assert e.point_index == int(np.argmin(ref))
    assert np.linalg.norm(e.point_object - e.point_element) == pytest.approx(e.distance)
    assert e.horizontal**2 + e.vertical**2 == pytest.approx(e.distance**2)


@pytest.mark.parametrize("m", [1, 5, 16, 17, 300, 2500])
def test_point_segment_distance_equals_brute_force(m):
    rng = np.random.default_rng(m)
    a = rng.uniform(-100, 100, (m, 3))
    b = a + rng.normal(0, 10, (m, 3))
    b[::7] = a[::7]
    pts = rng.uniform(-150, 150, (400, 3))
    pts[:20] = a[rng.integers(0, m, 20)]
    d, seg, closest = point_segment_distance(pts, a, b)
    brute = _brute_segments(pts, a, b)
    assert np.allclose(d, brute.min(axis=1), atol=1e-9)
    assert np.allclose(brute[np.arange(len(pts)), seg], d, atol=1e-9)
    assert np.allclose(np.linalg.norm(pts - closest, axis=1), d, atol=1e-9)
    assert np.allclose(d[:20], 0.0, atol=1e-9)


def test_point_segment_distance_far_coordinates_and_clusters():
    rng = np.random.default_rng(3)
    offset = np.array([4.5e5, 4.4e6, 120.0])
    a = offset + np.repeat(rng.uniform(-50, 50, (4, 3)), 100, axis=0) + rng.normal(0, 1, (400, 3))
    b = a + rng.normal(0, 0.5, (400, 3))
    pts = offset + rng.uniform(-80, 80, (1000, 3))
    d, _, _ = point_segment_distance(pts, a, b)
    assert np.allclose(d, _brute_segments(pts, a, b).min(axis=1), atol=1e-8)


def test_point_segment_distance_nan_and_empty_points():
    a, b = np.zeros((3, 3)), np.ones((3, 3))
    pts = np.array([[np.nan, 0, 0], [1.0, 1.0, 2.0], [0, np.inf, 0]])
    d, seg, closest = point_segment_distance(pts, a, b)
    assert np.isnan(d[[0, 2]]).all() and (seg[[0, 2]] == -1).all() and np.isnan(closest[[0, 2]]).all()
    assert d[1] == pytest.approx(1.0)
    d, seg, closest = point_segment_distance(np.zeros((0, 3)), a, b)
    assert d.shape == (0,) and seg.shape == (0,) and closest.shape == (0, 3)
    with pytest.raises(ValueError):
        point_segment_distance(pts, np.zeros((0, 3)), np.zeros((0, 3)))


def test_point_segment_distance_memory_stays_bounded():
    rng = np.random.default_rng(5)
    poly = Catenary(P1, P2, 1200.0).sample(0.15)
    assert len(poly) > 2000
    pts = _points_around(Catenary(P1, P2, 1200.0), 100_000, seed=5)
    tracemalloc.start()
    try:
        d, seg, _ = polyline_distance(pts, poly)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200e6
    check = rng.integers(0, len(pts), 200)
    ref = _brute_segments(pts[check], poly[:-1], poly[1:]).min(axis=1)
    assert np.allclose(d[check], ref, atol=1e-9)


# ---- prisms and towers -----------------------------------------------------------------------

def _box_distance(points, lo, hi):
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.linalg.norm(gap, axis=1)


def test_nonconvex_prism_distance_is_exact_including_inside():
    l_shape = Prism([(0, 0), (10, 0), (10, 4), (4, 4), (4, 12), (0, 12)], 2.0, 9.0)
    boxes = [((0, 0, 2.0), (10, 4, 9.0)), ((0, 0, 2.0), (4, 12, 9.0))]
    rng = np.random.default_rng(11)
    pts = rng.uniform([-6, -6, -4], [16, 18, 15], (3000, 3))
    ref = np.min([_box_distance(pts, np.array(lo), np.array(hi)) for lo, hi in boxes], axis=0)
    d, closest = l_shape.distance(pts)
    assert (ref == 0).sum() > 100
    assert np.allclose(d, ref, atol=1e-9)
    assert np.allclose(np.linalg.norm(pts - closest, axis=1), d, atol=1e-9)
    assert np.allclose(l_shape.distance(closest)[0], 0.0, atol=1e-9)
    inside = ref == 0
    assert np.array_equal(closest[inside], pts[inside])
    assert np.array_equal(l_shape.contains(pts), inside)


def test_prism_accepts_closed_ring_and_rejects_bad_input():
    ring = Prism([(0, 0), (2, 0), (2, 2), (0, 2), (0, 0)], 0, 1)
    assert ring.footprint.shape == (4, 2)
    with pytest.raises(ValueError):
        Prism([(0, 0), (1, 1)], 0, 1)
    with pytest.raises(ValueError):
        Prism([(0, 0), (1, 0), (0, 1)], 5, 1)
    d, c = ring.distance(np.array([[np.nan, 0, 0]]))
    assert np.isnan(d).all() and np.isnan(c).all()


def test_default_tower_body_tapers_and_encloses_the_taper():
    t = Tower.default_body("T1", (100.0, 50.0, 10.0), 40.0, base_width=8.0, top_width=2.0)
    assert t.top == pytest.approx(50.0)
    assert [p.z_min for p in t.body] == pytest.approx([10, 20, 30, 40])
    widths = [np.ptp(p.footprint[:, 0]) for p in t.body]
    assert widths == pytest.approx([8.0, 6.5, 5.0, 3.5])
    z = np.linspace(10.0, 50.0, 41)
    half = (8.0 + (2.0 - 8.0) * (z - 10.0) / 40.0) / 2
    surface = np.column_stack([100.0 + half, np.full_like(z, 50.0), z])
    assert np.allclose(t.distance(surface)[0], 0.0)
    pts = np.array([[100.0 + 14.0, 50.0, 11.0], [100.0, 50.0, 53.0], [100.0, 50.0, 30.0]])
    d, _ = t.distance(pts)
    assert d == pytest.approx([10.0, 3.0, 0.0])


@pytest.mark.parametrize("heading", [0.0, 30.0, 45.0, 117.0])
def test_tower_heading_turns_counter_clockwise(heading):
    t = Tower.default_body("T", (0.0, 0.0, 0.0), 20.0, base_width=6.0, top_width=6.0,
                           heading_deg=heading, sections=1)
    rng = np.random.default_rng(int(heading))
    pts = rng.uniform([-12, -12, -5], [12, 12, 25], (2000, 3))
    th = math.radians(heading)
    right = np.array([math.cos(th), math.sin(th)])
    fwd = np.array([-math.sin(th), math.cos(th)])
    local = np.column_stack([pts[:, :2] @ right, pts[:, :2] @ fwd, pts[:, 2]])
    ref = _box_distance(local, np.array([-3, -3, 0.0]), np.array([3, 3, 20.0]))
    assert np.allclose(t.distance(pts)[0], ref, atol=1e-9)
    corner = 3.0 * np.array([math.cos(th) - math.sin(th), math.sin(th) + math.cos(th)])
    assert np.isclose(t.body[0].footprint, corner).all(axis=1).any()


def test_keepout_distance_uses_its_prism():
    k = KeepOut("road", Prism([(0, 0), (10, 0), (10, 10), (0, 10)], 0.0, 5.0))
    d, c = k.distance(np.array([[5.0, 5.0, 8.0], [13.0, 14.0, 2.0]]))
    assert d == pytest.approx([3.0, 5.0])
    assert np.allclose(c, [[5, 5, 5], [10, 10, 2]])


# ---- site distances --------------------------------------------------------------------------

def _site(n_curves=5):
    phases = []
    for k, dy in enumerate((-6.0, 0.0, 6.0)):
        q1, q2 = P1 + (0, dy, 0), P2 + (0, dy, 0)
        phases.append((f"phase-{k}", conductor_envelope_polylines(q1, q2, 1000.0, 1600.0, n_curves)))
    towers = [Tower.default_body("T1", (P1[0], P1[1], 0.0), 34.0),
              Tower.default_body("T2", (P2[0], P2[1], 5.0), 48.0)]
    keepouts = [KeepOut("substation", Prism([(100, 0), (130, 0), (130, 30), (100, 30)], 0.0, 8.0))]
    return SiteDistances(phases, towers, keepouts)


def test_envelope_curves_span_the_configured_sags():
    curves = conductor_envelope_polylines((0, 0, 40.0), (300.0, 0, 40.0), 1000.0, 1600.0, 5)
    assert len(curves) == 5
    mid_z = np.array([np.interp(150.0, c[:, 0], c[:, 2]) for c in curves])
    sags = 40.0 - mid_z
    expect = [Catenary((0, 0, 40.0), (300.0, 0, 40.0), c).sag for c in (1000.0, 1600.0)]
    assert sags[0] == pytest.approx(expect[0], abs=1e-3)
    assert sags[-1] == pytest.approx(expect[1], abs=1e-3)
    assert np.allclose(np.diff(sags), np.diff(sags)[0], atol=0.02)
    for c in curves:
        assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() <= 0.5
    one = conductor_envelope_polylines((0, 0, 40.0), (300.0, 0, 40.0), 1000.0, 1600.0, 1)
    assert np.allclose(one[0], curves[0])
    with pytest.raises(ValueError):
        conductor_envelope_polylines((0, 0, 40.0), (300.0, 0, 40.0), 1600.0, 1000.0)


def test_envelope_worst_case_below_and_above_the_line():
    p1, p2 = (0, 0, 40.0), (300.0, 0, 40.0)
    low = Catenary(p1, p2, 1000.0)
    high = Catenary(p1, p2, 1600.0)
    site = SiteDistances([("L", conductor_envelope_polylines(p1, p2, 1000.0, 1600.0, 5))])
    below = site.query(np.array([[150.0, 0.0, 40.0 - low.sag - 10.0]])).by_id("L")
    assert below.distance == pytest.approx(10.0, abs=1e-3)
    assert below.vertical == pytest.approx(10.0, abs=1e-3)
    assert below.point_element[2] == pytest.approx(40.0 - low.sag, abs=1e-3)
    above = site.query(np.array([[150.0, 0.0, 40.0 - high.sag + 6.0]])).by_id("L")
    assert above.distance == pytest.approx(6.0, abs=1e-3)
    assert above.vertical == pytest.approx(-6.0, abs=1e-3)


def test_report_fields_are_consistent_and_match_per_element_references():
    site = _site()
    rng = np.random.default_rng(8)
    pts = rng.uniform([30, -40, 0], [250, 180, 60], (3000, 3))
    pts[7] = np.nan
    report = site.query(pts)
    assert [e.element_id for e in report.elements] == site.element_ids
    assert [e.kind for e in report.elements] == ["conductor"] * 3 + ["tower"] * 2 + ["keepout"]
    for e in report.elements:
        assert e.point_index != 7
        assert np.array_equal(e.point_object, pts[e.point_index])
        assert np.linalg.norm(e.point_object - e.point_element) == pytest.approx(e.distance, abs=1e-9)
        assert e.horizontal**2 + e.vertical**2 == pytest.approx(e.distance**2, abs=1e-9)
        assert e.vertical == pytest.approx(e.point_element[2] - e.point_object[2])
    finite = np.isfinite(pts).all(axis=1)
    for k in range(3):
        polys = conductor_envelope_polylines(P1 + (0, (-6.0, 0.0, 6.0)[k], 0),
                                             P2 + (0, (-6.0, 0.0, 6.0)[k], 0), 1000.0, 1600.0)
        ref = min(polyline_distance(pts[finite], p)[0].min() for p in polys)
        assert report.by_id(f"phase-{k}").distance == pytest.approx(ref, abs=1e-9)
    t2 = Tower.default_body("T2", (P2[0], P2[1], 5.0), 48.0)
    assert report.by_id("T2").distance == pytest.approx(np.nanmin(t2.distance(pts)[0]))
    assert report.nearest.distance == report.min_distance
    assert report.min_distance == min(e.distance for e in report.elements)
    with pytest.raises(KeyError):
        report.by_id("nope")


def test_object_under_the_line_reports_element_above():
    site = _site()
    cat = Catenary(P1, P2, 1000.0)
    assert 0 < cat.s0 < cat.span
    mid = cat.lowest_point
    report = site.query(np.array([mid - (0, 0, 12.0), mid - (0, 0, 20.0)]))
    e = report.by_id("phase-1")
    assert e.point_index == 0
    assert e.distance == pytest.approx(12.0, abs=1e-3)
    assert e.vertical == pytest.approx(12.0, abs=1e-3) and e.horizontal < 0.01
    assert report.nearest.element_id == "phase-1"


@pytest.mark.parametrize("pts", [np.zeros((0, 3)), np.full((4, 3), np.nan)])
def test_empty_or_all_nan_points_give_defined_report(pts):
    report = _site().query(pts)
    assert len(report.elements) == 6
    for e in report.elements:
        assert e.distance == math.inf and e.point_index == -1 and e.horizontal == math.inf
        assert np.isnan(e.point_object).all() and np.isnan(e.point_element).all()
    assert report.min_distance == math.inf
    assert report.nearest is not None


def test_empty_site_and_empty_report():
    report = SiteDistances().query(np.zeros((3, 3)))
    assert report.elements == [] and report.nearest is None and report.min_distance == math.inf
    assert DistanceReport().nearest is None
    e = ElementDistance("x", "tower", 1.0, 0, np.zeros(3), np.ones(3), 1.0, 1.0)
    assert DistanceReport([e]).by_id("x") is e


def test_duplicate_element_ids_rejected():
    line = [np.array([[0, 0, 10.0], [10, 0, 10.0]])]
    with pytest.raises(ValueError, match="duplicate"):
        SiteDistances([("T1", line)], [Tower.default_body("T1", (0, 0, 0), 30.0)])


def test_single_point_and_single_polyline_array_inputs():
    line = np.array([[0, 0, 10.0], [10, 0, 10.0]])
    site = SiteDistances([("L", line)])
    e = site.query(np.array([5.0, 3.0, 6.0])).by_id("L")
    assert e.distance == pytest.approx(5.0)
    assert e.horizontal == pytest.approx(3.0) and e.vertical == pytest.approx(4.0)


def test_query_of_100k_points():
    site = _site()
    rng = np.random.default_rng(9)
    pts = rng.uniform([0, -50, 0], [300, 200, 70], (100_000, 3))
    report = site.query(pts)
    assert len(report.elements) == 6
    for e in report.elements:
        assert 0 <= e.point_index < len(pts)
        assert np.isfinite(e.distance) and e.point_element.shape == (3,)
    sub = pts[:5000]
    sub_report = site.query(sub)
    for e, f in zip(report.elements, sub_report.elements):
        assert e.distance <= f.distance


# -- the culled query against the exact one (issue 14) -----------------------------------------
from pathlib import Path  # noqa: E402

from pipeline.site import load_site_text  # noqa: E402

SITES = Path(__file__).resolve().parents[1] / "config" / "sites"


def _assert_same(fast: DistanceReport, exact: DistanceReport, near_m: float = 5.0) -> None:
    """Every element's distance within 1 cm (near the wire) of the exact query's, and the named
    point pair consistent with that distance."""
    assert [e.element_id for e in fast.elements] == [e.element_id for e in exact.elements]
    for f, x in zip(fast.elements, exact.elements):
        if not math.isfinite(x.distance):
            assert not math.isfinite(f.distance)
            continue
        tol = 0.01 if x.distance < near_m else 0.01 + 1e-6 * x.distance
        assert abs(f.distance - x.distance) <= tol, (f.element_id, f.distance, x.distance)
        assert np.linalg.norm(f.point_object - f.point_element) == pytest.approx(f.distance, abs=1e-6)


def _site_clouds(site, rng):
    """Random clouds over the span, clouds hugging each conductor's envelope (within cm to
    metres, inside the sag sheet too) and around and inside the towers."""
    curves = np.concatenate([np.concatenate(c.envelope_polylines()) for c in site.conductors])
    lo, hi = curves.min(axis=0) - [60, 60, 30], curves.max(axis=0) + [60, 60, 20]
    for n in (1, 7, 300, 2000):
        yield rng.uniform(lo, hi, (n, 3))
    for c in site.conductors:
        polys = c.envelope_polylines()
        loose, tight = polys[0], polys[-1]
        for spread in (0.005, 0.05, 0.5, 3.0, 15.0):
            v = loose[rng.integers(len(loose), size=400)]
            yield v + rng.normal(0.0, spread, (400, 3))
        # inside the sheet: between the extreme curves, off the plane by a few cm
        k = rng.integers(len(loose), size=200)
        f = rng.uniform(0, 1, (200, 1))
        sheet = loose[k] + f * (tight[np.minimum(k, len(tight) - 1)] - loose[k])
        yield sheet + rng.normal(0.0, 0.03, (200, 3))
    for t in site.towers:
        x, y, z = t.position
        yield np.column_stack([rng.normal(x, 6, 500), rng.normal(y, 6, 500), rng.uniform(z - 2, t.top + 5, 500)])


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_culled_query_agrees_with_exact_on_example_sites(site_file):
    site = load_site_text((SITES / site_file).read_text(), site_file)
    rng = np.random.default_rng(14)
    for distances in (site.distances, site.nominal_distances):
        # the start-up bounds are in use for every element of these sites
        assert set(distances._fast) == set(distances.element_ids)
        wires, index = distances._wire_index
        assert wires == [c.id for c in site.conductors]
        n = indexed = 0
        for cloud in _site_clouds(site, rng):
            fast, exact = distances.query(cloud), distances.query_exact(cloud)
            _assert_same(fast, exact)
            n += 1
            indexed += index.query(cloud) is not None    # not the per-element fallback
        assert n > 20 and indexed >= 0.8 * n


def test_culled_query_keeps_the_sag_envelope_worst_case():
    """A point inside the sag sheet, off the sampled curves: the envelope's worst case (its
    horizontal offset from the sheet) in both queries, not the distance to the nearest curve."""
    loose, tight = Catenary(P1, P2, 500.0), Catenary(P1, P2, 900.0)
    polys = conductor_envelope_polylines(P1, P2, 500.0, 900.0, n_curves=3)
    sd = SiteDistances(conductors=[("A", polys, (loose, tight))])
    s = 0.5 * loose.span
    u = (P2 - P1)[:2] / np.linalg.norm((P2 - P1)[:2])
    mid_z = 0.5 * (loose.z_at(np.array([s]))[0] + tight.z_at(np.array([s]))[0])
    on_sheet = np.array([P1[0] + s * u[0], P1[1] + s * u[1], mid_z])
    normal = np.array([-u[1], u[0], 0.0])
    pts = np.vstack([on_sheet + 0.3 * normal, on_sheet + [0, 0, 40.0]])
    fast, exact = sd.query(pts), sd.query_exact(pts)
    assert fast.elements[0].distance == pytest.approx(0.3, abs=1e-9)
    _assert_same(fast, exact)


def test_culled_query_on_random_sites_and_non_planar_fallback():
    rng = np.random.default_rng(3)
    for trial in range(12):
        sd, p1, p2, polys, wiggly = random_span_distances(rng)
        assert "W" not in sd._fast        # not in one vertical plane: the exact search as before
        assert {"A", "T", "K"} <= set(sd._fast)
        lo = np.minimum(p1, p2) - [40, 40, 30]
        hi = np.maximum(p1, p2) + [40, 40, 20]
        for n in (1, 50, 1500):
            pts = rng.uniform(lo, hi, (n, 3))
            _assert_same(sd.query(pts), sd.query_exact(pts))
        near = polys[0][rng.integers(len(polys[0]), size=300)] + rng.normal(0, 0.2, (300, 3))
        _assert_same(sd.query(near), sd.query_exact(near))


def test_sheet_off_its_conductors_plane_is_measured_exactly():
    """A sag sheet given with curves that are not the conductor's own: that conductor keeps the
    exact search, and the answer is still the exact one."""
    polys = conductor_envelope_polylines(P1, P2, 500.0, 900.0, n_curves=3)
    other = P2 + [0.0, 30.0, 0.0]
    sd = SiteDistances(conductors=[("A", polys, (Catenary(P1, other, 500.0), Catenary(P1, other, 900.0))),
                                   ("B", [p + [5.0, 0.0, 0.0] for p in polys])])
    assert sd._wire_index[0] == ["B"]
    rng = np.random.default_rng(9)
    pts = polys[1][rng.integers(len(polys[1]), size=500)] + rng.normal(0, 2.0, (500, 3))
    _assert_same(sd.query(pts), sd.query_exact(pts))


def test_culled_query_ignores_non_finite_points_like_exact():
    site = load_site_text((SITES / "span_110kv.toml").read_text())
    pts = np.array([[np.nan, 0, 0], [0.0, 50.0, 20.0], [np.inf, 1, 1]])
    fast, exact = site.distances.query(pts), site.distances.query_exact(pts)
    _assert_same(fast, exact)
    assert all(e.point_index == 1 for e in fast.elements)


def test_planar_bounds_hold_beyond_the_span_and_are_tight_behind_an_end():
    """Beyond either end of the span no curve point lies above or below a point; the bounds
    there come from the wedge the curves lie in and from the end vertex. They must hold (lower
    ≤ exact ≤ upper) everywhere out there, be finite, and meet behind an end vertex, where the
    vertex is the nearest point (a car parked behind the tower: without them every point went
    through the exact search)."""
    from pipeline.distance import _PlanarConductor

    polys = conductor_envelope_polylines(P1, P2, 500.0, 900.0, n_curves=3)
    planar = _PlanarConductor.build(polys)
    assert planar is not None
    sd = SiteDistances(conductors=[("A", polys)], fast=False)
    u = (P2 - P1)[:2] / np.linalg.norm((P2 - P1)[:2])
    normal = np.array([-u[1], u[0], 0.0])
    span = float(np.linalg.norm((P2 - P1)[:2]))
    rng = np.random.default_rng(7)
    along = np.concatenate([rng.uniform(-80.0, -0.01, 400), rng.uniform(span + 0.01, span + 80.0, 400)])
    pts = (P1 + along[:, None] * np.append(u, 0.0) + rng.uniform(-40, 40, (800, 1)) * normal
           + rng.uniform(-40.0, 40.0, (800, 1)) * np.array([0.0, 0.0, 1.0]))
    lo, up = planar.bounds(pts)
    exact = np.array([sd.query_exact(p[None]).elements[0].distance for p in pts])
    assert np.all(np.isfinite(up))
    assert np.all(lo <= exact + 1e-9) and np.all(exact <= up + 1e-9)
    # behind the first tower and below its attachment: the end vertex is nearest, both bounds meet
    behind = P1 + np.array([*(-18.0 * u + 26.0 * normal[:2]), -31.0])
    lo1, up1 = planar.bounds(behind[None])
    d1 = sd.query_exact(behind[None]).elements[0].distance
    assert d1 == pytest.approx(np.linalg.norm(behind - P1), abs=1e-9)
    assert up1[0] - lo1[0] <= 2 * planar.slack + 1e-9


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_an_object_beyond_the_span_is_measured_by_the_index_not_the_fallback(site_file):
    """A car parked behind the first tower, off the line's axis (people_under_line's car): the
    start-up index measures it, with the exact query's figures, instead of giving up and
    sending every point through the per-element search."""
    site = load_site_text((SITES / site_file).read_text(), site_file)
    rng = np.random.default_rng(5)
    for distances in (site.distances, site.nominal_distances):
        wires, index = distances._wire_index
        c = site.conductors[0]
        first = np.concatenate(c.envelope_polylines())
        p1 = first[np.argmin(np.linalg.norm(first[:, :2] - first[0, :2], axis=1))]
        far = first[np.argmax(np.linalg.norm(first[:, :2] - first[0, :2], axis=1))]
        u = (far - p1)[:2] / np.linalg.norm((far - p1)[:2])
        normal = np.array([-u[1], u[0]])
        centre = p1[:2] - 18.0 * u + 22.0 * normal
        car = np.column_stack([centre[0] + rng.uniform(-2, 2, 300), centre[1] + rng.uniform(-1, 1, 300),
                               rng.uniform(0.2, 1.5, 300)])
        assert index.query(car) is not None
        _assert_same(distances.query(car), distances.query_exact(car))


@pytest.mark.parametrize("name", ["span_110kv", "span_220kv"])
def test_curves_inside_the_sag_envelope_add_nothing_beside_its_sheet(name):
    """The site measures each wire's envelope by its two extreme curves and the sheet between
    them; the curves inside it (five in all, as it was) give the same exact distances."""
    from pipeline.distance import SiteDistances

    site = load_site_text((SITES / f"{name}.toml").read_text())
    five = SiteDistances(conductors=[(c.id, c.envelope_polylines(n_curves=5), c.envelope_extremes())
                                     for c in site.conductors],
                         towers=list(site.towers), keepouts=list(site.keepouts))
    assert any(len(c.envelope_polylines()) == 2 for c in site.conductors)
    rng = np.random.default_rng(7)
    for c in site.conductors:
        s = rng.uniform(0.0, 1.0, 600)
        pts = c.p1 + s[:, None] * (c.p2 - c.p1) + rng.normal(0.0, 3.0, (600, 3))
        pts[:, 2] -= rng.uniform(0.0, 8.0, 600)        # from the wire down to a boom below it
        for chunk in np.array_split(pts, 12):
            a = five.query_exact(chunk).elements
            b = site.distances.query_exact(chunk).elements
            assert [e.distance for e in b] == pytest.approx([e.distance for e in a], abs=1e-9)


@pytest.mark.parametrize("site_file", ["span_110kv.toml", "span_220kv.toml"])
def test_plane_grid_never_exceeds_the_in_plane_distance_of_any_point_of_its_cell(site_file):
    """The conductors' start-up grid (issue 14): each cell's value bounds from below the
    in-plane distance to the conductor's curves of every point in the cell, measured here by
    brute force over every segment; and it is tight to within the cell's diagonal, or it would
    prune nothing."""
    site = load_site_text((SITES / site_file).read_text(), site_file)
    idx = site.distances._wire_index[1]
    vz = idx.seg_a[:, 2]
    rng = np.random.default_rng(7)
    for c in range(idx.C):
        segs = [(idx.vs[v], vz[v], idx.vs[v + 1], vz[v + 1])
                for k in range(idx.curve_start[c], idx.curve_end[c]) for v in range(idx.vstart[k], idx.vend[k] - 1)]
        a = np.array([[s0, z0] for s0, z0, _, _ in segs])
        b = np.array([[s1, z1] for _, _, s1, z1 in segs])
        ns, nz = int(idx.g_ns[c]), int(idx.g_nz[c])
        grid = idx.grid[idx.g_off[c]:idx.g_off[c] + ns * nz].reshape(ns, nz).astype(float)
        cells = rng.integers(0, [ns, nz], size=(3000, 2))
        pts = np.column_stack([idx.g_s0[c], idx.g_z0[c]]) + (cells + rng.uniform(0, 1, (3000, 2))) * idx.g_cell
        ab = b - a
        r = pts[:, None, :] - a[None]
        t = np.clip(np.einsum("nmk,mk->nm", r, ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
        d = np.linalg.norm(r - t[..., None] * ab, axis=-1).min(axis=1)
        bound = grid[cells[:, 0], cells[:, 1]]
        assert (bound <= d).all(), (c, float((bound - d).max()))
        assert (d - bound).max() <= 2 * math.sqrt(2) * idx.g_cell + 1e-6

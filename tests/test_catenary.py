import math

import numpy as np
import pytest

from pipeline.catenary import Catenary, parabolic_sag, sag_from_tension

GAMMA_LGJ150 = 32.75e-3


@pytest.mark.parametrize("sigma0, expected", [(40.0, 9.22), (50.0, 7.38), (67.3, 5.48)])
def test_worked_case_lgj150_300m(sigma0, expected):
    assert sag_from_tension(300.0, sigma0, GAMMA_LGJ150) == pytest.approx(expected, abs=0.01)


@pytest.mark.parametrize("C", [300.0, 1221.4, 1526.7, 5000.0])
@pytest.mark.parametrize("span", [50.0, 300.0, 400.0])
def test_level_catenary_sag_is_closed_form(C, span):
    cat = Catenary((10.0, -5.0, 40.0), (10.0 + span * 0.6, -5.0 + span * 0.8, 40.0), C)
    assert cat.span == pytest.approx(span)
    assert cat.sag == pytest.approx(C * (math.cosh(span / (2 * C)) - 1), rel=1e-9)
    assert cat.lowest_point[2] == pytest.approx(40.0 - cat.sag, abs=1e-9)
    assert cat.arc_length == pytest.approx(2 * C * math.sinh(span / (2 * C)), rel=1e-12)


@pytest.mark.parametrize("sigma0", [40.0, 50.0, 67.3])
def test_parabola_within_4cm_up_to_400m(sigma0):
    C = sigma0 / GAMMA_LGJ150
    for span in (100.0, 250.0, 400.0):
        exact = sag_from_tension(span, sigma0, GAMMA_LGJ150)
        assert exact > parabolic_sag(span, C)
        assert exact - parabolic_sag(span, C) < 0.04


def test_parabola_deviation_grows_with_span():
    C = 40.0 / GAMMA_LGJ150
    assert sag_from_tension(600.0, 40.0, GAMMA_LGJ150) - parabolic_sag(600.0, C) > 0.1


def test_inclined_span_passes_through_both_supports():
    p1 = np.array([100.0, 200.0, 35.0])
    p2 = np.array([100.0 + 280.0, 200.0 - 120.0, 62.0])
    for C in (400.0, 1500.0, 1e7):
        cat = Catenary(p1, p2, C)
        ends = cat.points([0.0, cat.span])
        assert np.abs(ends - np.stack([p1, p2])).max() < 1e-3
        assert cat.z_at(0.0) == pytest.approx(35.0, abs=1e-3)
        assert cat.z_at(cat.span) == pytest.approx(62.0, abs=1e-3)


def test_inclined_curve_satisfies_the_catenary_equation():
    cat = Catenary((0, 0, 20.0), (300.0, 0, 50.0), 900.0)
    s = np.linspace(0, 300, 31)
    z = cat.z_low + cat.C * (np.cosh((s - cat.s0) / cat.C) - 1)
    assert np.allclose(cat.z_at(s), z, atol=1e-9)
    assert np.allclose(cat.points(s)[:, 1], 0.0)
    assert np.allclose(cat.points(s)[:, 0], s)


def test_inclined_sag_is_mid_span_chord_distance_and_close_to_parabola():
    p1, p2 = np.array([0.0, 0.0, 30.0]), np.array([0.0, 300.0, 60.0])
    cat = Catenary(p1, p2, 1526.7)
    chord_mid = (p1[2] + p2[2]) / 2
    assert cat.sag == pytest.approx(chord_mid - cat.z_at(150.0), abs=1e-9)
    cos_beta = 300.0 / math.hypot(300.0, 30.0)
    assert cat.sag == pytest.approx(300.0**2 / (8 * 1526.7 * cos_beta), abs=0.04)


def test_lowest_point_is_support_when_vertex_outside_span():
    cat = Catenary((0, 0, 0.0), (200.0, 0, 80.0), 500.0)
    assert cat.s0 < 0
    assert np.allclose(cat.lowest_point, [0, 0, 0])
    level = Catenary((0, 0, 10.0), (200.0, 0, 10.0), 500.0)
    assert level.lowest_point[0] == pytest.approx(100.0)


@pytest.mark.parametrize("dh", [0.0, 25.0, -40.0])
@pytest.mark.parametrize("C", [250.0, 1526.7, 2e5])
def test_from_sag_round_trip(dh, C):
    p1, p2 = (5.0, 5.0, 40.0), (5.0 + 300.0, 5.0 + 40.0, 40.0 + dh)
    cat = Catenary(p1, p2, C)
    back = Catenary.from_sag(p1, p2, cat.sag)
    assert back.C == pytest.approx(C, rel=1e-8)
    assert back.sag == pytest.approx(cat.sag, abs=1e-9)


def test_from_sag_worked_case():
    cat = Catenary.from_sag((0, 0, 30.0), (300.0, 0, 30.0), 7.38)
    assert cat.C == pytest.approx(50.0 / GAMMA_LGJ150, rel=2e-3)


@pytest.mark.parametrize("sag", [0.0, -1.0, float("nan"), float("inf")])
def test_from_sag_rejects_bad_sag(sag):
    with pytest.raises(ValueError, match="sag"):
        Catenary.from_sag((0, 0, 30.0), (300.0, 0, 30.0), sag)


def test_rejects_vertical_or_degenerate_span():
    with pytest.raises(ValueError, match="horizontally"):
        Catenary.from_sag((1.0, 2.0, 10.0), (1.0, 2.0, 50.0), 3.0)
    with pytest.raises(ValueError, match="horizontally"):
        Catenary((1.0, 2.0, 10.0), (1.0, 2.0, 50.0), 1000.0)
    with pytest.raises(ValueError, match="C"):
        Catenary((0, 0, 0), (100, 0, 0), 0.0)


@pytest.mark.parametrize("spacing", [0.5, 2.0, 7.3])
def test_sample_spacing_and_ends(spacing):
    p1, p2 = np.array([0.0, 0.0, 30.0]), np.array([210.0, 210.0, 55.0])
    cat = Catenary(p1, p2, 700.0)
    poly = cat.sample(spacing)
    steps = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    assert steps.max() <= spacing
    assert steps.sum() == pytest.approx(cat.arc_length, rel=1e-5)
    assert len(poly) == math.ceil(cat.arc_length / spacing) + 1
    assert np.allclose(poly[0], p1) and np.allclose(poly[-1], p2)
    s = np.hypot(poly[:, 0], poly[:, 1])
    assert np.allclose(poly[:, 2], cat.z_at(s), atol=1e-9)


def test_default_sample_spacing_is_half_metre():
    poly = Catenary((0, 0, 30.0), (300.0, 0, 30.0), 1526.7).sample()
    assert np.linalg.norm(np.diff(poly, axis=0), axis=1).max() <= 0.5


def test_is_immutable():
    cat = Catenary((0, 0, 30.0), (300.0, 0, 30.0), 1526.7)
    with pytest.raises(AttributeError):
        cat.C = 10.0
    with pytest.raises(ValueError):
        cat.p1[0] = 5.0

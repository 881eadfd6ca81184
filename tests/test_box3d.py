"""The 3D box helpers: the cloud's footprint centre is numpy's nanmedian, value for value."""
from __future__ import annotations

import warnings

import numpy as np

from pipeline.box3d import footprint_centre


def test_footprint_centre_is_the_nanmedian_of_x_and_y() -> None:
    rng = np.random.default_rng(3)
    for t in range(600):
        n = int(rng.integers(1, 60))
        p = np.round(rng.standard_normal((n, 3)) * 40, 1 if t % 2 else 6)   # ties when rounded
        if t % 3 == 0:
            p[rng.random((n, 3)) < 0.25] = np.nan
        if t % 5 == 0:
            p[rng.random((n, 3)) < 0.1] = np.inf
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # an all-NaN column
            ref = np.nanmedian(p, axis=0)[:2]
        np.testing.assert_array_equal(footprint_centre(p), ref)


def test_footprint_centre_of_an_even_count_is_the_mean_of_the_middle_two() -> None:
    p = np.array([[0.0, 5.0, 0.0], [10.0, 1.0, 0.0], [4.0, np.nan, 0.0], [2.0, 3.0, 0.0]])
    assert footprint_centre(p) == (3.0, 3.0)
    assert all(np.isnan(footprint_centre(np.full((3, 3), np.nan))))


def test_footprint_centre_on_large_sorted_and_tied_clouds() -> None:
    """The selection that replaced a sort, on an object's sizes and on the orders that break a
    naive quickselect: sorted, reversed, all equal, few distinct values."""
    rng = np.random.default_rng(4)
    clouds = []
    for n in (999, 1000, 4096):
        base = rng.standard_normal((n, 3)) * 30
        clouds += [base, np.sort(base, axis=0), np.sort(base, axis=0)[::-1].copy(), np.full((n, 3), 7.5),
                   rng.integers(0, 3, (n, 3)).astype(float)]
    for p in clouds:
        p = p.copy()
        p[rng.random(p.shape) < 0.05] = np.nan
        np.testing.assert_array_equal(footprint_centre(p), np.nanmedian(p, axis=0)[:2])


def test_fit_on_ground_is_the_three_calls_it_replaces():
    """``fit_on_ground`` gives exactly ``fit_box`` on the ground under ``footprint_centre`` and
    ``highest_point``: clouds with NaN rows, ties for the top, too few points, none finite, on a
    plane and on a DEM."""
    from pipeline.box3d import fit_box, fit_on_ground, highest_point
    from pipeline.ground import HeightmapGround, PlaneGround

    X, Y = np.meshgrid(np.arange(40.0), np.arange(30.0))
    grounds = (PlaneGround(), HeightmapGround((-200.0, -150.0), (10.0, 10.0), 2.0 + 0.01 * X - 0.02 * Y))
    rng = np.random.default_rng(8)
    clouds = [rng.normal([40.0, -12.0, 6.0], [6.0, 2.0, 3.0], (n, 3)) for n in (3, 17, 400, 999)]
    tied = rng.normal(0.0, 1.0, (50, 3))
    tied[[7, 20, 33], 2] = 9.0                                  # three rows share the top
    holed = clouds[2].copy()
    holed[[0, 5, 9], [2, 0, 1]] = np.nan
    holed[11] = np.inf
    clouds += [tied, holed, np.zeros((2, 3)), np.full((6, 3), np.nan), np.zeros((0, 3))]
    for g in grounds:
        for c in clouds:
            cx, cy = footprint_centre(c)
            want = fit_box(c, ground_z=float(g.height(np.array([cx]), np.array([cy]))[0]))
            box, top = fit_on_ground(c, g)
            assert np.array_equal(top, highest_point(c)) if top is not None else highest_point(c) is None
            assert (box is None) == (want is None)
            if box is not None:
                assert np.array_equal(box.center, want.center) and np.array_equal(box.size, want.size)
                assert box.yaw_deg == want.yaw_deg

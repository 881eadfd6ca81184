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

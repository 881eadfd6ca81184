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

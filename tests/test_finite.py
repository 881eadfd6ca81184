"""pipeline/finite.py: missing numbers and the finite rows of a cloud."""
from __future__ import annotations

import math

import numpy as np

from pipeline.finite import finite_or_none, finite_points, finite_rows


def test_finite_or_none_keeps_real_numbers_only():
    assert finite_or_none(np.float32(2.5)) == 2.5 and finite_or_none(3) == 3.0
    for bad in (None, math.nan, math.inf, -math.inf, "1.0", True, [1.0]):
        assert finite_or_none(bad) is None


def test_finite_rows_and_points_match_the_row_wise_filter():
    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 500):
        p = rng.normal(0.0, 10.0, (n, 3))
        assert np.array_equal(finite_rows(p), np.arange(n))
        assert finite_points(p) is p                      # all finite: no copy
        if n:
            p[rng.integers(n, size=max(1, n // 10)), rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
            ref = np.flatnonzero(np.all(np.isfinite(p), axis=1))
            assert np.array_equal(finite_rows(p), ref)
            assert np.array_equal(finite_points(p), p[ref])

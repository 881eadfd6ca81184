"""pipeline/finite.py: missing numbers and the finite rows of a cloud."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.finite import box_floats, finite_or_none, finite_points, finite_rows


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


def test_box_floats_reads_a_box_as_numpy_does():
    """The fast path for a tuple of floats and the numpy path for anything else give the same
    four Python floats, and the same errors."""
    for box in [(1.5, 2.0, 30.25, 40.0), (np.float64(1.5), 2.0, np.float64(30.25), 40.0), (1, 2, 30, 40),
                [1.5, 2.0, 30.25, 40.0], np.array([1.5, 2.0, 30.25, 40.0]), np.array([[1.5, 2.0], [30.25, 40.0]]),
                (np.float32(1.1), 2.0, 3.0, 4.0), (math.nan, 2.0, math.inf, 4.0), ("1.5", 2.0, 3.0, 4.0)]:
        got = box_floats(box)
        assert all(type(v) is float for v in got)
        np.testing.assert_array_equal(got, np.asarray(box, dtype=float).reshape(4))
    for bad in [(1.0, 2.0, 3.0), (1.0, 2.0, 3.0, 4.0, 5.0), ("a", 2.0, 3.0, 4.0), None]:
        with pytest.raises((TypeError, ValueError)):
            box_floats(bad)

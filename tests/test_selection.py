"""pipeline/selection.py: the compiled order statistics give numpy's values exactly."""
from __future__ import annotations

import numpy as np
import pytest

from numba import njit

from pipeline.selection import abs_median_near, select


@njit(cache=False)
def _median_of_abs(r):      # what the fit computed before: numba's own median of |r|
    return np.median(np.abs(r))


def test_select_is_the_kth_of_a_sort():
    rng = np.random.default_rng(5)
    for t in range(400):
        n = int(rng.integers(1, 300))
        a = rng.integers(0, 4, n).astype(float) if t % 3 == 0 else rng.standard_normal(n)
        if t % 5 == 0:
            a = np.sort(a)[::-1].copy()
        k = int(rng.integers(0, n))
        ref = np.sort(a)
        b = a.copy()
        assert select(b, n, k) == ref[k]
        assert (b[:k] <= b[k]).all() and (b[k + 1:] >= b[k]).all()
        np.testing.assert_array_equal(np.sort(b), ref)           # a reordering, nothing lost


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 999, 1000])
def test_abs_median_near_is_the_median_whatever_the_guess(n):
    rng = np.random.default_rng(n)
    for t in range(60):
        r = rng.laplace(size=n) * 0.01
        if t % 4 == 0:
            r = np.round(r, 3)                                    # ties
        ref = float(np.median(np.abs(r)))
        buf = np.empty(n)
        for guess in (ref, ref * 1.02, ref * 0.97, ref * 1.5, ref * 0.2, 0.0, -1.0, np.nan, np.inf):
            for rel in (0.03, 0.1):
                assert abs_median_near(r, buf, guess, rel) == ref, (guess, rel)


def test_abs_median_near_with_nan_or_inf_is_numbas_median():
    rng = np.random.default_rng(9)
    r = rng.standard_normal(101)
    r[7] = np.inf
    buf = np.empty(101)
    ref = _median_of_abs(r)
    assert abs_median_near(r, buf, ref, 0.03) == ref
    r[3] = np.nan
    ref = _median_of_abs(r)
    got = abs_median_near(r, buf, 0.8, 0.5)
    assert (np.isnan(ref) and np.isnan(got)) or got == ref
    assert np.isnan(abs_median_near(np.empty(0), buf, 1.0, 0.1))

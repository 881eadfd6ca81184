"""Order statistics for the compiled loops: a selection, and the median of absolute values
that a robust fit asks for every iteration. Each gives exactly the value a sort would."""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def select(a, n, k):
    """The k-th smallest of a[:n] (no NaN), reordering a[:n] so that a[:k] ≤ a[k] ≤ a[k + 1:n]:
    Hoare's selection with a median-of-three pivot, linear on average where a sort (numba's
    np.sort) cost four to six times as much on an object's thousand points."""
    lo, hi = 0, n - 1
    while hi > lo:
        x, y, z = a[lo], a[(lo + hi) // 2], a[hi]
        if x > y:
            x, y = y, x
        if y > z:
            y = z
            if x > y:
                y = x
        pivot = y
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@njit(cache=True, nogil=True)
def middle(a, n, k, pair):
    """A median's last step: the k-th smallest of a[:n], or with ``pair`` the mean of the
    (k − 1)-th and k-th (k ≥ 1), reordering a[:n]."""
    top = select(a, n, k)
    if not pair:
        return top
    low = a[0]              # the largest of the k values the selection left below a[k]
    for i in range(1, k):
        if a[i] > low:
            low = a[i]
    return (low + top) / 2


@njit(cache=True, nogil=True)
def abs_median_near(r, buf, guess, rel):
    """``np.median(np.abs(r))`` (the mean of the middle two of an even count), reading ``r`` once
    when the median lies within ``rel`` of ``guess`` and no value is NaN: only the values in that
    bracket are kept (in ``buf``, at least len(r) long) and the median is selected among them,
    ranked by the count below the bracket. An iterative fit passes its last median, which moves
    little, instead of selecting from all values again. Otherwise, or without a usable guess,
    it selects from all of them."""
    n = r.shape[0]
    if n == 0:
        return np.nan
    h = n // 2
    first = h - 1 if n % 2 == 0 else h      # the lowest rank the median needs
    if math.isfinite(guess) and guess > 0.0:
        lo, hi = guess * (1.0 - rel), guess * (1.0 + rel)
        below, m, nan = 0, 0, False
        for i in range(n):
            a = abs(r[i])
            if a < lo:
                below += 1
            elif a <= hi:
                buf[m] = a
                m += 1
            elif not a > hi:
                nan = True
        if not nan and below <= first and h < below + m:
            return middle(buf, m, h - below, n % 2 == 0)
    for i in range(n):
        buf[i] = abs(r[i])
    return np.median(buf[:n])

"""Numbers that may be missing: the one ``finite_or_none`` every reader and JSON writer uses, and
the one filter of a point cloud's finite rows."""
from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float when it is a finite real number (numpy scalars included, bools not);
    None for anything else: None, NaN, infinity, text, a missing field's odd value."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def finite_rows(points: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``points`` (N, k) with every value finite. A cloud is nearly always
    finite throughout, which one flat check settles; the row-wise reduction it replaces cost
    some 50 µs a cloud, several times an object."""
    p = np.asarray(points)
    if np.isfinite(p).all():
        return np.arange(len(p))
    return np.flatnonzero(np.isfinite(p).all(axis=1))


def finite_points(points: np.ndarray) -> np.ndarray:
    """The rows of ``points`` (N, k) with every value finite: ``points`` itself when all are
    (callers must not write into the result)."""
    p = np.asarray(points)
    return p if np.isfinite(p).all() else p[np.isfinite(p).all(axis=1)]

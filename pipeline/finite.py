"""Numbers that may be missing: the one ``finite_or_none`` every reader and JSON writer uses, the
one filter of a point cloud's finite rows, and the one reading of a box's four numbers."""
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


def box_floats(box: Any) -> tuple[float, float, float, float]:
    """A box (x1, y1, x2, y2) as four Python floats, as ``np.asarray(box, dtype=float)`` reads it
    (TypeError or ValueError when it cannot). A tuple of floats, what detections carry, is read
    without building an array: every object's box is read half a dozen times a frame."""
    if type(box) is tuple and len(box) == 4 and all(isinstance(v, float) for v in box):
        x1, y1, x2, y2 = box
        return float(x1), float(y1), float(x2), float(y2)
    x1, y1, x2, y2 = np.asarray(box, dtype=float).reshape(4).tolist()
    return x1, y1, x2, y2

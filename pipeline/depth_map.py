"""A frame's metric depth, converted from the depth network's output only where it is read.

Anchoring fits 1/z = a·r + b per frame, but only the pixels inside detection boxes are lifted:
converting the whole 640 × 360 map was a millisecond a frame spent on pixels nobody read.
``MetricDepth.window`` converts one window; ``full`` the whole map, once, for a caller that
needs it (the naive baseline, model evaluation). Every pixel's value is the same either way.
"""
from __future__ import annotations

import numpy as np
from numba import njit


class MetricDepth:
    """Planar metric depth (m, NaN where unknown) of an (H, W) frame: from a network's
    relative inverse depth and its anchor (``inverse``), from a metric network's output
    (``metric``: non-positive or non-finite values are unknown), or a map given whole (``of``)."""

    def __init__(self, values: np.ndarray, kind: str, a: float = 1.0, b: float = 0.0) -> None:
        if kind not in ("inverse", "metric", "given"):
            raise ValueError(f"unknown depth kind {kind!r}")
        self._values = values
        self._kind = kind
        self._a, self._b = float(a), float(b)
        self._full: np.ndarray | None = values if kind == "given" else None

    @classmethod
    def inverse(cls, relative: np.ndarray, a: float, b: float) -> MetricDepth:
        return cls(relative, "inverse", a, b)

    @classmethod
    def metric(cls, values: np.ndarray) -> MetricDepth:
        return cls(values, "metric")

    @classmethod
    def of(cls, depth) -> MetricDepth:
        """A map already in metres (an oracle's, a test's): read as it is."""
        if isinstance(depth, MetricDepth):
            return depth
        return cls(np.asarray(depth, dtype=float), "given")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self._values.shape)

    def window(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """Rows r0 … r1 − 1, columns c0 … c1 − 1, in metres (a new array unless given whole)."""
        if self._full is not None:
            return self._full[r0:r1, c0:c1]
        return self._convert(self._values[r0:r1, c0:c1])

    def full(self) -> np.ndarray:
        """The whole map in metres (converted on the first call, then kept)."""
        if self._full is None:
            self._full = self._convert(self._values)
        return self._full

    def _convert(self, v: np.ndarray) -> np.ndarray:
        if self._kind == "inverse":
            return _metric_from_inverse(v, self._a, self._b)
        return np.where(np.isfinite(v) & (v > 0), v, np.nan).astype(float)


@njit(cache=True, nogil=True)
def _metric_from_inverse(r, a, b):
    """Planar depth 1 / (a·r + b), NaN where that is not a finite positive number."""
    h, w = r.shape
    out = np.empty((h, w))
    for i in range(h):
        for j in range(w):
            inv = a * np.float64(r[i, j]) + b
            out[i, j] = 1.0 / inv if np.isfinite(inv) and inv > 0 else np.nan
    return out

"""Conductor shape between two attachment points: z = z_low + C·(cosh((s − s0)/C) − 1).

C = H/w (horizontal tension over weight per metre), or σ0/γ in Chinese design tables. The curve
lies in the vertical plane through the two attachment points; s is the horizontal distance from p1.
Differences of cosh are written as products of sinh so that stiff spans (large C) keep full
precision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def sag_from_tension(span_m: float, sigma0_mpa: float, gamma_n_per_m_mm2: float) -> float:
    """Exact level-span sag C·(cosh(L/2C) − 1) in metres, C = σ0/γ (σ0 in N/mm² = MPa, γ in
    N/(m·mm²), so C is in metres)."""
    if sigma0_mpa <= 0 or gamma_n_per_m_mm2 <= 0:
        raise ValueError("sigma0 and gamma must be positive")
    c = sigma0_mpa / gamma_n_per_m_mm2
    return float(2.0 * c * math.sinh(span_m / (4.0 * c)) ** 2)


def parabolic_sag(span_m: float, C: float) -> float:
    """Parabolic approximation L²/(8C) of the level-span sag."""
    if C <= 0:
        raise ValueError("C must be positive")
    return float(span_m * span_m / (8.0 * C))


def _shape(span: float, dh: float, C: float) -> tuple[float, float]:
    """(A, s0): A = asinh(Δh / (2C·sinh(L/2C))) and the lowest-point offset s0 = L/2 − C·A."""
    with np.errstate(over="ignore"):
        denom = 2.0 * C * np.sinh(span / (2.0 * C))
    a = float(np.arcsinh(dh / denom)) if np.isfinite(denom) else 0.0
    return a, span / 2.0 - C * a


def _chord_sag(span: float, dh: float, C: float) -> float:
    """Vertical distance from the chord to the curve at mid-span (inf where cosh overflows)."""
    a, _ = _shape(span, dh, C)
    x = span / (4.0 * C)
    with np.errstate(over="ignore", invalid="ignore"):
        sag = dh / 2.0 - 2.0 * C * np.sinh(a - x) * np.sinh(x)
    return float(sag) if np.isfinite(sag) else math.inf


@dataclass(frozen=True, eq=False)
class Catenary:
    """A conductor hanging from p1 to p2 (site frame, metres) with catenary constant C (metres).

    Immutable; the derived shape (span, s0, z_low) is solved once at construction so that the curve
    passes exactly through both attachment points.
    """

    p1: np.ndarray
    p2: np.ndarray
    C: float
    span: float = field(init=False)
    s0: float = field(init=False)
    z_low: float = field(init=False)
    _u: np.ndarray = field(init=False, repr=False)
    _a: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p1 = np.array(self.p1, dtype=float).reshape(3)
        p2 = np.array(self.p2, dtype=float).reshape(3)
        C = float(self.C)
        if not (np.all(np.isfinite(p1)) and np.all(np.isfinite(p2))):
            raise ValueError("attachment points must be finite")
        if not (math.isfinite(C) and C > 0):
            raise ValueError(f"catenary constant C must be positive and finite, got {self.C!r}")
        horiz = p2[:2] - p1[:2]
        span = float(np.hypot(*horiz))
        if span < 1e-6:
            raise ValueError("attachment points coincide horizontally: no span")
        a, s0 = _shape(span, p2[2] - p1[2], C)
        z_low = p1[2] - 2.0 * C * math.sinh(s0 / (2.0 * C)) ** 2
        p1.flags.writeable = False
        p2.flags.writeable = False
        u = horiz / span
        u.flags.writeable = False
        for name, value in (("p1", p1), ("p2", p2), ("C", C), ("span", span), ("s0", s0),
                            ("z_low", z_low), ("_u", u), ("_a", a)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_sag(cls, p1, p2, sag_m: float) -> "Catenary":
        """The catenary through p1, p2 whose mid-span chord sag is sag_m (C found by bisection)."""
        p1 = np.asarray(p1, dtype=float).reshape(3)
        p2 = np.asarray(p2, dtype=float).reshape(3)
        sag_m = float(sag_m)
        if not (math.isfinite(sag_m) and sag_m > 0):
            raise ValueError(f"sag must be positive and finite, got {sag_m!r}")
        span = float(np.hypot(*(p2[:2] - p1[:2])))
        if span < 1e-6:
            raise ValueError("attachment points coincide horizontally: no span")
        dh = float(p2[2] - p1[2])
        cos_beta = span / math.hypot(span, dh)
        guess = span * span / (8.0 * sag_m * cos_beta)
        lo = hi = guess
        for _ in range(200):
            if _chord_sag(span, dh, lo) > sag_m:
                break
            lo /= 2.0
        else:
            raise ValueError(f"no catenary has a sag of {sag_m} m over a {span:.3f} m span")
        for _ in range(200):
            if _chord_sag(span, dh, hi) < sag_m:
                break
            hi *= 2.0
        else:
            raise ValueError(f"no catenary has a sag of {sag_m} m over a {span:.3f} m span")
        for _ in range(200):
            mid = math.sqrt(lo * hi)
            if _chord_sag(span, dh, mid) > sag_m:
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-13 * hi:
                break
        return cls(p1, p2, math.sqrt(lo * hi))

    def z_at(self, s):
        """Height of the conductor at horizontal distance s from p1 (scalar or array)."""
        s = np.asarray(s, dtype=float)
        C = self.C
        z = self.p1[2] + 2.0 * C * np.sinh((s / 2.0 - self.s0) / C) * np.sinh(s / (2.0 * C))
        return float(z) if z.ndim == 0 else z

    def points(self, s) -> np.ndarray:
        """Site-frame points (N, 3) of the conductor at horizontal distances s from p1."""
        s = np.atleast_1d(np.asarray(s, dtype=float)).reshape(-1)
        xy = self.p1[:2] + s[:, None] * self._u
        return np.column_stack([xy, self.z_at(s)])

    def arc_length_to(self, s):
        """Length along the curve from p1 to horizontal distance s."""
        s = np.asarray(s, dtype=float)
        C = self.C
        return C * (np.sinh((s - self.s0) / C) + math.sinh(self.s0 / C))

    @property
    def arc_length(self) -> float:
        """Length of the conductor between its attachment points: 2C·sinh(L/2C)·cosh(A)."""
        return float(2.0 * self.C * math.sinh(self.span / (2.0 * self.C)) * math.cosh(self._a))

    def sample(self, max_spacing: float = 0.5) -> np.ndarray:
        """Polyline (N, 3) from p1 to p2 with equal arc-length steps of at most max_spacing."""
        if not max_spacing > 0:
            raise ValueError("max_spacing must be positive")
        total = self.arc_length
        n = max(1, math.ceil(total / max_spacing))
        ell = np.linspace(0.0, total, n + 1)
        C = self.C
        s = self.s0 + C * np.arcsinh(ell / C - math.sinh(self.s0 / C))
        s[0], s[-1] = 0.0, self.span
        pts = self.points(s)
        pts[0], pts[-1] = self.p1, self.p2
        return pts

    @property
    def sag(self) -> float:
        """Vertical distance from the chord p1–p2 down to the curve at mid-span."""
        return _chord_sag(self.span, float(self.p2[2] - self.p1[2]), self.C)

    @property
    def lowest_point(self) -> np.ndarray:
        """Lowest point of the conductor between its supports (3,): the vertex, or the lower
        support when the vertex lies outside the span."""
        if 0.0 <= self.s0 <= self.span:
            return self.points(self.s0)[0]
        return (self.p1 if self.p1[2] <= self.p2[2] else self.p2).copy()

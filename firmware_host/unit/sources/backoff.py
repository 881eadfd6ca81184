"""The reconnect backoff every source (and the IO board) uses."""
from __future__ import annotations

import random
from typing import Callable


class Backoff:
    """Exponential backoff with full-range jitter: the n-th delay is drawn uniformly from
    ``[d·(1 − jitter), d]`` where ``d = min(maximum, initial · factor**n)``. Bounded, so a camera
    that comes back is picked up within ``maximum`` seconds; jittered, so units that lost power
    together do not hammer a shared RTSP server in lockstep."""

    def __init__(self, initial: float = 0.5, maximum: float = 30.0, factor: float = 2.0,
                 jitter: float = 0.25, rng: Callable[[], float] = random.random):
        if not (initial > 0 and maximum >= initial and factor >= 1 and 0 <= jitter < 1):
            raise ValueError("backoff needs initial > 0, maximum >= initial, factor >= 1, "
                             "0 <= jitter < 1")
        self.initial, self.maximum, self.factor, self.jitter = initial, maximum, factor, jitter
        self._rng = rng
        self.failures = 0

    def next(self) -> float:
        base = min(self.maximum, self.initial * self.factor ** min(self.failures, 64))
        self.failures += 1
        return base * (1.0 - self.jitter * self._rng())

    def reset(self) -> None:
        self.failures = 0

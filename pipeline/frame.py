"""The unit of work that flows from a source into perception."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Frame:
    """One captured image: BGR uint8 (H, W, 3), capture time in epoch seconds, source sequence
    number (1-based, increasing), and optional side data a recording carries (depth in metres as
    float32 with NaN where unknown, instance mask as uint16, truth dict)."""

    seq: int
    t_capture: float
    image: np.ndarray
    source: str = ""
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None
    truth: dict[str, Any] | None = field(default=None, repr=False)

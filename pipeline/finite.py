"""Numbers that may be missing: the one ``finite_or_none`` every reader and JSON writer uses."""
from __future__ import annotations

import math
import numbers
from typing import Any


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float when it is a finite real number (numpy scalars included, bools not);
    None for anything else: None, NaN, infinity, text, a missing field's odd value."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    value = float(value)
    return value if math.isfinite(value) else None

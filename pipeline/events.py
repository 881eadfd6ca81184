"""Alarm levels, the AlarmEvent every level change produces, and its unit-unique sequence numbers.

An AlarmEvent is what SCADA, the platform and the outbox see; its JSON form
(``to_dict``, schema ``towerwatch.alarm/1``) is the wire format on Zenoh ``…/alarm`` and in
``events?since=N`` backfill, so it is strict JSON: no NaN or infinity, ``None`` instead.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import MISSING, dataclass, fields
from enum import IntEnum
from typing import Any, Callable

EVENT_SCHEMA = "towerwatch.alarm/1"
SCOPES = ("track", "unit")
REASONS = ("raise", "escalate", "lower", "clear", "lost", "merged")


class Level(IntEnum):
    NONE = 0
    NOTICE = 1
    WARNING = 2
    ALARM = 3


@dataclass(frozen=True)
class AlarmEvent:
    """One level change of a track or of the whole unit.

    ``time`` is the capture time (epoch s) of the frame that decided the change. ``threshold_m``
    is the threshold of the level boundary crossed: the new level's for a rise, the left level's
    for a fall (the rise happened below it, the fall above it + hysteresis). For a unit event the
    track fields describe the track that sets the unit level (after the change, or before it when
    the unit clears). ``verified`` is False when the clearance rule behind the threshold is not a
    verified rule; ``rule_status`` says what it is.
    """

    seq: int
    time: float
    site_id: str
    unit_id: str
    scope: str
    track_id: int | None
    hazard_class: str | None
    level: Level
    previous_level: Level
    distance_m: float | None
    sigma_m: float | None
    d_low_m: float | None
    element: str | None
    threshold_m: float | None
    rule_id: str | None
    reason: str
    verified: bool = True
    rule_status: str = ""
    causes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"schema": EVENT_SCHEMA}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Level):
                value = value.name
            elif isinstance(value, tuple):
                value = list(value)
            elif isinstance(value, float) and not math.isfinite(value):
                value = None
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AlarmEvent":
        """Parse ``to_dict`` output; raises ValueError naming the first bad key."""
        if not isinstance(data, dict):
            raise ValueError(f"expected an alarm event object, got {type(data).__name__}")
        if data.get("schema") != EVENT_SCHEMA:
            raise ValueError(f"schema: expected {EVENT_SCHEMA!r}, got {data.get('schema')!r}")
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data:
                if f.default is not MISSING:
                    continue
                raise ValueError(f"{f.name}: required key is missing")
            values[f.name] = data[f.name]
        try:
            values["level"] = parse_level(values["level"])
            values["previous_level"] = parse_level(values["previous_level"])
        except (KeyError, ValueError) as exc:
            raise ValueError(f"level: {exc}") from None
        if not isinstance(values["seq"], int) or isinstance(values["seq"], bool) or values["seq"] < 1:
            raise ValueError(f"seq: expected a positive integer, got {values['seq']!r}")
        if values["reason"] not in REASONS:
            raise ValueError(f"reason: expected one of {REASONS}, got {values['reason']!r}")
        for key in ("site_id", "unit_id"):
            if not isinstance(values[key], str):
                raise ValueError(f"{key}: expected a text, got {values[key]!r}")
        tid = values["track_id"]
        if tid is not None and (not isinstance(tid, int) or isinstance(tid, bool)):
            raise ValueError(f"track_id: expected an integer or null, got {tid!r}")
        causes = values.get("causes", ())
        if not isinstance(causes, (list, tuple)) or not all(isinstance(c, str) for c in causes):
            raise ValueError(f"causes: expected a list of texts, got {causes!r}")
        values["causes"] = tuple(causes)
        if values["scope"] not in SCOPES:
            raise ValueError(f"scope: expected one of {SCOPES}, got {values['scope']!r}")
        for key in ("time", "distance_m", "sigma_m", "d_low_m", "threshold_m"):
            v = values[key]
            if v is None and key != "time":
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{key}: expected a finite number, got {v!r}")
            values[key] = float(v)
        return cls(**values)


def parse_level(value: Any, *, clamp: bool = False, default: Any = MISSING) -> Level:
    """A Level from a Level, its int value or its name (any case): the one level parser of the
    unit (events, links, the IO board). ``clamp``: a finite number outside 0..3 becomes the
    nearest level (a reader of foreign data). Anything else raises ValueError naming the value,
    or gives ``default`` when one is given."""
    try:
        if isinstance(value, str):
            try:
                return Level[value.upper()]
            except KeyError:
                raise ValueError(f"unknown level {value!r}") from None
        if isinstance(value, bool):
            raise ValueError(f"expected a level name, got {value!r}")
        if clamp and isinstance(value, numbers.Real) and math.isfinite(value):
            return Level(max(int(Level.NONE), min(int(Level.ALARM), int(value))))
        if isinstance(value, numbers.Integral):
            try:
                return Level(int(value))
            except ValueError:
                raise ValueError(f"unknown level {value!r}") from None
        raise ValueError(f"expected a level name, got {value!r}")
    except ValueError:
        if default is MISSING:
            raise
        return default


class EventSequence:
    """Unit-unique, strictly increasing event numbers that survive restarts.

    Contract (why a number can never be handed out twice):
    the sequence only hands out numbers below a *reserved mark*. Before it first needs a number at
    or above the mark it calls ``reserve(new_mark)``, which must durably store ``new_mark`` (write
    temp, fsync, rename) before returning; if ``reserve`` raises, no number is handed out and
    ``next()`` raises. At boot the daemon passes ``start = resume(stored_mark, outbox_max_seq)``:
    every number used before the restart is below the stored mark, so none can come again, even
    if the outbox was pruned or lost. The price is a gap of up to ``block`` numbers after each
    restart: numbers are increasing and unique, not contiguous; collectors find missed events by
    ``events?since=N``, never by counting.

    Without ``reserve`` (tests, replay) the caller alone guarantees that ``start`` exceeds every
    number ever used.
    """

    def __init__(self, start: int = 1, *, reserve: Callable[[int], None] | None = None,
                 block: int = 1000):
        if not isinstance(start, int) or isinstance(start, bool) or start < 1:
            raise ValueError(f"start: expected an integer >= 1, got {start!r}")
        if block < 1:
            raise ValueError(f"block: expected an integer >= 1, got {block!r}")
        self._next = start
        self._reserve = reserve
        self._block = block
        self._mark = start if reserve is not None else None

    @staticmethod
    def resume(stored_mark: int | None, outbox_max_seq: int | None) -> int:
        """The ``start`` after a restart: above the stored mark and above anything in the outbox."""
        return max(1, stored_mark or 1, (outbox_max_seq or 0) + 1)

    @property
    def last(self) -> int:
        """The last number handed out (``start - 1`` before the first)."""
        return self._next - 1

    @property
    def reserved_mark(self) -> int | None:
        return self._mark

    def next(self) -> int:
        if self._mark is not None and self._next >= self._mark:
            new_mark = self._next + self._block
            self._reserve(new_mark)
            self._mark = new_mark
        n = self._next
        self._next += 1
        return n

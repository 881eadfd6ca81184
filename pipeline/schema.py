"""Typed reading of nested config dicts with errors that name the key path.

Every config source (TOML files, override JSON, Zenoh payloads, Modbus writes) goes
through these readers, so an operator always sees the same kind of message:
``towers[1].height: expected a positive number of metres, got -3``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

_MISSING = object()
REQUIRED = _MISSING


class ConfigError(ValueError):
    """One or more invalid values; ``problems`` holds one ``path: message`` string each."""

    def __init__(self, problems: Sequence[str], source: str | None = None):
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        if len(self.problems) == 1:
            text = head + self.problems[0]
        else:
            text = head + f"{len(self.problems)} problems:\n  " + "\n  ".join(self.problems)
        super().__init__(text)


def _describe(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}" if len(value) != 1 else "a list of 1"
    if isinstance(value, str):
        return repr(value)
    return repr(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass
class Problems:
    """Shared error collector for one validation pass."""

    items: list[str] = field(default_factory=list)

    def add(self, path: str, message: str) -> None:
        self.items.append(f"{path}: {message}")

    def raise_if_any(self, source: str | None = None) -> None:
        if self.items:
            raise ConfigError(self.items, source)


class Node:
    """A view of one table of the config, with its path, reporting into a shared ``Problems``.

    Readers return ``None`` after recording a problem, so one pass collects every problem;
    call ``problems.raise_if_any()`` before using the values to build objects.
    """

    def __init__(self, data: Any, path: str = "", problems: Problems | None = None):
        self.problems = problems if problems is not None else Problems()
        self.path = path
        self._used: set[str] = set()
        if not isinstance(data, dict):
            self.problems.add(path or "<root>", f"expected a table, got {_describe(data)}")
            data = {}
        self.data = data

    # -- helpers -------------------------------------------------------------------------
    def key_path(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key: str, default: Any, expected: str) -> tuple[bool, Any]:
        """(present, value); a missing required key is recorded and gives (False, None)."""
        self._used.add(key)
        if key in self.data:
            return True, self.data[key]
        if default is _MISSING:
            self.problems.add(self.key_path(key), f"required key is missing (expected {expected})")
            return False, None
        return False, default

    def raw(self, key: str, default: Any = REQUIRED, expected: str = "a value") -> tuple[bool, Any]:
        """(present, value) without type checking, for readers of shapes the typed readers do
        not cover; the key counts as known. A missing required key is recorded."""
        return self._get(key, default, expected)

    def fail(self, key: str, expected: str, got: Any) -> None:
        self.problems.add(self.key_path(key), f"expected {expected}, got {_describe(got)}")

    def finish(self) -> None:
        """Report keys that no reader asked for: a typo must not be silently ignored."""
        for key in self.data:
            if key not in self._used:
                self.problems.add(self.key_path(key), "unknown key")

    # -- scalar readers ------------------------------------------------------------------
    def number(self, key: str, default: Any = REQUIRED, *, min: float | None = None,
               max: float | None = None, exclusive_min: bool = False, unit: str = "",
               expected: str | None = None) -> float | None:
        if expected is None:
            expected = _range_text(min, max, exclusive_min, unit)
        present, value = self._get(key, default, expected)
        if not present:
            return value
        if not _is_number(value) or not math.isfinite(value):
            self.fail(key, expected, value)
            return None
        if min is not None and (value < min or (exclusive_min and value <= min)):
            self.fail(key, expected, value)
            return None
        if max is not None and value > max:
            self.fail(key, expected, value)
            return None
        return float(value)

    def integer(self, key: str, default: Any = REQUIRED, *, min: int | None = None,
                max: int | None = None, expected: str | None = None) -> int | None:
        if expected is None:
            expected = "an integer" + _bounds_text(min, max, "")
        present, value = self._get(key, default, expected)
        if not present:
            return value
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            self.fail(key, expected, value)
            return None
        if (min is not None and value < min) or (max is not None and value > max):
            self.fail(key, expected, value)
            return None
        return value

    def boolean(self, key: str, default: Any = REQUIRED) -> bool | None:
        present, value = self._get(key, default, "true or false")
        if not present:
            return value
        if not isinstance(value, bool):
            self.fail(key, "true or false", value)
            return None
        return value

    def string(self, key: str, default: Any = REQUIRED, *, choices: Iterable[str] | None = None,
               nonempty: bool = True) -> str | None:
        choices = list(choices) if choices is not None else None
        expected = ("one of " + ", ".join(repr(c) for c in choices)) if choices else "a text"
        present, value = self._get(key, default, expected)
        if not present:
            return value
        if not isinstance(value, str) or (nonempty and not value.strip()):
            self.fail(key, expected if choices else "a non-empty text", value)
            return None
        if choices is not None and value not in choices:
            self.fail(key, expected, value)
            return None
        return value

    def vector(self, key: str, length: int | None = None, default: Any = REQUIRED, *,
               unit: str = "metres", min_length: int = 1) -> list[float] | None:
        what = f"a list of {length} numbers" if length else f"a list of at least {min_length} numbers"
        expected = f"{what} ({unit})" if unit else what
        present, value = self._get(key, default, expected)
        if not present:
            return value
        if (not isinstance(value, list) or (length is not None and len(value) != length)
                or len(value) < min_length
                or not all(_is_number(v) and math.isfinite(v) for v in value)):
            self.fail(key, expected, value)
            return None
        return [float(v) for v in value]

    def matrix(self, key: str, cols: int, default: Any = REQUIRED, *, min_rows: int = 1,
               unit: str = "metres") -> list[list[float]] | None:
        expected = f"a list of at least {min_rows} [{', '.join(['n'] * cols)}] rows ({unit})"
        present, value = self._get(key, default, expected)
        if not present:
            return value
        ok = isinstance(value, list) and len(value) >= min_rows and all(
            isinstance(row, list) and len(row) == cols
            and all(_is_number(v) and math.isfinite(v) for v in row) for row in value)
        if not ok:
            self.fail(key, expected, value)
            return None
        return [[float(v) for v in row] for row in value]

    # -- structure readers ---------------------------------------------------------------
    def table(self, key: str, required: bool = True) -> "Node | None":
        self._used.add(key)
        if key not in self.data:
            if required:
                self.problems.add(self.key_path(key), "required table is missing")
                return Node({}, self.key_path(key), Problems())  # detached: no cascade of errors
            return None
        return Node(self.data[key], self.key_path(key), self.problems)

    def tables(self, key: str, *, min_count: int = 0) -> list["Node"]:
        self._used.add(key)
        value = self.data.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, "an array of tables ([[" + self.key_path(key) + "]])", value)
            return []
        if len(value) < min_count:
            self.problems.add(self.key_path(key),
                              f"expected at least {min_count} entries, got {len(value)}")
        return [Node(v, f"{self.key_path(key)}[{i}]", self.problems) for i, v in enumerate(value)]


def _bounds_text(lo: float | None, hi: float | None, unit: str, exclusive_min: bool = False) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f" in {'(' if exclusive_min else '['}{_fmt(lo)}, {_fmt(hi)}]{u}"
    if lo is not None:
        return f" {'>' if exclusive_min else '>='} {_fmt(lo)}{u}"
    if hi is not None:
        return f" <= {_fmt(hi)}{u}"
    return f" ({unit})" if unit else ""


def _range_text(lo: float | None, hi: float | None, exclusive_min: bool, unit: str) -> str:
    unit_words = {"m": "metres", "s": "seconds", "deg": "degrees", "px": "pixels", "kV": "kV"}
    u = unit_words.get(unit, unit)
    if lo == 0 and exclusive_min and hi is None:
        return f"a positive number of {u}" if u else "a positive number"
    if lo == 0 and not exclusive_min and hi is None:
        return f"a non-negative number of {u}" if u else "a non-negative number"
    return "a number" + _bounds_text(lo, hi, u, exclusive_min)


def _fmt(x: float) -> str:
    return f"{x:g}"

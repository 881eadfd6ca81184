"""The unit's configuration on disk: the operator's TOML, the runtime overrides beside the state,
and the one path every change takes: validate -> apply live -> persist atomically -> audit.

The operator's TOML is never rewritten; remote changes live in ``<state_dir>/overrides.json``
layered over it, so the operator can always see and undo what was changed from afar.
"""
from __future__ import annotations

import json
import logging
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline.clearance import ClearanceTable, load_clearance_text
from pipeline.schema import ConfigError
from pipeline.site import Site, load_site_text
from pipeline.unit_config import (Layer, UnitConfig, check_live_keys, deep_merge, leaves, nested,
                                  unit_config_from_layers)

from .atomic_file import atomic_write_text

log = logging.getLogger(__name__)

OVERRIDES_NAME = "overrides.json"
AUDIT_NAME = "config_audit.jsonl"


def read_config_text(path: str | Path, what: str = "file") -> str:
    """A config file's text; missing or undecodable is a ConfigError naming the file."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{what} not found"], str(p)) from None
    except (UnicodeDecodeError, IsADirectoryError, PermissionError) as exc:
        raise ConfigError([f"cannot read {what}: {exc}"], str(p)) from None


def read_toml(path: str | Path, what: str = "file") -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed file is a ConfigError naming it."""
    try:
        return tomllib.loads(read_config_text(path, what))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], str(path)) from None


def load_site_file(path: str | Path) -> Site:
    return load_site_text(read_config_text(path, "site file"), str(path))


def load_clearance_file(path: str | Path | None = None) -> ClearanceTable:
    """The clearance rules (bundled config/clearances.toml unless a path is given)."""
    if path is None:
        import config as config_pkg

        path = Path(config_pkg.__file__).resolve().parent / "clearances.toml"
    return load_clearance_text(read_config_text(path, "clearance table"), str(path))


@dataclass(frozen=True)
class ConfigChange:
    """One accepted change: who made it, when, and each changed key's old and new value."""

    source: str
    time: float
    changes: dict[str, tuple[Any, Any]]

    def as_dict(self) -> dict[str, Any]:
        return {"source": self.source, "time": self.time,
                "changes": {k: {"old": o, "new": n} for k, (o, n) in self.changes.items()}}


class ConfigStore:
    """Effective unit config = defaults < operator TOML < overrides file.

    ``apply`` is the single entry point for changes from any source; listeners registered with
    ``on_change`` receive the new config and the change record (the alarm policy re-reads its
    thresholds there, the links publish it as an event).
    """

    def __init__(self, config_path: str | Path, state_dir: str | Path | None = None):
        self.config_path = Path(config_path).resolve()
        self.file_data = read_toml(self.config_path)
        self.warnings: list[str] = []
        base_config, _ = unit_config_from_layers([self._file_layer()])
        self.state_dir = Path(state_dir) if state_dir is not None else self.resolve(base_config.unit.state_dir)
        self.overrides_path = self.state_dir / OVERRIDES_NAME
        self.audit_path = self.state_dir / AUDIT_NAME
        self._remove_stale_temp_files()
        self.overrides = self._read_overrides()
        self._lock = threading.RLock()
        self._listeners: list[Callable[[UnitConfig, ConfigChange], None]] = []
        try:
            self.config, self.origin = unit_config_from_layers(self._layers(self.overrides))
        except ConfigError as exc:
            self._quarantine(f"overrides no longer valid over {self.config_path}: {exc}")
            self.overrides = {}
            self.config, self.origin = unit_config_from_layers(self._layers({}))

    # -- reading -------------------------------------------------------------------------------
    def _file_layer(self) -> Layer:
        return Layer(f"file {self.config_path}", self.file_data)

    def _layers(self, overrides: dict[str, Any]) -> list[Layer]:
        layers = [self._file_layer()]
        if overrides:
            layers.append(Layer(f"override {self.overrides_path}", overrides))
        return layers

    def _remove_stale_temp_files(self) -> None:
        """Temp files of a writer killed mid-write (the target itself is always whole)."""
        for tmp in self.state_dir.glob(f".{OVERRIDES_NAME}.*.tmp"):
            try:
                tmp.unlink()
            except OSError:
                pass

    def _read_overrides(self) -> dict[str, Any]:
        try:
            text = self.overrides_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}
        try:
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ValueError("top level is not an object")
            check_live_keys(data)
            return data
        except (ValueError, ConfigError) as exc:
            self._quarantine(f"{self.overrides_path}: unreadable ({exc})")
            return {}

    def _quarantine(self, reason: str) -> None:
        """A bad override file must not stop the unit guarding the line: set it aside, run on the
        operator's file, and say so loudly."""
        aside = self.overrides_path.with_name(f"{OVERRIDES_NAME}.rejected-{int(time.time())}")
        try:
            self.overrides_path.replace(aside)
            reason += f"; moved to {aside}"
        except OSError:
            pass
        self.warnings.append(reason)
        log.error("config: %s", reason)

    def resolve(self, path: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        p = Path(path)
        return p if p.is_absolute() else (self.config_path.parent / p).resolve()

    def site(self) -> Site:
        return load_site_file(self.resolve(self.config.unit.site))

    # -- changing ------------------------------------------------------------------------------
    def on_change(self, listener: Callable[[UnitConfig, ConfigChange], None]) -> None:
        self._listeners.append(listener)

    def validate(self, changes: dict[str, Any]) -> tuple[UnitConfig, dict[str, Any]]:
        """Check a change (nested or dotted keys) without applying it: the new config and the
        new overrides. Raises ConfigError naming the key."""
        if not isinstance(changes, dict) or not changes:
            raise ConfigError(["expected a non-empty table of key = value changes"])
        change = nested(changes)
        check_live_keys(change)
        new_overrides = deep_merge(self.overrides, change)
        config, _ = unit_config_from_layers(self._layers(new_overrides))
        return config, new_overrides

    def apply(self, changes: dict[str, Any], source: str) -> ConfigChange:
        """Validate -> apply live -> persist atomically -> audit. Nothing changes on error."""
        with self._lock:
            new_config, new_overrides = self.validate(changes)
            old = dict(leaves(self.config.as_dict()))
            new = dict(leaves(new_config.as_dict()))
            diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
            record = ConfigChange(source=source, time=time.time(), changes=diff)
            text = json.dumps(new_overrides, indent=2, sort_keys=True) + "\n"
            atomic_write_text(self.overrides_path, text)
            self.overrides = new_overrides
            self.config, self.origin = unit_config_from_layers(self._layers(new_overrides))
            self._audit(record)
        for listener in self._listeners:
            try:
                listener(self.config, record)
            except Exception:  # a faulty listener must not undo an accepted change
                log.exception("config listener failed")
        return record

    def _audit(self, record: ConfigChange) -> None:
        self.audit_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.audit_path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record.as_dict(), sort_keys=True) + "\n")
            fh.flush()

    # -- showing -------------------------------------------------------------------------------
    def describe(self) -> list[tuple[str, Any, str]]:
        """(dotted key, effective value, where it came from) for every setting."""
        return [(k, v, self.origin.get(k, "default")) for k, v in leaves(self.config.as_dict())]

"""The unit's configuration on disk: the operator's TOML, the runtime overrides beside the state,
and the one path every change takes: validate -> apply live -> persist atomically -> audit.

The operator's TOML is never rewritten; remote changes live in ``<state_dir>/overrides.json``
layered over it, so the operator can always see and undo what was changed from afar.

Every check that can refuse a config runs in ``validate``, before anything is written: the schema,
the clearance-rule selection and the thresholds of every hazard class in use (the site's voltage,
config/clearances.toml, config/hazard_classes.toml and the classes ``alarm.by_class`` names), and
the checks the unit's listeners register with ``add_check``. So a change a listener would refuse
is refused with the key named, for Zenoh, Modbus and the CLI alike, and nothing is saved.

An override file that any check refuses at start-up is quarantined: renamed to
``overrides.rejected-<UTC time>.json`` with the reason beside it (``….reason``); the unit runs
on the operator's file and reports the fault CONFIG_QUARANTINED until an operator clears it
(``towerwatch config clear-quarantine``, or deleting the files). A listener that still fails
after a save is the fault CONFIG_NOT_APPLIED. A remote change never stops the unit starting.
"""
from __future__ import annotations

import json
import logging
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from pipeline.clearance import ClearanceTable, load_clearance_text, thresholds_for
from pipeline.schema import ConfigError
from pipeline.site import Site, load_site_text
from pipeline.unit_config import (AlarmSection, Layer, UnitConfig, check_live_keys, deep_merge,
                                  leaves, nested, unit_config_from_layers)
from storage.atomic_file import atomic_write_text

from .messages import Fault

log = logging.getLogger(__name__)

OVERRIDES_NAME = "overrides.json"
AUDIT_NAME = "config_audit.jsonl"
REJECTED_PREFIX = "overrides.rejected-"          # + UTC time + ".json"; the reason in + ".reason"
LEGACY_REJECTED_GLOB = f"{OVERRIDES_NAME}.rejected-*"  # what older software set aside
CLEARED_DIR = "rejected"                         # quarantined files an operator has cleared
CONFIG_QUARANTINED = Fault.CONFIG_QUARANTINED
CONFIG_NOT_APPLIED = Fault.CONFIG_NOT_APPLIED

Check = Callable[[UnitConfig], None]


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


def hazard_class_names(path: str | Path | None = None) -> tuple[str, ...]:
    """The class names of config/hazard_classes.toml (the classes the unit knows without a
    detector manifest)."""
    if path is None:
        import config as config_pkg

        path = Path(config_pkg.__file__).resolve().parent / "hazard_classes.toml"
    classes = read_toml(path, "hazard class table").get("classes")
    return tuple(classes) if isinstance(classes, dict) else ()


def check_thresholds(alarm: AlarmSection, table: ClearanceTable, voltage_kv: float,
                     classes: Iterable[str | None]) -> None:
    """The alarm thresholds of each class (None: a class without its own entry) can be computed
    for this line: the clearance rule can be selected and serves the voltage. One ConfigError with
    every problem, each naming its key (``alarm.clearance_rule: …``)."""
    problems: list[str] = []
    for cls in dict.fromkeys([None, *classes, *alarm.by_class]):
        try:
            thresholds_for(alarm, table, voltage_kv, cls)
        except ConfigError as exc:
            for p in exc.problems:
                text = p if cls is None or cls not in alarm.by_class else f"{p} (class {cls})"
                if text not in problems:
                    problems.append(text)
    if problems:
        raise ConfigError(problems)


@dataclass(frozen=True)
class Quarantined:
    """An override file set aside at start-up: where it lies now, why, and since when."""

    path: Path
    reason: str
    time: float

    def as_dict(self) -> dict[str, Any]:
        return {"file": str(self.path), "reason": self.reason, "time": self.time}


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
    thresholds there, the links publish it as an event). Whatever a listener could refuse is
    checked before the save by a check registered with ``add_check``.

    ``clearance_table`` and ``hazard_classes`` default to the bundled config/clearances.toml and
    config/hazard_classes.toml (what the unit's alarm policy uses).
    """

    def __init__(self, config_path: str | Path, state_dir: str | Path | None = None, *,
                 clearance_table: ClearanceTable | None = None,
                 hazard_classes: Iterable[str] | None = None, read_only: bool = False):
        """``read_only``: look, never touch the state folder (``config check`` / ``show`` on a
        live unit's folder): an override file the unit would quarantine is reported in
        ``warnings`` and left where it is."""
        self.config_path = Path(config_path).resolve()
        self.read_only = read_only
        self.file_data = read_toml(self.config_path)
        self.warnings: list[str] = []
        base_config, _ = unit_config_from_layers([self._file_layer()])
        self.state_dir = Path(state_dir) if state_dir is not None else self.resolve(base_config.unit.state_dir)
        self.overrides_path = self.state_dir / OVERRIDES_NAME
        self.audit_path = self.state_dir / AUDIT_NAME
        self._table = clearance_table
        self._classes = tuple(hazard_classes) if hazard_classes is not None else None
        self._site: Site | None = None
        self._checks: list[tuple[str, Check]] = [("alarm thresholds", self._check_thresholds)]
        self._lock = threading.RLock()
        self._listeners: list[Callable[[UnitConfig, ConfigChange], None]] = []
        self.not_applied: list[str] = []  # listeners that failed on the last accepted change
        self._remove_stale_temp_files()
        self.overrides: dict[str, Any] = {}
        self.config, self.origin = base_config, {}
        self._load_overrides(self._read_overrides())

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
        if self.read_only:
            return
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
        except (OSError, UnicodeDecodeError) as exc:
            self._quarantine(f"unreadable: {exc}")
            return {}
        try:
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ValueError("top level is not an object")
            check_live_keys(data)
            return data
        except (ValueError, RecursionError, ConfigError) as exc:
            self._quarantine(f"unreadable ({exc})")
            return {}

    def _load_overrides(self, overrides: dict[str, Any]) -> None:
        """Run on the overrides if every check passes; else quarantine them and run on the
        operator's file, unless that file fails the same checks (then the fault is the operator's
        own: the overrides stay, and whoever uses the config reports the error)."""
        base, base_origin = unit_config_from_layers(self._layers({}))
        if not overrides:
            self.overrides, self.config, self.origin = {}, base, base_origin
            return
        try:
            config, origin = unit_config_from_layers(self._layers(overrides))
            self.check(config)
        except ConfigError as exc:
            try:
                self.check(base)
            except ConfigError as base_exc:
                self.warnings.append(f"{self.config_path}: {base_exc}")
                log.error("config: the operator's file fails its checks: %s", base_exc)
                try:
                    config, origin = unit_config_from_layers(self._layers(overrides))
                except ConfigError:
                    config, origin = base, base_origin
                self.overrides, self.config, self.origin = overrides, config, origin
                return
            self._quarantine(f"refused over {self.config_path}: {exc}")
            self.overrides, self.config, self.origin = {}, base, base_origin
            return
        self.overrides, self.config, self.origin = overrides, config, origin

    def recheck(self) -> bool:
        """Run every check (those added since start-up too) on the config in force; quarantine
        the overrides if they fail and the operator's file alone passes. True when the config in
        force changed (the caller re-applies it)."""
        with self._lock:
            before = self.config
            try:
                self.check(before)
                return False
            except ConfigError:
                pass
            self._load_overrides(self.overrides)
            return self.config != before

    def _quarantine(self, reason: str) -> None:
        """A bad override file must not stop the unit guarding the line: set it aside with its
        reason, run on the operator's file, and say so loudly (fault CONFIG_QUARANTINED)."""
        if self.read_only:
            self.warnings.append(f"{self.overrides_path} would be quarantined when the unit starts: {reason}")
            return
        now = time.time()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
        aside = self.state_dir / f"{REJECTED_PREFIX}{stamp}.json"
        n = 1
        while aside.exists() or _reason_path(aside).exists():
            aside = self.state_dir / f"{REJECTED_PREFIX}{stamp}-{n}.json"
            n += 1
        reason = f"{self.overrides_path}: {reason}"
        try:
            self.overrides_path.replace(aside)
        except OSError as exc:
            reason += f"; could not be moved aside ({exc}), ignored for this run"
        else:
            reason += f"; moved to {aside.name}"
            try:
                atomic_write_text(_reason_path(aside), _reason_text(reason, now))
            except OSError as exc:
                log.error("config: cannot write the quarantine reason beside %s: %s", aside, exc)
            try:
                self._audit_line({"source": "start-up", "time": now, "event": "quarantined",
                                  "file": str(aside), "reason": reason, "changes": {}})
            except OSError as exc:
                log.error("config: cannot audit the quarantine: %s", exc)
        self.warnings.append(reason)
        log.error("config: override file quarantined: %s", reason)

    def quarantined(self) -> list[Quarantined]:
        """Override files set aside and not yet cleared by an operator, oldest first."""
        found = sorted(self.state_dir.glob(f"{REJECTED_PREFIX}*.json"))
        found += sorted(p for p in self.state_dir.glob(LEGACY_REJECTED_GLOB) if p.is_file())
        out = []
        for p in found:
            why = _reason_path(p)
            try:
                reason = why.read_text(encoding="utf-8").split("\n\n")[0].strip() if why else ""
            except (OSError, UnicodeDecodeError):
                reason = ""
            reason = reason or "set aside at start-up (no reason file)"
            try:
                mtime = p.stat().st_mtime
            except OSError:
                continue  # cleared meanwhile
            out.append(Quarantined(p, reason, mtime))
        return out

    def clear_quarantine(self) -> list[Path]:
        """An operator has seen the quarantined files: move them (and their reasons) into
        ``<state_dir>/rejected/``, which ends CONFIG_QUARANTINED. Returns the new paths."""
        moved = []
        dest_dir = self.state_dir / CLEARED_DIR
        for q in self.quarantined():
            dest_dir.mkdir(parents=True, exist_ok=True)
            for p in (q.path, _reason_path(q.path)):
                if p is not None and p.exists():
                    p.replace(dest_dir / p.name)
                    moved.append(dest_dir / p.name)
        if moved:
            self._audit_line({"source": "operator", "time": time.time(), "event": "quarantine cleared",
                              "files": [str(p) for p in moved], "changes": {}})
        return moved

    def faults(self) -> list[str]:
        """The config faults to publish: CONFIG_QUARANTINED while a quarantined file is not
        cleared, CONFIG_NOT_APPLIED while the last accepted change failed a listener."""
        out = []
        if self.quarantined():
            out.append(CONFIG_QUARANTINED)
        if self.not_applied:
            out.append(CONFIG_NOT_APPLIED)
        return out

    def status(self) -> dict[str, Any]:
        """What the state publishes about the config beside the fault names."""
        return {"quarantined": [q.as_dict() for q in self.quarantined()],
                "not_applied": list(self.not_applied)}

    def resolve(self, path: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        p = Path(path)
        return p if p.is_absolute() else (self.config_path.parent / p).resolve()

    def site(self) -> Site:
        return load_site_file(self.resolve(self.config.unit.site))

    # -- checking ------------------------------------------------------------------------------
    def add_check(self, check: Check, name: str | None = None) -> None:
        """Register a check every config must pass before it is saved or used (what a listener
        would refuse). It raises ConfigError naming the key; any other exception refuses too."""
        self._checks.append((name or getattr(check, "__qualname__", "check"), check))

    def check(self, config: UnitConfig) -> None:
        """Every registered check on ``config``; one ConfigError with all their problems."""
        problems: list[str] = []
        for name, fn in self._checks:
            try:
                fn(config)
            except ConfigError as exc:
                problems += [p for p in exc.problems if p not in problems]
            except Exception as exc:  # a check that cannot judge refuses: never save blind
                log.exception("config check %s failed", name)
                problems.append(f"{name}: check failed: {type(exc).__name__}: {exc}")
        if problems:
            raise ConfigError(problems)

    def _check_thresholds(self, config: UnitConfig) -> None:
        """What the alarm policy computes from ``[alarm]``: thresholds for every class in use."""
        if self._site is None:
            self._site = self.site()
        if self._table is None:
            self._table = load_clearance_file()
        if self._classes is None:
            self._classes = hazard_class_names()
        check_thresholds(config.alarm, self._table, self._site.voltage_kv, self._classes)

    # -- changing ------------------------------------------------------------------------------
    def on_change(self, listener: Callable[[UnitConfig, ConfigChange], None]) -> None:
        self._listeners.append(listener)

    def validate(self, changes: dict[str, Any]) -> tuple[UnitConfig, dict[str, Any]]:
        """Check a change (nested or dotted keys) without applying it: the new config and the
        new overrides. Runs the schema and every check. Raises ConfigError naming the key."""
        if not isinstance(changes, dict) or not changes:
            raise ConfigError(["expected a non-empty table of key = value changes"])
        change = nested(changes)
        check_live_keys(change)
        new_overrides = deep_merge(self.overrides, change)
        config, _ = unit_config_from_layers(self._layers(new_overrides))
        self.check(config)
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
        failed = []
        for listener in self._listeners:
            try:
                listener(self.config, record)
            except Exception as exc:  # saved: a failing listener is the fault CONFIG_NOT_APPLIED
                name = getattr(listener, "__qualname__", repr(listener))
                failed.append(f"{name}: {type(exc).__name__}: {exc}")
                log.exception("config change by %s saved but not applied by %s", source, name)
        self.not_applied = failed
        return record

    def _audit(self, record: ConfigChange) -> None:
        self._audit_line(record.as_dict())

    def _audit_line(self, entry: dict[str, Any]) -> None:
        self.audit_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.audit_path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(entry, sort_keys=True) + "\n")
            fh.flush()

    # -- showing -------------------------------------------------------------------------------
    def describe(self) -> list[tuple[str, Any, str]]:
        """(dotted key, effective value, where it came from) for every setting."""
        return [(k, v, self.origin.get(k, "default")) for k, v in leaves(self.config.as_dict())]


def _reason_text(reason: str, when: float) -> str:
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(when))
    return (f"{reason}\n\nquarantined at start-up, {stamp}. The unit runs on the operator's file "
            f"and reports CONFIG_QUARANTINED until an operator clears it: "
            f"`towerwatch config clear-quarantine` (or delete this file and its .json).\n")


def _reason_path(quarantined: Path) -> Path | None:
    """overrides.rejected-<time>.json -> overrides.rejected-<time>.reason (older software's
    overrides.json.rejected-<time> has none)."""
    if quarantined.name.startswith(REJECTED_PREFIX) and quarantined.suffix == ".json":
        return quarantined.with_suffix(".reason")
    return None

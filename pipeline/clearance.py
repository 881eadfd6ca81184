"""Clearance rules (config/clearances.toml) and the alarm thresholds they give a line voltage.

The table is data with a citation per row; ``load_clearance_table`` validates a parsed TOML dict
with the schema readers, so a bad row is named by its key path (``rules[3].kv_max``).
``thresholds_for`` turns the selected rule plus the unit's alarm section into the three level
thresholds, and says where each came from and whether the rule behind them is verified.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from typing import Any

from .events import Level
from .schema import ConfigError, Node, Problems
from .unit_config import AlarmSection

TABLE_SCHEMA = "towerwatch.clearances/1"
APPLIES_TO = ("equipment", "travel", "corridor", "building", "zone")
DIRECTIONS = ("any", "horizontal", "vertical")
STATUSES = ("verified", "secondary source", "unverified")
AUTO = "auto"
AUTO_APPLIES_TO = "equipment"
MAX_KV = 1200.0


@dataclass(frozen=True)
class ClearanceRule:
    """One row: a minimum clearance for voltages ``kv_min < V <= kv_max``."""

    id: str
    standard: str
    clause: str
    kv_min: float
    kv_max: float
    clearance_m: float
    applies_to: str
    source: str
    verified: bool
    status: str
    direction: str = "any"
    classes: tuple[str, ...] = ()

    def covers(self, voltage_kv: float) -> bool:
        return self.kv_min < voltage_kv <= self.kv_max

    @property
    def label(self) -> str:
        return f"{self.id} ({self.status})"


@dataclass(frozen=True)
class ClearanceTable:
    rules: tuple[ClearanceRule, ...]

    def get(self, rule_id: str) -> ClearanceRule | None:
        return next((r for r in self.rules if r.id == rule_id), None)

    def covering(self, voltage_kv: float, applies_to: str | None = None,
                 verified_only: bool = False) -> list[ClearanceRule]:
        return [r for r in self.rules if r.covers(voltage_kv)
                and (applies_to is None or r.applies_to == applies_to)
                and (r.verified or not verified_only)]

    def select(self, voltage_kv: float, rule: str = AUTO) -> ClearanceRule:
        """The rule whose clearance is the ALARM threshold.

        ``"auto"``: the largest clearance among VERIFIED ``equipment`` rules covering the voltage.
        Corridor, building, travel and zone rules are not physical equipment clearances (the
        电力设施保护条例 corridor is a permit zone in which cranes legitimately work), so they
        never set the ALARM level. A rule id selects that row, verified or not.
        Raises ConfigError naming ``alarm.clearance_rule``.
        """
        if rule == AUTO:
            candidates = self.covering(voltage_kv, AUTO_APPLIES_TO, verified_only=True)
            if not candidates:
                raise ConfigError([f"alarm.clearance_rule: no verified equipment clearance rule covers "
                                   f"{voltage_kv:g} kV; name a rule or set alarm.thresholds.alarm_m "
                                   f"(OSHA leaves lines over 1000 kV to the utility)"])
            return max(candidates, key=lambda r: r.clearance_m)
        found = self.get(rule)
        if found is None:
            raise ConfigError([f"alarm.clearance_rule: unknown clearance rule {rule!r} "
                               f"(config/clearances.toml has {len(self.rules)} rules)"])
        if not found.covers(voltage_kv):
            raise ConfigError([f"alarm.clearance_rule: rule {rule!r} covers {found.kv_min:g} < V <= "
                               f"{found.kv_max:g} kV, not this line's {voltage_kv:g} kV"])
        return found

    def stricter_unchecked(self, voltage_kv: float, than: ClearanceRule) -> list[ClearanceRule]:
        """Unverified equipment rules asking for more than ``than``: worth an operator's look."""
        return sorted((r for r in self.covering(voltage_kv, AUTO_APPLIES_TO)
                       if not r.verified and r.clearance_m > than.clearance_m),
                      key=lambda r: -r.clearance_m)

    def zones(self, voltage_kv: float, hazard_class: str | None) -> list[ClearanceRule]:
        """Verified activity-ban zones (e.g. the 300 m kite ban) for this hazard class."""
        if hazard_class is None:
            return []
        return [r for r in self.covering(voltage_kv, "zone", verified_only=True)
                if hazard_class in r.classes]


def load_clearance_text(text: str, source: str | None = None) -> ClearanceTable:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], source) from None
    return load_clearance_table(data, source)


def load_clearance_table(data: dict[str, Any], source: str | None = None) -> ClearanceTable:
    """Validate a parsed clearances.toml; one ConfigError lists every bad key by path."""
    problems = Problems()
    root = Node(data, "", problems)
    root.string("schema", TABLE_SCHEMA, choices=(TABLE_SCHEMA,))
    rows = [_rule(n) for n in root.tables("rules", min_count=1)]
    root.finish()
    seen: dict[str, int] = {}
    for i, row in enumerate(rows):
        if row is None:
            continue
        if row.id in seen:
            problems.add(f"rules[{i}].id", f"duplicate id {row.id!r} (also rules[{seen[row.id]}])")
        seen.setdefault(row.id, i)
    problems.raise_if_any(source)
    return ClearanceTable(tuple(rows))


def _rule(node: Node) -> ClearanceRule | None:
    values = {
        "id": node.string("id"),
        "standard": node.string("standard"),
        "clause": node.string("clause"),
        "kv_min": node.number("kv_min", min=0, max=MAX_KV, unit="kV"),
        "kv_max": node.number("kv_max", min=0, exclusive_min=True, max=MAX_KV,
                              expected=f"a voltage in kV, in (0, {MAX_KV:g}]"),
        "clearance_m": node.number("clearance_m", min=0, exclusive_min=True, max=1000,
                                   expected="a clearance in metres, in (0, 1000]"),
        "applies_to": node.string("applies_to", choices=APPLIES_TO),
        "source": node.string("source"),
        "verified": node.boolean("verified"),
        "status": node.string("status", choices=STATUSES),
        "direction": node.string("direction", "any", choices=DIRECTIONS),
        "classes": _classes(node),
    }
    node.finish()
    ok = None not in values.values()
    if values["kv_min"] is not None and values["kv_max"] is not None \
            and values["kv_min"] >= values["kv_max"]:
        node.fail("kv_max", f"a voltage above kv_min ({values['kv_min']:g} kV)", values["kv_max"])
        ok = False
    if values["verified"] is not None and values["status"] is not None \
            and values["verified"] != (values["status"] == "verified"):
        node.problems.add(node.key_path("verified"),
                          f"verified = {str(values['verified']).lower()} contradicts "
                          f"status {values['status']!r}")
        ok = False
    if values["applies_to"] == "zone" and values["classes"] == ():
        node.problems.add(node.key_path("classes"), "a zone rule names the hazard classes it bans")
        ok = False
    return ClearanceRule(**values) if ok else None


def _classes(node: Node) -> tuple[str, ...] | None:
    expected = "a list of hazard class names"
    present, value = node.raw("classes", [], expected)
    if not present:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
        node.fail("classes", expected, value)
        return None
    return tuple(value)


@dataclass(frozen=True)
class Thresholds:
    """The d_low thresholds of one hazard class: a level is entered below its threshold.

    ``verified`` is the selected rule's flag (False when no rule backs the thresholds);
    ``origins`` says per level where its value came from; ``notes`` carries what an operator must
    see (unverified rule, overrides below the rule, stricter unverified rules).
    """

    alarm_m: float
    warning_m: float
    notice_m: float
    rule_id: str | None
    verified: bool
    status: str
    origins: tuple[tuple[str, str], ...] = ()
    notes: tuple[str, ...] = ()

    def threshold(self, level: Level) -> float:
        return {Level.ALARM: self.alarm_m, Level.WARNING: self.warning_m,
                Level.NOTICE: self.notice_m}[level]

    @property
    def text(self) -> str:
        head = (f"ALARM {self.alarm_m:g} m, WARNING {self.warning_m:g} m, NOTICE {self.notice_m:g} m; "
                f"rule {self.rule_id or 'none'} ({self.status})")
        return "; ".join([head, *self.notes])


def thresholds_for(alarm: AlarmSection, table: ClearanceTable, voltage_kv: float,
                   hazard_class: str | None = None) -> Thresholds:
    """Thresholds for a hazard class on a line of ``voltage_kv``.

    ALARM = the selected rule's clearance, WARNING = ALARM + warning_margin_m,
    NOTICE = ALARM + notice_margin_m (widened to a verified zone rule for its classes, e.g. the
    300 m kite ban). Explicit values override, most specific first: ``alarm.by_class[class]``,
    then ``alarm.thresholds``; a level without an explicit value follows the effective ALARM.
    The result is made monotone (NOTICE >= WARNING >= ALARM) by raising the outer levels, never
    by lowering ALARM. With ``clearance_rule = "auto"`` and no rule for the voltage, an explicit
    alarm_m is enough; otherwise ConfigError.
    """
    levels = ("alarm_m", "warning_m", "notice_m")
    explicit: dict[str, tuple[float, str]] = {}
    per_class = alarm.by_class.get(hazard_class) if hazard_class is not None else None
    for key in levels:
        if getattr(alarm.thresholds, key) is not None:
            explicit[key] = (getattr(alarm.thresholds, key), f"alarm.thresholds.{key}")
        if per_class is not None and getattr(per_class, key) is not None:
            explicit[key] = (getattr(per_class, key), f"alarm.by_class.{hazard_class}.{key}")

    try:
        rule: ClearanceRule | None = table.select(voltage_kv, alarm.clearance_rule)
    except ConfigError:
        if alarm.clearance_rule != AUTO or "alarm_m" not in explicit:
            raise
        rule = None

    notes: list[str] = []
    origins: dict[str, str] = {}
    if "alarm_m" in explicit:
        alarm_m, origins["alarm_m"] = explicit["alarm_m"]
        if rule is not None and alarm_m < rule.clearance_m:
            notes.append(f"{origins['alarm_m']} = {alarm_m:g} m is below rule {rule.id}'s "
                         f"{rule.clearance_m:g} m")
    else:
        alarm_m, origins["alarm_m"] = rule.clearance_m, f"rule {rule.id}"

    def derived(key: str, margin_key: str) -> float:
        if key in explicit:
            value, origins[key] = explicit[key]
            return value
        origins[key] = f"alarm_m + alarm.{margin_key}"
        return alarm_m + getattr(alarm, margin_key)

    warning_m = derived("warning_m", "warning_margin_m")
    notice_m = derived("notice_m", "notice_margin_m")
    if "notice_m" not in explicit:
        for zone in table.zones(voltage_kv, hazard_class):
            if zone.clearance_m > notice_m:
                notice_m, origins["notice_m"] = zone.clearance_m, f"zone rule {zone.id}"
    if warning_m < alarm_m:
        notes.append(f"WARNING {warning_m:g} m raised to ALARM {alarm_m:g} m")
        warning_m = alarm_m
    if notice_m < warning_m:
        notes.append(f"NOTICE {notice_m:g} m raised to WARNING {warning_m:g} m")
        notice_m = warning_m

    if rule is None:
        status = f"no clearance rule covers {voltage_kv:g} kV: operator thresholds"
        notes.insert(0, "NOT BACKED BY A CLEARANCE RULE")
    else:
        status = rule.status
        if not rule.verified:
            notes.insert(0, f"UNVERIFIED RULE {rule.id} ({rule.status}): {rule.standard}, {rule.clause}")
        stricter = table.stricter_unchecked(voltage_kv, rule)
        if stricter:
            notes.append("unverified rules asking for more: "
                         + ", ".join(f"{r.id} {r.clearance_m:g} m" for r in stricter))
    return Thresholds(alarm_m=alarm_m, warning_m=warning_m, notice_m=notice_m,
                      rule_id=rule.id if rule else None, verified=bool(rule and rule.verified),
                      status=status, origins=tuple((k, origins[k]) for k in levels),
                      notes=tuple(notes))

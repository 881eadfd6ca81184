"""Clearance table: the shipped rows, rule selection per voltage, thresholds and their overrides."""
from __future__ import annotations

import copy
import tomllib

import pytest

from conftest import CONFIG_DIR
from pipeline.clearance import load_clearance_table, load_clearance_text, thresholds_for
from pipeline.events import Level
from pipeline.schema import ConfigError
from pipeline.unit_config import AlarmSection, ClassThresholds, unit_config_from_dict

TEXT = (CONFIG_DIR / "clearances.toml").read_text()
DATA = tomllib.loads(TEXT)


@pytest.fixture(scope="module")
def table():
    return load_clearance_table(DATA)


def test_shipped_rows_cite_sources_and_mark_unverified(table) -> None:
    assert len(table.rules) >= 40
    assert all(r.source.strip() and r.standard.strip() for r in table.rules)
    osha = [r for r in table.rules if r.id.startswith("osha-1926.1408-A")]
    assert [r.clearance_m for r in osha] == [3.05, 4.57, 6.10, 7.62, 10.67, 13.72]
    assert all(r.verified for r in osha)
    by_status = {r.status for r in table.rules if r.standard.startswith("GB 26859")}
    assert by_status == {"unverified"}
    assert not any(r.verified for r in table.rules if r.standard.startswith(("GB 6067", "JGJ 46")))
    assert "NOT EVERY ROW IS VERIFIED" in TEXT


@pytest.mark.parametrize("kv, rule_id, metres", [
    (110, "osha-1926.1408-A-200", 4.57),
    (220, "osha-1926.1408-A-350", 6.10),
    (500, "osha-1926.1408-A-500", 7.62),
    (50, "osha-1926.1408-A-50", 3.05),      # boundary: "up to 50 kV" includes 50
    (50.5, "osha-1926.1408-A-200", 4.57),
])
def test_auto_picks_the_largest_verified_equipment_clearance(table, kv, rule_id, metres) -> None:
    rule = table.select(kv)
    assert (rule.id, rule.clearance_m) == (rule_id, metres)


def test_auto_ignores_the_corridor_and_unverified_rows(table) -> None:
    # At 110 kV the verified corridor is 10 m and the unverified GB 26859 row is 5 m: neither is
    # an equipment clearance auto may use, so the ALARM threshold stays OSHA's 4.57 m.
    assert table.get("cn-dlss-art10-110").clearance_m == 10.0
    assert table.get("gb26859-2011-110").clearance_m == 5.0
    assert table.select(110).clearance_m == 4.57


def test_explicit_gb_rule(table) -> None:
    rule = table.select(220, "gb6067-1985-A2-220")
    assert (rule.clearance_m, rule.verified, rule.status) == (6.0, False, "secondary source")
    th = thresholds_for(AlarmSection(clearance_rule="gb26859-2011-110"), table, 110, "mobile_crane")
    assert (th.alarm_m, th.warning_m, th.notice_m) == (5.0, 7.0, 10.0)
    assert th.verified is False and th.rule_id == "gb26859-2011-110"
    assert "UNVERIFIED" in th.text


def test_unknown_rule_id_is_named(table) -> None:
    with pytest.raises(ConfigError) as exc:
        table.select(110, "gb6067-2099-A9")
    assert "alarm.clearance_rule" in str(exc.value) and "gb6067-2099-A9" in str(exc.value)


def test_rule_not_covering_the_voltage_is_refused(table) -> None:
    with pytest.raises(ConfigError, match=r"'osha-1926.1408-A-350'.*110 kV"):
        table.select(110, "osha-1926.1408-A-350")


def test_no_rule_over_1000_kv_unless_the_operator_sets_alarm_m(table) -> None:
    with pytest.raises(ConfigError, match="1100 kV"):
        thresholds_for(AlarmSection(), table, 1100, None)
    th = thresholds_for(AlarmSection(thresholds=ClassThresholds(alarm_m=20.0)), table, 1100, None)
    assert (th.alarm_m, th.rule_id, th.verified) == (20.0, None, False)


@pytest.mark.parametrize("mutate, path", [
    (lambda d: d["rules"][3].update(kv_max=10), "rules[3].kv_max"),
    (lambda d: d["rules"][0].update(clearance_m=-1), "rules[0].clearance_m"),
    (lambda d: d["rules"][2].pop("source"), "rules[2].source"),
    (lambda d: d["rules"][5].update(verified=True, status="unverified"), "rules[5].verified"),
    (lambda d: d["rules"][1].update(applies_to="crane"), "rules[1].applies_to"),
    (lambda d: d["rules"][4].update(kv_maxx=3), "rules[4].kv_maxx"),
    (lambda d: d["rules"][6].update(id=d["rules"][0]["id"]), "rules[6].id"),
])
def test_malformed_row_error_names_the_key(mutate, path) -> None:
    data = copy.deepcopy(DATA)
    mutate(data)
    with pytest.raises(ConfigError) as exc:
        load_clearance_table(data, "clearances.toml")
    assert path in str(exc.value)


def test_invalid_toml_text_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_clearance_text("[[rules]\nid = 1", "clearances.toml")


def test_thresholds_from_rule_and_margins(table) -> None:
    th = thresholds_for(AlarmSection(warning_margin_m=2.0, notice_margin_m=5.0), table, 110, "mobile_crane")
    assert (th.alarm_m, th.warning_m, th.notice_m) == (4.57, pytest.approx(6.57), pytest.approx(9.57))
    assert th.verified and th.rule_id == "osha-1926.1408-A-200"
    assert th.threshold(Level.WARNING) == th.warning_m
    # stricter unverified rows stay visible to the operator
    assert "gb26859-2011-110" in th.text


def test_unit_then_class_overrides_and_derived_levels(table) -> None:
    alarm = AlarmSection(thresholds=ClassThresholds(alarm_m=5.0, notice_m=12.0),
                         by_class={"person": ClassThresholds(alarm_m=3.0)})
    crane = thresholds_for(alarm, table, 110, "mobile_crane")
    assert (crane.alarm_m, crane.warning_m, crane.notice_m) == (5.0, 7.0, 12.0)
    person = thresholds_for(alarm, table, 110, "person")
    assert (person.alarm_m, person.warning_m, person.notice_m) == (3.0, 5.0, 12.0)
    assert dict(person.origins)["alarm_m"] == "alarm.by_class.person.alarm_m"
    assert any("below rule" in n for n in person.notes)


def test_overrides_never_leave_levels_out_of_order(table) -> None:
    alarm = AlarmSection(thresholds=ClassThresholds(warning_m=6.0), by_class={"crane": ClassThresholds(alarm_m=8.0)})
    th = thresholds_for(alarm, table, 110, "crane")
    assert th.alarm_m == 8.0 and th.warning_m == 8.0 and th.notice_m >= th.warning_m


def test_kite_ban_widens_notice_only_for_kites(table) -> None:
    kite = thresholds_for(AlarmSection(), table, 110, "kite")
    crane = thresholds_for(AlarmSection(), table, 110, "mobile_crane")
    assert kite.notice_m == 300.0 and kite.alarm_m == crane.alarm_m == 4.57
    assert crane.notice_m == pytest.approx(9.57)


def test_alarm_section_from_unit_config_feeds_thresholds(table) -> None:
    cfg = unit_config_from_dict({"unit": {"site": "s.toml", "state_dir": "/tmp/x"},
                                 "alarm": {"clearance_rule": "gb6067.1-2010-220",
                                           "by_class": {"person": {"alarm_m": 7.0}}}})
    th = thresholds_for(cfg.alarm, table, 220, "person")
    assert th.alarm_m == 7.0 and th.rule_id == "gb6067.1-2010-220" and not th.verified

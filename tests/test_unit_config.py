"""Unit config: every key validated with an error that names it; layering keeps provenance."""
from __future__ import annotations

import copy
import tomllib

import pytest

from pipeline.schema import ConfigError
from pipeline.unit_config import (Layer, check_live_keys, leaves, nested, unit_config_from_dict,
                                  unit_config_from_layers)

from conftest import CONFIG_DIR

DEFAULT = tomllib.loads((CONFIG_DIR / "default.toml").read_text())


def set_path(data: dict, dotted: str, value) -> dict:
    out = copy.deepcopy(data)
    cursor = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        cursor = cursor[p]
    cursor[parts[-1]] = value
    return out


def del_path(data: dict, dotted: str) -> dict:
    out = copy.deepcopy(data)
    cursor = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        cursor = cursor[p]
    del cursor[parts[-1]]
    return out


def error_text(data: dict) -> str:
    with pytest.raises(ConfigError) as exc:
        unit_config_from_dict(data)
    return str(exc.value)


def test_bundled_default_is_valid():
    cfg = unit_config_from_dict(DEFAULT)
    assert cfg.unit.site.endswith("span_110kv.toml")
    assert cfg.alarm.raise_s == 0.5 and cfg.links.zenoh.scouting is False


@pytest.mark.parametrize("key", ["unit.site", "unit.state_dir"])
def test_missing_required_key_is_named(key):
    assert key in error_text(del_path(DEFAULT, key))


def test_missing_required_table_is_named():
    assert "unit: required table is missing" in error_text(del_path(DEFAULT, "unit"))


def wrong_type_for(value):
    if isinstance(value, bool):
        return "yes"
    if isinstance(value, (int, float)):
        return "fast"
    if isinstance(value, str):
        return 42
    if isinstance(value, list):
        return 3
    raise AssertionError(value)


@pytest.mark.parametrize("key", [k for k, _ in leaves(DEFAULT)])
def test_every_wrong_type_is_named(key):
    value = dict(leaves(DEFAULT))[key]
    text = error_text(set_path(DEFAULT, key, wrong_type_for(value)))
    assert key + ":" in text, text


NUMERIC = [k for k, v in leaves(DEFAULT) if isinstance(v, (int, float)) and not isinstance(v, bool)]


@pytest.mark.parametrize("key", NUMERIC)
@pytest.mark.parametrize("bad", [-1e9, 1e9])
def test_every_out_of_range_number_is_named(key, bad):
    text = error_text(set_path(DEFAULT, key, bad))
    assert key + ":" in text, text


@pytest.mark.parametrize("key,value", [
    ("source.kind", "gopro"), ("links.zenoh.mode", "router"), ("links.modbus_rtu.parity", "X"),
    ("unit.log_level", "loud"), ("links.zenoh.connect", ["127.0.0.1:7447"]),
])
def test_bad_choices_are_named(key, value):
    assert key + ":" in error_text(set_path(DEFAULT, key, value))


def test_unknown_keys_are_reported_not_ignored():
    text = error_text(set_path(DEFAULT, "alarm.raise_secs", 1.0))
    assert "alarm.raise_secs: unknown key" in text
    assert "nope: unknown key" in error_text({**DEFAULT, "nope": 1})


def test_all_problems_reported_at_once():
    data = set_path(set_path(DEFAULT, "alarm.k_sigma", -1), "links.modbus_tcp.port", 70000)
    exc = pytest.raises(ConfigError, unit_config_from_dict, data).value
    assert len(exc.problems) == 2


def test_threshold_order_is_checked():
    data = set_path(DEFAULT, "alarm.thresholds", {"alarm_m": 6.0, "warning_m": 5.0})
    assert "alarm.thresholds.warning_m" in error_text(data)
    ok = set_path(DEFAULT, "alarm.by_class", {"person": {"alarm_m": 2.0, "notice_m": 6.0}})
    assert unit_config_from_dict(ok).alarm.by_class["person"].alarm_m == 2.0


def test_tls_needs_its_ca():
    data = set_path(DEFAULT, "links.zenoh.tls", {"enabled": True})
    assert "links.zenoh.tls.root_ca" in error_text(data)


def test_layers_record_where_each_value_came_from():
    overrides = nested({"alarm.raise_s": 1.5})
    cfg, origin = unit_config_from_layers([Layer("file", DEFAULT), Layer("override", overrides)])
    assert cfg.alarm.raise_s == 1.5 and origin["alarm.raise_s"] == "override"
    assert origin["alarm.clear_s"] == "file"
    assert origin["storage.snapshot_keep"] == "file"
    minimal = {"unit": {"site": "s.toml", "state_dir": "/tmp/x"}}
    _, origin2 = unit_config_from_layers([Layer("file", minimal)])
    assert origin2["alarm.raise_s"] == "default" and origin2["unit.site"] == "file"


def test_remote_changes_limited_to_live_keys():
    check_live_keys(nested({"alarm.raise_s": 1.0}))
    with pytest.raises(ConfigError, match="unit.state_dir: cannot be changed remotely"):
        check_live_keys(nested({"unit.state_dir": "/tmp"}))

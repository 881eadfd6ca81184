"""The config store: one change path, atomic persistence, provenance, and a bad override file
that never stops the unit."""
from __future__ import annotations

import json
import os
import random
import signal
import time
from pathlib import Path

import pytest

from storage.atomic_file import atomic_write_text
from comms.config_store import ConfigStore, read_toml
from pipeline.schema import ConfigError

from conftest import CONFIG_DIR


@pytest.fixture
def unit_config(tmp_path: Path) -> Path:
    text = (CONFIG_DIR / "default.toml").read_text()
    text = text.replace('site = "sites/span_110kv.toml"', f'site = "{CONFIG_DIR / "sites/span_110kv.toml"}"')
    text = text.replace('state_dir = "/var/lib/towerwatch"', 'state_dir = "state"')
    path = tmp_path / "unit.toml"
    path.write_text(text)
    return path


def test_loads_bundled_config_and_site(unit_config: Path):
    store = ConfigStore(unit_config)
    assert store.state_dir == unit_config.parent / "state"
    assert store.site().site_id == "demo-110"
    assert store.origin["alarm.raise_s"].startswith("file ")


def test_apply_validates_persists_and_audits(unit_config: Path):
    store = ConfigStore(unit_config)
    seen = []
    store.on_change(lambda cfg, change: seen.append((cfg.alarm.raise_s, change.source)))
    change = store.apply({"alarm.raise_s": 1.25}, source="zenoh")
    assert change.changes == {"alarm.raise_s": (0.5, 1.25)}
    assert seen == [(1.25, "zenoh")]
    assert json.loads(store.overrides_path.read_text()) == {"alarm": {"raise_s": 1.25}}
    audit = [json.loads(line) for line in store.audit_path.read_text().splitlines()]
    assert audit[-1]["source"] == "zenoh" and audit[-1]["changes"]["alarm.raise_s"] == {"old": 0.5, "new": 1.25}
    again = ConfigStore(unit_config)
    assert again.config.alarm.raise_s == 1.25
    assert again.origin["alarm.raise_s"].startswith("override ")
    assert "raise_s = 0.5" in unit_config.read_text(), "the operator's file is never rewritten"


@pytest.mark.parametrize("changes,key", [
    ({"alarm.raise_s": -1}, "alarm.raise_s"),
    ({"alarm.raise_s": "soon"}, "alarm.raise_s"),
    ({"alarm.bogus": 1}, "alarm.bogus"),
    ({"unit.state_dir": "/tmp"}, "unit.state_dir"),
    ({"alarm.thresholds.alarm_m": 8, "alarm.thresholds.warning_m": 3}, "alarm.thresholds.warning_m"),
])
def test_invalid_change_changes_nothing(unit_config: Path, changes, key):
    store = ConfigStore(unit_config)
    store.apply({"alarm.clear_s": 4.0}, source="setup")
    before = store.overrides_path.read_bytes()
    with pytest.raises(ConfigError) as exc:
        store.apply(changes, source="test")
    assert key in str(exc.value)
    assert store.overrides_path.read_bytes() == before
    assert store.config.alarm.clear_s == 4.0 and store.config.alarm.raise_s == 0.5


def test_corrupt_override_file_is_set_aside_not_fatal(unit_config: Path):
    state = unit_config.parent / "state"
    state.mkdir()
    (state / "overrides.json").write_text('{"alarm": {"raise_s": ')
    store = ConfigStore(unit_config)
    assert store.config.alarm.raise_s == 0.5
    assert store.warnings and "overrides.json" in store.warnings[0]
    assert list(state.glob("overrides.rejected-*.json"))


def test_missing_and_malformed_files_are_named(tmp_path: Path):
    with pytest.raises(ConfigError, match="nothere.toml: file not found"):
        read_toml(tmp_path / "nothere.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[unit\nsite=")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        read_toml(bad)


def _payload(i: int) -> dict:
    value = 1.0 + (i % 2)
    return {f"alarm.by_class.class{k}.alarm_m": value + k * 0.01 for k in range(60)} | {"alarm.raise_s": value}


def test_override_write_killed_at_random_points_never_leaves_a_broken_file(unit_config: Path):
    """200 writer processes SIGKILLed at random moments: the file is always the old or a new
    complete version, and a fresh store loads it without complaint."""
    rng = random.Random(7)
    valid = {1.0, 2.0}
    store = ConfigStore(unit_config)
    store.apply(_payload(0), source="kill-test")   # a complete version exists before the first kill
    for attempt in range(200):
        pid = os.fork()
        if pid == 0:  # child: write forever until killed
            try:
                child = ConfigStore(unit_config)
                i = attempt
                while True:
                    child.apply(_payload(i), source="kill-test")
                    i += 1
            finally:
                os._exit(0)
        time.sleep(rng.uniform(0.0, 0.03))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        if store.overrides_path.exists():
            data = json.loads(store.overrides_path.read_text())
            assert data["alarm"]["raise_s"] in valid
            classes = data["alarm"]["by_class"]
            assert len(classes) == 60 and len({round(v["alarm_m"] - int(v["alarm_m"]) , 2) for v in classes.values()}) == 60
    fresh = ConfigStore(unit_config)
    assert not fresh.warnings
    assert fresh.config.alarm.raise_s in valid
    assert not [p for p in store.state_dir.iterdir() if p.suffix == ".tmp"], \
        "temp files of killed writers are cleaned at start-up"


def test_atomic_write_replaces_whole_file(tmp_path: Path):
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


# -- every check before the save; quarantine at start-up; faults instead of log lines -------------
BAD_RULES = [
    ({"alarm.clearance_rule": "no-such-rule"}, "unknown clearance rule"),
    ({"alarm.clearance_rule": "osha-1926.1408-A-500"}, "not this line's 110 kV"),  # 350-500 kV row
    ({"alarm": {"clearance_rule": "no-such-rule", "by_class": {"person": {"alarm_m": 3.0}}}},
     "unknown clearance rule"),
]


@pytest.mark.parametrize("changes,reason", BAD_RULES)
def test_a_rule_the_thresholds_cannot_use_is_refused_before_the_save(unit_config: Path, changes, reason):
    """The schema accepts any rule name; the clearance selection runs inside validation, so the
    change is refused with the key named and nothing is written, audited or applied."""
    store = ConfigStore(unit_config)
    store.apply({"alarm.clear_s": 4.0}, source="setup")
    seen = []
    store.on_change(lambda cfg, change: seen.append(change))
    files = store.overrides_path.read_bytes(), store.audit_path.read_bytes()
    with pytest.raises(ConfigError) as exc:
        store.apply(changes, source="zenoh")
    assert "alarm.clearance_rule" in str(exc.value) and reason in str(exc.value)
    assert (store.overrides_path.read_bytes(), store.audit_path.read_bytes()) == files
    assert store.config.alarm.clearance_rule == "auto" and seen == []
    assert ConfigStore(unit_config).faults() == [], "the next start is clean"


def test_a_rule_that_serves_the_line_is_accepted(unit_config: Path):
    store = ConfigStore(unit_config)
    store.apply({"alarm.clearance_rule": "osha-1926.1408-A-200"}, source="zenoh")
    assert ConfigStore(unit_config).config.alarm.clearance_rule == "osha-1926.1408-A-200"


def test_a_registered_check_refuses_before_anything_is_written(unit_config: Path):
    store = ConfigStore(unit_config)

    def listener_check(cfg):
        if cfg.alarm.raise_s > 5:
            raise ConfigError([f"alarm.raise_s: the policy refuses {cfg.alarm.raise_s:g} s"])
    store.add_check(listener_check)
    with pytest.raises(ConfigError, match="alarm.raise_s: the policy refuses 7 s"):
        store.apply({"alarm.raise_s": 7.0}, source="modbus-tcp")
    assert not store.overrides_path.exists() and not store.audit_path.exists()

    def broken_check(cfg):
        raise RuntimeError("boom")
    store.add_check(broken_check, "broken")
    with pytest.raises(ConfigError, match="broken: check failed: RuntimeError: boom"):
        store.apply({"alarm.raise_s": 1.0}, source="zenoh")
    assert not store.overrides_path.exists(), "a check that cannot judge refuses"


def poison(unit_config: Path, overrides: dict) -> bytes:
    state = unit_config.parent / "state"
    state.mkdir(exist_ok=True)
    raw = json.dumps(overrides).encode()
    (state / "overrides.json").write_bytes(raw)
    return raw


def test_poisoned_overrides_are_quarantined_with_their_reason(unit_config: Path):
    raw = poison(unit_config, {"alarm": {"clearance_rule": "no-such-rule", "raise_s": 2.0}})
    store = ConfigStore(unit_config)
    assert store.config.alarm.clearance_rule == "auto" and store.config.alarm.raise_s == 0.5, \
        "runs on the operator's file"
    assert not store.overrides_path.exists() and store.overrides == {}
    (q,) = store.quarantined()
    assert q.path.name.startswith("overrides.rejected-") and q.path.suffix == ".json"
    assert q.path.read_bytes() == raw, "kept byte for byte as evidence"
    assert "alarm.clearance_rule" in q.reason and "unknown clearance rule" in q.reason
    reason_file = q.path.with_suffix(".reason").read_text()
    assert "alarm.clearance_rule" in reason_file and "towerwatch config clear-quarantine" in reason_file
    assert store.faults() == ["CONFIG_QUARANTINED"]
    assert store.status()["quarantined"][0]["file"] == str(q.path)
    audit = json.loads(store.audit_path.read_text().splitlines()[-1])
    assert audit["event"] == "quarantined" and "alarm.clearance_rule" in audit["reason"]
    # the fault outlives restarts until an operator clears it
    again = ConfigStore(unit_config)
    assert again.faults() == ["CONFIG_QUARANTINED"] and len(again.quarantined()) == 1
    moved = again.clear_quarantine()
    assert sorted(p.name for p in moved) == sorted([q.path.name, q.path.with_suffix(".reason").name])
    assert all(p.parent.name == "rejected" and p.exists() for p in moved)
    assert again.faults() == [] and store.faults() == [], "a running unit sees the clear too"
    assert ConfigStore(unit_config).faults() == []


def test_schema_invalid_and_legacy_quarantined_files_count(unit_config: Path):
    poison(unit_config, {"alarm": {"raise_s": -1}})
    store = ConfigStore(unit_config)
    assert store.faults() == ["CONFIG_QUARANTINED"] and "alarm.raise_s" in store.quarantined()[0].reason
    legacy = store.state_dir / "overrides.json.rejected-1700000000"
    legacy.write_text("{}")
    assert len(store.quarantined()) == 2
    store.clear_quarantine()
    assert store.faults() == [] and (store.state_dir / "rejected" / legacy.name).exists()


def test_two_quarantines_in_one_second_keep_both(unit_config: Path):
    poison(unit_config, {"alarm": {"clearance_rule": "a"}})
    ConfigStore(unit_config)
    poison(unit_config, {"alarm": {"clearance_rule": "b"}})
    store = ConfigStore(unit_config)
    reasons = sorted(q.reason for q in store.quarantined())
    assert len(reasons) == 2 and "'a'" in reasons[0] and "'b'" in reasons[1]


def test_no_quarantine_when_the_operators_file_fails_the_same_checks(unit_config: Path):
    """Then the fault is the operator's, not the remote change's: the overrides stay."""
    unit_config.write_text(unit_config.read_text().replace('clearance_rule = "auto"',
                                                           'clearance_rule = "no-such-rule"'))
    assert 'clearance_rule = "no-such-rule"' in unit_config.read_text()
    poison(unit_config, {"alarm": {"raise_s": 2.0}})
    store = ConfigStore(unit_config)
    assert store.overrides_path.exists() and store.quarantined() == []
    assert any("alarm.clearance_rule" in w for w in store.warnings)


def test_recheck_quarantines_what_a_later_check_refuses(unit_config: Path):
    poison(unit_config, {"alarm": {"raise_s": 9.0}})
    store = ConfigStore(unit_config)
    assert store.config.alarm.raise_s == 9.0

    def policy(cfg):
        if cfg.alarm.raise_s >= 5:
            raise ConfigError(["alarm.raise_s: too slow for the policy"])
    store.add_check(policy)
    assert store.recheck() is True
    assert store.config.alarm.raise_s == 0.5 and store.faults() == ["CONFIG_QUARANTINED"]
    assert "too slow" in store.quarantined()[0].reason
    assert store.recheck() is False


def test_a_listener_failing_after_the_save_is_the_fault_config_not_applied(unit_config: Path):
    store = ConfigStore(unit_config)
    calls = []

    def flaky(cfg, change):
        calls.append(cfg.alarm.raise_s)
        if cfg.alarm.raise_s == 2.0:
            raise RuntimeError("policy would not take it")
    store.on_change(flaky)
    store.apply({"alarm.raise_s": 2.0}, source="zenoh")
    assert json.loads(store.overrides_path.read_text()) == {"alarm": {"raise_s": 2.0}}, "saved"
    assert store.faults() == ["CONFIG_NOT_APPLIED"]
    assert "policy would not take it" in store.status()["not_applied"][0]
    store.apply({"alarm.raise_s": 1.0}, source="zenoh")
    assert calls == [2.0, 1.0] and store.faults() == [], "cleared by a change that applies"

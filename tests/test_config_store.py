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

from comms.atomic_file import atomic_write_text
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
    assert list(state.glob("overrides.json.rejected-*"))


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

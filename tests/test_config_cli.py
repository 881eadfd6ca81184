"""`towerwatch config check|show` as an operator runs it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from firmware_host import cli

from conftest import CONFIG_DIR


def write_config(tmp_path: Path, **replace: str) -> Path:
    text = (CONFIG_DIR / "default.toml").read_text()
    text = text.replace('site = "sites/span_110kv.toml"', f'site = "{CONFIG_DIR / "sites/span_110kv.toml"}"')
    text = text.replace('state_dir = "/var/lib/towerwatch"', f'state_dir = "{tmp_path / "state"}"')
    text = text.replace('"../models/', f'"{CONFIG_DIR.parent / "models"}/')  # config check opens them
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "unit.toml"
    path.write_text(text)
    return path


def test_check_ok(tmp_path, capsys):
    assert cli.main(["config", "check", "--config", str(write_config(tmp_path))]) == 0
    out = capsys.readouterr().out
    assert "config OK" in out and "demo-110/cam01, 110 kV, 2 towers, 4 conductors" in out
    assert "thresholds [all classes]: ALARM 4.57 m" in out  # OSHA Table A, > 50 to 200 kV


def test_check_names_the_bad_key_and_exits_nonzero(tmp_path, capsys):
    path = write_config(tmp_path, **{"raise_s = 0.5": "raise_s = -1"})
    assert cli.main(["config", "check", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "alarm.raise_s: expected a number in [0, 60] seconds, got -1" in err


def test_check_reports_a_bad_site(tmp_path, capsys):
    site = tmp_path / "site.toml"
    site.write_text((CONFIG_DIR / "sites/span_110kv.toml").read_text().replace("height = 29.0", "height = -3", 1))
    path = write_config(tmp_path)
    path.write_text(path.read_text().replace(str(CONFIG_DIR / "sites/span_110kv.toml"), str(site)))
    assert cli.main(["config", "check", "--config", str(path)]) == 2
    assert "towers[0].height: expected a positive number of metres, got -3" in capsys.readouterr().err


def test_show_marks_where_values_came_from(tmp_path, capsys):
    path = write_config(tmp_path)
    state = tmp_path / "state"
    state.mkdir()
    (state / "overrides.json").write_text(json.dumps({"alarm": {"clear_s": 5.0}}))
    assert cli.main(["config", "show", "--config", str(path)]) == 0
    lines = {line.split("=")[0].strip(): line for line in capsys.readouterr().out.splitlines() if "=" in line}
    assert "5.0" in lines["alarm.clear_s"] and "# override" in lines["alarm.clear_s"]
    assert "# file" in lines["alarm.raise_s"]
    assert "# default" in lines["alarm.thresholds.alarm_m"]


def test_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("towerwatch")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "firmware_host.cli"]
    out = subprocess.run(cmd + ["config", "check", "--json", "--config", str(write_config(tmp_path))],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["site"]["site_id"] == "demo-110"


def test_check_reports_a_quarantine_and_clear_quarantine_ends_it(tmp_path, capsys):
    from comms.config_store import ConfigStore
    path = write_config(tmp_path)
    state = tmp_path / "state"
    state.mkdir()
    poisoned = json.dumps({"alarm": {"clearance_rule": "no-such-rule"}})
    (state / "overrides.json").write_text(poisoned)
    assert cli.main(["config", "check", "--config", str(path)]) == 0, "runs on the operator's file"
    out = capsys.readouterr().out
    assert "thresholds [all classes]: ALARM 4.57 m" in out
    assert "warning:" in out and "alarm.clearance_rule" in out and "would be quarantined" in out
    # check only looks: a live unit's state folder is not touched
    assert (state / "overrides.json").read_text() == poisoned and not list(state.glob("overrides.rejected-*"))
    ConfigStore(path)                                   # the unit starting: it quarantines
    assert cli.main(["config", "check", "--config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "CONFIG_QUARANTINED" in out and "clear-quarantine" in out, "told until an operator clears it"
    (aside,) = state.glob("overrides.rejected-*.json")
    assert cli.main(["config", "clear-quarantine", "--config", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"cleared: {aside.name}" in out and "alarm.clearance_rule" in out
    assert not list(state.glob("overrides.rejected-*")) and (state / "rejected" / aside.name).exists()
    assert cli.main(["config", "check", "--config", str(path)]) == 0
    assert "CONFIG_QUARANTINED" not in capsys.readouterr().out
    assert cli.main(["config", "clear-quarantine", "--config", str(path)]) == 0
    assert "nothing quarantined" in capsys.readouterr().out


def test_check_opens_the_models_and_fails_on_a_missing_one(tmp_path, capsys):
    """`config check` opens every model it names; a detector path that does not exist is a
    config error naming the key, not "config OK"."""
    good = write_config(tmp_path)
    assert cli.main(["config", "check", "--config", str(good)]) == 0
    assert "model OK:  models.detector:" in capsys.readouterr().out
    text = good.read_text()
    detector_line = next(l for l in text.splitlines() if l.startswith("detector = "))
    good.write_text(text.replace(detector_line, f'detector = "{tmp_path / "nope.json"}"'))
    assert cli.main(["config", "check", "--config", str(good)]) == 2
    captured = capsys.readouterr()
    assert "config OK" not in captured.out
    assert "models.detector:" in captured.err and "nope.json" in captured.err
    assert "manifest not found" in captured.err

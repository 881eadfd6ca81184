"""systemd/: the unit verifies and scores ≤ 2.0 on `systemd-analyze security --offline`, it
carries the settings the daemon relies on, and install.sh parses and dry-runs cleanly."""
from __future__ import annotations

import configparser
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "towerwatch.service"
RULES = REPO / "systemd" / "99-towerwatch-oak.rules"
INSTALL = REPO / "systemd" / "install.sh"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def unit_values() -> dict[str, list[str]]:
    """[Service]/[Unit]/[Install] keys → all their values (systemd allows repeats)."""
    values: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line[0] in "#;[" or "=" not in line:
            continue
        key, _, value = line.partition("=")
        values.setdefault(key.strip(), []).append(value.strip())
    return values


def unit_with_local_exec(tmp_path: Path) -> Path:
    """The unit with ExecStart pointed at an executable that exists here (verify checks it)."""
    exe = Path(sys.executable).parent / "towerwatch"
    if not exe.exists():
        exe = tmp_path / "towerwatch"
        exe.write_text("#!/bin/sh\nexit 0\n")
        exe.chmod(0o755)
    text = re.sub(r"(?m)^ExecStart=/opt/towerwatch/venv/bin/towerwatch",
                  f"ExecStart={exe}", UNIT.read_text())
    assert str(exe) in text
    out = tmp_path / "towerwatch.service"
    out.write_text(text)
    return out


@needs_analyze
def test_systemd_analyze_verify_passes(tmp_path):
    unit = unit_with_local_exec(tmp_path)
    r = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    complaints = [ln for ln in (r.stdout + r.stderr).splitlines()
                  if "towerwatch" in ln and ln.strip()]
    assert r.returncode == 0, r.stdout + r.stderr
    assert complaints == [], "\n".join(complaints)


@needs_analyze
def test_security_exposure_at_most_2_0(tmp_path):
    unit = unit_with_local_exec(tmp_path)
    r = subprocess.run([ANALYZE, "security", "--offline=true", str(unit)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout + r.stderr)
    assert m, r.stdout[-2000:] + r.stderr
    score = float(m.group(1))
    print(f"systemd-analyze security --offline=true: {score}")
    assert score <= 2.0, r.stdout


def test_unit_has_what_the_daemon_relies_on():
    v = unit_values()
    one = {k: vals[-1] for k, vals in v.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert int(one["WatchdogSec"]) >= 10 and one["Restart"] == "on-failure"
    assert one["ExecStart"] == "/opt/towerwatch/venv/bin/towerwatch run --config /etc/towerwatch/unit.toml"
    assert one["User"] == one["Group"] == "towerwatch" and "dialout" in one["SupplementaryGroups"]
    assert one["StateDirectory"] == "towerwatch" and one["LogsDirectory"] == "towerwatch"
    for key, want in [("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                      ("NoNewPrivileges", "yes"), ("DevicePolicy", "closed")]:
        assert one[key] == want, key
    assert one["CapabilityBoundingSet"] == one["AmbientCapabilities"] == "CAP_NET_BIND_SERVICE"
    assert set(v["DeviceAllow"]) == {"char-usb_device rw", "char-ttyUSB rw", "char-ttyACM rw"}
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6",
                                                          "AF_NETLINK"}
    assert "@system-service" in v["SystemCallFilter"]
    assert "DEPTHAI_TELEMETRY=0" in one["Environment"].split()
    assert one["MemoryMax"].endswith("M") and one["WantedBy"] == "multi-user.target"


def test_udev_rule_gives_the_oak_to_the_service_group():
    rules = [ln for ln in RULES.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(rules) == 1
    rule = rules[0]
    assert 'SUBSYSTEM=="usb"' in rule and 'ATTRS{idVendor}=="03e7"' in rule
    assert 'GROUP="towerwatch"' in rule and 'MODE="0660"' in rule


def test_install_script_parses_and_dry_runs(tmp_path):
    subprocess.run(["bash", "-n", str(INSTALL)], check=True, timeout=30)
    assert os.access(INSTALL, os.X_OK)
    r = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", str(tmp_path / "opt")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "dry run" in out and not (tmp_path / "opt").exists()
    for expected in ("venv", "/etc/towerwatch", "towerwatch.service",
                     "99-towerwatch-oak.rules", "systemctl enable towerwatch.service"):
        assert expected in out, expected
    assert ("useradd --system" in out) or ("user towerwatch exists" in out)
    assert "dialout" in out
    assert f"--constraint {REPO / 'constraints.txt'}" in out     # the tested library versions
    again = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", str(tmp_path / "opt")],
                           capture_output=True, text=True, timeout=60)
    assert again.stdout == out                         # a dry run changes nothing
    bad = subprocess.run(["bash", str(INSTALL), "--bogus"], capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 2 and "unknown option" in bad.stderr

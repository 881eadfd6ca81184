"""The product path (bundled models, default config) on short twin recordings, in the routine run:
the hazard in view is detected and ranged, and a short negative raises no ALARM. Loose bounds:
the held-out suite (config/eval/heldout.toml) is where accuracy is measured; this catches a
bundle, manifest or pipeline change that blinds the unit."""
from __future__ import annotations

import json
from pathlib import Path

from firmware_host import cli
from sim.scenario import load
from sim.twin import Twin


def product_run(tmp: Path, scenario: str, seed: int, frames: int, capsys) -> dict:
    rec = tmp / scenario
    Twin(load(scenario), seed=seed, size=(640, 360)).write(rec, frames=frames)
    out = tmp / f"{scenario}-out"
    assert cli.main(["replay", str(rec), "--out", str(out), "--no-video"]) == 0
    capsys.readouterr()
    assert cli.main(["eval", str(rec), "--results", str(out), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_bundled_models_detect_and_range_a_crane(tmp_path, capsys):
    s = product_run(tmp_path, "crane_breach", 9003, 60, capsys)
    d = s["distance"]
    assert d["n"] >= 20, "the crane is in view in the first 6 s"
    assert d["coverage"] >= 0.7, d
    assert d["abs_error_m"]["median"] < 5.0, d["abs_error_m"]
    assert s["detection"]["alarmable_recall"] >= 0.7


def test_the_bundled_models_raise_no_alarm_on_a_short_negative(tmp_path, capsys):
    s = product_run(tmp_path, "people_under_line", 9004, 50, capsys)
    assert s["alarms"]["alarm_entries"] == 0, s["alarms"]
    assert s["alarms"]["over_alarm_s"] == 0.0

"""`towerwatch replay` and `towerwatch eval` on twin recordings, as an engineer runs them."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from firmware_host import cli
from sim.scenario import load
from sim.twin import Twin


def record(tmp: Path, scenario: str, size=(320, 180), frames=None, seed=2) -> Path:
    out = tmp / scenario
    Twin(load(scenario), seed=seed, size=size).write(out, frames=frames, with_depth=True)
    return out


def replay_and_eval(rec: Path, out: Path, capsys, *extra: str) -> dict:
    assert cli.main(["replay", str(rec), "--out", str(out), *extra]) == 0
    capsys.readouterr()
    assert cli.main(["eval", str(rec), "--results", str(out), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_replay_writes_everything_and_eval_reads_it(tmp_path, capsys):
    rec = record(tmp_path, "excavator_pass", frames=30)
    out = tmp_path / "out"
    score = replay_and_eval(rec, out, capsys, "--oracle-boxes", "--oracle-depth")
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 30 and all("stage_ms" in r and "objects" in r for r in rows)
    assert any(o.get("nearest") for r in rows for o in r["objects"])
    chart = cv2.imread(str(out / "distance.png"))
    assert chart is not None and chart.shape[0] > 100
    video = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    for key in ("distance", "alarms", "detection"):
        assert key in score
    assert {"n", "coverage", "abs_error_m", "near_threshold", "by_range"} <= set(score["distance"])
    assert {"breaches", "alarmed_within_1s", "missed_breach_s", "over_alarm_s", "false_alarm_entries",
            "false_alarms_per_hour", "confusion"} <= set(score["alarms"])
    assert score["detection"]["recall"] == 1.0  # oracle boxes
    assert score["distance"]["coverage"] > 0.9   # oracle boxes and depth range what is in view


def test_replay_refuses_a_missing_recording(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "nope" in capsys.readouterr().err


def test_oracle_depth_needs_depth_in_the_recording(tmp_path, capsys):
    rec = tmp_path / "nodepth"
    Twin(load("excavator_pass"), seed=1, size=(320, 180)).write(rec, frames=3, with_depth=False)
    with pytest.raises(ValueError, match="needs a recording with depth"):
        cli.main(["replay", str(rec), "--out", str(tmp_path / "o"), "--oracle-boxes", "--oracle-depth", "--no-video"])


@pytest.mark.slow
def test_crane_breach_alarms_in_time_and_clears(tmp_path, capsys):
    rec = record(tmp_path, "crane_breach", size=(640, 360))
    score = replay_and_eval(rec, tmp_path / "out", capsys, "--oracle-boxes", "--oracle-depth", "--no-video")
    a = score["alarms"]
    print(json.dumps(score, indent=1))
    assert a["breaches"] >= 1 and a["alarmed_within_1s"] == a["breaches"]
    assert a["false_alarm_entries"] == 0
    events = [json.loads(x) for x in (tmp_path / "out" / "events.jsonl").read_text().splitlines()]
    unit = [e for e in events if e["scope"] == "unit"]
    assert unit[-1]["level"] != "ALARM", "the alarm clears after the crane retracts"


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["birds_flyby", "crane_safe_work", "traffic_far"])
def test_negative_scenarios_raise_no_alarm(tmp_path, capsys, scenario):
    rec = record(tmp_path, scenario, size=(640, 360))
    score = replay_and_eval(rec, tmp_path / "out", capsys, "--oracle-boxes", "--oracle-depth", "--no-video")
    print(scenario, json.dumps(score["alarms"]))
    assert score["alarms"]["alarm_entries"] == 0 and score["alarms"]["over_alarm_s"] == 0

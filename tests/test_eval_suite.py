"""`towerwatch eval --suite`: render, replay on the product path, score; and the suite files."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_host import cli
from firmware_host.commands.eval import load_suite
from pipeline.schema import ConfigError

REPO = Path(__file__).resolve().parents[1]
KEYS = {"alarms": {"breaches", "alarmed_within_1s", "missed_breach_s", "over_alarm_s",
                   "false_alarm_entries", "false_alarms_per_hour", "confusion"},
        "distance": {"n", "coverage", "abs_error_m", "nominal_abs_error_m", "near_threshold",
                     "unsafe_share", "rel_error_5m_plus", "sigma2_coverage"}}


def write_suite(tmp: Path, body: str) -> Path:
    p = tmp / "suite.toml"
    p.write_text('schema = "towerwatch.eval-suite/1"\nname = "t"\n' + body)
    return p


def test_two_short_runs_end_to_end_on_the_product_path(tmp_path, capsys):
    suite = write_suite(tmp_path, """
[[runs]]
scenario = "crane_breach"
seed = 9001
size = [320, 180]
frames = 12
[[runs]]
scenario = "traffic_far"
seed = 9002
size = [320, 180]
frames = 12
""")
    argv = ["eval", "--suite", str(suite), "--work", str(tmp_path / "work"), "--json"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(s["scenario"], s["seed"]) for s in out] == [("crane_breach", 9001), ("traffic_far", 9002)]
    for s in out:
        for section, keys in KEYS.items():
            assert keys <= set(s[section]), (section, keys - set(s[section]))
        assert s["frames"] == 12
        assert sum(sum(row.values()) for row in s["alarms"]["confusion"].values()) == 12
        assert s["inputs"].startswith("product path")
        assert "_distance_rows" not in s
    # traffic_far's vehicles are in view: they are scored for distance, ranged or not
    assert out[1]["distance"]["n"] > 0
    # the recordings are kept and reused; the table names its inputs and has a pooled row
    saved = tmp_path / "suite.json"
    assert cli.main(["eval", "--suite", str(suite), "--work", str(tmp_path / "work"), "--save", str(saved)]) == 0
    text = capsys.readouterr().out
    doc = json.loads(saved.read_text())
    assert [r["seed"] for r in doc["runs"]] == [9001, 9002]
    assert doc["pooled"]["frames"] == 24
    assert doc["pooled"]["distance"]["n"] == sum(r["distance"]["n"] for r in doc["runs"])
    assert "inputs: product path" in text and "\nALL " in text
    assert (tmp_path / "work" / "rec" / "crane_breach-s9001-320x180-f12" / "meta.json").exists()


def test_a_bad_suite_names_every_bad_key_and_renders_nothing(tmp_path, capsys):
    suite = write_suite(tmp_path, """
[[runs]]
scenario = "no_such_scene"
seed = 1
[[runs]]
scenario = "crane_breach"
seed = -4
size = [320]
""")
    assert cli.main(["eval", "--suite", str(suite), "--work", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert "runs[0].scenario" in err and "runs[1].seed" in err and "runs[1].size" in err
    assert not (tmp_path / "w" / "rec").exists()


def test_eval_needs_a_recording_or_a_suite(capsys):
    assert cli.main(["eval"]) == 2
    assert "--suite" in capsys.readouterr().err


def test_the_heldout_suite_has_every_scenario_and_shares_no_seed_with_tuning():
    from sim.scenario import SCENARIO_DIR
    _, held = load_suite(REPO / "config" / "eval" / "heldout.toml")
    tuning_files = sorted((REPO / "config" / "eval").glob("tuning*.toml"))
    assert {p.stem for p in tuning_files} >= {"tuning", "tuning_quick", "tuning_detector", "tuning_fit"}
    tune = [r for p in tuning_files for r in load_suite(p)[1]]
    assert {r.scenario for r in held} == {p.stem for p in SCENARIO_DIR.glob("*.toml")}
    assert not {(r.scenario, r.seed) for r in held} & {(r.scenario, r.seed) for r in tune}
    # seeds spoken for by training, tests, the demo and earlier tuning (docs/evaluation.md)
    assert all(r.seed > 100 for r in held)
    doc = (REPO / "docs" / "evaluation.md").read_text()
    for seed in sorted({r.seed for r in tune}):
        assert f"{seed}" in doc



def test_tuning_pool_is_exactly_the_five_tuning_suites_it_pools():
    """tuning_pool.toml copies the runs of five suites; it must not drift from them."""
    parts = ["tuning_fit", "tuning_quick", "tuning_s31", "tuning_s32", "tuning_detector"]
    want = [r for name in parts for r in load_suite(REPO / "config" / "eval" / f"{name}.toml")[1]]
    _, pool = load_suite(REPO / "config" / "eval" / "tuning_pool.toml")
    assert pool == want

def test_load_suite_refuses_a_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_suite(tmp_path / "nope.toml")


@pytest.mark.slow
def test_the_heldout_suite_runs_on_the_product_path(tmp_path, capsys):
    """The full held-out suite (about 5 200 frames): what the README's figures come from."""
    assert cli.main(["eval", "--suite", str(REPO / "config" / "eval" / "heldout.toml"),
                     "--work", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out) == 14


def test_a_recording_being_read_is_not_rewritten_until_the_reader_is_done(tmp_path):
    # A product run reads a shared recording while an oracle run wants to re-render it with
    # depth: the renderer's exclusive lock waits for the reader's shared one, and two readers
    # never wait for each other.
    import threading

    from firmware_host.commands.eval import recording_lock

    rec = tmp_path / "rec" / "crane_breach-s1-640x360"
    order: list[str] = []
    reading, release = threading.Event(), threading.Event()

    def reader() -> None:
        with recording_lock(rec, exclusive=False):
            order.append("read start")
            reading.set()
            release.wait(10)
            order.append("read end")

    def writer() -> None:
        with recording_lock(rec, exclusive=True):
            order.append("render")

    r = threading.Thread(target=reader)
    r.start()
    assert reading.wait(10)
    with recording_lock(rec, exclusive=False):      # a second reader is not held up
        order.append("second read")
    w = threading.Thread(target=writer)
    w.start()
    w.join(0.3)
    assert w.is_alive()                              # the renderer is waiting for the reader
    release.set()
    r.join(10)
    w.join(10)
    assert order == ["read start", "second read", "read end", "render"]

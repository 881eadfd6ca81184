"""Issue 13 unit tests on the real pipeline: keep-out on_enter rules, the reach envelope, a NaN σ
and truncation on the result, and HAZARD_UNMEASURED as a real level that the IO board shows.

Boxes are projected from site-frame rectangles by the 110 kV example span's camera (at 640x360);
without a depth map GCDR ranges them from ground contact (and the height prior, where a class has
one), as the pipeline does when the depth model is absent."""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from conftest import SITES_DIR
from firmware_host.unit import ioboard as io
from firmware_host.unit.models_loader import Models, load_hazard_classes
from firmware_host.unit.processing import UnitProcessor
from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import load_clearance_table, thresholds_for
from pipeline.events import EventSequence, Level
from pipeline.frame import Frame
from pipeline.perception import DetectionInput, Perception, alarm_inputs
from pipeline.schema import ConfigError
from pipeline.site import site_from_dict
from pipeline.tracking import Tracker
from pipeline.unit_config import AlarmSection

BASE = tomllib.loads((SITES_DIR / "span_110kv.toml").read_text())
TABLE = load_clearance_table(tomllib.loads((SITES_DIR.parent / "clearances.toml").read_text()))
CLASSES = load_hazard_classes()
SIZE = (640, 360)
IMAGE = np.zeros((8, 8, 3), np.uint8)
FPS = 10
T0 = 1_750_000_000.0


def site(on_enter: str | None = None):
    """The example span plus a keep-out far from every wire and tower (so only its rule can
    raise anything), with ``on_enter`` on both keep-outs when given."""
    data = copy.deepcopy(BASE)
    data["keepouts"].append({"name": "pipeline corridor", "z": [0.0, 3.0],
                             "footprint": [[-60.0, 30.0], [-40.0, 30.0], [-40.0, 50.0], [-60.0, 50.0]]})
    for k in data["keepouts"]:
        if on_enter is not None:
            k["on_enter"] = on_enter
    return site_from_dict(data, "site.toml")


def box_of(perception: Perception, x: float, y: float, width: float, height: float):
    """Image box of an upright rectangle standing on the ground at (x, y)."""
    g = float(perception.site.ground.height(np.array([x]), np.array([y]))[0])
    pts = np.array([[x - width / 2, y, g], [x + width / 2, y, g], [x - width / 2, y, g + height],
                    [x + width / 2, y, g + height]])
    uv, _ = perception.camera.project(pts)
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))


def run(perception: Perception, dets_fn, seconds: float = 2.0):
    """Feed the same detections for ``seconds``; (policy, events, last result)."""
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, TABLE, perception.site.voltage_kv, c), AlarmSection(),
                         EventSequence(1), "demo-110", "cam01")
    perception.tracker = Tracker()
    events, result = [], None
    for k in range(int(seconds * FPS)):
        t = T0 + k / FPS
        result = perception.process(Frame(k + 1, t, IMAGE), boxes=dets_fn(k))
        events += policy.update(t, alarm_inputs(result))
    return policy, events, result


@pytest.fixture(scope="module")
def perception_for():
    cache = {}

    def get(on_enter: str | None = None) -> Perception:
        if on_enter not in cache:
            cache[on_enter] = Perception(site(on_enter), SIZE, CLASSES)
        return cache[on_enter]
    return get


# -- keep-out rules -------------------------------------------------------------------------------
def test_keepout_on_enter_parses_defaults_to_notice_and_is_validated():
    s = site()
    assert s.on_enter("T1 foundation zone") == "notice"          # declared keep-outs never ignored
    assert site("alarm").on_enter("T1 foundation zone") == "alarm"
    bad = copy.deepcopy(BASE)
    bad["keepouts"][0]["on_enter"] = "siren"
    with pytest.raises(ConfigError, match=r"keepouts\[0\]\.on_enter: expected one of 'notice', 'warning', 'alarm'"):
        site_from_dict(bad)
    dup = copy.deepcopy(BASE)
    dup["keepouts"].append(copy.deepcopy(dup["keepouts"][0]))
    with pytest.raises(ConfigError, match=r"keepouts\[1\]\.name: duplicate name"):
        site_from_dict(dup)


@pytest.mark.parametrize("rule, level", [("notice", Level.NOTICE), ("warning", Level.WARNING),
                                         ("alarm", Level.ALARM)])
def test_a_vehicle_in_a_keepout_raises_its_on_enter_level(perception_for, rule, level):
    p = perception_for(rule)
    inside = box_of(p, -50.0, 38.0, 4.5, 1.5)                    # a car in the pipeline corridor
    policy, events, result = run(p, lambda k: [DetectionInput(inside, "car", "vehicle", 0.9)])
    assert result.objects[0].keepouts_entered == ("pipeline corridor",)
    assert result.objects[0].clearance.nearest.d_low_m > 20.0    # nowhere near a wire or tower
    assert policy.unit_level == level
    unit = [e for e in events if e.scope == "unit"][-1]
    assert "keepout:pipeline corridor" in unit.causes
    outside = box_of(p, -50.0, 10.0, 4.5, 1.5)
    policy, events, result = run(p, lambda k: [DetectionInput(outside, "car", "vehicle", 0.9)])
    assert result.objects[0].keepouts_entered == () and policy.unit_level == Level.NONE


# -- reach envelope -------------------------------------------------------------------------------
def test_reach_envelope_raises_notice_for_a_crane_whose_boom_could_reach_the_wire(perception_for):
    p = perception_for()
    body = box_of(p, -22.0, 60.0, 8.0, 3.5)                       # boom folded: 3.5 m tall, 18 m from A
    policy, events, result = run(p, lambda k: [DetectionInput(body, "mobile_crane", "machine", 0.9)])
    obj = result.objects[0]
    assert obj.ok and obj.clearance.nearest.d_low_m > 9.57      # what it shows is far from every wire
    assert obj.reach_d_low_m is not None and obj.reach_d_low_m < 4.57
    assert policy.unit_level == Level.NOTICE
    assert "reach_envelope" in [e for e in events if e.scope == "unit"][-1].causes
    # an excavator (10 m reach) at the same place cannot reach the wire: no NOTICE
    policy, _, result = run(p, lambda k: [DetectionInput(body, "excavator", "machine", 0.9)])
    assert result.objects[0].reach_d_low_m > 4.57 and policy.unit_level == Level.NONE


# -- NaN σ and truncation on the perception path --------------------------------------------------
def test_a_non_finite_sigma_on_the_perception_path_is_hazard_unmeasured(perception_for, monkeypatch):
    p = perception_for()
    far = box_of(p, -40.0, 80.0, 3.0, 3.2)
    original = p._measure_object

    def nan_sigma(*a, **kw):
        res = original(*a, **kw)
        res.gcdr = replace(res.gcdr, sigma=math.nan)
        return res

    monkeypatch.setattr(p, "_measure_object", nan_sigma)
    policy, events, result = run(p, lambda k: [DetectionInput(far, "dump_truck", "vehicle", 0.9)])
    assert "HAZARD_UNMEASURED" in result.faults and result.objects[0].unmeasured
    assert policy.unit_level == Level.WARNING and result.hazard_unmeasured == [result.tracks[0].track_id]


def test_truncated_boxes_are_flagged_and_without_usable_cues_are_unmeasured(perception_for):
    p = perception_for()
    x1, y1, x2, y2 = box_of(p, -20.0, 60.0, 8.0, 12.0)
    side = (0.0, y1, x2, y2)
    policy, events, result = run(p, lambda k: [DetectionInput(side, "mobile_crane", "machine", 0.9)], 1.0)
    obj = result.objects[0]
    assert obj.ok and obj.truncated == ("left",) and obj.as_dict()["truncated"] == ["left"]
    assert "truncated" in result.tracks[0].causes
    cut = (x1, y1, x2, SIZE[1] - 0.5)                             # bottom cut: no ground contact
    policy, events, result = run(p, lambda k: [DetectionInput(cut, "mobile_crane", "machine", 0.9)])
    obj = result.objects[0]
    assert not obj.ok and obj.truncated == ("bottom",) and "image border" in obj.unmeasured
    assert policy.unit_level == Level.WARNING and "HAZARD_UNMEASURED" in result.faults


# -- HAZARD_UNMEASURED is a level: the unit and its IO board show WARNING ---------------------------
def test_an_unmeasured_hazard_drives_the_unit_and_io_board_to_warning():
    s = site()
    up = UnitProcessor(s, SIZE, AlarmSection(), Models(), oracle_boxes=True)
    x1, y1, x2, _ = box_of(up.perception, -20.0, 60.0, 8.0, 12.0)
    truth = {"objects": [{"id": 1, "class": "mobile_crane", "box2d": [x1, y1, x2, SIZE[1] - 0.5]}]}
    steps = [up.step(Frame(k + 1, T0 + k / FPS, np.zeros((SIZE[1], SIZE[0], 3), np.uint8), truth=truth))
             for k in range(2 * FPS)]
    assert steps[-1].unit_level == Level.WARNING
    unit = [e for st in steps for e in st.events if e.scope == "unit"]
    assert [e.level for e in unit] == [Level.WARNING]
    assert set(unit[0].causes) == {"truncated", "hazard_unmeasured"}
    # the daemon hands step.unit_level to IoBoard.set_level: WARNING is the strobe pattern
    assert io.outputs_for_level(steps[-1].unit_level) == io.STROBE
    assert up.policy.tracks_with("hazard_unmeasured") == [steps[-1].result.tracks[0].track_id]
    assert steps[-1].hazard_unmeasured == up.policy.tracks_with("hazard_unmeasured")  # state field
    assert "HAZARD_UNMEASURED" in steps[-1].result.faults


def test_config_check_shows_each_keepout_rule(tmp_path, capsys):
    from firmware_host import cli
    from conftest import CONFIG_DIR

    site_text = (SITES_DIR / "span_110kv.toml").read_text().replace(
        'name = "T1 foundation zone"', 'name = "T1 foundation zone"\non_enter = "warning"')
    (tmp_path / "site.toml").write_text(site_text)
    text = (CONFIG_DIR / "default.toml").read_text()
    text = text.replace('site = "sites/span_110kv.toml"', f'site = "{tmp_path / "site.toml"}"')
    text = text.replace('state_dir = "/var/lib/towerwatch"', f'state_dir = "{tmp_path / "state"}"')
    text = text.replace('"../models/', f'"{CONFIG_DIR.parent / "models"}/')
    (tmp_path / "unit.toml").write_text(text)
    assert cli.main(["config", "check", "--config", str(tmp_path / "unit.toml")]) == 0
    assert "keep-out [T1 foundation zone]: a hazard inside raises WARNING" in capsys.readouterr().out
    assert cli.main(["config", "check", "--json", "--config", str(tmp_path / "unit.toml")]) == 0
    import json
    data = json.loads(capsys.readouterr().out)
    assert data["site"]["keepouts"] == {"T1 foundation zone": {"on_enter": "warning"}}


def test_a_tiny_hazard_box_that_cannot_be_ranged_is_loud_not_dropped(perception_for):
    """kite_on_line at 640x360: the kite at the line is a 2x3 px box. Before, any skipped box under
    8 px was dropped without a fault, even a truth box; now it is HAZARD_UNMEASURED (WARNING)."""
    p = perception_for()
    kite = (345.0, 146.0, 347.0, 149.0)
    policy, events, result = run(p, lambda k: [DetectionInput(kite, "kite", "foreign_object", 0.9)])
    assert not result.objects[0].ok and result.objects[0].unmeasured   # no depth map: no cue for a kite
    assert "HAZARD_UNMEASURED" in result.faults and policy.unit_level == Level.WARNING
    bird = (345.0, 146.0, 347.0, 149.0)
    policy, events, result = run(p, lambda k: [DetectionInput(bird, "bird", "animal", 0.9)])
    assert "HAZARD_UNMEASURED" not in result.faults and policy.unit_level == Level.NONE


def test_only_the_tower_crane_is_a_class_that_does_not_drive_and_the_key_is_validated():
    from pipeline.perception import hazard_classes_from_dict
    from pipeline.schema import ConfigError

    assert {n for n, c in CLASSES.items() if c.fixed} == {"tower_crane"}
    from conftest import REPO
    from models.verify import load_runner
    bundled = load_runner(REPO / "models" / "twdet-s.int8.json", 1)[1]
    assert load_hazard_classes(detector=bundled)["tower_crane"].fixed   # the manifest's classes keep it
    ok = hazard_classes_from_dict({"classes": {"derrick": {"hazard": "machine", "height_prior": False,
                                                           "fixed": True}}})
    assert ok["derrick"].fixed
    with pytest.raises(ConfigError) as err:
        hazard_classes_from_dict({"classes": {"derrick": {"hazard": "machine", "height_prior": False,
                                                          "fixed": "yes"}}}, "classes.toml")
    assert "fixed" in str(err.value)


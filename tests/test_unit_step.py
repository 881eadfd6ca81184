"""pipeline.unit.UnitStep: the whole per-frame step, driven frame by frame with no files and no
models — a fake detector in, events out."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import load_clearance_text, thresholds_for
from pipeline.events import EventSequence, Level
from pipeline.frame import Frame
from pipeline.perception import ClassPrior, HazardClass, Perception
from pipeline.site import load_site_text
from pipeline.unit import UnitStep, nearest_distance
from pipeline.unit_config import AlarmSection

from conftest import CONFIG_DIR


class Detector:
    """Reports one person standing 2 m from the foot of tower T1, every frame."""
    capped = 0

    def __init__(self, box):
        self.box = box

    def detect(self, image):
        return [SimpleNamespace(box=self.box, class_name="person", hazard="person", score=0.9,
                                height_m=None, height_log_sigma=None)]


def test_a_person_at_the_tower_foot_is_ranged_and_alarmed_through_the_whole_step():
    site = load_site_text((CONFIG_DIR / "sites" / "span_110kv.toml").read_text(), "span_110kv.toml")
    table = load_clearance_text((CONFIG_DIR / "clearances.toml").read_text())
    classes = {"person": HazardClass("person", "person", ClassPrior(1.72, 0.12), 0.3)}
    size = (640, 360)
    perception = Perception(site, size, classes)
    cam = perception.camera
    foot = np.array([[-2.0, -6.0, 0.0], [-2.0, -6.0, 1.72]])       # 2 m off the tower's corner
    (u0, v_bottom), (_, v_top) = cam.project(foot)[0]
    box = (u0 - 1.5, v_top, u0 + 1.5, v_bottom)
    perception.detector = Detector(box)
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, table, site.voltage_kv, c), AlarmSection(),
                         EventSequence(1), site.site_id, site.unit_id)
    unit = UnitStep(perception, policy, classes)
    image = np.zeros((size[1], size[0], 3), np.uint8)
    out, events = None, []
    for k in range(20):
        out = unit.step(Frame(k + 1, 1000.0 + 0.1 * k, image))
        events += out.events
    d, sigma, obj = nearest_distance(out.result)
    assert obj is not None and obj.clearance.nearest.element_id == "T1"
    assert d < 4.57 and out.unit_level == Level.ALARM
    raised = [e for e in events if e.scope == "unit" and e.level == Level.ALARM]
    assert len(raised) == 1 and raised[0].time <= 1000.0 + 1.0   # confirmed, then raise_s 0.5 s


def _unit(detector):
    site = load_site_text((CONFIG_DIR / "sites" / "span_110kv.toml").read_text(), "span_110kv.toml")
    table = load_clearance_text((CONFIG_DIR / "clearances.toml").read_text())
    classes = {"person": HazardClass("person", "person", ClassPrior(1.72, 0.12), 0.3)}
    perception = Perception(site, (640, 360), classes)
    perception.detector = detector
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, table, site.voltage_kv, c), AlarmSection(),
                         EventSequence(1), site.site_id, site.unit_id)
    return UnitStep(perception, policy, classes), perception.camera


class Failing:
    capped = 0

    def detect(self, image):
        raise RuntimeError("onnxruntime: invalid output shape")


def test_a_blind_unit_holds_its_alarm_and_a_blind_unit_with_nothing_in_view_warns():
    foot = np.array([[-2.0, -6.0, 0.0], [-2.0, -6.0, 1.72]])
    unit, cam = _unit(None)
    (u0, v_bottom), (_, v_top) = cam.project(foot)[0]
    unit.perception.detector = Detector((u0 - 1.5, v_top, u0 + 1.5, v_bottom))
    image = np.zeros((360, 640, 3), np.uint8)
    for k in range(20):
        out = unit.step(Frame(k + 1, 1000.0 + 0.1 * k, image))
    assert out.unit_level == Level.ALARM
    unit.perception.detector = Failing()
    events = []
    for k in range(20, 20 + 150):                      # 15 s blind: longer than the lost timeout
        f = Frame(k + 1, 1000.0 + 0.1 * k, image)
        try:
            out = unit.step(f)
        except RuntimeError:
            out = unit.blind(f)
        events += out.events
        assert out.unit_level == Level.ALARM and out.result.faults == ["MODEL_FAILED"]
    assert [e for e in events if e.scope == "unit"] == []

    quiet, _ = _unit(Failing())
    events = []
    for k in range(10):
        events += quiet.blind(Frame(k + 1, 1000.0 + 0.1 * k, image)).events
    unit_ev = [e for e in events if e.scope == "unit"]
    assert [(e.level, e.causes) for e in unit_ev] == [(Level.WARNING, ("model_failed",))]


def test_a_camera_that_moved_raises_warning_until_the_view_matches_again():
    class Nothing:
        capped = 0

        def detect(self, image):
            return []

    rng = np.random.default_rng(3)
    base = cv2_blur(rng.integers(0, 255, (360, 640, 3), dtype=np.uint8))
    moved = np.roll(base, (14, 22), axis=(0, 1))
    unit, _ = _unit(Nothing())
    levels, faults = [], []
    for k in range(150):
        img = moved if 30 <= k < 90 else base
        out = unit.step(Frame(k + 1, 1000.0 + 0.1 * k, img))
        levels.append(out.unit_level)
        faults.append("CAMERA_MOVED" in out.result.faults)
    assert not any(faults[:30]) and any(faults[30:90])
    assert levels[29] == Level.NONE and Level.WARNING in levels[30:95]
    assert levels[-1] == Level.NONE                     # the view matched again, clear_s later


def cv2_blur(img):
    import cv2
    return cv2.GaussianBlur(img, (0, 0), 3)

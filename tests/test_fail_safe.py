"""Issue 13, "a hazard in view is never silent": property tests over a true breach.

A machine on the 110 kV example span drives in under phase A, holds inside the clearance
(OSHA 4.57 m) and drives out. It is modelled as what the pipeline itself assumes without a depth
map: a fronto-parallel rectangle standing on the ground, seen by the site's calibrated camera, so
the unperturbed detection stream measures the truth and every miss below is the perturbation's.
The detection stream then goes through the real Perception (GCDR, clearance), Tracker and
AlarmPolicy with random drops, class flips to ``bird``, NaN distance σ, truncation at the image
border and occlusion, and the unit level must never sit at NONE for more than raise_s + 1 s while
the truth is under the clearance. Random generators are seeded; each case runs several seeds.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SITES_DIR
from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import load_clearance_table, thresholds_for
from pipeline.events import EventSequence, Level
from pipeline.frame import Frame
from pipeline.gcdr import ClassPrior
from pipeline.perception import DetectionInput, HazardClass, Perception, alarm_inputs
from pipeline.site import load_site_text
from pipeline.tracking import Tracker, TrackerParams
from pipeline.unit_config import AlarmSection

import tomllib

FPS = 10.0
T0 = 1_750_000_000.0
ALARM = AlarmSection()
TABLE = load_clearance_table(tomllib.loads((SITES_DIR.parent / "clearances.toml").read_text()))
# The example span, its lattice towers reduced to one prism each: the tower bodies' many prisms
# are most of a distance query's time and nothing here comes near a tower.
SITE = load_site_text((SITES_DIR / "span_110kv.toml").read_text().replace(
    "top_width = 1.8\n", "top_width = 1.8\n[[towers.body]]\n"
    "footprint = [[-3.5, -3.5], [3.5, -3.5], [3.5, 3.5], [-3.5, 3.5]]\nz = [0.0, 29.0]\n"))
SIZE = (640, 360)
IMAGE = np.zeros((8, 8, 3), np.uint8)  # perception needs no pixels without a detector / depth model
# A machine without a reach envelope (so the reach NOTICE cannot hide a miss), one with the
# mobile crane's, and the bird its votes may drift to.
CLASSES = {
    "machine": HazardClass("machine", "machine", ClassPrior(height_prior=False), back_extent_m=0.0),
    "mobile_crane": HazardClass("mobile_crane", "machine",
                                ClassPrior(height_prior=False, reach_m=33.0, pivot_height_m=2.5), 0.0),
    "bird": HazardClass("bird", "animal", ClassPrior(height_prior=False), 0.2),
}
Y, HEIGHT, WIDTH = 60.0, 12.0, 3.0


def x_at(t: float) -> float:
    """East coordinate of the machine: first seen already under phase A (x = -4.2), 2.8 m to its
    west, for 8 s (it came out from behind cover: nothing warned before), then out at 3 m/s."""
    return -7.0 if t < 8.0 else -7.0 - 3.0 * (t - 8.0)


def truth_box(t: float) -> tuple[tuple[float, float, float, float], float]:
    """Image box of the machine at time t and its true clearance to the nearest conductor."""
    cam = PERCEPTION.camera
    x = x_at(t)
    g = float(SITE.ground.height(np.array([x]), np.array([Y]))[0])
    corners = np.array([[x - WIDTH / 2, Y, g], [x + WIDTH / 2, Y, g],
                        [x - WIDTH / 2, Y, g + HEIGHT], [x + WIDTH / 2, Y, g + HEIGHT]])
    uv, _ = cam.project(corners)
    box = (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))
    # the truth as the pipeline models it: the rectangle at the planar depth of its ground contact
    base = np.array([[x, Y, g]])
    z = float(((base - cam.pose.centre) @ cam.pose.R_cw[:, 2])[0])
    us, vs = np.meshgrid(np.linspace(box[0], box[2], 8), np.linspace(box[1], box[3], 8))
    pts = cam.unproject(np.column_stack([us.ravel(), vs.ravel()]), np.full(64, z))
    d = min(e.distance for e in SITE.distances.query(pts).elements if e.kind == "conductor")
    return box, d


DURATION = 12.0
PERCEPTION = Perception(SITE, SIZE, CLASSES)  # built once: its background maps take a while
TRUTH = [truth_box(k / FPS) for k in range(int(DURATION * FPS))]


class CorruptSigma(Tracker):
    """The NaN-σ perturbation: the distance σ of a detection reaching the tracker becomes NaN."""

    def __init__(self, rng: np.random.Generator, p: float, params: TrackerParams = TrackerParams()):
        super().__init__(params)
        self.rng, self.p = rng, p

    def update(self, t, detections):
        from dataclasses import replace

        out = [replace(d, distance_sigma_m=math.nan) if self.p and self.rng.random() < self.p else d
               for d in detections]
        return super().update(t, out)


def perturb(box, cls: str, rng: np.random.Generator, kind: str, p: float):
    """One frame's detections under perturbation ``kind`` (probability ``p`` per frame)."""
    w, h = SIZE
    x1, y1, x2, y2 = box
    hit = rng.random() < p
    if kind == "drop" and hit:
        return []
    if kind == "flip" and hit:
        return [DetectionInput(box, "bird", "animal", 0.9)]
    if kind == "truncate" and hit:   # the box runs off the image at one border
        side = rng.integers(4)
        box = (0.0 if side == 0 else x1, 0.0 if side == 1 else y1,
               w - 0.5 if side == 2 else x2, h - 0.5 if side == 3 else y2)
    if kind == "occlude" and hit:    # part of the box hidden: one side or the bottom
        f = rng.uniform(0.1, 0.5)
        side = rng.integers(3)
        if side == 0:
            box = (x1 + f * (x2 - x1), y1, x2, y2)
        elif side == 1:
            box = (x1, y1, x2 - f * (x2 - x1), y2)
        else:  # bottom hidden (a trench, a parked car): no ground contact for this box
            box = (x1, y1, x2, y2 - f * (y2 - y1))
    return [DetectionInput(box, cls, "machine", 0.9)]


def run(kind: str, seed: int, p: float, cls: str = "machine", every: int = 1,
        params: TrackerParams = TrackerParams()):
    """Replay the breach under one perturbation; (longest NONE run while the truth is under the
    clearance, s; the levels; the truth distances)."""
    rng = np.random.default_rng(seed)
    perception = PERCEPTION
    perception.tracker = CorruptSigma(rng, p if "nan_sigma" in kind else 0.0, params)
    policy = AlarmPolicy(lambda a, c: thresholds_for(a, TABLE, SITE.voltage_kv, c), ALARM,
                         EventSequence(1), SITE.site_id, SITE.unit_id)
    clearance = policy.thresholds(None).alarm_m
    worst, since, levels = 0.0, None, []
    for k, (box, d_true) in enumerate(TRUTH):
        t = T0 + k / FPS
        if k % every == 0:
            kinds = kind.split("+")
            dets = [DetectionInput(box, cls, "machine", 0.9)]
            for kd in kinds:
                if dets:
                    dets = perturb(dets[0].box, dets[0].class_name, rng, kd, p) if dets[0].class_name != "bird" \
                        else dets
            result = perception.process(Frame(k + 1, t, IMAGE), boxes=dets)
            policy.update(t, alarm_inputs(result))
        level = policy.unit_level
        levels.append(level)
        if d_true < clearance and level == Level.NONE:
            since = t if since is None else since
            worst = max(worst, t - since + 1 / FPS)
        else:
            since = None
    return worst, levels, [d for _, d in TRUTH]


def test_the_unperturbed_breach_is_a_breach_and_alarms() -> None:
    worst, levels, d = run("none", 0, 0.0)
    under = np.asarray(d) < 4.57
    assert under[0] and under.sum() / FPS >= 7.0       # the truth is under the clearance from the start
    assert max(levels) == Level.ALARM and worst <= ALARM.raise_s + 1.0


@pytest.mark.parametrize("kind, p, cls", [
    ("drop", 0.6, "machine"), ("flip", 0.45, "machine"), ("nan_sigma", 0.5, "machine"),
    ("truncate", 0.5, "machine"), ("occlude", 0.5, "machine"), ("occlude", 0.5, "mobile_crane"),
    ("drop+flip+nan_sigma+truncate+occlude", 0.3, "machine"),
    ("drop+flip+nan_sigma+truncate+occlude", 0.3, "mobile_crane"),
])
def test_a_true_breach_is_never_silent(kind, p, cls) -> None:
    bound = ALARM.raise_s + 1.0
    for seed in range(3):
        worst, levels, _ = run(kind, 100 + seed, p, cls)
        print(f"{kind} p={p} {cls} seed {seed}: longest NONE under the clearance {worst:.2f} s")
        assert worst <= bound + 1e-6, f"{kind} p={p} {cls} seed {seed}: NONE for {worst:.2f} s under the clearance"


def test_the_property_can_fail_the_old_confirmation_rule_fails_it() -> None:
    """The same breach with the tracker confirming as before issue 13 (3 hits, a tentative track
    dropped after 0.2 s of misses) under 60 % drops: the unit stays at NONE far too long."""
    old = TrackerParams(confirm_k=3, confirm_n=3, confirm_window_s=0.2)
    worst = max(run("drop", 100 + seed, 0.6, "machine", params=old)[0] for seed in range(3))
    assert worst > ALARM.raise_s + 1.0


def test_a_lone_one_frame_false_detection_never_alarms() -> None:
    rng = np.random.default_rng(7)
    for trial in range(40):
        perception = PERCEPTION
        perception.tracker = Tracker()
        policy = AlarmPolicy(lambda a, c: thresholds_for(a, TABLE, SITE.voltage_kv, c), ALARM,
                             EventSequence(1), SITE.site_id, SITE.unit_id)
        k_blob = int(rng.integers(5, 40))
        box, _ = TRUTH[int(rng.integers(60, 120))]         # right under the wire
        events = []
        for k in range(60):
            t = T0 + k / FPS
            dets = [DetectionInput(box, "machine", "machine", 0.99)] if k == k_blob else []
            events += policy.update(t, alarm_inputs(perception.process(Frame(k + 1, t, IMAGE), boxes=dets)))
        assert events == [] and policy.unit_level == Level.NONE, f"trial {trial}"

"""Perception + alarm policy for one unit, built from its config: the part of the daemon that
replay, eval, bench and `run` share, so all four measure the same code."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from comms.config_store import load_clearance_file
from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import ClearanceTable, Thresholds, thresholds_for
from pipeline.events import AlarmEvent, EventSequence, Level
from pipeline.frame import Frame
from pipeline.perception import (ALARM_HAZARDS, FrameResult, Perception, PerceptionSettings, alarm_inputs,
                                 truth_detections)
from pipeline.site import Site
from pipeline.unit_config import AlarmSection, ModelsSection

from .models_loader import Models, load_depth, load_detector, load_hazard_classes, load_ppcdo


def load_models(section: ModelsSection, resolve, *, detector: str | None = None,
                depth: str | None = None, ppcdo: str | None = None, use_config: bool = True) -> Models:
    """Runners from explicit manifest paths, else (``use_config``) from the unit config's."""
    def pick(explicit: str | None, configured: str) -> Path | None:
        if explicit:
            return Path(explicit)
        if use_config and configured:
            return resolve(configured)
        return None

    models = Models()
    threads = section.intra_op_threads
    if (p := pick(detector, section.detector)) is not None:
        models.detector = load_detector(p, threads, section.score_threshold,
                                        max_objects=section.max_objects)
    if (p := pick(depth, section.depth)) is not None:
        models.depth = load_depth(p, threads)
    if (p := pick(ppcdo, section.ppcdo)) is not None:
        models.ppcdo = load_ppcdo(p, threads)
    return models


@dataclass
class StepOutput:
    result: FrameResult
    events: list[AlarmEvent]
    levels: dict[int, Level] = field(default_factory=dict)
    unit_level: Level = Level.NONE
    hazard_unmeasured: list[int] = field(default_factory=list)
    """Tracks the policy holds as HAZARD_UNMEASURED (in view, not ranged): Zenoh state field."""


class UnitProcessor:
    """One frame in, the frame's result and any alarm events out."""

    def __init__(self, site: Site, frame_size: tuple[int, int], alarm: AlarmSection, models: Models, *,
                 sequence: EventSequence | None = None, table: ClearanceTable | None = None,
                 oracle_boxes: bool = False, oracle_depth: bool = False):
        self.site = site
        self.models = models
        self.classes = load_hazard_classes(detector=models.detector)
        self.table = table or load_clearance_file()
        self.perception = Perception(site, frame_size, self.classes, detector=models.detector,
                                     depth_model=models.depth, ppcdo=models.ppcdo,
                                     settings=PerceptionSettings(k_sigma=alarm.k_sigma))
        self.policy = AlarmPolicy(lambda a, c: thresholds_for(a, self.table, site.voltage_kv, c), alarm,
                                  sequence or EventSequence(1), site.site_id, site.unit_id)
        self.oracle_boxes = oracle_boxes
        self.oracle_depth = oracle_depth
        self._reference_set = False

    def hazard_kind(self, hazard_class: str) -> str:
        known = self.classes.get(hazard_class)
        return known.hazard if known else "machine"  # an unknown class is treated as a hazard

    def thresholds(self, hazard_class: str | None = None) -> Thresholds:
        return self.policy.thresholds(hazard_class)

    def set_alarm_config(self, alarm: AlarmSection) -> None:
        self.policy.set_alarm_config(alarm)
        self.perception.settings = PerceptionSettings(k_sigma=alarm.k_sigma)

    def step(self, frame: Frame) -> StepOutput:
        if not self._reference_set:
            self.perception.set_motion_reference(frame.image)
            self._reference_set = True
        boxes = truth_detections(frame.truth, self.classes) if self.oracle_boxes else None
        depth = frame.depth if self.oracle_depth else None
        if self.oracle_depth and depth is None:
            raise ValueError(f"frame {frame.seq}: --oracle-depth needs a recording with depth/")
        result = self.perception.process(frame, boxes=boxes, depth=depth)
        # Alarmability is the tracker's: a track once measured as an alarmable hazard stays so
        # until it leaves the view, whatever its votes drift to (issue 13).
        events = self.policy.update(frame.t_capture, alarm_inputs(result))
        unmeasured = self.policy.tracks_with("hazard_unmeasured")
        if unmeasured and "HAZARD_UNMEASURED" not in result.faults:
            result.faults.append("HAZARD_UNMEASURED")  # the fault bit follows the level it raised
        return StepOutput(result, events, self.policy.track_levels(), self.policy.unit_level, unmeasured)


def nearest_distance(result: FrameResult) -> tuple[float, float, Any]:
    """(d, σ, object) of the frame's nearest hazard; NaN when there is none."""
    near = result.nearest
    if near is None:
        return float("nan"), float("nan"), None
    e = near.clearance.nearest
    return float(e.distance_m), float(e.sigma_m), near

"""The whole per-frame step of one unit, pure: the oracle switch, perception, and the alarm
policy's update from the tracks (docs/architecture.md, "one frame's walk").

``firmware_host.unit.processing.UnitProcessor`` builds one from the unit's config and files
(models, clearance table, class table); replay, eval, bench and `towerwatch run` all step the
same object, so all four measure the same code. A test can drive it frame by frame with fake
runners and no files."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from .alarm_policy import AlarmPolicy
from .clearance import Thresholds
from .events import AlarmEvent, Level
from .frame import Frame
from .perception import (Fork, FrameResult, HazardClass, Inference, Perception, alarm_inputs,
                         truth_detections)
from .unit_config import AlarmSection


# faults of a frame that are unit conditions of the alarm policy (a WARNING floor of the unit)
UNIT_CONDITION_FAULTS = (("camera_moved", "CAMERA_MOVED"),)


@dataclass
class StepOutput:
    result: FrameResult
    events: list[AlarmEvent]
    levels: dict[int, Level] = field(default_factory=dict)
    unit_level: Level = Level.NONE
    hazard_unmeasured: list[int] = field(default_factory=list)
    """Tracks the policy holds as HAZARD_UNMEASURED (in view, not ranged): Zenoh state field."""


class UnitStep:
    """One frame in, the frame's result and any alarm events out.

    ``oracle_boxes`` / ``oracle_depth``: evaluation only, the frame's truth boxes / depth replace
    the detector / depth model."""

    def __init__(self, perception: Perception, policy: AlarmPolicy, classes: dict[str, HazardClass], *,
                 oracle_boxes: bool = False, oracle_depth: bool = False):
        self.perception = perception
        self.policy = policy
        self.classes = classes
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
        self.perception.settings = replace(self.perception.settings, k_sigma=alarm.k_sigma)

    def step(self, frame: Frame) -> StepOutput:
        """The whole step of one frame: ``finish(infer(frame))``."""
        return self.finish(self.infer(frame))

    def infer(self, frame: Frame, fork: Fork | None = None) -> Inference:
        """The model half of a frame's step (Perception.infer; ``fork`` lets the depth network
        run beside the detector). It touches no state that ``finish`` uses, except on the very
        first frame, whose image becomes the camera-motion reference before anything else runs,
        so a pipelined loop may run it for frame N+1 while ``finish`` runs for frame N."""
        if not self._reference_set:
            self.perception.set_motion_reference(frame.image)
            self._reference_set = True
        boxes = truth_detections(frame.truth, self.classes) if self.oracle_boxes else None
        depth = frame.depth if self.oracle_depth else None
        if self.oracle_depth and depth is None:
            raise ValueError(f"frame {frame.seq}: --oracle-depth needs a recording with depth/")
        return self.perception.infer(frame, boxes=boxes, depth=depth, fork=fork)

    def finish(self, inference: Inference) -> StepOutput:
        """The rest of the frame's step: perception after the models, then the alarm policy.
        Frames must be finished in capture order."""
        frame = inference.frame
        result = self.perception.finish(inference)
        # Alarmability is the tracker's: a track once measured as an alarmable hazard stays so
        # until it leaves the view, whatever its votes drift to (docs/alarms.md, class drift).
        conditions = [c for c, fault in UNIT_CONDITION_FAULTS if fault in result.faults]
        events = self.policy.update(frame.t_capture, alarm_inputs(result), conditions)
        unmeasured = self.policy.tracks_with("hazard_unmeasured")
        if unmeasured and "HAZARD_UNMEASURED" not in result.faults:
            result.faults.append("HAZARD_UNMEASURED")  # the fault bit follows the level it raised
        return StepOutput(result, events, self.policy.track_levels(), self.policy.unit_level, unmeasured)

    def blind(self, frame: Frame) -> StepOutput:
        """A frame that could not be processed (a model failed to run): every track keeps its
        level, and the unit is at least WARNING with the cause ``model_failed`` after raise_s."""
        events = self.policy.update(frame.t_capture, [], ["model_failed"], blind=True)
        result = FrameResult(frame.seq, frame.t_capture, [], [], None, None, {}, faults=["MODEL_FAILED"])
        return StepOutput(result, events, self.policy.track_levels(), self.policy.unit_level)


def nearest_distance(result: FrameResult) -> tuple[float, float, Any]:
    """(d, σ, object) of the frame's nearest hazard; NaN when there is none."""
    near = result.nearest
    if near is None:
        return float("nan"), float("nan"), None
    e = near.clearance.nearest
    return float(e.distance_m), float(e.sigma_m), near

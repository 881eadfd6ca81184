"""One frame through the pipeline (docs/architecture.md, one frame's walk): detect → depth → anchor → lift → GCDR → PPCDO → 3D box →
hazard distance → tracks. Pure and frame-driven: a test (or the daemon) calls ``process`` with a
Frame and gets a FrameResult; the alarm policy runs on the result's tracks afterwards.

Oracle inputs (truth 2D boxes, truth depth) are evaluation tools that isolate a stage's error;
the product path takes both from the models.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from .anchoring import AnchorResult, CameraMotionDetector, MotionResult, anchor, background_depth, background_samples
from .box3d import Box3D, fit_on_ground, highest_point
from .camera import Camera
from .depth_map import MetricDepth
from .finite import finite_or_none
from .frame import Frame
from .events import Level
from .gcdr import (DEFAULT_DSF, LABEL_EDGE_SIGMA, RIGID_EXTENT_FACTOR, BoxEdgeSigma, ClassPrior, Cue,
                   DistanceSensitivity, GcdrResult, bound_rigid_depth, bound_to_reach, gate_far_tail, ground_contacts,
                   refine, rescale_points, snap_to_slewing_plane, SLEW_PLANE_ABOVE_PIVOT_M)
from .hazard import HazardMeasurement, MeasureRequest, measure, measure_many
from .lifting import LiftResult, base_column, farthest_point_sampling, lift
from .schema import REQUIRED, Node, Problems
from .site import Site
from .site_silhouettes import SiteStructureFilter
from .tracking import Tracker, TrackInput, TrackMeasurement, TrackState
from .wire_watch import WireCorridor, WireObject, WireWatch

# Hazard kinds that raise alarms; animals (birds on the wires) are tracked and reported only.
ALARM_HAZARDS = frozenset({"machine", "vehicle", "person", "foreign_object"})
UNMEASURED_MIN_PX = 0.0
"""A skipped hazard box at least this wide and high is HAZARD_UNMEASURED. It was 8 px, and a
kite at the line on kite_on_line (640x360) is a 2x3 px box: even given the truth box it was
dropped without a word. Any detected hazard that cannot be ranged is now loud; spurious blobs
are the detector's score threshold's and the tracker's k-of-n confirmation's to reject."""
FALLBACK_GRID = 8  # points per box side when there is no depth map to lift from
ORACLE_DEPTH_RESIDUAL = 0.002  # truth depth: only the 1 cm quantisation of the recording
WIRE_CLASS = "foreign_object"  # what the wire watch reports (config/hazard_classes.toml)
WIRE_MIN_SIGMA_M = 0.5
ORACLE_DSF = DistanceSensitivity(edges=(), factors=(1.0,))


@dataclass(frozen=True)
class HazardClass:
    name: str
    hazard: str
    prior: ClassPrior
    back_extent_m: float = 0.5
    fixed: bool = False
    """A class that does not drive (a tower crane): its track is held like a parked one's
    (``lost_stationary_s``) from its first measurement, not only after it was seen still."""


def hazard_classes_from_dict(data: dict[str, Any], source: str = "") -> dict[str, HazardClass]:
    """config/hazard_classes.toml → {name: HazardClass}; errors name the key."""
    problems = Problems()
    root = Node(data, "", problems)
    table = root.table("classes")
    out: dict[str, HazardClass] = {}
    for name in list(table.data):
        n = table.table(name)
        hazard = n.string("hazard", choices=("machine", "person", "vehicle", "foreign_object", "animal", "ignore"))
        has_prior = n.raw("height_prior", True)[1]
        if not isinstance(has_prior, bool):
            n.fail("height_prior", "false (no height prior) or absent", has_prior)
            has_prior = False
        need = REQUIRED if has_prior else math.nan
        h = n.number("height_m", need, min=0, exclusive_min=True, max=200, unit="m")
        s = n.number("height_sigma_m", need, min=0, exclusive_min=True, max=50, unit="m")
        off = n.number("contact_offset_m", 0.0, min=0, max=50, unit="m")
        off_s = n.number("contact_offset_sigma_m", None, min=0, max=50, unit="m")
        back = n.number("back_extent_m", 0.5, min=0, max=50, unit="m")
        reach = n.number("reach_m", None, min=0, exclusive_min=True, max=150, unit="m")
        pivot = n.number("pivot_height_m", 0.0, min=0, max=50, unit="m")
        contact = n.boolean("ground_contact", True)
        fixed = n.boolean("fixed", False)
        if reach is not None:
            n.string("reach_source")  # a reach envelope must say where its figure comes from
        elif n.has("reach_source"):
            n.string("reach_source")
        n.finish()
        if None not in (hazard, off, back, pivot, contact, fixed) and (not has_prior or None not in (h, s)):
            out[name] = HazardClass(name, hazard, ClassPrior(
                height_m=h if has_prior else math.nan, height_sigma_m=s if has_prior else math.nan,
                height_prior=has_prior, contact_offset_m=off,
                contact_offset_sigma_m=off_s if off_s is not None else 0.5 * off,
                reach_m=reach if reach is not None else math.nan, pivot_height_m=pivot,
                ground_contact=contact), back, fixed)
    table.finish()
    root.finish()
    problems.raise_if_any(source)
    return out


@dataclass(frozen=True)
class DetectionInput:
    """A 2D detection as perception needs it (from the detector, or a truth box for oracle runs).
    ``box`` is in the camera model's pixel coordinates: pixel centres at integers, so that the
    pixel in column c spans c − ½ … c + ½ (pipeline/camera.py)."""

    box: tuple[float, float, float, float]
    class_name: str
    hazard: str
    score: float = 1.0
    height_m: float | None = None
    height_log_sigma: float | None = None
    truth_id: int | None = None
    edge_shift_px: float | None = None
    """How far the edge model (pipeline/box_edge.py) moved the detector's bottom edge; None
    where it did not (no model, a truth box, or no reading)."""


@dataclass
class ObjectResult:
    detection: DetectionInput
    gcdr: GcdrResult | None = None
    n_points: int = 0
    points: np.ndarray | None = field(default=None, repr=False)
    box3d: Box3D | None = None
    top: np.ndarray | None = None
    clearance: HazardMeasurement | None = None
    track_id: int | None = None
    skipped: str = ""
    n_gated: int = 0
    """Points moved along their rays back to the object: from far behind it (gcdr.gate_far_tail),
    beyond a rigid class's size (bound_rigid_depth) or outside an articulated class's reach of its
    pivot (bound_to_reach); a measure of how much the depth map smeared it."""
    unmeasured: str = ""
    """Why this hazard cannot be trusted to be ranged ("" when it can): skipped, a non-finite σ,
    cues that disagree beyond reason. The alarm policy makes it at least WARNING."""
    reach_d_low_m: float | None = None
    """Articulated classes: nearest approach the working parts could make from the measured
    base (d_low of the pivot to the nearest conductor minus the class's reach)."""
    keepouts_entered: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.skipped and self.clearance is not None and self.clearance.nearest is not None

    @property
    def truncated(self) -> tuple[str, ...]:
        """The image sides cutting this object's box."""
        return self.gcdr.truncated if self.gcdr is not None else ()

    @property
    def ranged(self) -> bool:
        """Ranged with a usable σ: its distance can drive the alarm level."""
        if not self.ok:
            return False
        near = self.clearance.nearest
        return (math.isfinite(near.distance_m) and math.isfinite(near.sigma_m) and near.sigma_m >= 0
                and math.isfinite(self.gcdr.sigma))

    def as_dict(self) -> dict[str, Any]:
        d = self.detection
        out: dict[str, Any] = {"class": d.class_name, "hazard": d.hazard, "score": round(d.score, 4),
                               "box2d": [round(float(v), 2) for v in d.box], "truth_id": d.truth_id,
                               "edge_shift_px": finite_or_none(d.edge_shift_px),
                               "track_id": self.track_id, "skipped": self.skipped or None,
                               "n_points": self.n_points, "n_gated": self.n_gated,
                               "truncated": list(self.truncated), "unmeasured": self.unmeasured or None,
                               "reach_d_low_m": finite_or_none(self.reach_d_low_m),
                               "keepouts_entered": list(self.keepouts_entered)}
        if self.gcdr is not None:
            out["gcdr"] = self.gcdr.as_dict()
        if self.box3d is not None:
            out["box3d"] = self.box3d.as_dict()
        if self.top is not None:
            out["top"] = [float(v) for v in self.top]
        if self.clearance is not None:
            near = self.clearance.nearest
            out["nearest"] = near.as_dict() if near else None
            out["distances"] = {e.element_id: e.as_dict() for e in self.clearance.elements}
        return out


@dataclass
class FrameResult:
    seq: int
    t_capture: float
    objects: list[ObjectResult]
    tracks: list[TrackState]
    anchor: AnchorResult | None
    motion: MotionResult | None
    stage_ms: dict[str, float]
    faults: list[str] = field(default_factory=list)
    suppressed: list[dict[str, Any]] = field(default_factory=list)
    """Detections taken for the site's own towers (class, score, box, site_tower): not hazards."""

    @property
    def nearest(self) -> ObjectResult | None:
        ok = [o for o in self.objects if o.ok]
        return min(ok, key=lambda o: o.clearance.nearest.d_low_m) if ok else None

    @property
    def hazard_unmeasured(self) -> list[int]:
        """Ids of the confirmed alarmable tracks seen this frame that could not be ranged."""
        return sorted(m.track_id for m in alarm_inputs(self) if "hazard_unmeasured" in m.causes)

    def as_dict(self) -> dict[str, Any]:
        a = self.anchor
        m = self.motion
        return {
            "seq": self.seq, "t": self.t_capture,
            "objects": [o.as_dict() for o in self.objects],
            "tracks": [_track_dict(t) for t in self.tracks],
            "anchor": None if a is None else {"a": finite_or_none(a.a), "b": finite_or_none(a.b),
                                              "residual": finite_or_none(a.residual),
                                              "inlier_fraction": finite_or_none(a.inlier_fraction), "ok": a.ok,
                                              "reason": a.reason or None},
            "motion": None if m is None else {"moved": m.moved, "angle_deg": finite_or_none(m.angle_deg), "ok": m.ok,
                                              "reason": m.reason or None},
            "stage_ms": {k: round(v, 3) for k, v in self.stage_ms.items()},
            "faults": list(self.faults),
            "suppressed": list(self.suppressed),
        }



def _track_dict(t: TrackState) -> dict[str, Any]:
    return {"id": t.track_id, "class": t.hazard_class, "confirmed": t.confirmed, "measured": t.measured,
            "alarmable": t.alarmable, "alarm_class": t.alarm_class or None, "unmeasured": t.unmeasured or None,
            "causes": list(t.causes),
            "position": [finite_or_none(v) for v in t.position], "velocity": [finite_or_none(v) for v in t.velocity],
            "speed_mps": finite_or_none(t.speed_mps), "stationary": t.stationary, "distance_m": finite_or_none(t.distance_m),
            "approach_speed_mps": finite_or_none(t.approach_speed_mps), "time_to_breach_s": finite_or_none(t.time_to_breach_s),
            "element": t.element}


@dataclass(frozen=True)
class PerceptionSettings:
    k_sigma: float = 2.0
    n_points: int = 512        # PPCDO's cloud (farthest-point sampled)
    max_points: int = 4096     # clearance is measured on up to this many foreground points
    motion_every: int = 15
    motion_threshold_deg: float = 0.3
    min_anchor_inliers: float = 0.6
    wire_watch: bool = True    # foreign objects on the conductors from the wires' own pixels (wire_watch.py)
    slewing_plane: bool = False   # working parts onto one vertical plane (gcdr.snap_to_slewing_plane)


class StageTimer:
    """Milliseconds per named stage of one frame, all from one clock (FrameResult.stage_ms)."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.start = self._t = clock()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        """The time since the last lap (or reset) was stage ``name``."""
        now = self.clock()
        self.ms[name] = (now - self._t) * 1e3
        self._t = now

    def reset(self) -> None:
        """The time from the last lap to now belongs to no stage (it still counts in the total)."""
        self._t = self.clock()

    def total(self) -> dict[str, float]:
        self.ms["total"] = (self.clock() - self.start) * 1e3
        return self.ms


Fork = Callable[[Callable[[], Any]], Callable[[], Any]]
"""Starts a call elsewhere and returns the function that waits for its value (Perception.infer)."""


@dataclass
class Inference:
    """What the models made of one frame (Perception.infer), all Perception.finish needs.

    ``stage_ms``: "detect" and "depth", each its own call's time, and "inference", the wall time
    of the whole model stage (less than their sum when they ran side by side)."""

    frame: Frame
    boxes: list[DetectionInput]
    oracle_boxes: bool
    capped: bool
    depth: Any | None
    """The depth model's output (``values``, ``kind``), None without a model or with oracle depth."""
    oracle_depth: np.ndarray | None
    stage_ms: dict[str, float]


class DetectorRunner(Protocol):
    """What Perception needs of a detector (pipeline.detector.Detector, or a test's fake): each
    detection has ``box``, ``class_name``, ``hazard``, ``score``, ``height_m`` and
    ``height_log_sigma``. An optional ``capped`` counts the detections the per-frame cap dropped."""

    def detect(self, image: np.ndarray) -> Sequence[Any]: ...


class DepthRunner(Protocol):
    """A depth model (pipeline.depth_model.DepthModel): ``predict`` returns an object with
    ``values`` (H, W) and ``kind`` ("relative" inverse depth, or "metric")."""

    def predict(self, image: np.ndarray) -> Any: ...


class EdgeRefiner(Protocol):
    """The box-edge model (pipeline.box_edge.EdgeModel): each box's bottom edge read again from
    the frame, or None where it has no reading."""

    def refine(self, image: np.ndarray, boxes: Sequence[Sequence[float]]) -> list[Any]: ...


class PointRefiner(Protocol):
    """PPCDO (pipeline.ppcdo.Ppcdo): refines ``points`` (its input size) pseudo points at a time."""

    points: int

    def refine(self, points: np.ndarray) -> np.ndarray: ...


DETECTOR_BOX_ORIGIN_PX = 0.5
"""Detectors report boxes in continuous image coordinates from the image's top-left corner (the
convention detector training uses: our labels put x2 at the last pixel + 1, as YOLO-style labels
do), where a pixel centre lies at c + ½; the camera model puts it at c. Perception subtracts this
from every detector box, or a box's bottom edge reads half a pixel low: about 1.6 m nearer
through the ground contact at 125 m from a 10 m pole (fy = 500 px at 640 × 360)."""


class Perception:
    """The per-frame pipeline of one camera. Models are optional so that evaluation can feed
    oracle boxes / depth; without a depth model and without oracle depth the network cue is
    absent and GCDR ranges objects from their height prior and ground contact."""

    def __init__(self, site: Site, frame_size: tuple[int, int], classes: dict[str, HazardClass], *,
                 detector: DetectorRunner | None = None, depth_model: DepthRunner | None = None,
                 ppcdo: PointRefiner | None = None, edge: EdgeRefiner | None = None,
                 settings: PerceptionSettings = PerceptionSettings(), tracker: Tracker | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 cpu_clock: Callable[[], float] = time.thread_time):
        w, h = frame_size
        cam = site.camera
        if (w, h) != cam.size:
            cam = Camera(cam.intrinsics.scaled(w, h), cam.pose)
        self.site = site.with_camera(cam)
        self.camera = cam
        self.classes = classes
        self.detector = detector
        self.depth_model = depth_model
        self.ppcdo = ppcdo
        self.edge = edge
        self._refined_edge_sigma = edge_model_sigma(edge)
        self.settings = settings
        self.tracker = tracker or Tracker()
        self.clock = clock
        self.cpu_clock = cpu_clock
        # Anchoring fits the depth network to what it sees, which through a lattice tower is
        # mostly the ground behind; segmenting a hazard from the scene must instead treat tower
        # members (and what lies behind them) as background, or a crane in front of a tower
        # picks up tower pixels and measures itself onto the tower.
        self.background = background_depth(self.site, cam)
        self.background_solid = background_depth(self.site, cam, include_towers=True)
        self._background_samples = background_samples(self.background)
        self._motion: CameraMotionDetector | None = None
        self._last_motion: MotionResult | None = None
        self._frames = 0
        self.structures = SiteStructureFilter(self.site, cam)
        self.wire_watch = (WireWatch(WireCorridor(self.site, cam, sky=~np.isfinite(self.background)))
                           if settings.wire_watch else None)
        compile_loops(self.site)
        self._warm_object_path()

    def _warm_object_path(self) -> None:
        """One made-up object through every per-object stage at start-up: numba compiles (or
        loads) the object path's loops for this camera's arrays, and the lens table is built,
        before the unit reports ready rather than on the first hazard. Touches no state."""
        w, h = self.camera.size
        box = (0.4 * w, 0.5 * h, 0.45 * w, 0.6 * h)
        near = np.where(np.isfinite(self.background_solid), 0.5 * self.background_solid, 50.0)
        name = next(iter(self.classes), "warm-up")
        hazard = self.classes[name].hazard if name in self.classes else "machine"
        self._objects([DetectionInput(box, name, hazard)], near, 0.02, False)

    def set_motion_reference(self, image: np.ndarray) -> None:
        """The commissioning image the camera's pose was calibrated on."""
        self._motion = CameraMotionDetector(image, self.camera, threshold_deg=self.settings.motion_threshold_deg)

    # -- stages ------------------------------------------------------------------------------------
    def _detect(self, image: np.ndarray) -> list[DetectionInput]:
        found = [d for d in self.detector.detect(image) if d.hazard != "ignore"]
        edges = self.edge.refine(image, [d.box for d in found]) if self.edge is not None and found else ()
        out = []
        for i, d in enumerate(found):
            x1, y1, x2, y2 = (float(v) for v in d.box)
            e = edges[i] if i < len(edges) else None
            if e is not None:
                y2 = e.y2
            o = DETECTOR_BOX_ORIGIN_PX
            out.append(DetectionInput((x1 - o, y1 - o, x2 - o, y2 - o), d.class_name, d.hazard, float(d.score),
                                      d.height_m, d.height_log_sigma,
                                      edge_shift_px=None if e is None else e.shift_px))
        return out

    def _class(self, det: DetectionInput) -> HazardClass:
        """The detection's class entry; a class the table does not know has no height prior, the
        default back extent and drives."""
        known = self.classes.get(det.class_name)
        return known or HazardClass(det.class_name, det.hazard, ClassPrior(height_prior=False))

    def _prior(self, det: DetectionInput) -> ClassPrior:
        return self._class(det).prior

    def process(self, frame: Frame, *, boxes: list[DetectionInput] | None = None,
                depth: np.ndarray | None = None) -> FrameResult:
        """Run every stage on ``frame``. ``boxes`` / ``depth`` (metric, planar, NaN unknown)
        replace the detector / depth model (oracle evaluation). The same as
        ``finish(infer(frame, ...))``, the two halves a pipelined loop runs apart."""
        return self.finish(self.infer(frame, boxes=boxes, depth=depth))

    def infer(self, frame: Frame, *, boxes: list[DetectionInput] | None = None,
              depth: np.ndarray | None = None, fork: Fork | None = None) -> Inference:
        """The model stages of ``frame``: the detector (unless ``boxes``) and the depth network
        (unless ``depth``). They read the image only and touch no state of this object, so the
        inference of one frame may run while ``finish`` runs on the frame before it.

        ``fork``: a function that starts a call elsewhere and returns the function that waits for
        its value (or raises its exception). Given one, the depth network runs through it beside
        the detector; without it the two run one after the other. pipeline/ starts no thread of
        its own. Should the detector fail, the depth call is still waited for, so no model call of
        this frame is left running."""
        clock = self.clock
        t_start = clock()
        image = frame.image
        ms: dict[str, float] = {}
        run_detector = boxes is None and self.detector is not None
        run_depth = depth is None and self.depth_model is not None

        def depth_call() -> Any:
            t0 = clock()
            out = self.depth_model.predict(image)
            ms["depth"] = (clock() - t0) * 1e3
            return out

        join = fork(depth_call) if fork is not None and run_depth and run_detector else None
        detections, capped = boxes, False
        try:
            if boxes is None:
                t0 = clock()
                detections = self._detect(image) if self.detector is not None else []
                capped = bool(getattr(self.detector, "capped", 0))   # more than models.max_objects
                ms["detect"] = (clock() - t0) * 1e3
        except BaseException:
            if join is not None:
                try:
                    join()
                except BaseException:   # noqa: BLE001 - the detector's failure is the one raised
                    pass
            raise
        depth_output = None
        if join is not None:
            depth_output = join()
        elif run_depth:
            depth_output = depth_call()
        ordered = {k: ms[k] for k in ("detect", "depth") if k in ms}
        ordered["inference"] = (clock() - t_start) * 1e3
        return Inference(frame, detections, boxes is not None, capped, depth_output,
                         None if depth is None else depth, ordered)

    def finish(self, inference: Inference) -> FrameResult:
        """Every stage after the models, on ``inference`` (``infer``'s, of this Perception):
        site structures, anchoring, the camera-motion check, the objects and the tracks. Frames
        must be finished in capture order: the tracker and the motion check carry state."""
        timer = StageTimer(self.clock)
        faults: list[str] = []
        frame = inference.frame
        image = frame.image
        boxes = inference.boxes
        depth = inference.oracle_depth

        suppressed: list[dict[str, Any]] = []
        if not inference.oracle_boxes:
            if inference.capped:
                faults.append("DETECTIONS_CAPPED")
            boxes, suppressed = self._site_structures(boxes)
        timer.reset()

        metric = None
        anchor_result = None
        if depth is not None:
            metric = MetricDepth.of(np.asarray(depth, dtype=np.float64))
        elif inference.depth is not None:
            out = inference.depth
            anchor_result = anchor(out.values, self.background, [b.box for b in boxes],
                                   metric=(out.kind == "metric"), samples=self._background_samples,
                                   min_inlier_fraction=self.settings.min_anchor_inliers)
            timer.lap("anchor")
            if anchor_result.ok:
                metric = anchor_result.depth
            else:
                faults.append("DEPTH_ANCHOR_FAILED")
        timer.reset()

        if self._motion is not None and self._frames % max(1, self.settings.motion_every) == 0:
            self._last_motion = self._motion.check(image)
            timer.lap("motion")
        motion = self._last_motion
        moved = motion is not None and motion.moved
        if moved:
            faults.append("CAMERA_MOVED")
        on_wires: list[WireObject] = []
        if self.wire_watch is not None:
            if moved:
                self.wire_watch.reset()
            on_wires = self.wire_watch.update(frame.t_capture, image, [b.box for b in boxes])
            timer.lap("wires")

        if depth is not None:
            residual = ORACLE_DEPTH_RESIDUAL
        elif anchor_result is not None and anchor_result.ok:
            residual = anchor_result.residual
        else:
            residual = math.nan
        oracle = depth is not None
        cpu0 = self.cpu_clock()
        objects = self._objects(boxes, metric, residual, oracle, on_wires)
        if any(o.unmeasured and o.detection.hazard in ALARM_HAZARDS for o in objects):
            faults.append("HAZARD_UNMEASURED")  # seen but not ranged: never a silent "safe"
        timer.lap("objects")
        objects_cpu_ms = (self.cpu_clock() - cpu0) * 1e3

        inputs, index = [], []
        for i, o in enumerate(objects):
            if (x := self._track_input(o)) is not None:
                inputs.append(x)
                index.append(i)
        tracks = self.tracker.update(frame.t_capture, inputs)
        for tr in tracks:
            if tr.measured and tr.detection is not None:
                objects[index[tr.detection]].track_id = tr.track_id
        timer.lap("track")
        finished = timer.total()
        stage = {**inference.stage_ms, **finished, "objects_cpu": objects_cpu_ms}
        stage["total"] = inference.stage_ms.get("inference", 0.0) + finished["total"]
        self._frames += 1
        return FrameResult(frame.seq, frame.t_capture, objects, tracks, anchor_result, motion, stage, faults,
                           suppressed)

    def _site_structures(self, boxes: list[DetectionInput]) -> tuple[list[DetectionInput], list[dict[str, Any]]]:
        """Detections that are the site's own towers (pipeline/site_silhouettes.py) leave the
        hazard list and are reported in ``FrameResult.suppressed``."""
        keep, gone = [], []
        for det in boxes:
            tower = self.structures.tower_of(det.box, det.hazard)
            if tower is None:
                keep.append(det)
            else:
                gone.append({"class": det.class_name, "score": round(det.score, 4),
                             "box2d": [round(float(v), 2) for v in det.box], "site_tower": tower})
        return keep, gone

    def _track_input(self, o: ObjectResult) -> TrackInput | None:
        """The tracker's view of one object. Ranged objects carry their position and distance;
        a hazard that could not be ranged still goes in (position None, with the reason), so its
        track lives and the policy hears of it; only boxes too small to be more than noise, that
        were not ranged, stay out."""
        d = o.detection
        alarmable = d.hazard in ALARM_HAZARDS
        causes = tuple(["truncated"] if o.truncated else []) + tuple(f"keepout:{k}" for k in o.keepouts_entered)
        floor = max([Level[self.site.on_enter(k).upper()] for k in o.keepouts_entered], default=Level.NONE)
        if o.gcdr is not None and o.gcdr.conflict and o.ranged:
            floor, causes = max(floor, Level.WARNING), (*causes, "hazard_unmeasured", "cues_disagree")
        if o.gcdr is not None and o.gcdr.used == ["wire"]:
            causes = (*causes, "on_wire")      # the wire watch's: its range is the wire's, not measured
        if o.ranged:
            near = o.clearance.nearest
            pos = o.box3d.center if o.box3d is not None else np.median(o.points, axis=0)
            k = self.camera.intrinsics
            extent = max((d.box[2] - d.box[0]) / k.fx, (d.box[3] - d.box[1]) / k.fy) * float(o.gcdr.z)
            return TrackInput(d.box, tuple(float(v) for v in pos), float(o.gcdr.sigma), d.class_name, d.score,
                              float(near.distance_m), float(near.alarm_sigma_m), near.element_id, alarmable=alarmable,
                              floor=floor, causes=causes, reach_d_low_m=o.reach_d_low_m, extent_m=extent,
                              kind=d.hazard, fixed=self._class(d).fixed)
        if not o.unmeasured:
            return None
        return TrackInput(d.box, None, math.nan, d.class_name, d.score, alarmable=alarmable,
                          unmeasured=o.unmeasured, floor=floor, causes=causes, reach_d_low_m=o.reach_d_low_m,
                          kind=d.hazard, fixed=self._class(d).fixed)

    def _objects(self, boxes: list[DetectionInput], metric: MetricDepth | None, residual: float,
                 oracle_depth: bool, on_wires: list[WireObject] = ()) -> list[ObjectResult]:
        """Every detection of the frame, and every object the wire watch found on a conductor:
        each object's cloud on its own, then all the clearance queries of the frame together
        (hazard.measure_many: three passes over the site, the reach envelopes' pivots riding on
        the first), then each object's result and verdict."""
        contacts = ground_contacts([det.box for det in boxes], self.camera, self.site.ground)
        prepared = [self._prepare_object(det, metric, residual, oracle_depth, contact)
                    for det, contact in zip(boxes, contacts)]
        prepared += [self._prepare_on_wire(w) for w in on_wires]
        requests = [req for _, req, _ in prepared if req is not None]
        pivots = [pv for _, req, pv in prepared if req is not None and pv is not None]
        clearances, pivot_distances = measure_many(self.site.distances, requests,
                                                   nominal=self.site.nominal_distances, extra=pivots)
        clearances, pivot_distances = iter(clearances), iter(pivot_distances)
        out = []
        for res, req, pv in prepared:
            clearance = next(clearances) if req is not None else None
            reach = next(pivot_distances) if req is not None and pv is not None else None
            out.append(self._verdict(self._measure_object(res, clearance, reach)))
        return out

    def _measure_object(self, res: ObjectResult, clearance: HazardMeasurement | None,
                        reach: list[float] | None) -> ObjectResult:
        """One object's measurement from the frame's batched queries: its clearances, the
        keep-outs it entered, and its reach envelope's nearest approach (``reach``: its pivots'
        distance to each site element, ``_reach_pivots``). A skipped object comes with neither."""
        if clearance is None:
            return res
        res.clearance = clearance
        res.keepouts_entered = tuple(e.element_id for e in clearance.elements
                                     if e.kind == "keepout" and np.isfinite(e.d_low_m) and e.d_low_m <= 0.0)
        if reach is not None:
            d = [x for x, kind in zip(reach, self.site.distances.element_kinds)
                 if kind == "conductor" and math.isfinite(x)]
            res.reach_d_low_m = float(min(d) - self._prior(res.detection).reach_m) if d else None
        return res

    def _verdict(self, res: ObjectResult) -> ObjectResult:
        det = res.detection
        if not res.ok:
            if _box_size(det.box) > 0 and _box_size(det.box) >= UNMEASURED_MIN_PX:
                res.unmeasured = res.skipped or "not ranged"
        elif not res.ranged:
            res.unmeasured = "distance σ is not finite"
        elif res.gcdr.conflict:
            res.unmeasured = res.gcdr.conflict
        return res

    def _prepare_object(self, det: DetectionInput, metric: MetricDepth | None, residual: float,
                        oracle_depth: bool = False, contact: tuple[np.ndarray, float] | None = None
                        ) -> tuple[ObjectResult, MeasureRequest | None, np.ndarray | None]:
        """One object up to its clearance query: (result so far, the query — None when it was
        skipped —, the reach envelope's pivot points or None). ``contact``: its entry of the
        frame's ``ground_contacts``."""
        res = ObjectResult(det)
        prior = self._prior(det)
        rigid = prior.height_prior and math.isfinite(prior.height_m)   # a car, a person: size known
        lifted = None
        if metric is not None:
            lifted = lift(det.box, metric, self.camera, self.background_solid, n_points=self.settings.max_points,
                          split_background=rigid)
        head = None
        if det.height_m is not None and det.height_log_sigma is not None:
            head = (det.height_m, 2.0 * det.height_log_sigma)
        g = refine(det.box, self.camera, prior=prior, ground=self.site.ground, height_head=head,
                   fg_depth=lifted.depth if lifted is not None and lifted.ok else None,
                   anchor_residual=residual, dsf=ORACLE_DSF if oracle_depth else model_dsf(self.depth_model),
                   edge_sigma=LABEL_EDGE_SIGMA if det.truth_id is not None else detector_edge_sigma(self.detector),
                   bottom_edge_sigma=self._bottom_edge_sigma(det),
                   network_rel_floor=ORACLE_DEPTH_RESIDUAL if oracle_depth else 0.02, ground_contact=contact)
        res.gcdr = g
        if not g.ok:
            res.skipped = g.reason or "no depth cue"
            return res, None, None
        pivots = self._reach_pivots(det, g, lifted)
        if lifted is not None and lifted.ok:
            reach = _reach_behind(prior)
            centre = self.camera.pose.centre
            points, _ = rescale_points(lifted.points, g.z, self.camera)
            points, res.n_gated = gate_far_tail(points, g.z, det.box, self.camera, max_behind_m=reach)
            if rigid:
                points, n = bound_rigid_depth(points, g.z, RIGID_EXTENT_FACTOR * prior.height_m, self.camera)
                res.n_gated += n
            if pivots is not None:      # the middle pivot stands at the fused depth
                points, n = bound_to_reach(points, centre, pivots[1], reach)
                res.n_gated += n
                if self.settings.slewing_plane:
                    points, n, _ = snap_to_slewing_plane(points, centre, pivots[1], SLEW_PLANE_ABOVE_PIVOT_M, reach)
                    res.n_gated += n
        else:
            points = self._box_plane(det.box, g.z)
        if self.ppcdo is not None and len(points) >= self.ppcdo.points:
            points = self._refine_points(points[farthest_point_sampling(points, self.ppcdo.points)])
        res.points = points
        res.n_points = len(points)
        res.box3d, res.top = fit_on_ground(points, self.site.ground)
        query = points if len(points) >= 16 or res.box3d is None else np.vstack([points, res.box3d.corners()])
        footprint = g.z / self.camera.intrinsics.fx
        request = MeasureRequest(query, self.camera.pose.centre, g.z, g.sigma, self.settings.k_sigma,
                                 footprint_m=footprint, back_extent_m=self._back_extent(det))
        return res, request, pivots

    def _refine_points(self, points: np.ndarray) -> np.ndarray:
        """PPCDO on site-frame points: the refiner works in the camera frame it was trained in
        (the depth network's smear runs along the camera's z), so the points go there and back."""
        cam = self.camera
        return cam.camera_to_world(self.ppcdo.refine(cam.world_to_camera(points)))

    def _prepare_on_wire(self, w: WireObject) -> tuple[ObjectResult, MeasureRequest, None]:
        """An object the wire watch found on a conductor, ranged where its pixels' rays meet the
        conductor's vertical plane (its one cue, "wire"), with σ its size, at least WIRE_MIN_SIGMA_M."""
        res = ObjectResult(DetectionInput(w.box, WIRE_CLASS, "foreign_object", score=1.0))
        sigma = max(w.size_m, WIRE_MIN_SIGMA_M)
        cue = Cue("wire", w.depth_m, sigma / math.sqrt(2.0), True,
                  f"on {w.conductor_id}'s pixels since t={w.since:.1f}: range taken as the wire's")
        res.gcdr = GcdrResult(w.depth_m, sigma, {"wire": cue}, ["wire"], {})
        res.points = w.points
        res.n_points = len(w.points)
        res.top = highest_point(w.points)
        request = MeasureRequest(w.points, self.camera.pose.centre, w.depth_m, sigma, self.settings.k_sigma,
                                 footprint_m=w.depth_m / self.camera.intrinsics.fx, back_extent_m=0.0)
        return res, request, None

    def _reach_pivots(self, det: DetectionInput, g: GcdrResult, lifted: LiftResult | None = None
                      ) -> np.ndarray | None:
        """Reach envelope of an articulated class: the pivot above the measured ground contact
        (the ray through the box's bottom edge in the column where ``lifted`` shows the chassis
        standing — ``lifting.base_column`` —, else the box's centre, dropped to the ground) anywhere in its
        depth interval z ± k·σ; its least distance to a conductor there, less the class's reach, is the
        object's ``reach_d_low_m`` (``_objects``). None without a reach figure or a usable depth."""
        prior = self._prior(det)
        if not (math.isfinite(prior.reach_m) and g.ok and math.isfinite(g.sigma)):
            return None
        x1, _, x2, y2 = det.box
        k = self.settings.k_sigma
        zs = np.array([max(g.z - k * g.sigma, 0.1 * g.z), g.z, g.z + k * g.sigma])
        column = base_column(lifted) if lifted is not None and lifted.ok else math.nan
        u = column if math.isfinite(column) else 0.5 * (x1 + x2)
        base = self.camera.unproject_ray(u, y2, zs)
        gz = self.site.ground.height(base[:, 0], base[:, 1])
        base[:, 2] = np.where(np.isfinite(gz), gz, base[:, 2]) + prior.pivot_height_m
        return base

    def _bottom_edge_sigma(self, det: DetectionInput) -> BoxEdgeSigma | None:
        """The σ the edge model states for a bottom edge it read again (None where it did not,
        or states none: the bottom keeps the box's edge σ)."""
        return self._refined_edge_sigma if det.edge_shift_px is not None else None

    def _back_extent(self, det: DetectionInput) -> float:
        return self._class(det).back_extent_m

    def _box_plane(self, box, z: float) -> np.ndarray:
        """Points of a fronto-parallel plane over the box at planar depth z: the object's extent
        when no depth map says more."""
        x1, y1, x2, y2 = box
        us, vs = np.meshgrid(np.linspace(x1, x2, FALLBACK_GRID), np.linspace(y1, y2, FALLBACK_GRID))
        uv = np.column_stack([us.ravel(), vs.ravel()])
        return self.camera.unproject(uv, np.full(len(uv), z))


def compile_loops(site: Site) -> None:
    """Run the compiled loops once on tiny inputs, so that numba compiles them (or loads them
    from its cache) at start-up, before the unit reports ready, not on the first frame under the
    watchdog: cold they took 17 s on an idle 2-core machine and 45 s on a busy one, from the cache about 1 s."""
    centre = site.camera.pose.centre
    measure(site.distances, centre + np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0]]), centre, 10.0, 1.0)
    bg = np.linspace(20.0, 200.0, 32 * 32).reshape(32, 32)
    for dtype in (np.float32, np.float64):     # a network's output, and other arrays
        for samples in (None, background_samples(bg)):
            anchor((1.0 / bg).astype(dtype), bg, samples=samples)
            anchor(bg.astype(dtype), bg, metric=True, samples=samples)
    Camera(replace(site.camera.intrinsics, dist=(1e-3, 0.0, 0.0, 0.0)), site.camera.pose).normalised(np.zeros((1, 2)))
    farthest_point_sampling(bg.reshape(-1, 4)[:, :3], 8)
    bound_to_reach(np.array([[0.0, 10.0, 0.0]]) + centre, centre, centre + np.array([0.0, 10.0, 0.0]), 1.0)


def _reach_behind(prior: ClassPrior) -> float:
    """How far behind its visible surface a class can reach (m): an articulated machine's reach
    from its pivot, the pivot up to the footprint's far side (twice the contact offset, which
    measures to the centre) behind that surface; unbounded for a class without a reach."""
    if not math.isfinite(prior.reach_m):
        return math.inf
    return prior.reach_m + 2.0 * prior.contact_offset_m


def detector_edge_sigma(detector: Any) -> BoxEdgeSigma:
    """The box-edge σ its manifest states for ``detector``; a labelled box's without one."""
    spec = getattr(getattr(detector, "manifest", None), "box_edge_sigma", None)
    return BoxEdgeSigma(*spec) if spec else LABEL_EDGE_SIGMA


def edge_model_sigma(edge: Any) -> BoxEdgeSigma | None:
    """The σ its manifest states for a bottom edge ``edge`` read again; None without one."""
    spec = getattr(edge, "edge_sigma", None)
    return BoxEdgeSigma(*spec) if spec else None


def model_dsf(depth_model: Any) -> DistanceSensitivity:
    """The DSF table its manifest states for ``depth_model``; the placeholder without one."""
    spec = getattr(getattr(depth_model, "manifest", None), "dsf", None)
    return DistanceSensitivity(*spec) if spec else DEFAULT_DSF


def alarm_inputs(result: FrameResult) -> list[TrackMeasurement]:
    """The alarm policy's input from one frame: every confirmed alarmable track a detection
    joined this frame, ranged or not (tracking.TrackState.to_measurement)."""
    return [m for t in result.tracks if (m := t.to_measurement()) is not None]


def _box_size(box) -> float:
    x1, y1, x2, y2 = box
    return min(x2 - x1, y2 - y1)


def truth_detections(truth: dict[str, Any] | None, classes: dict[str, HazardClass]) -> list[DetectionInput]:
    """Oracle boxes from a recording's truth: every visible object with a 2D box."""
    out = []
    for obj in (truth or {}).get("objects", []):
        box = obj.get("box2d")
        if not obj.get("visible", True) or not box:
            continue
        cls = obj.get("class", "")
        hazard = classes[cls].hazard if cls in classes else "machine"
        out.append(DetectionInput(tuple(float(v) for v in box), cls, hazard, 1.0, truth_id=obj.get("id")))
    return out

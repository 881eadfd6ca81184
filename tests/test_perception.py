"""Perception on twin frames with oracle inputs, and its behaviour on bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_host.unit.models_loader import load_hazard_classes
from pipeline.frame import Frame
from pipeline.perception import DetectionInput, Perception, truth_detections
from sim.scenario import load
from sim.twin import Twin

CLASSES = load_hazard_classes()


def twin_frames(name: str, step: int, size=(640, 360), seed: int = 5):
    tw = Twin(load(name), seed=seed, size=size)
    for i in range(0, tw.n_frames, step):
        f = tw.render(i)
        depth = np.where(np.isfinite(f.depth), f.depth, np.nan).astype(np.float32)
        yield tw, Frame(i + 1, 1.7e9 + f.t, f.image, depth=depth, truth=f.truth)


def oracle_errors(name: str, step: int) -> list[tuple[float, float, float, float]]:
    """(measured d, true d, range from camera, one pixel's footprint there) of every visible
    object, d to the wires' nominal curves (where the twin hangs them)."""
    out, perception = [], None
    for tw, frame in twin_frames(name, step):
        if perception is None:
            perception = Perception(tw.site, tw.size, CLASSES)
        boxes = truth_detections(frame.truth, CLASSES)
        result = perception.process(frame, boxes=boxes, depth=frame.depth)
        truth = {o["id"]: o for o in frame.truth["objects"]}
        for obj in result.objects:
            t = truth[obj.detection.truth_id]
            x1, y1, x2, y2 = obj.detection.box
            if min(x2 - x1, y2 - y1) < 4:  # slivers at the image edge: skipped, with the reason
                assert not obj.ok and obj.skipped
                continue
            assert obj.ok, obj.skipped
            d = min(e.nominal_m for e in obj.clearance.elements if e.element_id in t["distances"])
            rng = np.linalg.norm(np.asarray(t["box3d"]["center"]) - perception.camera.pose.centre)
            footprint = obj.gcdr.z / perception.camera.intrinsics.fx
            out.append((d, t["nearest"]["distance"], rng, footprint))
    return out


@pytest.mark.parametrize("scenario", ["crane_breach", "excavator_pass"])
def test_oracle_boxes_and_depth_measure_within_one_percent(scenario):
    """With truth boxes and depth the remaining error is the pipeline's own geometry (lifting,
    rescaling, distance). Relative error is scored where it means something (d_true ≥ 5 m);
    nearer, the bound is absolute: the object's nearest point is only known to the pixel it
    was sampled at, so |d − d_true| stays within one pixel's footprint at the object's range."""
    rows = np.asarray(oracle_errors(scenario, step=10))
    d, d_true, rng, footprint = rows.T
    rel = np.abs(d - d_true) / d_true
    far = d_true >= 5.0
    print(f"{scenario}: n={len(rows)} median rel {np.median(rel):.4f}, at d_true>=5 m {np.median(rel[far]):.4f}; "
          f"max |err| {np.max(np.abs(d - d_true)):.3f} m; range {rng.min():.0f}-{rng.max():.0f} m")
    assert far.sum() >= 10
    assert np.median(rel[far]) <= 0.01
    near = ~far
    assert np.all(np.abs(d - d_true)[near] <= footprint[near] + 0.05)


@pytest.fixture(scope="module")
def one_frame():
    tw = Twin(load("excavator_pass"), seed=1, size=(320, 180))
    f = tw.render(tw.n_frames // 2)
    frame = Frame(1, 1.7e9, f.image, depth=np.where(np.isfinite(f.depth), f.depth, np.nan).astype(np.float32),
                  truth=f.truth)
    return Perception(tw.site, tw.size, CLASSES), frame


@pytest.mark.parametrize("case", ["nan", "inf", "zeros", "empty_boxes", "border", "tiny", "outside"])
def test_bad_inputs_give_defined_results(one_frame, case):
    perception, frame = one_frame
    h, w = frame.image.shape[:2]
    boxes = truth_detections(frame.truth, CLASSES) or [DetectionInput((100, 80, 140, 120), "excavator", "machine")]
    depth = frame.depth
    if case == "nan":
        depth = np.full_like(depth, np.nan)
    elif case == "inf":
        depth = np.full_like(depth, np.inf)
    elif case == "zeros":
        depth = np.zeros_like(depth)
    elif case == "empty_boxes":
        boxes = []
    elif case == "border":
        boxes = [DetectionInput((0, 0, 40, h), "person", "person")]
    elif case == "tiny":
        boxes = [DetectionInput((50, 50, 51, 51), "person", "person")]
    elif case == "outside":
        boxes = [DetectionInput((w + 10, h + 10, w + 50, h + 60), "car", "vehicle")]
    result = perception.process(frame, boxes=boxes, depth=depth)
    assert len(result.objects) == len(boxes)
    for obj in result.objects:
        if not obj.ok:
            assert obj.skipped, "a dropped object says why"
        else:
            near = obj.clearance.nearest
            assert math.isfinite(near.distance_m) and near.sigma_m > 0
    result.as_dict()  # JSON-ready whatever happened


def test_without_depth_gcdr_ranges_from_geometry(one_frame):
    """No depth model and no oracle depth: height prior / ground contact still give a range."""
    perception, frame = one_frame
    boxes = truth_detections(frame.truth, CLASSES)
    assert boxes
    result = perception.process(frame, boxes=boxes)
    obj = result.objects[0]
    assert obj.ok and "network" not in obj.gcdr.used and obj.gcdr.used


def test_a_hazard_that_cannot_be_ranged_is_a_fault_not_a_silent_safe(one_frame):
    perception, frame = one_frame
    nan = np.full_like(frame.depth, np.nan)
    border = [DetectionInput((0, 0, 60, frame.image.shape[0]), "mobile_crane", "machine")]
    result = perception.process(frame, boxes=border, depth=nan)
    assert not result.objects[0].ok and "HAZARD_UNMEASURED" in result.faults
    bird = [DetectionInput((0, 0, 60, frame.image.shape[0]), "bird", "animal")]
    assert "HAZARD_UNMEASURED" not in perception.process(frame, boxes=bird, depth=nan).faults


def test_detector_boxes_carry_the_detectors_edge_sigma_and_truth_boxes_a_labels(one_frame):
    """The same box from a detector whose manifest states a loose edge σ, and as a truth box:
    the detector's ground cue is wider; a runner without a manifest keeps the labelled σ."""
    from types import SimpleNamespace

    from pipeline.gcdr import DEFAULT_DSF, LABEL_EDGE_SIGMA, BoxEdgeSigma
    from pipeline.perception import DETECTOR_BOX_ORIGIN_PX, detector_edge_sigma, model_dsf
    perception, frame = one_frame
    truth = truth_detections(frame.truth, CLASSES)[0]

    class Runner:
        manifest = SimpleNamespace(box_edge_sigma=(3.0, 0.05))

        def detect(self, image):      # the truth box in the detector's corner-origin coordinates
            return [SimpleNamespace(box=tuple(v + DETECTOR_BOX_ORIGIN_PX for v in truth.box),
                                    class_name=truth.class_name, hazard=truth.hazard,
                                    score=0.9, height_m=None, height_log_sigma=None)]

    assert detector_edge_sigma(Runner()) == BoxEdgeSigma(3.0, 0.05)
    assert detector_edge_sigma(None) is LABEL_EDGE_SIGMA and detector_edge_sigma(object()) is LABEL_EDGE_SIGMA
    assert model_dsf(None) is DEFAULT_DSF
    assert model_dsf(SimpleNamespace(manifest=SimpleNamespace(dsf=((50.0,), (1.0, 2.0))))).factor(60.0) == 2.0
    oracle = perception.process(frame, boxes=[truth]).objects[0]
    perception.detector = Runner()
    try:
        detected = perception.process(frame).objects[0]
    finally:
        perception.detector = None      # the fixture is shared by the module's tests
    assert detected.detection.truth_id is None
    g_det, g_truth = detected.gcdr.cues["ground"], oracle.gcdr.cues["ground"]
    assert g_det.valid and g_truth.valid and g_det.z == pytest.approx(g_truth.z)
    assert g_det.sigma > 1.5 * g_truth.sigma


def test_a_detector_box_around_the_objects_pixels_is_read_at_their_edges(one_frame):
    """A detector box is in continuous coordinates from the image's corner: the box hugging an
    object's pixels c1 … c2, r1 … r2 is (c1, r1, c2 + 1, r2 + 1), as the training labels put it.
    Read in the camera's pixel-centre coordinates it spans c1 − ½ … c2 + ½, so its ground
    contact is the bottom row's lower edge: half a pixel below the bottom row's centre (the
    truth box's y2), not a whole pixel as read before, and nearer by the ground's slope there."""
    from types import SimpleNamespace

    perception, frame = one_frame
    truth = truth_detections(frame.truth, CLASSES)[0]
    c1, r1, c2, r2 = truth.box                       # inclusive pixel extents of the mask

    class Runner:
        manifest = None

        def detect(self, image):
            return [SimpleNamespace(box=(c1, r1, c2 + 1, r2 + 1), class_name=truth.class_name,
                                    hazard=truth.hazard, score=0.9, height_m=None, height_log_sigma=None)]

    perception.detector = Runner()
    try:
        detected = perception.process(frame).objects[0]
    finally:
        perception.detector = None
    assert detected.detection.box == (c1 - 0.5, r1 - 0.5, c2 + 0.5, r2 + 0.5)
    z = {v: perception.process(frame, boxes=[DetectionInput((c1, r1, c2, v), truth.class_name, truth.hazard)])
         .objects[0].gcdr.cues["ground"].z for v in (r2, r2 + 0.5, r2 + 1)}
    assert detected.gcdr.cues["ground"].z == pytest.approx(z[r2 + 0.5])
    assert z[r2] > z[r2 + 0.5] > z[r2 + 1]


def test_an_articulated_class_reaches_behind_itself_by_its_reach_and_footprint_only():
    from pipeline.perception import _reach_behind
    crane, car = CLASSES["mobile_crane"].prior, CLASSES["car"].prior
    assert math.isfinite(crane.reach_m)
    assert _reach_behind(crane) == pytest.approx(crane.reach_m + 2 * crane.contact_offset_m)
    assert _reach_behind(car) == math.inf        # no reach: the box's extent bounds it


def test_an_articulated_machines_cloud_stays_within_its_reach_of_its_pivot():
    """A boom the depth network smears towards the camera (its top rows read at a third of its
    foot's depth): a mobile crane's points are moved along their rays into its reach envelope
    about the pivot over its ground contact, and keep their pixels; a class without a reach
    (tower crane) keeps the smear."""
    from pipeline.site import load_site_text
    from conftest import SITES_DIR

    site = load_site_text((SITES_DIR / "span_220kv.toml").read_text())
    perception = Perception(site, (640, 360), CLASSES)
    cam = perception.camera
    box = (300.0, 150.0, 340.0, 230.0)
    metric = np.where(np.isfinite(perception.background_solid), 0.9 * perception.background_solid, 400.0)
    ground = [o.gcdr.z for o in perception._objects([DetectionInput(box, "tower_crane", "machine")], metric,
                                                    0.02, False)][0]
    rows = np.arange(150, 231)
    ramp = ground * np.exp(np.log(0.35) * (230 - rows) / 80.0)       # 0.35 × at the top row
    metric[150:231, 300:341] = ramp[:, None]
    crane, tower = perception._objects([DetectionInput(box, "mobile_crane", "machine"),
                                        DetectionInput(box, "tower_crane", "machine")], metric, 0.02, False)
    assert crane.ranged and tower.ranged
    prior = CLASSES["mobile_crane"].prior
    pivot = perception._reach_pivots(crane.detection, crane.gcdr)[1]
    radius = prior.reach_m + 2.0 * prior.contact_offset_m
    reach = np.linalg.norm(crane.points - pivot, axis=1)
    assert reach.max() <= radius + 1e-6
    assert perception._reach_pivots(tower.detection, tower.gcdr) is None
    tower_pivot = perception._reach_pivots(crane.detection, tower.gcdr)[1]    # where a crane's would be
    assert np.linalg.norm(tower.points - tower_pivot, axis=1).max() > radius + 5.0
    uv, _ = cam.project(crane.points)
    assert np.all((uv[:, 0] > 299.0) & (uv[:, 0] < 341.0) & (uv[:, 1] > 149.0) & (uv[:, 1] < 231.0))
    assert crane.n_gated > tower.n_gated
    # models.slewing_plane (off by default): the same crane's working parts on one vertical plane
    from pipeline.perception import PerceptionSettings
    planar = Perception(site, (640, 360), CLASSES, settings=PerceptionSettings(slewing_plane=True))
    snapped = planar._objects([DetectionInput(box, "mobile_crane", "machine")], metric, 0.02, False)[0]
    high = snapped.points[snapped.points[:, 2] > pivot[2] + 1.5]
    horizontal = high[:, :2] - pivot[:2]
    _, sv, _ = np.linalg.svd(horizontal - horizontal.mean(axis=0), full_matrices=False)
    assert len(high) >= 8 and sv[1] / sv[0] < 1e-6            # one vertical plane through the pivot
    assert snapped.n_gated > crane.n_gated


def test_an_articulated_machines_pivot_stands_over_its_chassis_not_its_box_centre():
    """A crane whose boom reaches up and out to the right of its chassis: the box's centre lies
    under the boom, 20 px (metres at this range) from the slewing centre. The pivot of its reach
    envelope and cloud bound stands in the column of the chassis the box's bottom rows show."""
    from pipeline.site import load_site_text
    from conftest import SITES_DIR

    site = load_site_text((SITES_DIR / "span_220kv.toml").read_text())
    perception = Perception(site, (640, 360), CLASSES)
    box = (300.0, 150.0, 360.0, 230.0)
    far = np.where(np.isfinite(perception.background_solid), perception.background_solid, 400.0)
    z = [o.gcdr.z for o in perception._objects([DetectionInput(box, "mobile_crane", "machine")],
                                               0.9 * far, 0.02, False)][0]
    metric = far.copy()
    metric[211:231, 300:321] = z                       # chassis: columns 300-320
    for k in range(61):                                # boom: from the chassis to the top right
        metric[210 - k, 310 + int(0.8 * k):312 + int(0.8 * k)] = z
    seen = []
    pivots = perception._reach_pivots
    perception._reach_pivots = lambda det, g, lifted=None: seen.append(pivots(det, g, lifted)) or seen[-1]
    crane = perception._objects([DetectionInput(box, "mobile_crane", "machine")], metric, 0.02, False)[0]
    assert crane.ranged and len(seen) == 1
    uv, _ = perception.camera.project(seen[0][1:2])
    assert uv[0, 0] == pytest.approx(310.0, abs=2.0)
    uv, _ = perception.camera.project(pivots(crane.detection, crane.gcdr)[1:2])    # the box's centre
    assert uv[0, 0] == pytest.approx(330.0, abs=2.0)


def test_the_first_hazard_compiles_nothing():
    """Start-up warms every compiled loop of the per-object path for the camera's arrays, so the
    first frame with a hazard does not stall the loop (and the watchdog) while numba compiles."""
    import importlib

    from numba.core.registry import CPUDispatcher

    from pipeline.site import load_site_text
    from conftest import SITES_DIR

    site = load_site_text((SITES_DIR / "span_220kv.toml").read_text())
    perception = Perception(site, (640, 360), CLASSES)
    loops = [f for m in ("anchoring", "camera", "distance_kernels", "gcdr", "ground", "hazard", "lifting")
             for f in vars(importlib.import_module(f"pipeline.{m}")).values() if isinstance(f, CPUDispatcher)]
    before = {f: len(f.signatures) for f in loops}
    assert len(loops) >= 12       # helpers only called from other loops compile inside them
    metric = np.where(np.isfinite(perception.background_solid), 0.7 * perception.background_solid, 80.0)
    boxes = [DetectionInput((300.0, 200.0, 340.0, 260.0), "mobile_crane", "machine"),
             DetectionInput((100.0, 150.0, 180.0, 200.0), "person", "person")]
    out = perception._objects(boxes, metric, 0.02, False)
    assert all(o.ranged for o in out), [o.skipped or o.unmeasured for o in out]
    assert {f.__name__: len(f.signatures) for f in loops} == {f.__name__: n for f, n in before.items()}


class _FlattenAlongCameraZ:
    """A stand-in PPCDO that moves every point to the cloud's median camera-frame depth (x, y
    kept): what a refiner removing a depth network's smear along the rays would do."""

    points = 32

    def refine(self, points: np.ndarray) -> np.ndarray:
        p = np.array(points, dtype=float)
        p[:, 2] = np.median(p[:, 2])
        return p


def test_ppcdo_refines_in_the_camera_frame_it_was_trained_in(one_frame):
    """The refiner's pairs are lifted in the camera frame; the pipeline's clouds are in the site
    frame. Fed site-frame points, a refiner that flattens the smear along the rays would flatten
    the object's height instead."""
    perception, frame = one_frame
    boxes = truth_detections(frame.truth, CLASSES)
    assert boxes
    perception.ppcdo = _FlattenAlongCameraZ()
    obj = perception.process(frame, boxes=boxes[:1], depth=frame.depth).objects[0]
    assert obj.ok and obj.n_points == _FlattenAlongCameraZ.points
    cam_z = perception.camera.world_to_camera(obj.points)[:, 2]
    assert np.ptp(cam_z) < 1e-6 * np.median(cam_z)
    assert np.ptp(obj.points[:, 2]) > 0.5, "the object keeps its height in the site frame"


def test_the_tracker_gets_the_sigma_that_puts_d_low_where_the_alarm_acts():
    """The tracker and the policy act on d − k·σ with σ the depth interval's (``alarm_sigma_m``),
    not the ±1 σ_z figure the clearance reports beside it; the two differ where the distance
    does not change linearly over the interval (the crane's boom passing the wire)."""
    tw = Twin(load("crane_breach"), seed=5, size=(320, 180))
    perception = Perception(tw.site, tw.size, CLASSES)
    captured: list = []
    update = perception.tracker.update
    perception.tracker.update = lambda t, inputs: (captured.append(list(inputs)), update(t, inputs))[1]
    seen = differ = 0
    for i in range(0, tw.n_frames, 40):
        f = tw.render(i)
        frame = Frame(i + 1, 1.7e9 + f.t, f.image, truth=f.truth)   # no depth: the wide σ of geometry alone
        result = perception.process(frame, boxes=truth_detections(frame.truth, CLASSES))
        ranged = [o for o in result.objects if o.ranged]
        inputs = [x for x in captured[-1] if x.distance_m is not None]
        assert len(inputs) == len(ranged)
        for o, x in zip(ranged, inputs):
            near = o.clearance.nearest
            assert x.distance_sigma_m == near.alarm_sigma_m and x.element == near.element_id
            assert near.d_low_m == pytest.approx(max(near.distance_m - 2.0 * x.distance_sigma_m, 0.0), abs=1e-9)
            seen += 1
            differ += abs(near.sigma_low_m - near.sigma_m) > 1e-3
    assert seen >= 5 and differ >= 1, (seen, differ)


def test_the_objects_stage_states_its_own_cpu_time_beside_its_wall_time():
    """On a unit whose models hold the cores, the objects stage's wall time includes the wait for
    a core; its thread CPU time (``objects_cpu``) is the stage's own cost. Two clocks that run
    at different rates tell them apart: the wall laps come from ``clock``, the CPU figure only
    from ``cpu_clock``."""
    tw = Twin(load("excavator_pass"), seed=1, size=(320, 180))
    f = tw.render(tw.n_frames // 2)
    frame = Frame(1, 1.7e9, f.image, depth=np.where(np.isfinite(f.depth), f.depth, np.nan).astype(np.float32),
                  truth=f.truth)
    ticks = {"wall": 0.0, "cpu": 0.0}

    def wall():
        ticks["wall"] += 0.010
        return ticks["wall"]

    def cpu():
        ticks["cpu"] += 0.001
        return ticks["cpu"]

    perception = Perception(tw.site, tw.size, CLASSES, clock=wall, cpu_clock=cpu)
    result = perception.process(frame, boxes=truth_detections(frame.truth, CLASSES))
    assert result.objects and all(o.ok for o in result.objects)
    assert result.stage_ms["objects_cpu"] == pytest.approx(1.0)     # one cpu tick between its two reads
    assert result.stage_ms["objects"] == pytest.approx(10.0)        # one wall tick per lap
    assert result.as_dict()["stage_ms"]["objects_cpu"] == pytest.approx(1.0)

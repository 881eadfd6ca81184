"""The box-edge model's window, its reading of the logits, the runner's contract, and how
perception applies a reading to a detector's box."""
from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from pipeline.box_edge import COLS, ROWS, EdgeModel, EdgeReading, edge_from_logits, edge_window  # noqa: E402
from pipeline.manifest import load_manifest  # noqa: E402
from pipeline.onnx_session import ModelError  # noqa: E402
from pipeline.schema import ConfigError  # noqa: E402


def frame_with_block(bottom_row: int, h: int = 120, w: int = 160) -> np.ndarray:
    """Light ground with a dark block over columns 60-99 whose last row is ``bottom_row``."""
    img = np.full((h, w, 3), 200, np.uint8)
    img[bottom_row - 20:bottom_row + 1, 60:100] = 40
    return img


def test_window_puts_the_box_edge_at_its_middle_boundary():
    img = frame_with_block(70)
    x, r0 = edge_window(img, (60.0, 50.0, 100.0, 71.0))      # corner-origin: last row 70 -> y2 71
    assert x.shape == (3, ROWS, COLS) and x.dtype == np.float32
    assert r0 == 71 - ROWS // 2
    grey = x.mean(axis=0)
    dark = grey[:, COLS // 2] < 0
    assert dark[:ROWS // 2].all() and not dark[ROWS // 2:].any()
    assert abs(float(x.mean())) < 1e-4


def test_window_below_the_frame_repeats_the_last_row_and_a_flat_window_stays_finite():
    img = np.full((40, 50, 3), 90, np.uint8)
    img[-1] = 10
    x, r0 = edge_window(img, (10.0, 20.0, 30.0, 39.5))
    assert r0 + ROWS > 40 and np.isfinite(x).all()
    assert np.allclose(x[:, 40 - r0:], x[:, 40 - r0 - 1:40 - r0])        # rows past the end repeat row 39
    flat, _ = edge_window(np.full((40, 50, 3), 77, np.uint8), (10.0, 5.0, 30.0, 20.0))
    assert np.all(flat == 0.0)


def test_window_of_a_box_at_the_frame_side_stays_inside_the_frame():
    img = frame_with_block(70)
    x, _ = edge_window(img, (150.0, 50.0, 400.0, 71.0))
    assert x.shape == (3, ROWS, COLS) and np.isfinite(x).all()


def test_logits_give_their_softmax_mean_and_mean_absolute_deviation():
    z = np.full((3, ROWS + 1), -50.0)
    z[0, 10] = 0.0                              # one boundary
    z[1, 12] = z[1, 13] = 0.0                   # halfway between two
    z[2, 5] = z[2, 25] = 0.0                    # two far apart: a wide reading
    mean, mad = edge_from_logits(z)
    assert mean[0] == pytest.approx(10.0) and mad[0] == pytest.approx(0.0, abs=1e-9)
    assert mean[1] == pytest.approx(12.5) and mad[1] == pytest.approx(0.5)
    assert mean[2] == pytest.approx(15.0) and mad[2] == pytest.approx(10.0)


def constant_logits_model(peak: int, rows: int = ROWS, cols: int = COLS, out_len: int | None = None) -> bytes:
    """logits = a fixed row peaked at boundary ``peak``, one row per input window."""
    n_out = rows + 1 if out_len is None else out_len
    row = np.full((1, n_out), -30.0, np.float32)
    row[0, peak] = 0.0
    nodes = [helper.make_node("ReduceMean", ["window"], ["m"], axes=[1, 2, 3], keepdims=1),
             helper.make_node("Reshape", ["m", "shape"], ["m2"]),
             helper.make_node("Mul", ["m2", "zero"], ["z"]),
             helper.make_node("Add", ["z", "row"], ["logits"])]
    graph = helper.make_graph(
        nodes, "edge_test",
        [helper.make_tensor_value_info("window", TensorProto.FLOAT, ["n", 3, rows, cols])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["n", n_out])],
        [numpy_helper.from_array(np.array([-1, 1], np.int64), "shape"),
         numpy_helper.from_array(np.zeros((1, 1), np.float32), "zero"),
         numpy_helper.from_array(row, "row")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def manifest(rows: int = ROWS, cols: int = COLS, **extra):
    data = {"name": "edge", "version": "0.1", "kind": "edge", "file": "e.onnx",
            "input": {"name": "window", "rows": rows, "cols": cols, "margin": 0.15},
            "output": {"name": "logits"}}
    data.update(extra)
    return load_manifest(data, "models/edge.json")


def test_runner_moves_each_edge_to_the_models_boundary_and_reports_the_shift():
    model = EdgeModel(manifest(), constant_logits_model(ROWS // 2 - 2))     # 2 rows above the window's middle
    img = frame_with_block(70)
    boxes = [(60.0, 50.0, 100.0, 71.0), (10.0, 10.0, 20.0, 30.4)]
    out = model.refine(img, boxes)
    assert [r.y2 for r in out] == pytest.approx([69.0, 28.0])
    assert [r.shift_px for r in out] == pytest.approx([-2.0, 28.0 - 30.4])
    assert all(r.sigma_px == pytest.approx(0.0, abs=1e-6) for r in out)


def test_runner_gives_no_reading_for_a_non_finite_box_or_a_shift_beyond_its_bound():
    far = EdgeModel(manifest(), constant_logits_model(0), max_shift_px=6.0)  # 16 rows up
    img = frame_with_block(70)
    assert far.refine(img, [(60.0, 50.0, 100.0, 71.0)]) == [None]
    near = EdgeModel(manifest(), constant_logits_model(ROWS // 2))
    out = near.refine(img, [(math.nan, 50.0, 100.0, 71.0), (60.0, 50.0, 100.0, 71.0)])
    assert out[0] is None and out[1].y2 == pytest.approx(71.0)
    assert near.refine(img, []) == []


def test_runner_refuses_a_model_whose_window_differs_from_its_manifest():
    with pytest.raises(ModelError, match=r"input\.name: manifest says \[N, 3, 32, 64\].*does not match"):
        EdgeModel(manifest(), constant_logits_model(3, rows=16))
    with pytest.raises(ModelError, match=r"output\.name: manifest says \[N, 33\]"):
        EdgeModel(manifest(), constant_logits_model(3, out_len=20))


def test_manifest_names_a_missing_or_bad_window_key():
    with pytest.raises(ConfigError, match=r"input\.rows"):
        load_manifest({"name": "edge", "version": "0.1", "kind": "edge", "file": "e.onnx",
                       "input": {"name": "window", "cols": 64, "margin": 0.15}, "output": {"name": "logits"}},
                      "models/edge.json")
    with pytest.raises(ConfigError, match=r"input\.margin"):
        manifest(**{"input": {"name": "window", "rows": 32, "cols": 64, "margin": -1}})


class _Detector:
    def __init__(self, boxes):
        self.boxes = boxes

    def detect(self, image):
        return [SimpleNamespace(box=b, class_name="excavator", hazard="machine", score=0.9,
                                height_m=None, height_log_sigma=None) for b in self.boxes]


class _Edge:
    def __init__(self, readings):
        self.readings, self.seen = readings, []

    def refine(self, image, boxes):
        self.seen.append([tuple(b) for b in boxes])
        return self.readings


def _perception(detector, edge):
    from pipeline.perception import Perception, edge_model_sigma
    p = Perception.__new__(Perception)          # _detect and _bottom_edge_sigma read only these
    p.detector, p.edge, p._refined_edge_sigma = detector, edge, edge_model_sigma(edge)
    return p


def test_perception_takes_the_readings_bottom_edge_and_keeps_the_rest_of_the_box():
    from pipeline.perception import DETECTOR_BOX_ORIGIN_PX as o
    boxes = [(10.0, 20.0, 30.0, 40.0), (50.0, 60.0, 70.0, 80.0)]
    edge = _Edge([EdgeReading(38.5, 0.7, -1.5), None])
    dets = _perception(_Detector(boxes), edge)._detect(np.zeros((100, 100, 3), np.uint8))
    assert edge.seen == [boxes]                  # corner-origin boxes, as the detector gave them
    assert dets[0].box == pytest.approx((10 - o, 20 - o, 30 - o, 38.5 - o)) and dets[0].edge_shift_px == -1.5
    assert dets[1].box == pytest.approx((50 - o, 60 - o, 70 - o, 80 - o)) and dets[1].edge_shift_px is None
    plain = _perception(_Detector(boxes), None)._detect(np.zeros((100, 100, 3), np.uint8))
    assert plain[0].box == pytest.approx((10 - o, 20 - o, 30 - o, 40 - o)) and plain[0].edge_shift_px is None


def test_runner_leaves_a_box_on_the_frames_bottom_edge_as_it_is():
    """A truncated bottom must stay truncated, or the ground cue would range a machine whose
    contact the camera cannot see."""
    up = EdgeModel(manifest(), constant_logits_model(ROWS // 2 - 3))         # 3 rows up
    img = frame_with_block(70)                                              # 120 rows
    out = up.refine(img, [(60.0, 80.0, 100.0, 120.0), (60.0, 80.0, 100.0, 118.6), (60.0, 80.0, 100.0, 110.0)])
    assert out[0] is None and out[1] is None
    assert out[2].y2 == pytest.approx(107.0)
    down = EdgeModel(manifest(), constant_logits_model(ROWS // 2 + 5))      # 5 rows down: into the border
    assert down.refine(img, [(60.0, 80.0, 100.0, 114.0)]) == [None]


BUNDLED = Path(__file__).resolve().parents[1] / "models" / "twedge-s.json"


def bundled_edge_model():
    from firmware_host.unit.models_loader import load_edge
    if not BUNDLED.exists():
        pytest.fail(f"{BUNDLED} is missing: the bundled box-edge model (models/train/edge.py --export)")
    return load_edge(BUNDLED, 1)


def test_bundled_model_finds_a_twin_machines_bottom_edge_from_a_box_moved_off_it():
    """Twin frames the model never trained on (seed 6 is a test seed), JPEG-coded as the
    recordings are: a machine's box with its bottom moved 3 px up or down comes back to within
    a pixel of the mask's own bottom edge."""
    import cv2
    from sim.scenario import load
    from sim.truth import mask_box
    from sim.twin import Twin
    model = bundled_edge_model()
    errors, given = [], []
    for name, k in (("crane_breach", 120), ("excavator_pass", 200), ("pump_truck_under_line", 150)):
        tw = Twin(load(name), seed=6, size=(640, 360))
        f = tw.render(k, with_truth=False)
        ok, enc = cv2.imencode(".jpg", f.image, [cv2.IMWRITE_JPEG_QUALITY, 85])
        img = cv2.imdecode(enc, cv2.IMREAD_COLOR)
        for actor in tw.actors_at(f.t):
            if actor.cls in ("bird", "kite", "balloon", "person"):
                continue
            box, n, trunc = mask_box(f.ids, actor.ident)
            if box is None or trunc or box[3] - box[1] < 6:
                continue
            x1, y1, x2, y2 = box[0], box[1], box[2] + 1.0, box[3] + 1.0
            for d in (-3.0, 3.0):
                (r,) = model.refine(img, [(x1, y1, x2, y2 + d)])
                assert r is not None, f"{name} frame {k} {actor.cls}: no reading"
                errors.append(r.y2 - y2)
                given.append(d)
    assert len(errors) >= 6
    e = np.abs(np.array(errors))
    assert np.median(e) <= 1.0 and np.mean(e) < 0.5 * np.mean(np.abs(given)), errors


def test_bundled_model_on_a_real_car_in_kitti():
    """An image our twin did not draw: the car in KITTI frame 000002 (33 px tall, about what a
    machine at 150 m is here). From a bottom edge moved up to 4 px either way, every reading
    lands on the same row, within a pixel of the annotated bottom (KITTI's y2, whichever of a
    pixel's centre or its lower side the annotators meant)."""
    import cv2
    from conftest import kitti_root
    from pipeline.kitti import parse_labels
    root = kitti_root() / "training"
    if not (root / "image_2" / "000002.png").exists():
        pytest.skip(f"KITTI samples not found at {root}")
    img = cv2.imread(str(root / "image_2" / "000002.png"))
    car = [o for o in parse_labels((root / "label_2" / "000002.txt").read_text()) if o.type == "Car"][0]
    x1, y1, x2, y2 = car.box2d
    model = bundled_edge_model()
    readings = [model.refine(img, [(x1, y1, x2, y2 + d)])[0] for d in (-4.0, -2.0, 0.0, 2.0, 4.0)]
    assert all(r is not None for r in readings)
    got = [r.y2 - y2 for r in readings]
    assert max(abs(g) for g in got) <= 1.0 and max(got) - min(got) <= 0.5, got


def test_manifest_states_the_refined_edges_sigma_and_perception_uses_it_only_for_moved_edges():
    from pipeline.gcdr import BoxEdgeSigma
    from pipeline.perception import DetectionInput
    m = manifest(edge_sigma={"floor_px": 0.5, "per_height": 0.02})
    assert m.edge_sigma == (0.5, 0.02)
    assert manifest().edge_sigma is None
    with pytest.raises(ConfigError, match=r"edge_sigma\.floor_px"):
        manifest(edge_sigma={"floor_px": 0.0})
    p = _perception(None, EdgeModel(m, constant_logits_model(ROWS // 2)))
    moved = DetectionInput((1.0, 2.0, 3.0, 4.0), "excavator", "machine", edge_shift_px=-1.0)
    kept = DetectionInput((1.0, 2.0, 3.0, 4.0), "excavator", "machine")
    assert p._bottom_edge_sigma(moved) == BoxEdgeSigma(0.5, 0.02)
    assert p._bottom_edge_sigma(kept) is None
    assert _perception(None, EdgeModel(manifest(), constant_logits_model(ROWS // 2)))._bottom_edge_sigma(moved) is None

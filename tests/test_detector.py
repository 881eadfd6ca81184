"""Detector runner: pre-processing, the three decoders, NMS, the height head, and load-time checks,
driven by tiny ONNX graphs whose outputs encode known boxes."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("onnx", reason="the tests build their ONNX graphs with the onnx package")

from onnx import TensorProto  # noqa: E402

from onnx_builders import channel_means_model, constant_model  # noqa: E402
from pipeline.detector import Detection, Detector, decode, preprocess  # noqa: E402
from pipeline.manifest import load_manifest  # noqa: E402
from pipeline.onnx_session import ModelError, make_session  # noqa: E402

CLASSES = [
    {"name": "mobile_crane", "hazard": "machine", "height_prior": False},
    {"name": "person", "hazard": "person", "height_prior": {"mean_m": 1.7, "sigma_m": 0.1}},
    {"name": "bird", "hazard": "ignore"},
]

# The frame is 128 wide x 64 high; the network input 64 x 64. Letterboxed (centre): r = 0.5,
# content 64 x 32, 16 rows of padding on top -> x_in = 0.5 x, y_in = 0.5 y + 16.
FRAME_W, FRAME_H = 128, 64
BOX_A = (20.0, 10.0, 60.0, 50.0)     # class 0
BOX_B = (80.0, 4.0, 120.0, 40.0)     # class 1


def to_input(box, r=0.5, pad_x=0.0, pad_y=16.0):
    """Frame box -> (cx, cy, w, h) in network-input pixels, by hand."""
    x1, y1, x2, y2 = box
    x1, x2 = x1 * r + pad_x, x2 * r + pad_x
    y1, y2 = y1 * r + pad_y, y2 * r + pad_y
    return ((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1)


def to_xyxy(cxcywh):
    cx, cy, w, h = cxcywh
    return (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


def manifest(decoder="yolov8", classes=CLASSES, width=64, height=64, source="models/det.json",
             **extra):
    output = {"name": "output0", "decoder": decoder}
    output.update(extra.pop("output", {}))
    inp = {"name": "images", "width": width, "height": height, "colour": "rgb",
           "scale": 1 / 255, "letterbox": True}
    inp.update(extra.pop("input", {}))
    data = {"name": "det", "version": "1", "kind": "detector", "file": "det.onnx",
            "input": inp, "output": output, "classes": classes, **extra}
    return load_manifest(data, source)


def yolov8_output(rows, nc=3, n=8):
    """rows: (cxcywh, class, score) -> [1, 4+nc, n]."""
    out = np.zeros((1, 4 + nc, n), dtype=np.float32)
    for i, (b, cls, score) in enumerate(rows):
        out[0, :4, i] = b
        out[0, 4 + cls, i] = score
    return out


def frame():
    return np.full((FRAME_H, FRAME_W, 3), 90, dtype=np.uint8)


def assert_box(det: Detection, box, tol=1e-3):
    assert det.box == pytest.approx(box, abs=tol), (det.box, box)


def test_yolov8_recovers_known_boxes_through_letterbox_on_a_wide_frame() -> None:
    out = yolov8_output([(to_input(BOX_A), 0, 0.9), (to_input(BOX_B), 1, 0.8)])
    det = Detector(manifest(), constant_model({"output0": out}))
    found = det.detect(frame())
    assert [d.class_name for d in found] == ["mobile_crane", "person"]
    assert_box(found[0], BOX_A)
    assert_box(found[1], BOX_B)
    assert found[0].score == pytest.approx(0.9) and found[0].hazard == "machine"
    assert found[1].class_id == 1 and found[1].height_m is None


def test_stretched_input_maps_x_and_y_separately() -> None:
    # letterbox false: 128 x 64 -> 64 x 64, so x_in = 0.5 x and y_in = y
    out = yolov8_output([((20.0, 30.0, 20.0, 40.0), 0, 0.9)])
    det = Detector(manifest(input={"letterbox": False}), constant_model({"output0": out}))
    (found,) = det.detect(frame())
    assert_box(found, BOX_A)


def test_yolox_decoded_output() -> None:
    nc, n = 3, 6
    out = np.zeros((1, n, 5 + nc), dtype=np.float32)
    out[0, 1, :4], out[0, 1, 4], out[0, 1, 5 + 0] = to_input(BOX_A), 0.9, 1.0
    out[0, 4, :4], out[0, 4, 4], out[0, 4, 5 + 1] = to_input(BOX_B), 0.5, 0.8
    out[0, 2, :4], out[0, 2, 4], out[0, 2, 5 + 1] = to_input(BOX_B), 0.2, 0.9   # 0.18 < 0.35
    m = manifest("yolox", output={"yolox_decoded": True})
    found = Detector(m, constant_model({"output0": out})).detect(frame())
    assert [(d.class_id, round(d.score, 4)) for d in found] == [(0, 0.9), (1, 0.4)]
    assert_box(found[0], BOX_A)
    assert_box(found[1], BOX_B)


def test_yolox_raw_grid_output_with_top_left_padding() -> None:
    # 64 x 64 input, strides 8/16/32 -> 64 + 16 + 4 = 84 cells; YOLOX pads bottom/right.
    nc = 3
    out = np.zeros((1, 84, 5 + nc), dtype=np.float32)
    a = to_input(BOX_A, pad_y=0.0)      # cx 20, cy 15, w 20, h 20
    b = to_input(BOX_B, pad_y=0.0)      # cx 50, cy 11, w 20, h 18
    # A in the stride-8 cell (gx 2, gy 1); B in the stride-16 cell (gx 3, gy 0)
    ia, ib = 1 * 8 + 2, 64 + 0 * 4 + 3
    out[0, ia, :4] = [a[0] / 8 - 2, a[1] / 8 - 1, math.log(a[2] / 8), math.log(a[3] / 8)]
    out[0, ib, :4] = [b[0] / 16 - 3, b[1] / 16 - 0, math.log(b[2] / 16), math.log(b[3] / 16)]
    out[0, ia, 4], out[0, ia, 5 + 0] = 1.0, 0.9
    out[0, ib, 4], out[0, ib, 5 + 1] = 1.0, 0.8
    m = manifest("yolox", output={"yolox_decoded": False}, input={"pad_position": "top_left"})
    found = Detector(m, constant_model({"output0": out})).detect(frame())
    assert [d.class_id for d in found] == [0, 1]
    assert_box(found[0], BOX_A, tol=1e-2)
    assert_box(found[1], BOX_B, tol=1e-2)


def test_nms_included_outputs_6_and_7_columns_and_a_custom_order() -> None:
    a, b = to_xyxy(to_input(BOX_A)), to_xyxy(to_input(BOX_B))
    six = np.zeros((1, 5, 6), dtype=np.float32)          # zero rows = Ultralytics padding
    six[0, 0] = [*b, 0.8, 1]
    six[0, 1] = [*a, 0.9, 0]
    found = Detector(manifest("nms"), constant_model({"output0": six})).detect(frame())
    assert [(d.class_name, round(d.score, 3)) for d in found] == [("mobile_crane", 0.9),
                                                                 ("person", 0.8)]
    assert_box(found[0], BOX_A)
    assert_box(found[1], BOX_B)

    seven = np.zeros((1, 3, 7), dtype=np.float32)
    seven[0, 0] = [*a, 0.9, 0, 0]
    seven[0, 1] = [*b, 0.95, 1, 1]                        # another batch item: not ours
    found = Detector(manifest("nms"), constant_model({"output0": seven})).detect(frame())
    assert [d.class_id for d in found] == [0]

    cols = ["batch", "x1", "y1", "x2", "y2", "class", "score"]
    v7 = np.zeros((2, 7), dtype=np.float32)
    v7[0] = [0, *b, 1, 0.7]
    m = manifest("nms", output={"nms_columns": cols})
    (found,) = Detector(m, constant_model({"output0": v7})).detect(frame())
    assert found.class_id == 1 and found.score == pytest.approx(0.7)
    assert_box(found, BOX_B)


def test_nms_suppresses_duplicates_of_one_class_but_not_other_classes() -> None:
    a = to_input(BOX_A)
    shifted = (a[0] + 1.0, a[1], a[2], a[3])              # IoU ~0.9 with a
    out = yolov8_output([(shifted, 0, 0.7), (a, 0, 0.9), (a, 1, 0.6), (to_input(BOX_B), 0, 0.5)])
    found = Detector(manifest(), constant_model({"output0": out})).detect(frame())
    assert [(d.class_id, round(d.score, 3)) for d in found] == [(0, 0.9), (1, 0.6), (0, 0.5)]
    assert_box(found[0], BOX_A)
    assert_box(found[1], BOX_A)


def test_agnostic_nms_keeps_one_of_a_machine_read_as_two_classes() -> None:
    a = to_input(BOX_A)
    shifted = (a[0] + 1.0, a[1], a[2], a[3])              # IoU ~0.9 with a
    out = yolov8_output([(a, 1, 0.6), (shifted, 0, 0.8), (to_input(BOX_B), 1, 0.5)])
    found = Detector(manifest(agnostic_nms_iou=0.7), constant_model({"output0": out})).detect(frame())
    assert [(d.class_id, round(d.score, 3)) for d in found] == [(0, 0.8), (1, 0.5)]
    lax = Detector(manifest(agnostic_nms_iou=0.95), constant_model({"output0": out})).detect(frame())
    assert len(lax) == 3                                   # IoU 0.9 is under 0.95: both stay
    with pytest.raises(Exception, match="agnostic_nms_iou"):
        manifest(agnostic_nms_iou=1.5)


@pytest.mark.parametrize("layout,uncertainty", [("channels_first", "log_sigma"),
                                                ("channels_last", "log_variance")])
def test_height_head_values_follow_their_boxes(layout: str, uncertainty: str) -> None:
    out = yolov8_output([(to_input(BOX_B), 1, 0.6), (to_input(BOX_A), 0, 0.9)], n=4)
    heights = np.array([[1.8, -1.0], [25.0, 0.5], [0.0, 0.0], [np.nan, 0.0]], dtype=np.float32)
    head = heights.T[None] if layout == "channels_first" else heights[None]
    m = manifest(height_head={"output": "height", "layout": layout, "uncertainty": uncertainty})
    found = Detector(m, constant_model({"output0": out, "height": head})).detect(frame())
    assert [d.class_id for d in found] == [0, 1]
    div = 2.0 if uncertainty == "log_variance" else 1.0
    assert found[0].height_m == pytest.approx(25.0)
    assert found[0].height_log_sigma == pytest.approx(0.5 / div)
    assert found[1].height_m == pytest.approx(1.8)
    assert found[1].height_log_sigma == pytest.approx(-1.0 / div)


def test_boxes_are_clipped_and_degenerate_ignored_and_weak_ones_dropped() -> None:
    rows = [
        ((to_input(BOX_A)[0] - 15, 31.0, 20.0, 20.0), 0, 0.9),   # sticks out left -> clipped
        ((32.0, 8.0, 10.0, 10.0), 1, 0.9),                      # entirely in the top padding
        ((40.0, 30.0, 0.0, 10.0), 1, 0.9),                      # zero width
        (to_input(BOX_B), 2, 0.95),                             # class with hazard "ignore"
        (to_input(BOX_B), 1, 0.2),                              # under the threshold
        ((63.0, 47.0, 4.0, 4.0), 1, 0.8),                       # bottom-right corner
    ]
    found = Detector(manifest(), constant_model({"output0": yolov8_output(rows)})).detect(frame())
    assert len(found) == 2
    left, corner = found
    assert left.box[0] == 0.0 and left.box[2] == pytest.approx(30.0)
    assert corner.box == pytest.approx((122.0, 58.0, 128.0, 64.0))
    for d in found:
        x1, y1, x2, y2 = d.box
        assert 0 <= x1 < x2 <= FRAME_W and 0 <= y1 < y2 <= FRAME_H


def test_no_detections_and_score_threshold_override() -> None:
    out = yolov8_output([(to_input(BOX_A), 0, 0.3)])
    model = constant_model({"output0": out})
    assert Detector(manifest(), model).detect(frame()) == []
    (found,) = Detector(manifest(), model, score_threshold=0.25).detect(frame())
    assert found.class_name == "mobile_crane"
    with pytest.raises(ModelError, match=r"score_threshold: expected a number in \(0, 1\]"):
        Detector(manifest(), model, score_threshold=0.0)
    empty = constant_model({"output0": yolov8_output([])})
    assert Detector(manifest(), empty).detect(frame()) == []


def test_wrong_class_count_is_refused_naming_manifest_and_model() -> None:
    model = constant_model({"output0": np.zeros((1, 4 + 2, 10), np.float32)})
    with pytest.raises(ModelError) as err:
        Detector(manifest(), model)
    text = str(err.value)
    assert text.startswith("models/det.onnx (manifest models/det.json): ")
    assert "classes: manifest has 3 class names" in text
    assert "[1, 4+3=7, N]" in text and "'output0' [1, 6, 10]" in text and "2 classes" in text

    yolox = constant_model({"output0": np.zeros((1, 10, 5 + 4), np.float32)})
    with pytest.raises(ModelError, match=r"\[1, N, 5\+3=8\].*\[1, 10, 9\].*4 classes"):
        Detector(manifest("yolox", output={"yolox_decoded": True}), yolox)


def test_wrong_input_size_or_names_are_refused_naming_both() -> None:
    model = constant_model({"output0": np.zeros((1, 7, 10), np.float32)}, width=64, height=64)
    with pytest.raises(ModelError) as err:
        Detector(manifest(width=640, height=480), model)
    text = str(err.value)
    assert "manifest size 640x480" in text and "is 64x64" in text
    assert "input.height 480 vs model 64" in text and "input.width 640 vs model 64" in text

    m = manifest(input={"name": "data"}, output={"name": "boxes"})
    with pytest.raises(ModelError) as err:
        Detector(m, model)
    assert len(err.value.problems) == 2
    assert "input.name: manifest names input 'data'" in str(err.value)
    assert "'images' [1, 3, 64, 64]" in str(err.value)
    assert "output.name: manifest names output 'boxes'" in str(err.value)
    assert "'output0' [1, 7, 10]" in str(err.value)


def test_height_head_and_raw_grid_shapes_are_checked_at_load() -> None:
    out = np.zeros((1, 7, 10), np.float32)
    m = manifest(height_head={"output": "height", "layout": "channels_last",
                              "uncertainty": "log_sigma"})
    model = constant_model({"output0": out, "height": np.zeros((1, 2, 10), np.float32)})
    with pytest.raises(ModelError, match=r"height_head\.layout: 'channels_last' expects "
                                         r"\[1, N, 2\].*has 10 there"):
        Detector(m, model)
    model = constant_model({"output0": out, "height": np.zeros((1, 8, 2), np.float32)})
    with pytest.raises(ModelError, match="has N = 8 but the detections output has N = 10"):
        Detector(m, model)
    raw = constant_model({"output0": np.zeros((1, 80, 8), np.float32)})
    with pytest.raises(ModelError, match=r"give 84 grid cells.*N = 80"):
        Detector(manifest("yolox", output={"yolox_decoded": False}), raw)


@pytest.mark.parametrize("payload", [b"", b"\x08\x07garbage not a protobuf", b"\x00" * 64])
def test_corrupt_model_bytes_give_a_clear_error_naming_the_file(payload: bytes) -> None:
    with pytest.raises(ModelError) as err:
        Detector(manifest(source="/etc/towerwatch/models/det.json"), payload)
    assert str(err.value).startswith("/etc/towerwatch/models/det.onnx: model: ")
    assert err.value.__cause__ is None
    assert err.value.__context__ is None or err.value.__suppress_context__
    assert "onnxruntime_pybind11_state" not in str(err.value)


def test_uint8_nhwc_and_float16_inputs() -> None:
    out = yolov8_output([(to_input(BOX_A), 0, 0.9)])
    half = constant_model({"output0": out}, input_type=TensorProto.FLOAT16)
    det = Detector(manifest(), half)
    assert det.input_dtype == np.float16
    (found,) = det.detect(frame())
    assert_box(found, BOX_A)
    model = constant_model({"output0": out}, layout="NHWC", input_type=TensorProto.UINT8)
    m = manifest(input={"layout": "NHWC", "scale": 1})
    (found,) = Detector(m, model).detect(frame())
    assert_box(found, BOX_A)
    with pytest.raises(ModelError, match="takes raw uint8 pixels, so scale must be 1"):
        Detector(manifest(input={"layout": "NHWC"}), model)
    with pytest.raises(ModelError, match="should have 3 channels there, it has 64"):
        Detector(manifest(), model)          # NHWC model read as NCHW


def test_detect_accepts_grey_and_refuses_malformed_frames() -> None:
    det = Detector(manifest(), constant_model({"output0": yolov8_output(
        [(to_input(BOX_A), 0, 0.9)])}))
    (found,) = det.detect(np.zeros((FRAME_H, FRAME_W), np.uint8))
    assert_box(found, BOX_A)
    for bad in (np.zeros((0, 10, 3), np.uint8), np.zeros((4, 4, 3), np.float32),
                np.zeros((4, 4, 2), np.uint8), "frame"):
        with pytest.raises(ValueError, match="image: expected"):
            det.detect(bad)


def means_session():
    return make_session(channel_means_model(width=32, height=32), 1, "means.onnx")


@pytest.mark.parametrize("colour", ["rgb", "bgr"])
def test_colour_order_and_normalisation_reach_the_network(colour: str) -> None:
    b, g, r = 10, 100, 200
    image = np.empty((48, 48, 3), np.uint8)
    image[:] = (b, g, r)
    m = manifest(width=32, height=32, input={"colour": colour, "mean": [0.1, 0.2, 0.3],
                                              "std": [0.5, 0.25, 0.125], "letterbox": False})
    tensor, _ = preprocess(image, m.input)
    means = means_session().run(None, {"images": tensor})[0].reshape(3)
    order = (r, g, b) if colour == "rgb" else (b, g, r)
    expected = [(v / 255 - mu) / sd
                for v, mu, sd in zip(order, (0.1, 0.2, 0.3), (0.5, 0.25, 0.125))]
    assert means == pytest.approx(expected, abs=1e-5)


def test_letterbox_padding_value_and_area_reach_the_network() -> None:
    # 32 x 16 frame into 32 x 32: half the input is padding of value 50
    image = np.full((16, 32, 3), 250, np.uint8)
    m = manifest(width=32, height=32, input={"pad_value": 50})
    tensor, t = preprocess(image, m.input)
    means = means_session().run(None, {"images": tensor})[0].reshape(3)
    assert means == pytest.approx([(250 + 50) / 2 / 255] * 3, abs=1e-5)
    assert (t.pad_x, t.pad_y, t.scale_x, t.scale_y) == (0, 8, 1.0, 1.0)


@pytest.mark.parametrize("letterbox,position", [(True, "centre"), (True, "top_left"),
                                                (False, "centre")])
def test_preprocess_geometry_round_trips_a_rectangle(letterbox: bool, position: str) -> None:
    image = np.zeros((90, 160, 3), np.uint8)
    image[30:60, 40:100] = 255                       # frame box (40, 30, 100, 60)
    m = manifest(width=64, height=48, input={"letterbox": letterbox, "pad_position": position,
                                              "pad_value": 0})
    tensor, t = preprocess(image, m.input)
    bright = tensor[0, 0] > 0.5
    ys, xs = np.nonzero(bright)
    found_in = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], float)
    back = t.boxes_to_image(found_in)[0]
    assert back == pytest.approx([40, 30, 100, 60], abs=3.5)
    if letterbox and position == "top_left":
        assert (t.pad_x, t.pad_y) == (0, 0)
    elif letterbox:
        assert t.pad_x == 0 and t.pad_y == 6          # 160x90 -> 64x36 in 64x48


def test_decode_alone_runtime_shape_mismatch_is_a_model_error() -> None:
    m = manifest()
    _, t = preprocess(frame(), m.input)
    with pytest.raises(ModelError, match=r"should be \[1, 7, N\]; got \[1, 9, 5\]"):
        decode({"output0": np.zeros((1, 9, 5), np.float32)}, m, t)
    assert decode({"output0": np.zeros((1, 7, 0), np.float32)}, m, t) == []


def test_sessions_are_set_up_for_a_small_shared_cpu() -> None:
    import onnxruntime as ort
    from pipeline.onnx_session import run_session

    session = make_session(channel_means_model(), 3, "means.onnx")
    so = session.get_session_options()
    assert (so.intra_op_num_threads, so.inter_op_num_threads) == (3, 1)
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session.get_providers() == ["CPUExecutionProvider"]
    with pytest.raises(ModelError, match="intra_op_threads: expected an integer >= 0"):
        make_session(channel_means_model(), -1, "means.onnx")
    with pytest.raises(ModelError, match=r"^means\.onnx: model: inference failed"):
        run_session(session, {"images": np.zeros((1, 3, 5, 5), np.int64)}, ["means"], "means.onnx")


def test_non_finite_outputs_and_unknown_class_ids_are_dropped_not_raised() -> None:
    out = yolov8_output([(to_input(BOX_A), 0, 0.9), (to_input(BOX_B), 1, 0.8),
                         ((np.inf, 30.0, 10.0, 10.0), 0, 0.9)])
    out[0, 4:, 1] = np.nan                                   # B's scores are NaN
    m = manifest()
    _, t = preprocess(frame(), m.input)
    (found,) = decode({"output0": out}, m, t)
    assert_box(found, BOX_A)
    a = to_xyxy(to_input(BOX_A))
    rows = np.array([[[*a, 0.9, 7], [*a, 0.8, np.nan], [*a, np.nan, 0], [*a, 0.7, 1]]],
                    np.float32)
    (found,) = decode({"output0": rows}, manifest("nms"), t)   # class 7 and NaN rows dropped
    assert found.class_id == 1 and found.score == pytest.approx(0.7)


# -- max_objects: a per-frame bound on detections -------------------------------------------------
def flood_output(n_boxes: int, width: int, height: int, nc: int = 3) -> np.ndarray:
    """A badly calibrated model: ``n_boxes`` separate person boxes on a grid, scores falling
    from 0.99, each its own object after NMS."""
    cols = int(math.ceil(math.sqrt(n_boxes)))
    cell_w, cell_h = width / cols, height / cols
    rows = []
    for i in range(n_boxes):
        cx, cy = (i % cols + 0.5) * cell_w, (i // cols + 0.5) * cell_h
        rows.append(((cx, cy, cell_w * 0.6, cell_h * 0.8), 1, 0.99 - 0.005 * i))
    return yolov8_output(rows, nc=nc, n=n_boxes)


def test_max_objects_keeps_the_best_scores_and_counts_what_it_dropped() -> None:
    out = flood_output(60, 64, 64)
    stretch = manifest(input={"letterbox": False})
    free = Detector(stretch, constant_model({"output0": out}))
    all_found = free.detect(frame())
    assert len(all_found) > 40 and free.capped == 0
    capped = Detector(stretch, constant_model({"output0": out}), max_objects=8)
    found = capped.detect(frame())
    assert len(found) == 8 and capped.capped == len(all_found) - 8
    assert [d.score for d in found] == [d.score for d in all_found[:8]]   # top score first
    few = Detector(manifest(), constant_model({"output0": yolov8_output(
        [(to_input(BOX_A), 0, 0.9)])}), max_objects=8)
    assert len(few.detect(frame())) == 1 and few.capped == 0
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ModelError, match="max_objects"):
            Detector(manifest(), constant_model({"output0": out}), max_objects=bad)


def test_the_cap_holds_the_objects_stage_in_budget_on_a_model_that_floods_boxes() -> None:
    """30 boxes a frame: uncapped every one goes through the per-object stages; with
    max_objects = 6 only six do, the frame says DETECTIONS_CAPPED, and the objects stage takes
    a fraction of the time."""
    from firmware_host.unit.models_loader import load_hazard_classes
    from pipeline.frame import Frame
    from pipeline.perception import Perception
    from sim.scenario import load
    from sim.twin import Twin
    tw = Twin(load("crane_breach"), seed=2, size=(320, 180))
    f = tw.render(100, with_truth=False)
    m = manifest(width=320, height=180, input={"letterbox": False})
    out = flood_output(30, 320, 180)
    classes = load_hazard_classes()
    results = {}
    for cap in (None, 6):
        det = Detector(m, constant_model({"output0": out}, width=320, height=180),
                       max_objects=cap)
        p = Perception(tw.site, tw.size, classes, detector=det)
        results[cap] = p.process(Frame(1, 1.7e9, f.image))
    flood, capped = results[None], results[6]
    assert len(flood.objects) >= 25 and "DETECTIONS_CAPPED" not in flood.faults
    assert len(capped.objects) == 6 and "DETECTIONS_CAPPED" in capped.faults
    assert capped.stage_ms["objects"] < flood.stage_ms["objects"] / 2
    print(f"objects stage: {flood.stage_ms['objects']:.1f} ms for {len(flood.objects)} objects, "
          f"{capped.stage_ms['objects']:.1f} ms capped at 6")

"""Model manifests: typed loading, and every problem reported with its key path."""
from __future__ import annotations

import copy
import json

import pytest

from pipeline.manifest import (DepthManifest, DetectorManifest, PpcdoManifest, load_manifest,
                               parse_manifest)
from pipeline.schema import ConfigError

DETECTOR = {
    "name": "det-test", "version": "1.0.0", "kind": "detector", "file": "det.onnx",
    "input": {"name": "images", "width": 640, "height": 640, "colour": "rgb",
              "scale": 1 / 255, "letterbox": True},
    "output": {"name": "output0", "decoder": "yolov8"},
    "classes": [
        {"name": "mobile_crane", "hazard": "machine", "height_prior": False},
        {"name": "person", "hazard": "person", "height_prior": {"mean_m": 1.72, "sigma_m": 0.09}},
        {"name": "bird", "hazard": "ignore"},
    ],
}


def detector(**changes) -> dict:
    d = copy.deepcopy(DETECTOR)
    d.update(changes)
    return d


def problems_of(data: dict) -> list[str]:
    with pytest.raises(ConfigError) as err:
        load_manifest(data, "models/det.json")
    assert err.value.source == "models/det.json"
    return err.value.problems


def test_detector_manifest_loads_typed_with_defaults() -> None:
    m = load_manifest(DETECTOR, "models/det.json")
    assert isinstance(m, DetectorManifest)
    assert m.model_path == "models/det.onnx"
    assert m.input.layout == "NCHW" and m.input.mean == (0.0, 0.0, 0.0)
    assert m.input.std == (1.0, 1.0, 1.0) and m.input.pad_value == 114
    assert m.input.pad_position == "centre"
    assert [c.name for c in m.classes] == ["mobile_crane", "person", "bird"]
    assert m.classes[0].height_prior is None
    assert m.classes[1].height_prior.mean_m == pytest.approx(1.72)
    assert m.classes[2].height_prior is None and m.classes[2].hazard == "ignore"
    assert (m.score_threshold, m.nms_iou, m.max_detections) == (0.35, 0.45, 100)
    assert m.height_head is None


def test_every_problem_is_reported_with_its_key_path() -> None:
    bad = detector(score_treshold=0.5)                       # typo
    bad["input"] = dict(bad["input"], colour="rgba", std=[1, 0, 1])
    del bad["input"]["width"]
    bad["classes"] = [dict(bad["classes"][0], hazard="tree"),
                      {"name": "person", "hazard": "person", "height_prior": True},
                      {"name": "person", "hazard": "person"}]
    text = "\n".join(problems_of(bad))
    for expected in ("score_treshold: unknown key",
                     "input.width: required key is missing",
                     "input.colour: expected one of 'rgb', 'bgr', got 'rgba'",
                     "input.std: expected 3 positive numbers",
                     "classes[0].hazard: expected one of",
                     "classes[1].height_prior: expected a table {mean_m, sigma_m} or false",
                     "classes[2].name: class name 'person' is already used by classes[1]"):
        assert expected in text, f"{expected!r} not in:\n{text}"


def test_kind_specific_keys_are_checked() -> None:
    yolox = detector(output={"name": "output", "decoder": "yolox"})
    assert any(p.startswith("output.yolox_decoded: required") for p in problems_of(yolox))
    # a yolox key in a yolov8 manifest is a mistake, not silently ignored
    stray = detector(output={"name": "output0", "decoder": "yolov8", "yolox_decoded": True})
    assert "output.yolox_decoded: unknown key" in problems_of(stray)
    cols = detector(output={"name": "o", "decoder": "nms", "nms_columns": ["x1", "y1", "x2"]})
    assert any(p.startswith("output.nms_columns: expected 6 or 7") for p in problems_of(cols))
    head = detector(height_head={"output": "output0", "layout": "channels_first",
                                 "uncertainty": "log_sigma"})
    assert any("separate output" in p for p in problems_of(head))


def test_yolox_and_nms_options_load() -> None:
    m = load_manifest(detector(output={"name": "out", "decoder": "yolox", "yolox_decoded": False,
                                       "yolox_strides": [8, 16]}), "det.json")
    assert m.output.yolox_decoded is False and m.output.yolox_strides == (8, 16)
    cols = ["batch", "x1", "y1", "x2", "y2", "class", "score"]
    m = load_manifest(detector(output={"name": "out", "decoder": "nms", "nms_columns": cols}),
                      "det.json")
    assert m.output.nms_columns == tuple(cols)


def test_depth_and_ppcdo_manifests() -> None:
    depth = {"name": "midas", "version": "2.1", "kind": "depth", "file": "midas.onnx",
             "input": {"name": "image", "width": 256, "height": 256, "colour": "rgb",
                       "scale": 1 / 255, "mean": [0.485, 0.456, 0.406],
                       "std": [0.229, 0.224, 0.225], "letterbox": False},
             "output": {"name": "depth", "kind": "relative_inverse"}}
    m = load_manifest(depth, "/opt/models/midas.json")
    assert isinstance(m, DepthManifest)
    assert (m.output_kind, m.output_scale, m.model_path) == ("relative_inverse", 1.0,
                                                             "/opt/models/midas.onnx")
    bad = copy.deepcopy(depth)
    bad["output"]["kind"] = "disparity"
    bad["classes"] = []
    with pytest.raises(ConfigError) as err:
        load_manifest(bad, "midas.json")
    assert "output.kind: expected one of 'relative_inverse', 'metric'" in str(err.value)
    assert "classes: unknown key" in err.value.problems

    pp = {"name": "ppcdo", "version": "0.1", "kind": "ppcdo", "file": "ppcdo.onnx",
          "points": 512, "input": {"name": "points"}, "output": {"name": "offsets"}}
    m = load_manifest(pp, "ppcdo.json")
    assert isinstance(m, PpcdoManifest) and (m.points, m.input_name, m.output_name) == (
        512, "points", "offsets")


def test_parse_manifest_names_bad_json_position() -> None:
    with pytest.raises(ConfigError) as err:
        parse_manifest('{"name": "x",\n "kind": }', "models/x.json")
    assert "models/x.json" in str(err.value) and "line 2" in str(err.value)
    m = parse_manifest(json.dumps(DETECTOR), "models/det.json")
    assert m.name == "det-test"


def test_unknown_kind_and_not_a_table() -> None:
    assert any(p.startswith("kind: expected one of") for p in problems_of(detector(kind="seg")))
    with pytest.raises(ConfigError, match="expected a table"):
        load_manifest([1, 2], "x.json")


def test_measured_sigmas_load_and_bad_ones_are_named() -> None:
    m = load_manifest(detector(box_edge_sigma={"floor_px": 1.2, "per_height": 0.05}), "models/det.json")
    assert m.box_edge_sigma == (1.2, 0.05)
    assert load_manifest(DETECTOR, "models/det.json").box_edge_sigma is None
    probs = problems_of(detector(box_edge_sigma={"floor_px": 0, "per_heigth": 0.05}))
    assert any(p.startswith("box_edge_sigma.floor_px:") for p in probs)
    assert any(p.startswith("box_edge_sigma.per_height:") for p in probs)     # missing
    assert any(p.startswith("box_edge_sigma.per_heigth: unknown key") for p in probs)

    depth = {"name": "d", "version": "1", "kind": "depth", "file": "d.onnx",
             "input": {"name": "image", "width": 256, "height": 256, "colour": "rgb", "scale": 1 / 255,
                       "letterbox": False},
             "output": {"name": "depth", "kind": "relative_inverse"},
             "dsf": {"edges_m": [40.0, 80.0], "factors": [1.0, 2.0, 4.0]}}
    assert load_manifest(depth, "d.json").dsf == ((40.0, 80.0), (1.0, 2.0, 4.0))
    flat = dict(depth, dsf={"edges_m": [], "factors": [1.5]})
    assert load_manifest(flat, "d.json").dsf == ((), (1.5,))
    for dsf, key in (({"edges_m": [80.0, 40.0], "factors": [1, 2, 3]}, "dsf.edges_m:"),
                     ({"edges_m": [40.0], "factors": [1, 2, 3]}, "dsf.factors:"),
                     ({"edges_m": [40.0], "factors": [1, -2]}, "dsf.factors:")):
        with pytest.raises(ConfigError) as err:
            load_manifest(dict(depth, dsf=dsf), "d.json")
        assert any(p.startswith(key) for p in err.value.problems), err.value.problems

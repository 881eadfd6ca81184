"""models/quantize.py options that the bundled INT8 depth model is made with (docs/models.md,
INT8): named nodes kept float by pattern (a typo refused, not silently quantised), the
percentile calibration's share, and what the manifest says about them. No torch needed."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.quantize import QuantizeError, matching_nodes, quantize


def _model(width: int, height: int):
    onnx = pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(0, 0.3, (4, 3, 3, 3)).astype(np.float32), "w")
    w1 = numpy_helper.from_array(rng.normal(0, 0.3, (4, 4, 3, 3)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(0, 0.3, (1, 4, 1, 1)).astype(np.float32), "w2")
    nodes = [helper.make_node("Conv", ["images", "w"], ["c"], pads=[1, 1, 1, 1], name="/e1/Conv"),
             helper.make_node("Relu", ["c"], ["r"], name="/e1/Relu"),
             helper.make_node("Conv", ["r", "w1"], ["c1"], pads=[1, 1, 1, 1], name="/d1/Conv"),
             helper.make_node("Relu", ["c1"], ["r1"], name="/d1/Relu"),
             helper.make_node("Conv", ["r1", "w2"], ["c2"], name="/head/Conv"),
             helper.make_node("Softplus", ["c2"], ["depth"], name="/Softplus")]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                                      [1, 3, height, width])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, height, width])],
        initializer=[w, w1, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _write(tmp_path: Path, w: int = 32, h: int = 24) -> tuple[Path, Path, list[np.ndarray]]:
    (tmp_path / "m.onnx").write_bytes(_model(w, h).SerializeToString())
    (tmp_path / "m.json").write_text(json.dumps(
        {"name": "tiny-depth", "version": "0", "kind": "depth", "file": "m.onnx",
         "input": {"name": "images", "width": w, "height": h, "colour": "rgb",
                   "scale": 1 / 255, "letterbox": False},
         "output": {"name": "depth", "kind": "relative_inverse"}}))
    rng = np.random.default_rng(2)
    return (tmp_path / "m.onnx", tmp_path / "m.json",
            [rng.uniform(0, 1, (1, 3, h, w)).astype(np.float32) for _ in range(4)])


def test_matching_nodes_patterns_in_graph_order_without_repeats() -> None:
    m = _model(8, 8)
    assert matching_nodes(m, ["/d1/*"]) == ["/d1/Conv", "/d1/Relu"]
    assert matching_nodes(m, ["*/Conv", "/e1/Conv"]) == ["/e1/Conv", "/d1/Conv", "/head/Conv"]
    assert matching_nodes(m, ["/head/Conv"]) == ["/head/Conv"]
    assert matching_nodes(m, []) == []
    with pytest.raises(QuantizeError, match="/d2/"):
        matching_nodes(m, ["/d1/*", "/d2/*"])


def _float_convs(model_path: str) -> list[str]:
    import onnx
    g = onnx.load(model_path).graph
    weights = {i.name for i in g.initializer}
    # a quantised Conv reads its weights through a DequantizeLinear; a float one reads the float
    # initializer itself
    return [n.name for n in g.node if n.op_type == "Conv" and n.input[1] in weights]


def test_float_nodes_stay_float_and_the_manifest_says_so(tmp_path: Path) -> None:
    model, man, frames = _write(tmp_path)
    res = quantize(model, frames, tmp_path / "a.onnx", man, float_nodes=["/d1/*"],
                   method="percentile", percentile=99.99, per_channel=False, reduce_range=True)
    assert _float_convs(res["model"]) == ["/d1/Conv"]
    assert res["float_nodes"] == ["/d1/Conv", "/d1/Relu"] and res["percentile"] == 99.99
    desc = json.loads(Path(res["manifest"]).read_text())["description"]
    assert "percentile 99.99" in desc and "2 named" in desc
    plain = quantize(model, frames, tmp_path / "b.onnx", man)
    assert _float_convs(plain["model"]) == [] and plain["float_nodes"] == []


def test_bad_float_node_and_percentile_are_refused(tmp_path: Path) -> None:
    model, man, frames = _write(tmp_path)
    with pytest.raises(QuantizeError, match="matches no node"):
        quantize(model, frames, tmp_path / "c.onnx", man, float_nodes=["/d9/*"])
    with pytest.raises(QuantizeError, match="percentile"):
        quantize(model, frames, tmp_path / "d.onnx", man, percentile=99.9)       # minmax
    with pytest.raises(QuantizeError, match="percentile"):
        quantize(model, frames, tmp_path / "e.onnx", man, method="percentile", percentile=120)
    assert not (tmp_path / "c.onnx").exists()

"""`towerwatch models verify` and `quantize`: every bundled manifest + model pair loads through the
pipeline runners and runs one input; a broken pair is reported, not crashed on; static INT8
quantisation of a small conv model calibrated on a recording gives a model the runner loads."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from firmware_host import models_cmd

REPO = Path(__file__).resolve().parents[1]
BUNDLED = models_cmd.find_manifests(REPO / "models")


@pytest.mark.skipif(not BUNDLED, reason="no model manifests bundled under models/ yet")
@pytest.mark.parametrize("manifest", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_model_verifies(manifest: Path) -> None:
    res = models_cmd.verify_one(manifest, threads=1)
    assert res["ok"], res.get("error")
    assert res["bytes"] is not None and res["bytes"] <= models_cmd.MAX_ONNX_BYTES


DEPTH = [p for p in BUNDLED if json.loads(p.read_text())["kind"] == "depth"
         and json.loads(p.read_text())["output"]["kind"] == "relative_inverse"]


@pytest.mark.skipif(not DEPTH, reason="no relative-depth model bundled under models/ yet")
@pytest.mark.parametrize("manifest", DEPTH, ids=[p.name for p in DEPTH])
def test_bundled_relative_depth_rises_with_inverse_depth(manifest: Path) -> None:
    """The MiDaS contract the anchoring stage relies on: larger = nearer, sky lowest. (A free
    scale-and-shift loss let an early model learn the inverted map; anchoring refused it.)"""
    from models.verify import load_runner
    from sim.scenario import load
    from sim.twin import Twin
    f = Twin(load("crane_breach"), seed=3, size=(512, 288)).render(200, with_truth=False)
    _, runner = load_runner(manifest, 1)
    pred = runner.predict(f.image).values
    z = f.depth.astype(np.float64)
    ok = np.isfinite(z) & (z > 1) & (z < 400) & np.isfinite(pred)
    assert np.corrcoef(pred[ok], 1.0 / z[ok])[0, 1] > 0.5
    sky = np.isposinf(z)
    if sky.any():
        assert np.median(pred[sky]) < np.median(pred[ok])


def _conv_depth_model(width: int, height: int) -> bytes:
    onnx = pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(0, 0.3, (4, 3, 3, 3)).astype(np.float32), "w")
    w2 = numpy_helper.from_array(rng.normal(0, 0.3, (1, 4, 1, 1)).astype(np.float32), "w2")
    nodes = [helper.make_node("Conv", ["images", "w"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("Conv", ["r", "w2"], ["c2"]),
             helper.make_node("Softplus", ["c2"], ["depth"])]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                                      [1, 3, height, width])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, height, width])],
        initializer=[w, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _manifest(file: str, width: int, height: int) -> dict:
    return {"name": "tiny-depth", "version": "0", "kind": "depth", "file": file,
            "input": {"name": "images", "width": width, "height": height, "colour": "rgb",
                      "scale": 1 / 255, "letterbox": False},
            "output": {"name": "depth", "kind": "relative_inverse"}}


def test_verify_passes_a_good_pair_and_reports_a_broken_one(tmp_path: Path, capsys) -> None:
    (tmp_path / "good.onnx").write_bytes(_conv_depth_model(32, 24))
    (tmp_path / "good.json").write_text(json.dumps(_manifest("good.onnx", 32, 24)))
    (tmp_path / "bad.json").write_text(json.dumps(_manifest("missing.onnx", 32, 24)))
    (tmp_path / "notes.json").write_text(json.dumps({"not": "a manifest"}))
    found = models_cmd.find_manifests(tmp_path)
    assert [p.name for p in found] == ["bad.json", "good.json"]
    good = models_cmd.verify_one(tmp_path / "good.json", threads=1)
    assert good["ok"] and good["kind"] == "depth"
    bad = models_cmd.verify_one(tmp_path / "bad.json", threads=1)
    assert not bad["ok"] and "missing.onnx" in bad["error"]
    import argparse
    ns = argparse.Namespace(dir=str(tmp_path), threads=1, bench=0, json=False)
    assert models_cmd.run_verify(ns) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "ok" in out


def test_quantize_static_int8_from_a_recording(tmp_path: Path) -> None:
    pytest.importorskip("onnx", reason="onnxruntime.quantization needs the onnx package")
    from firmware_host.models_loader import load_depth
    from sim.recording import RecordingWriter
    w, h = 32, 24
    (tmp_path / "m.onnx").write_bytes(_conv_depth_model(w, h))
    (tmp_path / "m.json").write_text(json.dumps(_manifest("m.onnx", w, h)))
    rng = np.random.default_rng(1)
    rec = tmp_path / "rec"
    with RecordingWriter(rec, fps=10, width=64, height=48) as wr:
        for i in range(6):
            wr.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), 1.7e9 + i / 10)
    res = models_cmd.quantize(tmp_path / "m.onnx", rec, frames=4)
    assert res["calibration_frames"] == 4
    out = Path(res["model"])
    assert out.name == "m.int8.onnx" and Path(res["manifest"]).name == "m.int8.json"
    import onnx
    ops = {n.op_type for n in onnx.load(str(out)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    fp, q = load_depth(tmp_path / "m.json", 1), load_depth(res["manifest"], 1)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a, b = fp.predict(img).values, q.predict(img).values
    assert np.isfinite(b).all()
    assert np.abs(a - b).mean() < 0.1 * (np.abs(a).mean() + 1e-6)
    assert models_cmd.verify_one(Path(res["manifest"]), threads=1)["ok"]


def test_quantize_float_last_keeps_the_final_convs_float(tmp_path: Path) -> None:
    pytest.importorskip("onnx", reason="onnxruntime.quantization needs the onnx package")
    import onnx
    w, h = 32, 24
    (tmp_path / "m.onnx").write_bytes(_conv_depth_model(w, h))
    (tmp_path / "m.json").write_text(json.dumps(_manifest("m.onnx", w, h)))
    rng = np.random.default_rng(2)
    frames = [rng.uniform(0, 1, (1, 3, h, w)).astype(np.float32) for _ in range(4)]

    def float_convs(**kw) -> int:
        out = tmp_path / f"q{len(kw)}.onnx"
        res = models_cmd.quantize(tmp_path / "m.onnx", frames, out, tmp_path / "m.json", **kw)
        g = onnx.load(res["model"]).graph
        weights = {i.name for i in g.initializer}
        # a quantised Conv reads its weights through a DequantizeLinear; a float one reads the
        # float initializer itself
        return sum(1 for n in g.node if n.op_type == "Conv" and n.input[1] in weights)

    assert float_convs() == 0
    assert float_convs(float_last=1) == 1
    assert float_convs(float_last=5) == 2

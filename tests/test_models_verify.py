"""`towerwatch models verify` and `quantize`: every bundled manifest + model pair loads through the
pipeline runners and runs one input; a broken pair is reported, not crashed on; static INT8
quantisation of a small conv model calibrated on a recording gives a model the runner loads."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from firmware_host.commands import models as models_cmd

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
    from firmware_host.unit.models_loader import load_depth
    from storage.recording import RecordingWriter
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


# -- bring your own model: the exporter-shaped fixtures of tests/make_model_fixtures.py ----------
BYOM = REPO / "tests" / "fixtures" / "byom"


def _copy(names: list[str], dest: Path) -> Path:
    import shutil
    dest.mkdir(parents=True, exist_ok=True)
    for n in names:
        shutil.copy(BYOM / n, dest / n)
    return dest


@pytest.mark.parametrize("model, decoder", [("yolov8n_320.onnx", "yolov8"),
                                            ("yolov8n_320_nms.onnx", "nms")])
def test_import_writes_a_manifest_that_verifies_and_replays(tmp_path: Path, capsys, model,
                                                            decoder) -> None:
    from firmware_host import cli
    from sim.scenario import load
    from sim.twin import Twin
    folder = _copy([model], tmp_path / "m")
    assert cli.main(["models", "import", str(folder / model), "--threads", "1"]) == 0
    out = capsys.readouterr().out
    manifest = folder / model.replace(".onnx", ".json")
    data = json.loads(manifest.read_text())
    assert data["output"] == {"name": "output0", "decoder": decoder}
    assert (data["input"]["width"], data["input"]["height"]) == (320, 320)
    hazards = {c["name"]: c["hazard"] for c in data["classes"]}
    assert len(hazards) == 80                              # from the names metadata
    assert hazards["person"] == "person" and hazards["truck"] == "vehicle"
    assert hazards["kite"] == "foreign_object" and hazards["toothbrush"] == "ignore"
    person = next(c for c in data["classes"] if c["name"] == "person")
    assert person["height_prior"]["mean_m"] == pytest.approx(1.72)
    assert "ignored (no hazard class" in out and "toothbrush" in out
    assert "ok   " in out and "decode" in out and "ms per run" in out
    assert models_cmd.verify_one(manifest, threads=1)["ok"]
    # a second import does not overwrite what the user may have edited
    assert cli.main(["models", "import", str(folder / model)]) == 2
    assert "already exists" in capsys.readouterr().err
    rec = tmp_path / "rec"
    Twin(load("crane_breach"), seed=2, size=(320, 180)).write(rec, frames=4, with_depth=False)
    res = tmp_path / "replay"
    assert cli.main(["replay", str(rec), "--out", str(res), "--no-config-models", "--detector",
                     str(manifest), "--no-video"]) == 0
    rows = [json.loads(r) for r in (res / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and all("detect" in r["stage_ms"] for r in rows)


def test_plain_and_nms_exports_decode_to_the_same_boxes(tmp_path: Path) -> None:
    """The NMS fixture is the plain head with its rows pre-selected: through their imported
    manifests both give the same best detection on a real frame."""
    from firmware_host.unit.models_loader import load_detector
    from models.importer import propose, write_manifest
    from models.verify import real_frame
    folder = _copy(["yolov8n_320.onnx", "yolov8n_320_nms.onnx"], tmp_path)
    dets = []
    for name in ("yolov8n_320.onnx", "yolov8n_320_nms.onnx"):
        prop = propose(folder / name, maps=[f"{c}=vehicle" for c in ("airplane", "bench")])
        dets.append(load_detector(write_manifest(prop, folder / name), 1).detect(real_frame()))
    assert dets[0], "the fixture should score something on a twin frame"
    a, b = dets[0][0], dets[1][0]
    assert a.class_name == b.class_name and a.score == pytest.approx(b.score, abs=1e-5)
    assert np.allclose(a.box, b.box, atol=1e-3)


def test_import_recognises_relative_and_metric_depth(tmp_path: Path) -> None:
    from models.importer import propose
    folder = _copy(["depth_relative.onnx", "depth_metric.onnx"], tmp_path)
    rel = propose(folder / "depth_relative.onnx").manifest
    met = propose(folder / "depth_metric.onnx", size=(392, 224)).manifest
    assert rel["kind"] == met["kind"] == "depth"
    assert rel["output"] == {"name": "predicted_depth", "kind": "relative_inverse"}
    assert met["output"]["kind"] == "metric"
    assert met["input"]["mean"] == [0.485, 0.456, 0.406]      # transformers' pixel_values
    assert (met["input"]["width"], met["input"]["height"]) == (392, 224)


def test_import_refuses_what_it_cannot_tell(tmp_path: Path, capsys) -> None:
    from firmware_host import cli
    folder = _copy(["yolov8n_320.onnx"], tmp_path)
    assert cli.main(["models", "import", str(folder / "yolov8n_320.onnx"), "--map",
                     "person=robot"]) == 2
    err = capsys.readouterr().err
    assert "--map 'person=robot'" in err and "hazard kind" in err
    assert cli.main(["models", "import", str(folder / "yolov8n_320.onnx"), "--size",
                     "640x640"]) == 2
    assert "fixed at 320x320" in capsys.readouterr().err
    assert not (folder / "yolov8n_320.json").exists()


def test_verify_exits_nonzero_on_a_missing_path_a_non_manifest_or_an_empty_folder(
        tmp_path: Path, capsys) -> None:
    from firmware_host import cli
    (tmp_path / "notes.json").write_text(json.dumps({"not": "a manifest"}))
    (tmp_path / "empty").mkdir()
    for target, says in [(tmp_path / "nope", "no such file or folder"),
                         (tmp_path / "notes.json", "not a model manifest"),
                         (tmp_path / "empty", "nothing verified")]:
        assert cli.main(["models", "verify", str(target)]) == 2
        assert says in capsys.readouterr().err
    assert cli.main(["models", "verify", "--dir", str(tmp_path / "nope")]) == 2


def test_the_size_budget_is_only_for_bundled_models_or_when_asked(tmp_path: Path) -> None:
    from models.importer import propose, write_manifest
    folder = _copy(["yolov8n_320.onnx"], tmp_path)
    manifest = write_manifest(propose(folder / "yolov8n_320.onnx"), folder / "yolov8n_320.onnx")
    free = models_cmd.verify_one(manifest, threads=1)
    assert free["ok"] and "budget" not in [s["step"] for s in free["steps"]]
    tight = models_cmd.verify_one(manifest, threads=1, budget_bytes=10_000)
    assert not tight["ok"] and tight["failed_step"] == "budget"
    assert "over the" in tight["error"]
    # what ran is still reported: the model ran and decoded before the budget said no
    assert [s["step"] for s in tight["steps"]] == ["manifest", "graph", "run", "decode", "timing"]


def test_external_data_model_loads_from_any_working_directory(tmp_path: Path,
                                                              monkeypatch) -> None:
    from firmware_host.unit.models_loader import load_detector
    from models.importer import propose, write_manifest
    from models.verify import model_bytes_on_disk, real_frame
    from pipeline.onnx_session import ModelError
    folder = _copy(["yolov8n_320_ext.onnx", "yolov8n_320_ext.onnx.data", "yolov8n_320.onnx"],
                   tmp_path / "models")
    assert (folder / "yolov8n_320_ext.onnx").stat().st_size < 10_000   # weights are elsewhere
    ext = write_manifest(propose(folder / "yolov8n_320_ext.onnx"), folder / "yolov8n_320_ext.onnx")
    plain = write_manifest(propose(folder / "yolov8n_320.onnx"), folder / "yolov8n_320.onnx")
    elsewhere = tmp_path / "var" / "lib" / "towerwatch"
    elsewhere.mkdir(parents=True)
    monkeypatch.chdir(elsewhere)                 # systemd's working directory, not the model's
    got = load_detector(ext, 1).detect(real_frame())
    want = load_detector(plain, 1).detect(real_frame())
    assert [d.box for d in got] == [d.box for d in want]
    monkeypatch.chdir(folder.parent)             # a relative manifest path, from another folder
    assert load_detector(Path("models") / ext.name, 1) is not None
    assert model_bytes_on_disk(folder / "yolov8n_320_ext.onnx") == pytest.approx(
        (folder / "yolov8n_320.onnx").stat().st_size, rel=0.05)
    (folder / "yolov8n_320_ext.onnx.data").unlink()
    with pytest.raises(ModelError) as err:
        load_detector(ext, 1)
    assert "external data" in str(err.value) and str(folder) in str(err.value)


def test_quantize_fixes_a_dynamic_input_quietly_and_leaves_nothing_behind(
        tmp_path: Path, monkeypatch, capsys) -> None:
    pytest.importorskip("onnx", reason="onnxruntime.quantization needs the onnx package")
    from firmware_host import cli
    from models.importer import propose, write_manifest
    folder = _copy(["yolov8n_320_dynamic.onnx"], tmp_path / "m")
    model = folder / "yolov8n_320_dynamic.onnx"
    write_manifest(propose(model), model)        # 320x320 from the imgsz metadata
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    rng = np.random.default_rng(3)
    frames = [rng.uniform(0, 1, (1, 3, 320, 320)).astype(np.float32) for _ in range(3)]
    res = models_cmd.quantize(model, frames)
    assert res["input_fixed"] == ["batch -> 1", "height -> 320", "width -> 320"]
    assert res["bytes"] == Path(res["model"]).stat().st_size
    assert res["fp32_bytes"] == model.stat().st_size
    assert list(cwd.iterdir()) == []             # no scratch files where it was run
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") <= 2     # quiet by default
    assert models_cmd.verify_one(Path(res["manifest"]), threads=1)["ok"]
    # a manifest size the fixed input cannot take: refused in one line, no traceback
    bad = json.loads((folder / "yolov8n_320_dynamic.json").read_text())
    (folder / "static.onnx").write_bytes((BYOM / "yolov8n_320.onnx").read_bytes())
    bad.update(file="static.onnx", input=dict(bad["input"], width=640, height=640))
    (folder / "static.json").write_text(json.dumps(bad))
    rec = tmp_path / "rec"
    from storage.recording import RecordingWriter
    with RecordingWriter(rec, fps=10, width=64, height=48) as wr:
        for i in range(2):
            wr.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), 1.7e9 + i / 10)
    assert cli.main(["models", "quantize", str(folder / "static.onnx"), "--calib", str(rec)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fixed size 320" in err and "Traceback" not in err

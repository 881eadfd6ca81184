"""PPCDO runner: normalisation round trip, manifest/model contract, and defensive clipping."""
from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from pipeline.manifest import load_manifest  # noqa: E402
from pipeline.onnx_session import ModelError  # noqa: E402
from pipeline.ppcdo import Ppcdo, normalise  # noqa: E402


def scaling_model(n: int, factor: float, model_n: int | None = None) -> bytes:
    """offsets = factor * points: a model that shrinks (factor < 0) or grows the cloud."""
    m = model_n if model_n is not None else n
    graph = helper.make_graph(
        [helper.make_node("Mul", ["points", "k"], ["offsets"])], "ppcdo_test",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, [1, m, 3])],
        [helper.make_tensor_value_info("offsets", TensorProto.FLOAT, [1, m, 3])],
        [numpy_helper.from_array(np.array(factor, dtype=np.float32), "k")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def manifest(n: int):
    return load_manifest({"name": "ppcdo", "version": "0.1", "kind": "ppcdo", "file": "p.onnx",
                          "points": n, "input": {"name": "points"}, "output": {"name": "offsets"}},
                         "models/ppcdo.json")


def test_normalise_is_centred_and_unit_rms():
    p = np.random.default_rng(0).normal([10, 50, 3], [2, 1, 4], (512, 3))
    x, norm = normalise(p)
    assert np.allclose(x.mean(axis=0), 0, atol=1e-12)
    assert np.sqrt(np.mean(np.sum(x ** 2, axis=1))) == pytest.approx(1.0)
    assert np.allclose(x * norm.scale + norm.centre, p)


def test_offsets_are_applied_in_metres():
    p = np.random.default_rng(1).normal([10, 50, 3], 2.0, (64, 3))
    refined = Ppcdo(manifest(64), scaling_model(64, -0.1)).refine(p)
    centre = p.mean(axis=0)
    assert np.allclose(refined - centre, 0.9 * (p - centre), atol=1e-5)


def test_offsets_are_clipped():
    p = np.random.default_rng(2).normal(0, 1.0, (32, 3))
    refined = Ppcdo(manifest(32), scaling_model(32, 50.0), max_offset=0.5).refine(p)
    x, norm = normalise(p)
    assert np.max(np.abs((refined - norm.centre) / norm.scale - x)) <= 0.5 + 1e-6


def test_wrong_point_count_is_refused_naming_both():
    with pytest.raises(ModelError, match=r"manifest says \[1, 64, 3\].*'points' \[1, 32, 3\]"):
        Ppcdo(manifest(64), scaling_model(64, 0.0, model_n=32))


def test_bad_input_passes_through_unchanged():
    runner = Ppcdo(manifest(16), scaling_model(16, -0.1))
    few = np.zeros((5, 3))
    assert np.array_equal(runner.refine(few), few)
    nan = np.full((16, 3), np.nan)
    assert np.isnan(runner.refine(nan)).all()

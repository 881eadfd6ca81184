"""Depth runner: the map comes back at the frame's size through the letterbox or stretch, NaN and
inf stay NaN, scale and kind follow the manifest, and a mismatched manifest is refused at load."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnx", reason="the tests build their ONNX graphs with the onnx package")

from onnx_builders import constant_model, grey_depth_model  # noqa: E402
from pipeline.depth_model import DepthModel, DepthOutput  # noqa: E402
from pipeline.manifest import load_manifest  # noqa: E402
from pipeline.onnx_session import ModelError  # noqa: E402


def manifest(width=32, height=32, letterbox=False, kind="relative_inverse", scale=1.0,
             output="depth", input_name="image", source="models/depth.json"):
    return load_manifest({
        "name": "depth", "version": "1", "kind": "depth", "file": "depth.onnx",
        "input": {"name": input_name, "width": width, "height": height, "colour": "rgb",
                  "scale": 1 / 255, "letterbox": letterbox},
        "output": {"name": output, "kind": kind, "scale": scale}}, source)


def test_map_is_resized_to_the_frame_and_non_finite_values_stay_nan() -> None:
    raw = np.full((1, 1, 8, 8), 2.0, np.float32)
    raw[0, 0, 2, 3] = np.nan
    raw[0, 0, 5, 6] = np.inf
    model = DepthModel(manifest(kind="metric", scale=0.001),
                       constant_model({"depth": raw}, input_name="image", width=32, height=32))
    out = model.predict(np.zeros((24, 40, 3), np.uint8))    # each output cell = 5 x 3 frame px
    assert isinstance(out, DepthOutput) and out.kind == "metric"
    assert out.values.shape == (24, 40) and out.values.dtype == np.float32
    assert np.isnan(out.values[7, 17])                       # inside cell (row 2, col 3)
    assert np.isnan(out.values[16, 32])                      # inside cell (row 5, col 6): was inf
    assert not np.isinf(out.values).any()
    finite = np.isfinite(out.values)
    assert 0 < (~finite).sum() <= 2 * 3 * (5 + 2) * (3 + 2)  # only around the two bad cells
    assert np.allclose(out.values[finite], 0.002)
    assert finite[0, 0] and finite[23, 39] and finite[20, 5]


@pytest.mark.parametrize("axis,half", [("x", False), ("y", False), ("y", True)])
def test_letterboxed_map_comes_back_aligned_without_the_padding(axis: str, half: bool) -> None:
    # frame 64 x 32 -> input 32 x 32: content 32 x 16 with 8 padding rows above and below
    h, w = 32, 64
    ramp = (np.arange(w) * 4) if axis == "x" else (np.arange(h) * 8)
    image = np.empty((h, w, 3), np.uint8)
    image[:] = (ramp[None, :, None] if axis == "x" else ramp[:, None, None]).astype(np.uint8)
    model = DepthModel(manifest(letterbox=True),
                       grey_depth_model(width=32, height=32, half_resolution=half))
    values = model.predict(image).values
    assert values.shape == (h, w)
    expected = image[:, :, 0].astype(np.float32) / 255
    inner = (slice(2, -2), slice(2, -2))           # the ramp's ends are clamped by the resize
    assert np.abs(values[inner] - expected[inner]).max() < (0.06 if half else 0.03)
    # no padding (114) leaked into the frame's top or bottom rows
    assert np.abs(values[[0, -1], 4:-4] - expected[[0, -1], 4:-4]).max() < 0.06


def test_dynamic_input_and_output_dims_are_accepted() -> None:
    model = DepthModel(manifest(width=48, height=24), grey_depth_model(dynamic=True))
    image = np.full((30, 60, 3), 51, np.uint8)
    values = model.predict(image).values
    assert values.shape == (30, 60) and np.allclose(values, 51 / 255, atol=1e-5)


@pytest.mark.parametrize("shape", [(1, 6, 6), (6, 6)])
def test_three_and_two_dim_outputs(shape) -> None:
    model = DepthModel(manifest(), constant_model({"depth": np.full(shape, 7.0, np.float32)},
                                                  input_name="image", width=32, height=32))
    out = model.predict(np.zeros((10, 20, 3), np.uint8))
    assert out.kind == "relative_inverse" and out.values.shape == (10, 20)
    assert np.allclose(out.values, 7.0)


def test_manifest_that_does_not_match_the_model_is_refused_naming_both() -> None:
    model = grey_depth_model(width=32, height=32)
    with pytest.raises(ModelError) as err:
        DepthModel(manifest(width=256, height=256), model)
    text = str(err.value)
    assert text.startswith("models/depth.onnx (manifest models/depth.json): ")
    assert "manifest size 256x256" in text and "is 32x32" in text
    with pytest.raises(ModelError, match=r"output\.name: manifest names output 'inv_depth'.*"
                                         r"'depth' \[1, 1, 32, 32\]"):
        DepthModel(manifest(output="inv_depth"), model)
    colour = constant_model({"depth": np.zeros((1, 3, 8, 8), np.float32)}, input_name="image",
                            width=32, height=32)
    with pytest.raises(ModelError, match=r"must be \[1, 1, h, w\].*\[1, 3, 8, 8\]"):
        DepthModel(manifest(), colour)


def test_corrupt_model_and_wrong_manifest_kind() -> None:
    with pytest.raises(ModelError, match=r"^models/depth\.onnx: model: cannot load the ONNX"):
        DepthModel(manifest(), b"\x0a\x03abc-not-onnx")
    det = load_manifest({
        "name": "d", "version": "1", "kind": "detector", "file": "d.onnx",
        "input": {"name": "image", "width": 32, "height": 32, "colour": "rgb", "scale": 1,
                  "letterbox": False},
        "output": {"name": "o", "decoder": "nms"}, "classes": [{"name": "a", "hazard": "person"}]},
        "d.json")
    with pytest.raises(ModelError, match="kind: expected a depth manifest"):
        DepthModel(det, grey_depth_model())

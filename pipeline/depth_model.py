"""The depth stage: an ONNX depth network described by its manifest -> a per-pixel map of the frame.

Relative inverse depth (MiDaS v2.1 / Depth Anything contract) or metric depth, as the manifest's
``output.kind`` says; the map is brought back to the frame's own size through the same letterbox
or stretch that fed the network. Non-finite outputs stay NaN: the anchoring stage
drops them and counts them in its quality figure, so nothing here invents a value.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .manifest import DepthManifest
from .onnx_session import (ImageTransform, ModelError, TensorInfo,
                           check_model_input, check_output_type, find_tensor, inputs_of,
                           make_session, outputs_of, preprocess, run_session)

__all__ = ["DepthModel", "DepthOutput", "depth_to_image"]


@dataclass(frozen=True)
class DepthOutput:
    """values: float32 (H, W) at the frame's size, NaN where the network gave no finite value;
    kind: "relative_inverse" (unitless, larger = nearer) or "metric" (metres)."""

    values: np.ndarray
    kind: str


class DepthModel:
    """Runs a manifest-described ONNX depth network on BGR frames.

    Raises ModelError at construction if the model cannot be loaded or does not match the manifest.
    """

    def __init__(self, manifest: DepthManifest, model_bytes: bytes, intra_op_threads: int = 2):
        if manifest.kind != "depth":
            raise ModelError([f"kind: expected a depth manifest, got {manifest.kind!r}"],
                             manifest.source)
        self.manifest = manifest
        self.source = manifest.model_path
        self.session = make_session(model_bytes, intra_op_threads, self.source)
        self.input_dtype = check_depth_model(manifest, inputs_of(self.session),
                                             outputs_of(self.session),
                                             f"{self.source} (manifest {manifest.source})")

    def predict(self, image_bgr: np.ndarray) -> DepthOutput:
        tensor, transform = preprocess(image_bgr, self.manifest.input, self.input_dtype)
        out = run_session(self.session, {self.manifest.input.name: tensor},
                          [self.manifest.output_name], self.source)[self.manifest.output_name]
        values = depth_to_image(out, transform, self.manifest.output_name, self.source)
        if self.manifest.output_scale != 1.0:
            values *= np.float32(self.manifest.output_scale)
        return DepthOutput(values, self.manifest.output_kind)


def check_depth_model(manifest: DepthManifest, inputs: list[TensorInfo],
                      outputs: list[TensorInfo], source: str) -> type:
    """Refuse (ModelError) a model whose input or depth output disagrees with the manifest;
    returns the numpy dtype the image input takes."""
    problems, dtype = check_model_input(inputs, manifest.input)
    out = find_tensor(outputs, manifest.output_name, "output.name", "output")
    if isinstance(out, str):
        problems.append(out)
    else:
        problems += check_output_type(out, "output.name")
        if not _depth_shape_ok(out.shape):
            problems.append(f"output.name: a depth output must be [1, 1, h, w], [1, h, w] or "
                            f"[h, w]; the model's is {out.describe()}")
    if problems:
        raise ModelError(problems, source)
    return dtype


def _depth_shape_ok(shape: tuple) -> bool:
    if len(shape) not in (2, 3, 4):
        return False
    lead = shape[:-2]
    return all(not isinstance(d, int) or d == 1 for d in lead)


def depth_to_image(raw: np.ndarray, transform: ImageTransform, name: str = "depth",
                   source: str = "") -> np.ndarray:
    """A depth output ([1, 1, h, w], [1, h, w] or [h, w], any h, w) -> float32 (H, W) at the
    frame's size: undo the letterbox padding and the resize (bilinear). A frame pixel whose
    interpolation touches a non-finite output value is NaN."""
    a = np.asarray(raw)
    if a.ndim not in (2, 3, 4) or any(d != 1 for d in a.shape[:-2]) or min(a.shape[-2:]) < 1:
        raise ModelError([f"output.name: depth output {name!r} has shape {list(a.shape)}; "
                          "expected [1, 1, h, w], [1, h, w] or [h, w]"], source)
    d = a.reshape(a.shape[-2:]).astype(np.float32)
    oh, ow = d.shape
    kx, ky = ow / transform.input_width, oh / transform.input_height
    # Frame pixel u (centre u + 0.5) -> input x = (u + 0.5) * sx + pad -> output index x * k - 0.5.
    ax, ay = transform.scale_x * kx, transform.scale_y * ky
    bx = 0.5 * ax + transform.pad_x * kx - 0.5
    by = 0.5 * ay + transform.pad_y * ky - 0.5
    # Keep only the output cells of the frame's content, so edge pixels replicate the content's
    # border instead of blending in the letterbox padding.
    c0, c1 = _span(transform.pad_x, transform.scale_x * transform.image_width, kx, ow)
    r0, r1 = _span(transform.pad_y, transform.scale_y * transform.image_height, ky, oh)
    d = d[r0:r1, c0:c1]
    bx, by = bx - c0, by - r0
    m = np.array([[ax, 0.0, bx], [0.0, ay, by]], dtype=np.float64)
    size = (transform.image_width, transform.image_height)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    bad = ~np.isfinite(d)
    if bad.any():
        d = np.where(bad, np.float32(0.0), d)
    values = cv2.warpAffine(d, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    if bad.any():
        touched = cv2.warpAffine(bad.astype(np.float32), m, size, flags=flags,
                                 borderMode=cv2.BORDER_REPLICATE)
        values[touched > 0] = np.nan
    return values


def _span(pad: int, content: float, k: float, size: int) -> tuple[int, int]:
    """The output cells [lo, hi) covering input pixels [pad, pad + content), at least one cell."""
    lo = min(max(int(round(pad * k)), 0), size - 1)
    hi = min(max(int(round((pad + content) * k)), lo + 1), size)
    return lo, hi

"""A detection box's bottom edge, found again in the frame's own pixels.

The ground cue ranges a machine from the row where it meets the ground, and at 125 m from a
10 m pole one row is about 3 m of range (fy = 500 px at 640 × 360). The detector sees the frame
downscaled to its input and regresses the whole box; on the named scenes its bottom edge
scatters by about 1.8 px and sits a pixel low (docs/evaluation.md). The edge model looks at a
window of the frame's native rows around that edge, the box's width resampled to a fixed number
of columns, and gives a distribution over where the edge lies in the window: its mean is the
refined edge, its mean absolute deviation the edge's Laplace scale.

``edge_window`` is shared by training (models/train/edge.py) and the unit, so both cut the same
window. Boxes here are in corner-origin coordinates (x2 = last column + 1), as detectors give them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .gcdr import BORDER_PX
from .manifest import EdgeManifest
from .onnx_session import ModelError, find_tensor, inputs_of, make_session, outputs_of, run_session

ROWS = 32
"""Frame rows in the window; the box's edge sits at its middle boundary."""
COLS = 64
"""Columns the box's width (plus MARGIN either side) is resampled to."""
MARGIN = 0.15
"""Of the box's width, taken either side of it: where the ground beside the machine shows."""
CONTRAST_FLOOR = 4.0
"""Grey levels added to the window's spread before it is normalised: a flat window stays flat."""


def edge_window(image: np.ndarray, box: Sequence[float], rows: int = ROWS, cols: int = COLS,
                margin: float = MARGIN) -> tuple[np.ndarray, int]:
    """(3, rows, cols) float32 window of a uint8 (H, W, 3) frame around ``box``'s bottom edge,
    zero-mean and scaled by its spread, and the frame row of its first row. Rows beyond the frame
    repeat its edge row."""
    h, w = image.shape[:2]
    x1, _, x2, y2 = (float(v) for v in box)
    bw = max(x2 - x1, 1.0)
    xa = min(max(int(math.floor(x1 - margin * bw)), 0), w - 1)
    xb = max(min(int(math.ceil(x2 + margin * bw)), w), xa + 1)
    r0 = int(round(y2)) - rows // 2
    strip = image[np.clip(np.arange(r0, r0 + rows), 0, h - 1), xa:xb]
    interp = cv2.INTER_AREA if strip.shape[1] > cols else cv2.INTER_LINEAR
    x = cv2.resize(strip, (cols, rows), interpolation=interp).astype(np.float32)
    x -= x.mean()
    x /= x.std() + CONTRAST_FLOOR
    return np.ascontiguousarray(x.transpose(2, 0, 1)), r0


def edge_from_logits(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, Laplace scale) in window boundaries of each row of (N, ROWS + 1) logits:
    boundary k is the top of window row k. Softmax mean and mean absolute deviation."""
    z = np.asarray(logits, dtype=np.float64)
    p = np.exp(z - z.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    k = np.arange(z.shape[1], dtype=np.float64)
    mean = p @ k
    mad = (p * np.abs(k[None, :] - mean[:, None])).sum(axis=1)
    return mean, mad


@dataclass(frozen=True)
class EdgeReading:
    """A refined bottom edge: ``y2`` in the box's coordinates, ``sigma_px`` its Laplace scale
    times √2 (a standard deviation), ``shift_px`` how far it moved the detector's edge."""

    y2: float
    sigma_px: float
    shift_px: float


MAX_SHIFT_PX = 6.0
"""The most a reading may move the detector's edge: beyond it the window was cut around the
wrong place (the model was trained on edges within ±7 px of where it looks)."""


class EdgeModel:
    """The ONNX box-edge model: ``refine(image, boxes)`` reads every box's bottom edge in one call."""

    def __init__(self, manifest: EdgeManifest, model_bytes: bytes, intra_op_threads: int = 2,
                 max_shift_px: float = MAX_SHIFT_PX):
        self.manifest = manifest
        self.source = manifest.model_path
        self.max_shift_px = float(max_shift_px)
        self.session = make_session(model_bytes, intra_op_threads, self.source)
        m = manifest
        problems = []
        for tensors, name, key, what, shape in (
                (inputs_of(self.session), m.input_name, "input.name", "input", (3, m.rows, m.cols)),
                (outputs_of(self.session), m.output_name, "output.name", "output", (m.rows + 1,))):
            found = find_tensor(tensors, name, key, what)
            if isinstance(found, str):
                problems.append(found)
                continue
            got = tuple(found.shape[1:])
            if len(found.shape) != len(shape) + 1 or any(isinstance(g, int) and g != e for g, e in zip(got, shape)):
                problems.append(f"{key}: manifest says [N, {', '.join(map(str, shape))}] "
                                f"(input.rows / input.cols), the model's {found.describe()} does not match")
        if problems:
            raise ModelError(problems, f"{self.source} (manifest {manifest.source})")

    @property
    def edge_sigma(self) -> tuple[float, float] | None:
        """(floor_px, per_height) of a refined edge's σ, as the manifest states it."""
        return self.manifest.edge_sigma

    def refine(self, image: np.ndarray, boxes: Sequence[Sequence[float]]) -> list[EdgeReading | None]:
        """One reading per box (corner-origin, as the detector gives it); None for a box that is
        not finite, one whose bottom touches the frame's (it stays truncated, so the ground cue
        stays out), or where the model's edge lies more than ``max_shift_px`` from the box's."""
        m = self.manifest
        bottom = image.shape[0] - 1.0 - BORDER_PX
        keep = [i for i, b in enumerate(boxes) if len(b) == 4 and all(math.isfinite(float(v)) for v in b)
                and float(b[3]) < bottom]
        out: list[EdgeReading | None] = [None] * len(boxes)
        if not keep:
            return out
        cut = [edge_window(image, boxes[i], m.rows, m.cols, m.margin) for i in keep]
        x = np.stack([w for w, _ in cut])
        logits = run_session(self.session, {m.input_name: x}, [m.output_name], self.source)[m.output_name]
        logits = np.asarray(logits, dtype=np.float64).reshape(len(keep), -1)
        if logits.shape[1] != m.rows + 1:
            return out
        mean, mad = edge_from_logits(logits)
        for j, i in enumerate(keep):
            y2 = cut[j][1] + float(mean[j])
            shift = y2 - float(boxes[i][3])
            if math.isfinite(y2) and abs(shift) <= self.max_shift_px and y2 < bottom:
                out[i] = EdgeReading(y2, math.sqrt(2.0) * float(mad[j]), shift)
        return out

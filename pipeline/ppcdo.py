"""PPCDO runner: a point-cloud network that predicts per-point offsets refining an
object's pseudo points. Contract: input ``[1, N, 3]`` float32 points in the camera frame (OpenCV:
x right, y down, z forward, the frame the pairs of models/train/ppcdo.py are lifted in), normalised
to the object (centred on their centroid, divided by their RMS radius), output ``[1, N, 3]`` offsets
in the same normalised units. The runner normalises, runs and maps the offsets back to metres; the
caller brings site-frame points to the camera frame and back (Perception._refine_points)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .manifest import PpcdoManifest
from .onnx_session import ModelError, find_tensor, inputs_of, make_session, outputs_of, run_session


@dataclass(frozen=True)
class Normalisation:
    centre: np.ndarray
    scale: float


def normalise(points: np.ndarray) -> tuple[np.ndarray, Normalisation]:
    centre = points.mean(axis=0)
    rel = points - centre
    scale = float(np.sqrt(np.mean(np.sum(rel * rel, axis=1)))) or 1.0
    return rel / scale, Normalisation(centre, scale)


class Ppcdo:
    def __init__(self, manifest: PpcdoManifest, model_bytes: bytes, intra_op_threads: int = 2,
                 max_offset: float = 0.5):
        self.manifest = manifest
        self.source = manifest.model_path
        self.max_offset = max_offset
        self.session = make_session(model_bytes, intra_op_threads, self.source)
        problems = []
        for tensors, name, key, what in ((inputs_of(self.session), manifest.input_name, "input.name", "input"),
                                         (outputs_of(self.session), manifest.output_name, "output.name", "output")):
            found = find_tensor(tensors, name, key, what)
            if isinstance(found, str):
                problems.append(found)
                continue
            shape = found.shape
            if len(shape) != 3 or shape[2] != 3 or (isinstance(shape[1], int) and shape[1] != manifest.points):
                problems.append(f"{key}: manifest says [1, {manifest.points}, 3] points, the model's "
                                f"{found.describe()} does not match")
        if problems:
            raise ModelError(problems, f"{self.source} (manifest {manifest.source})")

    @property
    def points(self) -> int:
        return self.manifest.points

    def refine(self, points: np.ndarray) -> np.ndarray:
        """Refined copy of ``points`` (N, 3) in metres; N must equal the manifest's point count.
        Offsets are clipped to ``max_offset`` normalised units (a network fed points unlike its
        training data must not tear an object apart)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) != self.points or not np.all(np.isfinite(p)):
            return p.copy()
        x, norm = normalise(p)
        out = run_session(self.session, {self.manifest.input_name: x[None].astype(np.float32)},
                          [self.manifest.output_name], self.source)[self.manifest.output_name]
        offsets = np.asarray(out, dtype=np.float64).reshape(-1, 3)
        if offsets.shape != x.shape or not np.all(np.isfinite(offsets)):
            return p.copy()
        offsets = np.clip(offsets, -self.max_offset, self.max_offset)
        return (x + offsets) * norm.scale + norm.centre

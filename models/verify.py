"""Load every manifest + ONNX model pair in a folder through the pipeline's own runners and run
one probe input (`towerwatch models verify`). A models/ tool: imports pipeline only."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

MODELS_DIR = Path(__file__).resolve().parent
MAX_ONNX_BYTES = 8 * 1024 * 1024
KINDS = ("detector", "depth", "ppcdo")


def load_runner(path: str | Path, threads: int = 2, score_threshold: float | None = None):
    """(manifest, runner) for a manifest file: Detector, DepthModel or Ppcdo."""
    from pipeline.depth_model import DepthModel
    from pipeline.detector import Detector
    from pipeline.manifest import parse_manifest
    from pipeline.onnx_session import ModelError
    from pipeline.ppcdo import Ppcdo
    p = Path(path)
    m = parse_manifest(p.read_text(encoding="utf-8"), str(p))
    try:
        data = Path(m.model_path).read_bytes()
    except FileNotFoundError:
        raise ModelError([f"file: model file {m.file!r} not found"],
                         f"{m.model_path} (manifest {p})") from None
    if m.kind == "detector":
        return m, Detector(m, data, threads, score_threshold=score_threshold)
    if m.kind == "depth":
        return m, DepthModel(m, data, threads)
    return m, Ppcdo(m, data, threads)


def find_manifests(folder: str | Path) -> list[Path]:
    """JSON files in ``folder`` (not its subfolders) that look like model manifests: an object
    with a ``kind`` among the model kinds and a ``file``."""
    out = []
    for p in sorted(Path(folder).glob("*.json")):
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and data.get("kind") in KINDS and "file" in data:
            out.append(p)
    return out


def probe_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A deterministic textured BGR frame (sky-ish top, ground-ish bottom, noise)."""
    rng = np.random.default_rng(seed)
    img = np.empty((height, width, 3), np.uint8)
    img[: height // 2] = (200, 170, 140)
    img[height // 2:] = (70, 110, 90)
    noise = rng.integers(-20, 21, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def verify_one(path: Path, threads: int = 2, bench: int = 0) -> dict[str, Any]:
    """Load one manifest + model through the pipeline runner and run one input."""
    from pipeline.manifest import parse_manifest
    path = Path(path)
    res: dict[str, Any] = {"manifest": str(path), "ok": False}
    try:
        m = parse_manifest(path.read_text(encoding="utf-8"), str(path))
        res.update(kind=m.kind, name=m.name, version=m.version, model=m.model_path)
        size = Path(m.model_path).stat().st_size if Path(m.model_path).exists() else None
        res["bytes"] = size
        m, runner = load_runner(path, threads)
        if m.kind == "detector":
            img = probe_image(m.input.width * 5 // 4, m.input.height * 5 // 4)
            fn = lambda: runner.detect(img)
            out = fn()
            res["output"] = f"{len(out)} detections on a probe frame"
        elif m.kind == "depth":
            img = probe_image(m.input.width * 5 // 4, m.input.height * 5 // 4)
            fn = lambda: runner.predict(img)
            out = fn()
            finite = float(np.isfinite(out.values).mean())
            res["output"] = f"{out.kind} map {out.values.shape}, {finite:.0%} finite"
            if finite < 0.99:
                raise ValueError(f"depth map only {finite:.0%} finite on a probe frame")
        else:
            rng = np.random.default_rng(0)
            pts = rng.normal(size=(m.points, 3)) * (2.0, 1.0, 3.0) + (5.0, 40.0, 3.0)
            fn = lambda: runner.refine(pts)
            out = fn()
            if out.shape != pts.shape or not np.all(np.isfinite(out)):
                raise ValueError(f"refined points {out.shape} not finite / wrong shape")
            res["output"] = f"{len(out)} points refined, mean shift " \
                            f"{float(np.linalg.norm(out - pts, axis=1).mean()):.3f} m"
        if size is not None and size > MAX_ONNX_BYTES:
            raise ValueError(f"{m.model_path} is {size / 2**20:.1f} MiB, over the 8 MiB limit")
        if bench:
            fn()
            t = time.perf_counter()
            for _ in range(bench):
                fn()
            res["ms"] = round(1000 * (time.perf_counter() - t) / bench, 2)
        res["ok"] = True
    except Exception as exc:        # any failure is the verdict for this pair, not a crash
        res["error"] = " ".join(str(exc).split())
    return res

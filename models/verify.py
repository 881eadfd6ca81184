"""Check that manifest + ONNX model pairs are valid for the unit (`towerwatch models verify`).

For each manifest, in order, and reported step by step so the output says what ran:

1. manifest   the JSON parses and passes the schema (pipeline/manifest.py);
2. graph      the model loads through the pipeline's own runner (external data resolved against
              the model's folder) and its inputs / outputs match the manifest;
3. run        one real frame (a twin frame of the crane_breach scenario) through the network:
              every raw output value finite;
4. decode     detector: the decode yields boxes inside the frame with the manifest's classes;
              depth: a map at the frame's size, >= 99 % finite; PPCDO: finite offsets;
5. timing     ms per run (one run, or the mean of ``bench`` runs);
6. budget     only for the bundled models (models/ itself, 8 MiB each) or with an explicit
              ``budget_bytes``: the size on disk, external data included. A user's model is not
              invalid for being large; the budget is ours.

A models/ tool: imports pipeline and sim only.
"""
from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

MODELS_DIR = Path(__file__).resolve().parent
MAX_ONNX_BYTES = 8 * 1024 * 1024        # the budget of each bundled model
KINDS = ("detector", "depth", "ppcdo", "edge")


class VerifyInputError(ValueError):
    """A path given to verify that is neither a manifest nor a folder holding manifests."""


def load_runner(path: str | Path, threads: int = 2, score_threshold: float | None = None):
    """(manifest, runner) for a manifest file: Detector, DepthModel, Ppcdo or EdgeModel."""
    from pipeline.box_edge import EdgeModel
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
    if m.kind == "edge":
        return m, EdgeModel(m, data, threads)
    return m, Ppcdo(m, data, threads)


def is_manifest(path: Path) -> bool:
    """A JSON object with a model ``kind`` and a ``file`` (other JSON, e.g. eval.json, is not)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("kind") in KINDS and "file" in data


def find_manifests(folder: str | Path) -> list[Path]:
    """JSON files in ``folder`` (not its subfolders) that look like model manifests."""
    return [p for p in sorted(Path(folder).glob("*.json")) if is_manifest(p)]


def manifests_at(path: str | Path) -> list[Path]:
    """The manifests a verify argument names: the file itself if it is a manifest, or the
    manifests in a folder. Raises VerifyInputError for a missing path, a file that is not a
    manifest, or a folder without any."""
    p = Path(path)
    if p.is_file():
        if not is_manifest(p):
            raise VerifyInputError(f"{p}: not a model manifest (a JSON object with a model kind "
                                   f"{'/'.join(KINDS)} and a file)")
        return [p]
    if p.is_dir():
        found = find_manifests(p)
        if not found:
            raise VerifyInputError(f"{p}: no model manifests in this folder: nothing verified")
        return found
    raise VerifyInputError(f"{p}: no such file or folder")


def model_files(model_path: str | Path) -> list[Path]:
    """The ONNX file and the external data files it names (those that exist). Reads the graph
    with the onnx package when it is installed; without it, the usual ``MODEL.onnx.data`` /
    ``MODEL.onnx_data`` beside the model."""
    p = Path(model_path)
    files = [p]
    names: set[str] = set()
    try:
        import onnx
        from onnx.external_data_helper import _get_all_tensors, uses_external_data
        m = onnx.load(str(p), load_external_data=False)
        for t in _get_all_tensors(m):
            if uses_external_data(t):
                names |= {e.value for e in t.external_data if e.key == "location"}
    except ImportError:
        names = {p.name + ".data", p.name + "_data"}
    except Exception:                    # an unreadable graph is reported by the load step
        names = set()
    files += [p.parent / n for n in sorted(names) if (p.parent / n).is_file()]
    return files


def model_bytes_on_disk(model_path: str | Path) -> int:
    """Size of the model with its external data."""
    return sum(f.stat().st_size for f in model_files(model_path))


@functools.lru_cache(maxsize=4)
def real_frame(width: int = 640, height: int = 360) -> np.ndarray:
    """A real-looking camera frame: the twin's crane_breach scenario mid-way (sky, ground,
    towers, conductors, a crane), rendered deterministically."""
    from sim.scenario import load
    from sim.twin import Twin
    tw = Twin(load("crane_breach"), seed=3, size=(width, height))
    frame = tw.render(min(200, tw.n_frames - 1), with_truth=False).image
    frame.setflags(write=False)
    return frame


def probe_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A deterministic textured BGR frame (sky-ish top, ground-ish bottom, noise)."""
    rng = np.random.default_rng(seed)
    img = np.empty((height, width, 3), np.uint8)
    img[: height // 2] = (200, 170, 140)
    img[height // 2:] = (70, 110, 90)
    noise = rng.integers(-20, 21, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def _raw_outputs(runner: Any, manifest: Any, image: np.ndarray) -> dict[str, np.ndarray]:
    """Every output of the network on ``image``, preprocessed as the runner does."""
    from pipeline.onnx_session import outputs_of, preprocess, run_session
    tensor, _ = preprocess(image, manifest.input, runner.input_dtype)
    names = [o.name for o in outputs_of(runner.session)]
    return run_session(runner.session, {manifest.input.name: tensor}, names, runner.source)


def _check_finite(outputs: dict[str, np.ndarray]) -> str:
    bad = {k: int((~np.isfinite(np.asarray(v, dtype=np.float64))).sum())
           for k, v in outputs.items() if np.asarray(v).dtype.kind == "f"}
    bad = {k: n for k, n in bad.items() if n}
    if bad:
        raise ValueError("the network's output is not finite on a real frame: "
                         + ", ".join(f"{k!r} has {n} non-finite values" for k, n in bad.items()))
    return ", ".join(f"{k} {list(np.shape(v))}" for k, v in outputs.items())


def is_bundled(path: Path) -> bool:
    try:
        return Path(path).resolve().parent == MODELS_DIR
    except OSError:
        return False


def verify_one(path: str | Path, threads: int = 2, bench: int = 0,
               budget_bytes: int | None = None, frame: np.ndarray | None = None
               ) -> dict[str, Any]:
    """Verify one manifest + model pair; never raises: the verdict is ``ok`` and ``error`` (the
    step that failed, and why). ``steps`` lists what ran and what it found. ``budget_bytes``:
    the size limit (default: 8 MiB for a bundled model, none otherwise)."""
    from pipeline.manifest import parse_manifest
    path = Path(path)
    res: dict[str, Any] = {"manifest": str(path), "ok": False, "steps": []}
    steps: list[dict[str, str]] = res["steps"]
    if budget_bytes is None and is_bundled(path):
        budget_bytes = MAX_ONNX_BYTES
    step = "manifest"
    try:
        m = parse_manifest(path.read_text(encoding="utf-8"), str(path))
        res.update(kind=m.kind, name=m.name, version=m.version, model=m.model_path)
        steps.append({"step": "manifest", "result": f"valid {m.kind} manifest"})
        step = "graph"
        res["bytes"] = model_bytes_on_disk(m.model_path) if Path(m.model_path).exists() else None
        m, runner = load_runner(path, threads)
        extra = len(model_files(m.model_path)) - 1
        steps.append({"step": "graph", "result": "loads, inputs and outputs match the manifest"
                      + (f" (weights in {extra} external data file(s))" if extra else "")})
        if m.kind in ("detector", "depth"):
            img = frame if frame is not None else real_frame()
            where = f"a {img.shape[1]}x{img.shape[0]} twin frame"
            step = "run"
            shapes = _check_finite(_raw_outputs(runner, m, img))
            steps.append({"step": "run", "result": f"ran on {where}: {shapes}, all finite"})
            step = "decode"
            if m.kind == "detector":
                fn = lambda: runner.detect(img)      # noqa: E731
                dets = fn()
                h, w = img.shape[:2]
                for d in dets:
                    x1, y1, x2, y2 = d.box
                    if not (0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h and np.isfinite(d.score)):
                        raise ValueError(f"decoded box {d.box} lies outside the {w}x{h} frame")
                kinds = sorted({d.class_name for d in dets})
                steps.append({"step": "decode", "result":
                              f"decoder {m.output.decoder!r}, {len(m.classes)} classes: "
                              f"{len(dets)} detections" + (f" ({', '.join(kinds[:5])})"
                                                           if kinds else "")})
                res["output"] = f"{len(dets)} detections on {where}"
            else:
                fn = lambda: runner.predict(img)     # noqa: E731
                out = fn()
                finite = float(np.isfinite(out.values).mean())
                if out.values.shape != img.shape[:2]:
                    raise ValueError(f"depth map {out.values.shape} is not the frame's size")
                if finite < 0.99:
                    raise ValueError(f"depth map only {finite:.0%} finite on {where}")
                vals = out.values[np.isfinite(out.values)]
                steps.append({"step": "decode", "result":
                              f"{out.kind} map {out.values.shape[1]}x{out.values.shape[0]}, "
                              f"{finite:.0%} finite, {vals.min():.3g}..{vals.max():.3g}"})
                res["output"] = f"{out.kind} map {out.values.shape}, {finite:.0%} finite"
        elif m.kind == "edge":
            step = "run"
            img = frame if frame is not None else real_frame()
            h, w = img.shape[:2]
            boxes = [(0.40 * w, 0.45 * h, 0.50 * w, 0.60 * h), (0.10 * w, 0.50 * h, 0.30 * w, 0.75 * h)]
            fn = lambda: runner.refine(img, boxes)   # noqa: E731
            out = fn()
            if len(out) != len(boxes) or any(r is not None and not np.isfinite([r.y2, r.sigma_px]).all() for r in out):
                raise ValueError(f"edge readings {out} not one finite reading (or none) per box")
            res["output"] = ", ".join("no reading" if r is None else f"edge moved {r.shift_px:+.2f} px (σ {r.sigma_px:.2f})"
                                      for r in out)
            steps.append({"step": "run", "result": f"{len(boxes)} boxes on a {w}x{h} twin frame: {res['output']}"})
        else:
            step = "run"
            rng = np.random.default_rng(0)
            pts = rng.normal(size=(m.points, 3)) * (2.0, 1.0, 3.0) + (5.0, 40.0, 3.0)
            fn = lambda: runner.refine(pts)          # noqa: E731
            out = fn()
            if out.shape != pts.shape or not np.all(np.isfinite(out)):
                raise ValueError(f"refined points {out.shape} not finite / wrong shape")
            res["output"] = (f"{len(out)} points refined, mean shift "
                             f"{float(np.linalg.norm(out - pts, axis=1).mean()):.3f} m")
            steps.append({"step": "run", "result": res["output"]})
        step = "timing"
        n = max(1, bench)
        if bench:
            fn()                                     # warm-up
        t = time.perf_counter()
        for _ in range(n):
            fn()
        res["ms"] = round(1000 * (time.perf_counter() - t) / n, 2)
        steps.append({"step": "timing", "result": f"{res['ms']} ms per run"
                      + (f" (mean of {n})" if bench else " (one run, no warm-up)")
                      + f", {threads} thread(s)"})
        size = res.get("bytes")
        if budget_bytes is not None:
            step = "budget"
            if size is not None and size > budget_bytes:
                raise ValueError(f"{m.model_path} is {size / 2**20:.1f} MiB with its data, over "
                                 f"the {budget_bytes / 2**20:g} MiB budget")
            steps.append({"step": "budget", "result":
                          f"{(size or 0) / 2**20:.1f} MiB within {budget_bytes / 2**20:g} MiB"})
        res["ok"] = True
    except Exception as exc:        # any failure is the verdict for this pair, not a crash
        res["failed_step"] = step
        res["error"] = " ".join(str(exc).split())
    return res

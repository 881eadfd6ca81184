"""`towerwatch models`: check and quantise the ONNX models the unit loads through manifests.

    towerwatch models verify [--dir models] [--bench 50]
        every manifest + model pair in the folder is loaded through the pipeline's own runners
        (detector, depth, PPCDO) and one input is run through it; exit 1 if any fails.
    towerwatch models quantize MODEL.onnx --calib REC [--manifest M.json] [--out OUT.onnx]
        static INT8 (QDQ) with onnxruntime.quantization: quant_pre_process, then calibration
        on frames of recording REC preprocessed exactly as the model's manifest says; writes
        OUT.onnx and a manifest for it (the input manifest with ``file`` changed).

Quantisation needs the ``onnx`` package (a development dependency); the unit needs only
onnxruntime to run the result.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

log = logging.getLogger("towerwatch.models")

REPO = Path(__file__).resolve().parents[1]
MODELS_DIR = REPO / "models"
MAX_ONNX_BYTES = 8 * 1024 * 1024
KINDS = ("detector", "depth", "ppcdo")


# ----------------------------------------------------------------------------------- verify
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


def _probe_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A deterministic textured BGR frame (sky-ish top, ground-ish bottom, noise)."""
    rng = np.random.default_rng(seed)
    img = np.empty((height, width, 3), np.uint8)
    img[: height // 2] = (200, 170, 140)
    img[height // 2:] = (70, 110, 90)
    noise = rng.integers(-20, 21, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def verify_one(path: Path, threads: int = 2, bench: int = 0) -> dict[str, Any]:
    """Load one manifest + model through the pipeline runner and run one input."""
    from firmware_host import models_loader as ml
    from pipeline.manifest import parse_manifest
    res: dict[str, Any] = {"manifest": str(path), "ok": False}
    try:
        m = parse_manifest(path.read_text(encoding="utf-8"), str(path))
        res.update(kind=m.kind, name=m.name, version=m.version, model=m.model_path)
        size = Path(m.model_path).stat().st_size if Path(m.model_path).exists() else None
        res["bytes"] = size
        if m.kind == "detector":
            runner = ml.load_detector(path, threads)
            img = _probe_image(m.input.width * 5 // 4, m.input.height * 5 // 4)
            fn = lambda: runner.detect(img)
            out = fn()
            res["output"] = f"{len(out)} detections on a probe frame"
        elif m.kind == "depth":
            runner = ml.load_depth(path, threads)
            img = _probe_image(m.input.width * 5 // 4, m.input.height * 5 // 4)
            fn = lambda: runner.predict(img)
            out = fn()
            finite = float(np.isfinite(out.values).mean())
            res["output"] = f"{out.kind} map {out.values.shape}, {finite:.0%} finite"
            if finite < 0.99:
                raise ValueError(f"depth map only {finite:.0%} finite on a probe frame")
        else:
            runner = ml.load_ppcdo(path, threads)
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


def run_verify(args: argparse.Namespace) -> int:
    paths = find_manifests(args.dir)
    if not paths:
        print(f"no model manifests in {args.dir}: nothing to verify")
        return 0
    results = [verify_one(p, args.threads, args.bench) for p in paths]
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            tag = "ok  " if r["ok"] else "FAIL"
            extra = f", {r['ms']} ms" if "ms" in r else ""
            what = r.get("output", "") if r["ok"] else r.get("error", "")
            print(f"{tag} {r['manifest']}: {r.get('kind', '?')} {r.get('name', '')} — {what}{extra}")
    return 0 if all(r["ok"] for r in results) else 1


# ----------------------------------------------------------------------------------- quantize
def manifest_for(model: Path, explicit: str | None) -> Path:
    """The manifest describing ``model``: --manifest, else MODEL.json beside it, else the one
    JSON manifest in its folder whose ``file`` names it."""
    if explicit:
        return Path(explicit)
    beside = model.with_suffix(".json")
    if beside.exists():
        return beside
    for p in find_manifests(model.parent):
        if json.loads(p.read_text())["file"] == model.name:
            return p
    raise SystemExit(f"{model}: no manifest found (give --manifest M.json)")


def recordings_under(path: str | Path) -> list[Path]:
    """A recording folder, or a folder of recordings (e.g. a `towerwatch sim --dataset` set)."""
    p = Path(path)
    if (p / "frames.jsonl").exists():
        return [p]
    subs = sorted(q for q in p.iterdir() if (q / "frames.jsonl").exists()) if p.is_dir() else []
    if not subs:
        raise SystemExit(f"{path}: not a recording, nor a folder of recordings")
    return subs


def calibration_tensors(manifest, recording: str | Path, frames: int) -> list[np.ndarray]:
    """Up to ``frames`` frames of the recording(s), evenly spaced, each preprocessed per the
    manifest's input (the same function the runners use)."""
    from pipeline.onnx_session import preprocess
    from sim.recording import Recording
    entries = []
    for r in recordings_under(recording):
        rec = Recording(r)
        entries += [(rec, e.seq) for e in rec.frame_index]
    if not entries:
        raise SystemExit(f"{recording}: no frames")
    picks = np.linspace(0, len(entries) - 1, min(frames, len(entries))).round().astype(int)
    out = []
    for k in sorted(set(picks.tolist())):
        rec, seq = entries[k]
        f = rec.read_frame(seq, with_truth=False)
        if f is not None:
            out.append(preprocess(f.image, manifest.input)[0])
    return out


def cpu_has_vnni() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_vnni" in flags or "avx_vnni" in flags or "asimddp" in flags


COMPUTE_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


def tail_nodes(model) -> list[str]:
    """Names of the nodes between the last compute ops (Conv, MatMul, Gemm) and the graph's
    outputs: the decode tail (sigmoid, box arithmetic, concat, resize). A detector's output0 mixes
    box pixels (0..640) and scores (0..1) in one tensor; one 8-bit scale for both rounds every
    score to 0 -- so the tail stays float. Unnamed nodes get names (the quantiser needs them)."""
    producer = {}
    for i, node in enumerate(model.graph.node):
        if not node.name:
            node.name = f"{node.op_type}_tw{i}"
        for o in node.output:
            producer[o] = node
    frontier = [o.name for o in model.graph.output]
    tail, seen = [], set()
    while frontier:
        t = frontier.pop()
        node = producer.get(t)
        if node is None or node.name in seen:
            continue
        seen.add(node.name)
        if node.op_type in COMPUTE_OPS:
            continue
        tail.append(node.name)
        frontier.extend(node.input)
    return tail


def quantize(model: str | Path, calib: str | Path | list[np.ndarray], out: str | Path | None = None,
             manifest: str | Path | None = None, frames: int = 64, per_channel: bool = True,
             reduce_range: bool | None = None, method: str = "minmax",
             out_manifest: str | Path | None = None,
             keep_tail_float: bool = True) -> dict[str, Any]:
    """Static INT8 QDQ of a detector or depth model; returns what was written. ``calib`` is a
    recording folder or a list of ready input tensors."""
    try:
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod,
                                              QuantFormat, QuantType, quant_pre_process,
                                              quantize_static)
    except ImportError as exc:
        raise SystemExit(f"quantization needs the onnx package ({exc}); pip install onnx") \
            from None
    from pipeline.manifest import parse_manifest
    model = Path(model)
    mpath = manifest_for(model, str(manifest) if manifest else None)
    m = parse_manifest(mpath.read_text(encoding="utf-8"), str(mpath))
    if m.kind not in ("detector", "depth"):
        raise SystemExit(f"{mpath}: static image calibration needs a detector or depth model, "
                         f"not {m.kind!r}")
    out = Path(out) if out else model.with_name(model.stem + ".int8.onnx")
    tensors = list(calib) if isinstance(calib, list) else calibration_tensors(m, calib, frames)
    if not tensors:
        raise SystemExit("no calibration frames")
    name = m.input.name

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{name: t} for t in tensors])

        def get_next(self):
            return next(self.it, None)

    if reduce_range is None:
        reduce_range = not cpu_has_vnni()
    methods = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
               "percentile": CalibrationMethod.Percentile}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model), str(pre))
        exclude: list[str] = []
        if keep_tail_float:
            import onnx
            pm = onnx.load(str(pre))
            exclude = tail_nodes(pm)
            onnx.save(pm, str(pre))
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        per_channel=per_channel, reduce_range=reduce_range,
                        calibrate_method=methods[method], nodes_to_exclude=exclude)
    data = json.loads(mpath.read_text(encoding="utf-8"))
    om = Path(out_manifest) if out_manifest else out.with_suffix(".json")
    data["file"] = os.path.relpath(out.resolve(), om.resolve().parent).replace(os.sep, "/")
    desc = data.get("description", "")
    data["description"] = (desc + " " if desc else "") + (
        f"INT8 static QDQ ({method}, {len(tensors)} calibration frames, per_channel="
        f"{per_channel}, reduce_range={reduce_range}, {len(exclude)} output-tail nodes kept "
        f"float) of {model.name}.")
    om.write_text(json.dumps(data, indent=1) + "\n")
    parse_manifest(om.read_text(), str(om))     # still valid
    return {"model": str(out), "manifest": str(om), "calibration_frames": len(tensors),
            "bytes": out.stat().st_size, "fp32_bytes": model.stat().st_size,
            "seconds": round(time.perf_counter() - t0, 1), "reduce_range": reduce_range,
            "float_tail_nodes": len(exclude), "method": method, "per_channel": per_channel}


def run_quantize(args: argparse.Namespace) -> int:
    res = quantize(args.model, args.calib, args.out, args.manifest, args.frames,
                   not args.per_tensor, args.reduce_range, args.method, args.out_manifest,
                   not args.quantize_tail)
    print(json.dumps(res, indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="verify bundled models; quantise a model to INT8")
    s = p.add_subparsers(dest="models_command", metavar="ACTION")
    v = s.add_parser("verify", help="load every manifest + model pair and run one input")
    v.add_argument("--dir", default=str(MODELS_DIR), help="folder of manifests (default models/)")
    v.add_argument("--threads", type=int, default=2)
    v.add_argument("--bench", type=int, default=0, help="also time N runs (ms per inference)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=run_verify)
    q = s.add_parser("quantize", help="static INT8 QDQ with calibration frames from a recording")
    q.add_argument("model", help="the FP32 ONNX model")
    q.add_argument("--calib", required=True, help="recording (or folder of recordings) of calibration frames")
    q.add_argument("--manifest", help="the model's manifest (default: found beside the model)")
    q.add_argument("--out", help="output ONNX (default MODEL.int8.onnx)")
    q.add_argument("--out-manifest", help="output manifest (default OUT.json)")
    q.add_argument("--frames", type=int, default=64, help="calibration frames (evenly spaced)")
    q.add_argument("--method", choices=("minmax", "entropy", "percentile"), default="minmax")
    q.add_argument("--quantize-tail", action="store_true",
                   help="also quantise the decode tail after the last Conv/MatMul (default: "
                        "kept float; mixed box/score outputs lose the scores in 8 bits)")
    q.add_argument("--per-tensor", action="store_true", help="per-tensor weights (faster)")
    rr = q.add_mutually_exclusive_group()
    rr.add_argument("--reduce-range", dest="reduce_range", action="store_true", default=None,
                    help="7-bit weights (x86 without VNNI; default: auto from /proc/cpuinfo)")
    rr.add_argument("--no-reduce-range", dest="reduce_range", action="store_false")
    q.set_defaults(func=run_quantize)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

"""Static INT8 (QDQ) quantisation of a manifest-described detector or depth model, calibrated on
recording frames preprocessed exactly as the manifest says (`towerwatch models quantize`).
A models/ tool: imports pipeline and sim only; needs the ``onnx`` package (development)."""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .verify import find_manifests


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


def last_compute_nodes(model, n: int) -> list[str]:
    """The last ``n`` compute nodes in graph (topological) order: a dense-output model's final
    decoder layers, which 8 bits cost the most (every output pixel passes through them)."""
    names = [node.name for node in model.graph.node if node.op_type in COMPUTE_OPS]
    return names[-n:] if n > 0 else []


def quantize(model: str | Path, calib: str | Path | list[np.ndarray], out: str | Path | None = None,
             manifest: str | Path | None = None, frames: int = 64, per_channel: bool = True,
             reduce_range: bool | None = None, method: str = "minmax",
             out_manifest: str | Path | None = None,
             keep_tail_float: bool = True, float_last: int = 0) -> dict[str, Any]:
    """Static INT8 QDQ of a detector or depth model; returns what was written. ``calib`` is a
    recording folder or a list of ready input tensors. ``float_last`` keeps that many of the
    last compute nodes float as well."""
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
        if keep_tail_float or float_last:
            import onnx
            pm = onnx.load(str(pre))
            exclude = (tail_nodes(pm) if keep_tail_float else []) + last_compute_nodes(pm, float_last)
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
        f"{per_channel}, reduce_range={reduce_range}, {len(exclude)} output-side nodes kept "
        f"float) of {model.name}.")
    om.write_text(json.dumps(data, indent=1) + "\n")
    parse_manifest(om.read_text(), str(om))     # still valid
    return {"model": str(out), "manifest": str(om), "calibration_frames": len(tensors),
            "bytes": out.stat().st_size, "fp32_bytes": model.stat().st_size,
            "seconds": round(time.perf_counter() - t0, 1), "reduce_range": reduce_range,
            "float_tail_nodes": len(exclude), "float_last_compute": float_last, "method": method,
            "per_channel": per_channel}

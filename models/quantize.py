"""Static INT8 (QDQ) quantisation of a manifest-described detector or depth model, calibrated on
recording frames preprocessed exactly as the manifest says (`towerwatch models quantize`).
A models/ tool: imports pipeline and sim only; needs the ``onnx`` package (development).

A dynamic-shape export (Ultralytics ``dynamic=True``: input [batch, 3, height, width]) is first
fixed to batch 1 and the manifest's input size, since the calibration and the unit feed exactly
that; a model whose fixed shape still cannot be inferred is refused with one line, not a
traceback. Every intermediate file goes to a temporary folder that is removed afterwards; the
quantiser's INFO / WARNING chatter is silenced unless ``verbose``. Sizes count external data.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .verify import find_manifests, model_bytes_on_disk


class QuantizeError(ValueError):
    """Why a model cannot be quantised, in one line naming the file."""


@contextlib.contextmanager
def _quiet(verbose: bool) -> Iterator[None]:
    """onnxruntime.quantization logs through the root logger and onnxruntime's own; keep both at
    errors only for the duration, unless ``verbose``."""
    if verbose:
        yield
        return
    import onnxruntime as ort
    root = logging.getLogger()
    saved = root.level, [(h, h.level) for h in root.handlers]
    root.setLevel(logging.ERROR)
    ort.set_default_logger_severity(3)
    try:
        yield
    finally:
        root.setLevel(saved[0])
        ort.set_default_logger_severity(2)


def fix_input_shape(model, input_name: str, layout: str, width: int, height: int) -> list[str]:
    """Set the image input's dynamic dims (batch, height, width) to 1 x height x width in place;
    returns what was changed ("batch -> 1", ...). Output and intermediate shapes are cleared so
    that shape inference derives them from the fixed input."""
    want = [1, 3, height, width] if layout == "NCHW" else [1, height, width, 3]
    changed = []
    for inp in model.graph.input:
        if inp.name != input_name:
            continue
        for d, v in zip(inp.type.tensor_type.shape.dim, want):
            if d.HasField("dim_value") and d.dim_value != v:
                raise QuantizeError(f"input {input_name!r} has fixed size {d.dim_value} where "
                                    f"the manifest says {v}")
            if not d.HasField("dim_value"):
                changed.append(f"{d.dim_param or '?'} -> {v}")
                d.ClearField("dim_param")
                d.dim_value = v
    if changed:
        del model.graph.value_info[:]
        for out in model.graph.output:
            for d in out.type.tensor_type.shape.dim:
                if not d.HasField("dim_value"):
                    d.ClearField("dim_param")
    return changed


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
    raise QuantizeError(f"{model}: no manifest found (give --manifest M.json, or run "
                        f"`towerwatch models import {model}`)")


def recordings_under(path: str | Path) -> list[Path]:
    """A recording folder, or a folder of recordings (e.g. a `towerwatch sim --dataset` set)."""
    p = Path(path)
    if (p / "frames.jsonl").exists():
        return [p]
    subs = sorted(q for q in p.iterdir() if (q / "frames.jsonl").exists()) if p.is_dir() else []
    if not subs:
        raise QuantizeError(f"{path}: not a recording, nor a folder of recordings")
    return subs


def calibration_tensors(manifest, recording: str | Path, frames: int) -> list[np.ndarray]:
    """Up to ``frames`` frames of the recording(s), evenly spaced, each preprocessed per the
    manifest's input (the same function the runners use)."""
    from pipeline.onnx_session import preprocess
    from storage.recording import Recording
    entries = []
    for r in recordings_under(recording):
        rec = Recording(r)
        entries += [(rec, e.seq) for e in rec.frame_index]
    if not entries:
        raise QuantizeError(f"{recording}: no frames")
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


def matching_nodes(model, patterns) -> list[str]:
    """Names of the nodes whose name matches one of ``patterns`` (fnmatch: ``/d1/*``, or an exact
    name). A pattern that matches no node is refused: a typo must not silently quantise what was
    meant to stay float."""
    from fnmatch import fnmatchcase
    names = [node.name for node in model.graph.node]
    out: list[str] = []
    for pat in patterns:
        hit = [n for n in names if fnmatchcase(n, pat)]
        if not hit:
            raise QuantizeError(f"float node {pat!r} matches no node of the model")
        out += [n for n in hit if n not in out]
    return out


def quantize(model: str | Path, calib: str | Path | list[np.ndarray], out: str | Path | None = None,
             manifest: str | Path | None = None, frames: int = 64, per_channel: bool = True,
             reduce_range: bool | None = None, method: str = "minmax",
             out_manifest: str | Path | None = None,
             keep_tail_float: bool = True, float_last: int = 0,
             float_nodes: tuple[str, ...] | list[str] = (),
             activation_symmetric: bool = False, percentile: float | None = None,
             extra_options: dict | None = None, verbose: bool = False) -> dict[str, Any]:
    """Static INT8 QDQ of a detector or depth model; returns what was written. ``calib`` is a
    recording folder or a list of ready input tensors. ``float_last`` keeps that many of the
    last compute nodes float as well; ``float_nodes`` (names or fnmatch patterns, see
    matching_nodes) keeps those nodes float. ``activation_symmetric`` uses symmetric activation
    ranges; ``percentile`` (method "percentile" only; onnxruntime's default 99.999) is the share
    of each activation's calibration values its range covers; ``extra_options`` goes to
    quantize_static as is. Raises QuantizeError (one line) for what it cannot do.

    twdepth-s (docs/models.md, INT8): its AbsRel is lost to a few outlying activation values that
    MinMax stretches the 8-bit range over; method="percentile", percentile=99.99,
    per_channel=False, reduce_range=True keeps it within 0.002 of FP32, all convs INT8."""
    try:
        import onnx
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod,
                                              QuantFormat, QuantType, quant_pre_process,
                                              quantize_static)
    except ImportError as exc:
        raise QuantizeError(f"quantization needs the onnx package ({exc}); pip install onnx") \
            from None
    from pipeline.manifest import parse_manifest
    from pipeline.schema import ConfigError
    model = Path(model)
    if not model.is_file():
        raise QuantizeError(f"{model}: no such model file")
    mpath = manifest_for(model, str(manifest) if manifest else None)
    try:
        m = parse_manifest(mpath.read_text(encoding="utf-8"), str(mpath))
    except FileNotFoundError:
        raise QuantizeError(f"{mpath}: manifest not found") from None
    except ConfigError as exc:
        raise QuantizeError(" ".join(str(exc).split())) from None
    if m.kind not in ("detector", "depth"):
        raise QuantizeError(f"{mpath}: static image calibration needs a detector or depth "
                            f"model, not {m.kind!r}")
    if method not in ("minmax", "entropy", "percentile"):
        raise QuantizeError(f"method: expected minmax, entropy or percentile, got {method!r}")
    if percentile is not None and (method != "percentile" or not 50.0 < percentile <= 100.0):
        raise QuantizeError(f"percentile {percentile!r}: needs method 'percentile' and a value in "
                            f"(50, 100]")
    out = Path(out) if out else model.with_name(model.stem + ".int8.onnx")
    tensors = list(calib) if isinstance(calib, list) else calibration_tensors(m, calib, frames)
    if not tensors:
        raise QuantizeError("no calibration frames")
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
    fixed: list[str] = []
    with tempfile.TemporaryDirectory(prefix="towerwatch-quant-") as tmp, _quiet(verbose):
        src = Path(tmp) / "fixed.onnx"
        try:
            graph = onnx.load(str(model))           # external data read from the model's folder
        except Exception as exc:
            raise QuantizeError(f"{model}: cannot read the ONNX model "
                                f"({' '.join(str(exc).split())[:200]})") from None
        fixed = fix_input_shape(graph, name, m.input.layout, m.input.width, m.input.height)
        onnx.save(graph, str(src))
        pre = Path(tmp) / "pre.onnx"
        try:
            quant_pre_process(str(src), str(pre))
        except Exception as exc:
            try:      # symbolic inference gave up: onnx's own shape inference is enough for QDQ
                quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
            except Exception:
                raise QuantizeError(
                    f"{model}: shape inference failed even with the input fixed to "
                    f"{m.input.width}x{m.input.height} from {mpath} "
                    f"({' '.join(str(exc).split())[:160]}); export it with a static input "
                    f"(Ultralytics: dynamic=False, imgsz=[h, w])") from None
        exclude: list[str] = []
        named: list[str] = []
        if keep_tail_float or float_last or float_nodes:
            pm = onnx.load(str(pre))
            tail_nodes(pm)                                  # names unnamed nodes
            named = matching_nodes(pm, float_nodes)
            exclude = (tail_nodes(pm) if keep_tail_float else []) + last_compute_nodes(pm, float_last)
            exclude += [n for n in named if n not in exclude]
            onnx.save(pm, str(pre))
        tmp_out = Path(tmp) / "int8.onnx"
        cwd_before = set(os.listdir("."))
        try:
            quantize_static(str(pre), str(tmp_out), Reader(), quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            per_channel=per_channel, reduce_range=reduce_range,
                            calibrate_method=methods[method], nodes_to_exclude=exclude,
                            extra_options={"ActivationSymmetric": activation_symmetric,
                                           **({"CalibPercentile": percentile}
                                              if percentile is not None else {}),
                                           **(extra_options or {})})
        except Exception as exc:
            raise QuantizeError(f"{model}: quantisation failed "
                                f"({' '.join(str(exc).split())[:200]})") from None
        finally:
            for leftover in set(os.listdir(".")) - cwd_before:     # the calibrator's scratch
                if leftover.startswith("augmented_model") or leftover.endswith(".onnx.data"):
                    Path(leftover).unlink(missing_ok=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        onnx.save(onnx.load(str(tmp_out)), str(out))             # one file beside the manifest
    data = json.loads(mpath.read_text(encoding="utf-8"))
    om = Path(out_manifest) if out_manifest else out.with_suffix(".json")
    data["file"] = os.path.relpath(out.resolve(), om.resolve().parent).replace(os.sep, "/")
    desc = data.get("description", "")
    how = method + (f" {percentile}" if percentile is not None else "")
    data["description"] = (desc + " " if desc else "") + (
        f"INT8 static QDQ ({how}, {len(tensors)} calibration frames, per_channel="
        f"{per_channel}, reduce_range={reduce_range}, {len(exclude)} output-side nodes kept "
        f"float{f' (of them {len(named)} named)' if named else ''}"
        f"{', symmetric activations' if activation_symmetric else ''}) of {model.name}.")
    om.write_text(json.dumps(data, indent=1) + "\n")
    parse_manifest(om.read_text(), str(om))     # still valid
    return {"model": str(out), "manifest": str(om), "calibration_frames": len(tensors),
            "bytes": model_bytes_on_disk(out), "fp32_bytes": model_bytes_on_disk(model),
            "input_fixed": fixed,
            "seconds": round(time.perf_counter() - t0, 1), "reduce_range": reduce_range,
            "float_tail_nodes": len(exclude), "float_last_compute": float_last, "method": method,
            "per_channel": per_channel, "float_nodes": named, "percentile": percentile,
            "activation_symmetric": activation_symmetric}

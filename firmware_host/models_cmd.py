"""`towerwatch models`: check and quantise the ONNX models the unit loads through manifests.

    towerwatch models verify [--dir models] [--bench 50]
        every manifest + model pair in the folder is loaded through the pipeline's own runners
        (detector, depth, PPCDO) and one input is run through it; exit 1 if any fails.
    towerwatch models quantize MODEL.onnx --calib REC [--manifest M.json] [--out OUT.onnx]
        static INT8 (QDQ) with onnxruntime.quantization: quant_pre_process, then calibration
        on frames of recording REC preprocessed exactly as the model's manifest says; writes
        OUT.onnx and a manifest for it (the input manifest with ``file`` changed).

Quantisation needs the ``onnx`` package (a development dependency); the unit needs only
onnxruntime to run the result. The work is done by models/verify.py and models/quantize.py
(models/ tools); this module is the command line.
"""
from __future__ import annotations

import argparse
import json

from models.quantize import quantize, tail_nodes  # noqa: F401  (re-exported for callers)
from models.verify import (MAX_ONNX_BYTES, MODELS_DIR, find_manifests,  # noqa: F401
                           probe_image, verify_one)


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


def run_quantize(args: argparse.Namespace) -> int:
    res = quantize(args.model, args.calib, args.out, args.manifest, args.frames,
                   not args.per_tensor, args.reduce_range, args.method, args.out_manifest,
                   not args.quantize_tail, args.float_last)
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
    q.add_argument("--float-last", type=int, default=0, metavar="N",
                   help="also keep the last N Conv/MatMul nodes float (dense outputs such as "
                        "depth maps lose most in their final layers)")
    q.add_argument("--per-tensor", action="store_true", help="per-tensor weights (faster)")
    rr = q.add_mutually_exclusive_group()
    rr.add_argument("--reduce-range", dest="reduce_range", action="store_true", default=None,
                    help="7-bit weights (x86 without VNNI; default: auto from /proc/cpuinfo)")
    rr.add_argument("--no-reduce-range", dest="reduce_range", action="store_false")
    q.set_defaults(func=run_quantize)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

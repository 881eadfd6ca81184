"""`towerwatch models`: bring in, check and quantise the ONNX models the unit loads through
manifests.

    towerwatch models import MODEL.onnx [--map NAME=KIND ...] [--size WxH] [--names FILE]
        inspect an exported model (Ultralytics YOLOv8/11 plain or NMS, YOLOX, depth), write
        the manifest beside it (MODEL.json) and verify it.
    towerwatch models verify [PATH ...] [--budget-mb 8] [--bench 50]
        each PATH is a manifest or a folder of manifests (default: the bundled models/); every
        pair is loaded through the pipeline's own runners and run on a real frame; exit 1 if any
        fails, 2 if a PATH is missing or holds no manifest. The size budget applies to the
        bundled models, or to any with --budget-mb.
    towerwatch models quantize MODEL.onnx --calib REC [--manifest M.json] [--out OUT.onnx]
        static INT8 (QDQ) with onnxruntime.quantization: quant_pre_process, then calibration
        on frames of recording REC preprocessed exactly as the model's manifest says; writes
        OUT.onnx and a manifest for it (the input manifest with ``file`` changed).

Quantisation needs the ``onnx`` package (a development dependency); the unit needs only
onnxruntime to run the result. The work is done by models/importer.py, models/verify.py and
models/quantize.py (models/ tools); this module is the command line.
"""
from __future__ import annotations

import argparse
import json
import sys

from models.quantize import QuantizeError, quantize, tail_nodes  # noqa: F401  (re-exported)
from models.verify import (MAX_ONNX_BYTES, MODELS_DIR, VerifyInputError,  # noqa: F401
                           find_manifests, manifests_at, probe_image, verify_one)


def print_result(r: dict) -> None:
    """One manifest's verdict, then each step that ran (and the one that failed)."""
    tag = "ok  " if r["ok"] else "FAIL"
    size = f", {r['bytes'] / 2**20:.1f} MiB" if r.get("bytes") else ""
    print(f"{tag} {r['manifest']}: {r.get('kind', '?')} {r.get('name', '')} "
          f"{r.get('version', '')}".rstrip() + (f" ({r['model']}{size})" if r.get("model") else ""))
    for s in r.get("steps", []):
        print(f"       {s['step']:<8} {s['result']}")
    if not r["ok"]:
        print(f"       {r.get('failed_step', '?'):<8} FAILED: {r.get('error', '')}")


def run_verify(args: argparse.Namespace) -> int:
    targets = list(getattr(args, "paths", None) or [])
    if getattr(args, "dir", None):
        targets.append(args.dir)
    if not targets:
        targets = [str(MODELS_DIR)]
    paths = []
    try:
        for t in targets:
            paths += manifests_at(t)
    except VerifyInputError as exc:
        print(f"models verify: {exc}", file=sys.stderr)
        return 2
    budget_mb = getattr(args, "budget_mb", None)
    budget = int(budget_mb * 2**20) if budget_mb is not None else None
    results = [verify_one(p, args.threads, args.bench, budget_bytes=budget) for p in paths]
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            print_result(r)
        bad = sum(not r["ok"] for r in results)
        print(f"{len(results) - bad} of {len(results)} model(s) verified"
              + (f"; {bad} failed" if bad else ""))
    return 0 if all(r["ok"] for r in results) else 1


def run_import(args: argparse.Namespace) -> int:
    from models.importer import (ImportProblem, parse_size, propose, read_names_file,
                                 write_manifest)
    from pipeline.schema import ConfigError
    try:
        size = parse_size(args.size) if args.size else None
        names = read_names_file(args.names) if args.names else None
        prop = propose(args.model, size=size, kind=args.kind, maps=args.map, names=names,
                       depth_kind=args.depth_kind, yolox_raw=args.yolox_raw, name=args.name,
                       score_threshold=args.score_threshold)
        dest = write_manifest(prop, args.model, args.out, args.force)
    except (ImportProblem, ConfigError) as exc:
        print(f"models import: {args.model}: {exc}", file=sys.stderr)
        return 2
    print(f"{args.model}: {prop.manifest['kind']}")
    for n in prop.notes:
        print(f"  {n}")
    if prop.mapping:
        kept = [(n, h, w) for n, h, w in prop.mapping if h != "ignore"]
        print(f"  classes: {len(kept)} of {len(prop.mapping)} map to a hazard")
        for n, h, w in kept:
            print(f"    {n} -> {h} ({w})")
        if prop.ignored:
            print(f"  ignored (no hazard class; --map NAME=KIND to keep one): "
                  + ", ".join(prop.ignored))
    print(f"wrote {dest}")
    res = verify_one(dest, args.threads)
    print_result(res)
    return 0 if res["ok"] else 1


def run_quantize(args: argparse.Namespace) -> int:
    try:
        res = quantize(args.model, args.calib, args.out, args.manifest, args.frames,
                       not args.per_tensor, args.reduce_range, args.method, args.out_manifest,
                       not args.quantize_tail, args.float_last, verbose=args.verbose)
    except QuantizeError as exc:
        print(f"models quantize: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    fixed = f", input fixed ({', '.join(res['input_fixed'])})" if res["input_fixed"] else ""
    print(f"wrote {res['model']} ({res['bytes'] / 2**20:.2f} MiB; FP32 "
          f"{res['fp32_bytes'] / 2**20:.2f} MiB with its data) and {res['manifest']}: "
          f"{res['calibration_frames']} calibration frames, {res['method']}, "
          f"reduce_range={res['reduce_range']}, {res['float_tail_nodes']} tail nodes float"
          f"{fixed}, {res['seconds']} s")
    print(f"check it: towerwatch models verify {res['manifest']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="import your own model; verify models; quantise to INT8")
    s = p.add_subparsers(dest="models_command", metavar="ACTION")
    i = s.add_parser("import", help="write a manifest for an exported ONNX model and verify it")
    i.add_argument("model", help="the ONNX file (Ultralytics, YOLOX or depth export)")
    i.add_argument("--map", action="append", metavar="NAME=KIND",
                   help="map a class name to a hazard kind (machine, person, vehicle, "
                        "foreign_object, animal, ignore) or to a class of "
                        "config/hazard_classes.toml; repeatable")
    i.add_argument("--names", help="class names file (one a line, JSON, or the data YAML) when "
                                   "the export's metadata has none")
    i.add_argument("--size", help="network input WxH for a dynamic-shape export")
    i.add_argument("--kind", choices=("detector", "depth"), help="default: told from the outputs")
    i.add_argument("--depth-kind", choices=("relative_inverse", "metric"),
                   help="default: told from the graph's last op")
    i.add_argument("--yolox-raw", action="store_true",
                   help="a YOLOX export without the in-graph box decode")
    i.add_argument("--name", help="manifest name (default: the file's stem)")
    i.add_argument("--score-threshold", type=float)
    i.add_argument("--out", help="manifest path (default MODEL.json beside the model)")
    i.add_argument("--force", action="store_true", help="replace an existing manifest")
    i.add_argument("--threads", type=int, default=2)
    i.set_defaults(func=run_import)
    v = s.add_parser("verify", help="check manifest + model pairs on a real frame")
    v.add_argument("paths", nargs="*", metavar="PATH",
                   help="manifest(s) or folder(s) of manifests (default: the bundled models/)")
    v.add_argument("--dir", help="a folder of manifests (same as giving it as PATH)")
    v.add_argument("--budget-mb", type=float, default=None,
                   help="fail a model bigger than this, external data included (default: 8 for "
                        "the bundled models, none for others)")
    v.add_argument("--threads", type=int, default=2)
    v.add_argument("--bench", type=int, default=0, help="time N runs (ms per inference)")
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
    q.add_argument("--verbose", action="store_true", help="show onnxruntime's quantiser log")
    q.add_argument("--json", action="store_true", help="print what was written as JSON")
    rr = q.add_mutually_exclusive_group()
    rr.add_argument("--reduce-range", dest="reduce_range", action="store_true", default=None,
                    help="7-bit weights (x86 without VNNI; default: auto from /proc/cpuinfo)")
    rr.add_argument("--no-reduce-range", dest="reduce_range", action="store_false")
    q.set_defaults(func=run_quantize)
    from .sigmas import add_parser as add_sigmas
    add_sigmas(s)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

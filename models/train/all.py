"""Everything from scratch, or any stage of it: twin data, training, export, INT8 quantisation,
held-out scores of FP32 and INT8 through the pipeline's own runners, and timing.

    python -m models.train.all                         # `make models`: all stages (long)
    python -m models.train.all --stages bundle         # export + quantise + score what is trained
    python -m models.train.all --stages bundle --bundle depth   # one model only
    python -m models.train.all --stages detector --minutes 60 --resume

Stages: data, detector (checkpoints/detector.pt, what ships), detector_ft (an experiment, not in
the default run: the fine-tune of it on the focus scenes with the appearance augmentation,
checkpoints/detector_ft.pt, scored worse on the tuning suites and not shipped), detector_span (an
experiment: the fine-tune of it with actors along the whole span, checkpoints/detector_span.pt,
DET_SPAN; measured on the tuning seeds and not shipped, docs/models.md), depth (the base
run, checkpoints/depth.pt), depth_fg (its fine-tune with the foreground-weighted loss,
checkpoints/depth_fg.pt, what ships), depth_fg2 (an experiment, not in the default run: the same
recipe again from depth_fg.pt on train scenes 1600-3199, checkpoints/depth_fg2.pt; nearer the truth
near the wire, rejected on the tuning seeds' unsafe share and over-alarm), depth_span (an
experiment: the same recipe on the span scenes, DEPTH_SPAN, rejected the same way), depth_near (an
experiment: v0.3.0 fine-tuned on the nearest-surface target, DEPTH_NEAR, checkpoints/depth_near.pt),
detector_gpu and depth_gpu (GPU_RECIPES: fine-tunes sized for a GPU machine, where
models/train/device_job.py runs them; here on the CPU with --device cpu, slowly), ppcdo_pairs, ppcdo,
ppcdo3 (an experiment: PPCDO fine-tuned from checkpoints/ppcdo.pt on pairs lifted as the unit lifts,
PPCDO3, checkpoints/ppcdo3.pt; measured on the tuning seeds and not shipped, docs/models.md),
edge (the box-edge model, models/train/edge.py: its own 640x360 scenes, EDGE; bundled, not on in
the default config), bundle, e2e (models/train/end_to_end.py: the unit over the held-out suite config/eval/heldout.toml
with the bundled config's models, scored frame by frame). Training stages resume from
models/checkpoints/*.pt with --resume. Results land in models/eval.json (not a manifest) and the
model cards (models/*.md) quote them.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .common import CKPT_DIR, MODELS_DIR, REPO, count_params, write_json
from .data import DATA_DIR, FOCUS_SEED, build, load_frames, parse_per_seed

DET_STEM, DEPTH_STEM, PPCDO_STEM = "twdet-s", "twdepth-s", "twppcdo-s"
CALIB_DIR = REPO / "out" / "models_calib"       # randomised recordings of the TRAIN seed
STAGES = ("data", "detector", "depth", "depth_fg", "ppcdo_pairs", "ppcdo", "edge", "bundle", "e2e")
# not in the default run: fine-tunes measured and rejected on the tuning seeds (docs/models.md)
EXPERIMENTS = ("detector_ft", "detector_span", "depth_fg2", "depth_span", "depth_near", "ppcdo3",
               "detector_gpu", "depth_gpu")
# INT8 depth: MinMax stretched 8 bits over a few outlying activations (docs/models.md, INT8)
DEPTH_INT8 = {"method": "percentile", "percentile": 99.99, "per_channel": False, "reduce_range": True}
# ... and calibrated on frames that look like a watched span as well as on the random scenes: every
# bundled scenario at its own seed (no suite's, docs/evaluation.md), a few frames each
CALIB_SCENE_SEED = 41
CALIB_SCENE_FRAMES = 8
DET_FT_STEPS = 3200         # the v0.3 fine-tune's schedule (steps after the base run)
DET_FT_SCENES = "1:500,3:579"   # its scenes: the first 500 of the train seed, 579 of the focus mix
# the span fine-tune (2026-12-22): the shipped detector on the train seed's scenes and as many of
# the span mix (seed 4, sim.dataset.SPAN_MIX: actors along the whole watched span, 10-450 m
# away), without the appearance steps (they erased objects of a few pixels); one thread
DET_SPAN = {"steps": 4000, "lr": 1e-3, "scenes": "1:1200,4:1200"}
# the same data for the depth network: v0.3.0's recipe (foreground weight 5) once more from its
# weights on 800 train-seed and 800 span-mix scenes; one thread beside the detector's run
DEPTH_SPAN = {"steps": 1500, "fg_weight": 5.0, "lr": 1e-3, "scenes": "1:800,4:800"}
# v0.3 depth: the base run fine-tuned with the box pixels weighted 1 + 5 (models/train/depth.py
# --fg-weight) on the first 1600 train scenes; chosen on the tuning seeds (docs/evaluation.md)
DEPTH_FG = {"steps": 3000, "fg_weight": 5.0, "lr": 1e-3, "frames": 6400}
# the same recipe once more from v0.3.0's weights on train scenes 1600-3199 (fresh to the v0.3
# fine-tune; 2500-3199 fresh to every run), 2000 steps, --max-minutes 58: it stopped at step 1896
DEPTH_FG2 = {"steps": 2000, "fg_weight": 5.0, "lr": 1e-3, "frames": 6400, "scenes": "1:1600-3200"}
# v0.3.0's weights fine-tuned on the nearest surface in each input pixel's footprint instead of
# the area mean, which blends a thin boom with the sky (models/train/depth.py TARGETS): the same
# foreground weight, on the first 800 train scenes (a part of v0.3.0's own data, so that the
# target is the one change); 2 threads
DEPTH_NEAR = {"steps": 1500, "fg_weight": 5.0, "lr": 1e-3, "scenes": "1:0-800", "target": "nearest"}
DEPTH_CKPT = "depth_fg.pt"      # the depth checkpoint that ships
# the shipped PPCDO's pairs (v0.2: every mask pixel, 512x288) and the ppcdo3 experiment's: at the
# unit's frame size from the shipped depth network, lifted as the unit lifts (the dominant-mode
# filter), fine-tuned from the shipped checkpoints/ppcdo.pt
PPCDO_PAIRS = ["--size", "512x288", "--no-mode-filter"]
PPCDO3 = {"init": "ppcdo.pt", "checkpoint": "ppcdo3.pt", "steps": 600, "batch": 8, "lr": 1e-3,
          "train_frames": 1200, "heldout_frames": 200, "data": REPO / "out" / "ppcdo3"}
# Fine-tunes sized for a machine with a GPU: models/train/device_job.py renders their scenes on
# every core there and trains them on the GPU within a time limit; `--stages NAME` runs the same
# recipe here on the CPU, many times slower. Set before any of them has run; a run's scores
# decide nothing until it is measured on the tuning seeds (docs/evaluation.md).
GPU_RECIPES = {
    # the shipped detector on ten times the steps and samples of its CPU run: the train seed's
    # scenes (actors 10-120 m) and the span mix (actors along the whole span), 2 : 1
    "detector_gpu": {"model": "detector", "init": "detector.pt", "steps": 12000, "batch": 32,
                     "lr": 1e-3, "scenes": "1:0-2400,4:0-1200"},
    # the shipped depth network's recipe (box pixels weighted 1 + 5) on the same scale
    "depth_gpu": {"model": "depth", "init": DEPTH_CKPT, "steps": 12000, "batch": 32, "lr": 1e-3,
                  "scenes": "1:0-2400,4:0-1200", "fg_weight": 5.0, "target": "area"},
}


def recipe_argv(name: str, checkpoint: Path | None = None, **overrides) -> tuple[str, list[str]]:
    """The trainer module and its arguments for a GPU recipe (the checkpoint defaults to
    checkpoints/NAME.pt; ``overrides`` replace the recipe's own values, for a test)."""
    r = {**GPU_RECIPES[name], **overrides}
    argv = ["--checkpoint", str(checkpoint or CKPT_DIR / f"{name}.pt"),
            "--init-from", str(CKPT_DIR / r["init"]), "--steps", str(r["steps"]),
            "--batch", str(r["batch"]), "--lr", str(r["lr"]), "--scenes", r["scenes"]]
    if r["model"] == "depth":
        argv += ["--fg-weight", str(r["fg_weight"]), "--target", r["target"]]
    return r["model"], argv
# the box-edge model (models/train/edge.py): its own scenes at the unit's 640x360, the train
# seed's random scenes and the span mix (actors 10-450 m along the span), 4 frames each
EDGE = {"scenes": "1:674,4:661", "heldout_scenes": 40, "steps": 3300, "batch": 128, "size": (640, 360)}
EDGE_DIR = REPO / "out" / "edge_data"


def calib_recordings(count: int = 48) -> Path:
    """Calibration frames: `towerwatch sim --dataset` recordings of the training seed (never the
    held-out seeds), at the unit camera's 640x360."""
    if not (CALIB_DIR.exists() and len(list(CALIB_DIR.glob("dataset_*/meta.json"))) >= count):
        from sim.dataset import write_dataset
        write_dataset(CALIB_DIR, count, seed=1, frames=1, size=(640, 360), with_depth=False,
                      with_masks=False)
    return CALIB_DIR


def scene_calibration(manifest_path: Path, seed: int = CALIB_SCENE_SEED,
                      frames: int = CALIB_SCENE_FRAMES, size: tuple[int, int] = (640, 360)) -> list[np.ndarray]:
    """Calibration inputs from the bundled scenarios (sim/scenarios) rendered at ``seed`` and the
    unit's 640x360: ``frames`` evenly spaced frames of each, preprocessed as ``manifest_path``
    says. The random training scenes alone left the depth model's INT8 ranges fitted to scenes
    unlike a span: +0.007 AbsRel on the named scenarios where the held-out split lost +0.003."""
    from pipeline.manifest import parse_manifest
    from pipeline.onnx_session import preprocess
    from sim.scenario import list_scenarios, load
    from sim.twin import Twin
    m = parse_manifest(Path(manifest_path).read_text(encoding="utf-8"), str(manifest_path))
    out = []
    for name, _ in list_scenarios():
        tw = Twin(load(name), seed=seed, size=size)
        for i in np.linspace(0, tw.n_frames - 1, frames).round().astype(int):
            out.append(preprocess(tw.render(int(i)).image, m.input)[0])
    return out


def calibration_inputs(manifest_path: Path, scenes: bool) -> Path | list[np.ndarray]:
    """What a model's INT8 ranges are fitted on: the training seed's random recordings, and with
    ``scenes`` the bundled scenarios' frames besides (``scene_calibration``)."""
    if not scenes:
        return calib_recordings()
    from models.quantize import calibration_tensors
    from pipeline.manifest import parse_manifest
    m = parse_manifest(Path(manifest_path).read_text(encoding="utf-8"), str(manifest_path))
    return calibration_tensors(m, calib_recordings(), 48) + scene_calibration(manifest_path)


def build_scenes(scenes: str) -> None:
    """Render (or find) the train scenes a run names as ``--scenes`` (seed:count or seed:start-stop)."""
    for seed, (start, stop) in parse_per_seed(scenes).items():
        build(DATA_DIR, "train", scenes=stop - start, frames=4, start=start, seed=seed)


def data_generator(split: str = "train") -> str:
    """The twin generator commit(s) recorded in a split's scene files."""
    files = sorted(p for p in (DATA_DIR / split).glob("*.npz") if not p.name.endswith(".tmp.npz"))
    gens = sorted({json.loads(str(np.load(p)["meta"])).get("generator", "unknown") for p in files})
    return ", ".join(gens) if gens else "unknown"


def bench(fn, runs: int = 40) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(runs):
        fn()
    return round(1000 * (time.perf_counter() - t) / runs, 2)


def _frame(w=640, h=360):
    from models.verify import probe_image as _probe_image
    return _probe_image(w, h)


def _bundle_image_model(module, checkpoint: str, stem: str, *, with_depth: bool, score: Callable,
                        run: Callable, score_kw: dict | None = None,
                        export_kw: Callable | None = None, quantize_kw: dict | None = None,
                        calib_scenes: bool = False) -> dict:
    """Export FP32, quantise INT8 on the training seed's frames, and score both through the
    pipeline's own runner: held-out and named-scenario splits, ms at 1 and 2 threads.
    ``score(runner, frames)`` evaluates one split; ``run(runner, image)`` is one inference."""
    from models.quantize import quantize
    from models.verify import load_runner
    net, st = module.load_net(CKPT_DIR / checkpoint)
    kw = export_kw(net) if export_kw else {}
    fp32 = module.export(net, MODELS_DIR, f"{stem}.fp32", **kw)
    write_json(MODELS_DIR / f"{stem}.fp32.json", module.manifest_dict(fp32.name))
    calib = calibration_inputs(MODELS_DIR / f"{stem}.fp32.json", calib_scenes)
    q = quantize(fp32, calib, MODELS_DIR / f"{stem}.int8.onnx",
                 MODELS_DIR / f"{stem}.fp32.json", frames=48,
                 out_manifest=MODELS_DIR / f"{stem}.int8.json", **(quantize_kw or {}))
    q["calibration"] = (f"48 random training-seed recordings (out/models_calib)"
                        + (f" + {CALIB_SCENE_FRAMES} frames of each bundled scenario at seed {CALIB_SCENE_SEED} "
                           "(models.train.all.scene_calibration)" if calib_scenes else ""))
    r = {"version": module.VERSION, "export": kw, "step": st["step"], "train_seconds": st["config"].get("train_seconds"),
         "train_frames": st["config"].get("train_frames"), "params": count_params(net),
         "config": {k: v for k, v in st["config"].items() if k != "data"}, "quantize": q,
         "generator": data_generator(),
         "generators": {sp: data_generator(sp) for sp in ("train", "heldout", "named")}}
    img = _frame()
    for tag in ("fp32", "int8"):
        man = MODELS_DIR / f"{stem}.{tag}.json"
        r[tag] = {"bytes": (MODELS_DIR / f"{stem}.{tag}.onnx").stat().st_size}
        for split in ("heldout", "named"):
            fs = load_frames(DATA_DIR / split, with_depth=with_depth)
            r[tag][split] = score(load_runner(man, 2, **(score_kw or {}))[1], fs)
        for threads in (1, 2):
            runner = load_runner(man, threads)[1]
            r[tag][f"ms_{threads}thr_640x360"] = bench(lambda: run(runner, img))
    return r


def bundle_detector(results: dict) -> None:
    from . import detector as D

    def score(det, fs):
        res = D.evaluate_runner(det.detect, fs)
        res["frames"] = len(fs)
        if det.manifest.agnostic_nms_iou is not None:
            # the network's own per-class figure, without the unit's one-object-per-machine pass
            import dataclasses
            shipped = det.manifest
            det.manifest = dataclasses.replace(shipped, agnostic_nms_iou=None)
            cw = D.evaluate_runner(det.detect, fs)
            det.manifest = shipped
            res["classwise_nms_only"] = {"mAP50": cw["mAP50"],
                                         "machines_20_150m_mAP50": cw["machines_20_150m_mAP50"]}
        return res

    results["detector"] = _bundle_image_model(D, "detector.pt", DET_STEM, with_depth=False, score=score,
                                              run=lambda det, img: det.detect(img),
                                              score_kw={"score_threshold": 0.05},
                                              export_kw=lambda net: {"sigma_scale": D.sigma_scale(
                                                  net, load_frames(DATA_DIR / "train", limit=400,
                                                                   with_depth=False))})


def bundle_depth(results: dict) -> None:
    from . import depth as P
    results["depth"] = _bundle_image_model(
        P, DEPTH_CKPT, DEPTH_STEM, with_depth=True,
        score=lambda dm, fs: P.evaluate_runner(lambda im: dm.predict(im).values, fs),
        run=lambda dm, img: dm.predict(img), quantize_kw=DEPTH_INT8, calib_scenes=True)


def bundle_ppcdo(results: dict) -> None:
    from models.verify import load_runner
    from . import ppcdo as C
    ck = CKPT_DIR / "ppcdo.pt"
    pairs_path = DATA_DIR / "ppcdo_pairs_heldout.npz"
    if not ck.exists() or not pairs_path.exists():
        results["ppcdo"] = {"skipped": "no checkpoint or no held-out pairs yet"}
        return
    net, st = C.load_net(ck)
    path = C.export(net, MODELS_DIR, PPCDO_STEM)
    write_json(MODELS_DIR / f"{PPCDO_STEM}.json", C.manifest_dict(path.name))
    runner = load_runner(MODELS_DIR / f"{PPCDO_STEM}.json", 2)[1]
    pairs, meta = C.load_pairs(pairs_path)
    pts = pairs["pseudo"][0].astype(np.float64)
    results["ppcdo"] = {"version": C.VERSION, "step": st["step"], "train_seconds": st["config"].get("train_seconds"),
                        "train_pairs": st["config"].get("train_pairs"),
                        "params": count_params(net), "bytes": path.stat().st_size,
                        "heldout_pairs_meta": meta, "fp32": C.evaluate(runner.refine, pairs),
                        "ms_2thr": bench(lambda: runner.refine(pts))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--minutes", type=float, default=240.0, help="training time per model")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="the GPU recipes' device: cpu, cuda or auto")
    ap.add_argument("--train-scenes", type=int, default=2500)
    ap.add_argument("--focus-scenes", type=int, default=579, help="train scenes of the focus mix (seed 3)")
    ap.add_argument("--bundle", default="detector,depth,ppcdo",
                    help="with the bundle stage: which models to export, quantise and score")
    a = ap.parse_args(argv)
    stages = [s.strip() for s in a.stages.split(",") if s.strip()]
    unknown = set(stages) - set(STAGES) - set(EXPERIMENTS)
    if unknown:
        ap.error(f"--stages: unknown {sorted(unknown)}; known: {', '.join(STAGES + EXPERIMENTS)}")
    common = ["--threads", str(a.threads), "--max-minutes", str(a.minutes)] + (
        ["--resume"] if a.resume else [])
    if "data" in stages:
        build(DATA_DIR, "heldout", scenes=60, frames=4)
        build(DATA_DIR, "named", frames=6)
        build(DATA_DIR, "train", scenes=a.train_scenes, frames=4)
    if "detector_ft" in stages:
        build(DATA_DIR, "train", scenes=a.focus_scenes, frames=4, seed=FOCUS_SEED)
    if "detector_span" in stages:
        build_scenes(DET_SPAN["scenes"])
    if "detector" in stages:
        from . import detector
        detector.main(["--checkpoint", str(CKPT_DIR / "detector.pt"), "--steps", "10200",
                       "--scenes", f"1:{a.train_scenes}"] + common)
    if "detector_ft" in stages:
        from . import detector
        detector.main(["--checkpoint", str(CKPT_DIR / "detector_ft.pt"), "--init-from",
                       str(CKPT_DIR / "detector.pt"), "--steps", str(DET_FT_STEPS), "--lr", "1e-3",
                       "--scenes", DET_FT_SCENES, "--appearance"] + common)
    if "detector_span" in stages:
        from . import detector
        detector.main(["--checkpoint", str(CKPT_DIR / "detector_span.pt"), "--init-from",
                       str(CKPT_DIR / "detector.pt"), "--steps", str(DET_SPAN["steps"]),
                       "--lr", str(DET_SPAN["lr"]), "--scenes", DET_SPAN["scenes"]] + common)
    if "depth" in stages:
        from . import depth
        depth.main(["--steps", "20000"] + common)
    if "depth_fg" in stages:
        from . import depth
        depth.main(["--checkpoint", str(CKPT_DIR / DEPTH_CKPT), "--init-from", str(CKPT_DIR / "depth.pt"),
                    "--fg-weight", str(DEPTH_FG["fg_weight"]), "--lr", str(DEPTH_FG["lr"]),
                    "--steps", str(DEPTH_FG["steps"]), "--limit", str(DEPTH_FG["frames"])] + common)
    if "depth_fg2" in stages:
        from . import depth
        build_scenes(DEPTH_FG2["scenes"])
        depth.main(["--checkpoint", str(CKPT_DIR / "depth_fg2.pt"), "--init-from", str(CKPT_DIR / DEPTH_CKPT),
                    "--fg-weight", str(DEPTH_FG2["fg_weight"]), "--lr", str(DEPTH_FG2["lr"]),
                    "--steps", str(DEPTH_FG2["steps"]), "--limit", str(DEPTH_FG2["frames"]),
                    "--scenes", DEPTH_FG2["scenes"]] + common)
    if "depth_span" in stages:
        from . import depth
        build_scenes(DEPTH_SPAN["scenes"])
        depth.main(["--checkpoint", str(CKPT_DIR / "depth_span.pt"), "--init-from", str(CKPT_DIR / DEPTH_CKPT),
                    "--fg-weight", str(DEPTH_SPAN["fg_weight"]), "--lr", str(DEPTH_SPAN["lr"]),
                    "--steps", str(DEPTH_SPAN["steps"]), "--scenes", DEPTH_SPAN["scenes"]] + common)
    if "depth_near" in stages:
        from . import depth
        build_scenes(DEPTH_NEAR["scenes"])
        depth.main(["--checkpoint", str(CKPT_DIR / "depth_near.pt"), "--init-from", str(CKPT_DIR / DEPTH_CKPT),
                    "--fg-weight", str(DEPTH_NEAR["fg_weight"]), "--lr", str(DEPTH_NEAR["lr"]),
                    "--steps", str(DEPTH_NEAR["steps"]), "--scenes", DEPTH_NEAR["scenes"],
                    "--target", DEPTH_NEAR["target"]] + common)
    for name in GPU_RECIPES:
        if name in stages:
            import importlib
            build_scenes(GPU_RECIPES[name]["scenes"])
            module, argv = recipe_argv(name)
            importlib.import_module(f".{module}", __package__).main(argv + common + ["--device", a.device])
    if "ppcdo_pairs" in stages:
        from . import ppcdo
        dm = MODELS_DIR / f"{DEPTH_STEM}.fp32.json"
        ppcdo.main(["--build-pairs", "--split", "train", "--frames", "600",
                    "--depth-manifest", str(dm)] + PPCDO_PAIRS)
        ppcdo.main(["--build-pairs", "--split", "heldout", "--frames", "120",
                    "--depth-manifest", str(dm)] + PPCDO_PAIRS)
    if "ppcdo" in stages:
        from . import ppcdo
        ppcdo.main(["--steps", "5000"] + common)
    if "ppcdo3" in stages:
        from . import ppcdo
        r, dm = PPCDO3, MODELS_DIR / f"{DEPTH_STEM}.fp32.json"
        for split in ("train", "heldout"):
            if not (r["data"] / f"ppcdo_pairs_{split}.npz").exists():
                ppcdo.main(["--build-pairs", "--split", split, "--frames", str(r[f"{split}_frames"]),
                            "--data", str(r["data"]), "--depth-manifest", str(dm)])
        ppcdo.main(["--data", str(r["data"]), "--init-from", str(CKPT_DIR / r["init"]),
                    "--checkpoint", str(CKPT_DIR / r["checkpoint"]), "--steps", str(r["steps"]),
                    "--batch", str(r["batch"]), "--lr", str(r["lr"])] + common)
    if "edge" in stages:
        from . import edge
        for seed, (start, stop) in parse_per_seed(EDGE["scenes"]).items():
            build(EDGE_DIR, "train", scenes=stop - start, frames=4, start=start, seed=seed, size=EDGE["size"])
        build(EDGE_DIR, "heldout", scenes=EDGE["heldout_scenes"], frames=4, size=EDGE["size"])
        edge.main(["--data", str(EDGE_DIR / "train"), "--heldout", str(EDGE_DIR / "heldout"),
                   "--scenes", EDGE["scenes"], "--steps", str(EDGE["steps"]), "--batch", str(EDGE["batch"]),
                   "--export"] + common)
    if "bundle" in stages:
        path = MODELS_DIR / "eval.json"
        fns = {"detector": bundle_detector, "depth": bundle_depth, "ppcdo": bundle_ppcdo}
        for name in [m.strip() for m in a.bundle.split(",") if m.strip()]:
            part: dict = {}
            fns[name](part)
            # re-read before writing: another bundle process may have stored its model meanwhile
            results = json.loads(path.read_text()) if path.exists() else {}
            results.update(part)
            results["measured_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            write_json(path, results)
            print(json.dumps(part, indent=1), flush=True)
    if "e2e" in stages:
        from . import end_to_end
        end_to_end.main(["--write", "--tag", "default"])   # the held-out suite, bundled config
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

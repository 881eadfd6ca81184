"""`towerwatch bench`: measured speed on this machine. Numbers for notes and the README; no test
asserts them."""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np

from comms.config_store import load_site_file

import config as config_pkg

DEFAULT_SITE = Path(config_pkg.__file__).resolve().parent / "sites" / "span_110kv.toml"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure speed and memory on this machine")
    p.add_argument("--site", default=str(DEFAULT_SITE), help="site file for the geometry figures")
    p.add_argument("--repeat", type=int, default=7, help="timed repetitions per figure")
    p.add_argument("--recording", help="recording to run the pipeline on (default: render "
                                       "crane_breach at 640x360 into a temporary folder)")
    p.add_argument("--frames", type=int, default=150, help="pipeline frames to time")
    p.add_argument("--rounds", type=int, default=1,
                   help="alternating passes: serial, overlapped, repeated this many times (pooled)")
    p.add_argument("--threads", type=int, default=None,
                   help="ONNX Runtime intra-op threads per model (default: the config's)")
    p.add_argument("--latency-speed", type=float, default=1.0,
                   help="release the frames at this multiple of their recorded rate for the latency figure")
    p.add_argument("--config", default=None, help="unit config whose models to use (default: bundled)")
    p.add_argument("--geometry-only", action="store_true", help="skip the pipeline figures")
    p.add_argument("--soak-frames", type=int, default=0,
                   help="also run this many frames through the looped recording and report the "
                        "RSS / file-descriptor / fps curve (36000 = one hour at 10 fps)")
    p.add_argument("--soak-models", action="store_true",
                   help="the soak runs the config's models on every frame (default: truth inputs)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def timed(fn: Callable[[], object], repeat: int) -> dict[str, float]:
    fn()  # warm-up: caches, lazy imports
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    times.sort()
    return {"median": statistics.median(times), "p90": times[min(len(times) - 1, int(0.9 * len(times)))],
            "min": times[0]}


def geometry_figures(site_path: str, repeat: int) -> dict[str, dict[str, float]]:
    site = load_site_file(site_path)
    rng = np.random.default_rng(0)
    lo = np.array([-60.0, -20.0, 0.0])
    hi = np.array([60.0, 340.0, 40.0])
    points = rng.uniform(lo, hi, (100_000, 3))
    distances = site.distances
    cam = site.camera
    pixels = cam.pixel_grid(step=2)
    origin, dirs = cam.rays(pixels)
    figures = {
        "distance_100k_points_ms": timed(lambda: distances.query(points), repeat),
        "distance_512_points_ms": timed(lambda: distances.query(points[:512]), repeat * 5),
        "project_100k_points_ms": timed(lambda: cam.project(points), repeat),
        "unproject_100k_pixels_ms": timed(lambda: cam.unproject(pixels[:100_000], np.full(100_000, 50.0)), repeat),
        f"ground_intersect_{len(pixels)}_rays_ms": timed(lambda: site.ground.intersect(origin, dirs), repeat),
    }
    figures["_elements"] = {"conductors": len(site.conductors), "towers": len(site.towers),
                            "keepouts": len(site.keepouts)}
    return figures


def run(args: argparse.Namespace) -> int:
    result: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "processor": platform.machine()},
        "geometry": geometry_figures(args.site, args.repeat),
    }
    if not args.geometry_only:
        from .bench_pipeline import pipeline_figures

        result.update(pipeline_figures(args.recording, args.frames, args.config, rounds=args.rounds,
                                       threads=args.threads, latency_speed=args.latency_speed))
    if args.soak_frames:
        from .bench_pipeline import soak

        result["soak"] = soak(args.recording, args.soak_frames, args.config, models=args.soak_models)
    from firmware_host.unit.health import PROCESS_PEAK, read_rss_split_bytes

    result["peak_rss_mb"] = PROCESS_PEAK.process_bytes() / 2 ** 20

    split = read_rss_split_bytes()
    result["rss_end_mb"] = {k: v / 2 ** 20 for k, v in split.items()} if split else None
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"towerwatch bench — {result['machine']['cpus']} CPUs, Python {result['machine']['python']}")
    for name, fig in result["geometry"].items():
        if name.startswith("_"):
            continue
        print(f"  {name:<36} median {fig['median']:9.2f} ms   p90 {fig['p90']:9.2f} ms")
    if "fps" in result:
        print(f"pipeline on {result['recording']} ({result['frames']} frames, {result['inputs']}; "
              f"{result['intra_op_threads']} intra-op thread(s) per model)")
        ser = result["serial"]
        print(f"  {'':<36} {'overlapped':>22}   {'serial':>22}")
        for name, fig in result["stages_ms"].items():
            s_fig = ser["stages_ms"].get(name, {"median": float("nan"), "p90": float("nan")})
            print(f"  {name:<36} {fig['median']:9.2f} / {fig['p90']:7.2f} ms   "
                  f"{s_fig['median']:9.2f} / {s_fig['p90']:7.2f} ms   (median / p90)")
        for name in ser["stages_ms"]:
            if name not in result["stages_ms"]:
                s_fig = ser["stages_ms"][name]
                print(f"  {name:<36} {'':>22}   {s_fig['median']:9.2f} / {s_fig['p90']:7.2f} ms")
        print(f"  frames/s {result['fps']:.1f} overlapped, {ser['fps']:.1f} serial; outside inference "
              f"{100 * result['outside_inference_share']:.0f} % / {100 * ser['outside_inference_share']:.0f} % "
              f"of the frame period; results identical to serial: {result['identical_to_serial']}")
        for label, fig in (("overlapped", result), ("serial", ser)):
            wall, cpu = fig.get("objects_ms_by_count") or {}, fig.get("objects_cpu_ms_by_count") or {}
            if wall:
                print(f"  objects stage by objects in view ({label}): " + ", ".join(
                    f"{k}: {w['median']:.1f} ms" + (f" ({cpu[k]['median']:.1f} CPU)" if k in cpu else "")
                    for k, w in wall.items()) + " (median wall, its own thread's CPU)")
        b = result["baseline"]
        if b["fps"]:
            print(f"  baseline {b['name']} ({b['depth_input']}): {b['fps']:.1f} frames/s with its depth stages, "
                  f"{b['geometry_only_fps']:.1f} geometry only; speed-up {result['speedup_vs_baseline']:.1f}x "
                  f"overlapped, {ser['speedup_vs_baseline']:.1f}x serial")
        else:
            print(f"  baseline {b['name']}: no usable depth, not measured")
        for label, fig in (("overlapped", result), ("serial", ser)):
            lat = fig.get("latency_ms")
            if lat and lat["n"]:
                print(f"  capture -> bus ({label}): p50 {lat['p50']:.0f} ms, p99 {lat['p99']:.0f} ms over "
                      f"{lat['n']} frames ({lat['dropped']} dropped; {lat['clock']})")
        for ps in result["passes"]:
            la = " ".join(f"{v:.2f}" for v in (ps["loadavg"][0] or [])[:1] + (ps["loadavg"][1] or [])[:1])
            st = ps["stages_ms_median"]
            print(f"  pass {ps['round']} {ps['mode']:<10} load {la:<10} {ps['fps']:5.1f} frames/s, outside "
                  f"inference {100 * (ps['outside_inference_share'] or 0):3.0f} %, objects "
                  f"{st.get('objects', float('nan')):5.1f} ms, identical {ps['identical_to_serial']}")
    if "soak" in result:
        sk = result["soak"]
        print(f"soak ({sk['inputs']}, {sk['loop']} loop): {sk['frames']} frames; RSS growth {sk['rss_growth_mb']:+.1f} MB (second half vs first); "
              f"fds {sk['fds_first_last']}")
        for c in sk["curve"]:
            print(f"  frame {c['frame']:>7}  RSS {c['rss_mb']:7.1f} MB  fds {c['fds']}  {c['fps']:.1f} frames/s")
    if result.get("loop_peak_rss_mb") is not None:
        print(f"  peak RSS while the unit's loop ran {result['loop_peak_rss_mb']:.0f} MB "
              f"(the bench's process, building units and the baseline, {result['peak_rss_mb']:.0f} MB)")
    else:
        print(f"  peak RSS {result['peak_rss_mb']:.0f} MB")
    if result["rss_end_mb"]:
        end = result["rss_end_mb"]
        print(f"  at the end: {end['anon']:.0f} MB the process's own, {end['file']:.0f} MB of mapped files "
              f"(libraries, models: shared, and as large as the page cache lets them be)")
    return 0

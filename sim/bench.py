"""Render speed of the twin, for `towerwatch bench`: frames per second rendering a scenario at a
given size on one core (OpenCV held to one thread), with and without computing truth.

    python -m sim.bench [SCENARIO] [--size 640x360] [--frames 100]
"""
from __future__ import annotations

import argparse
import sys
import time

import cv2


def bench_render(scenario: str = "crane_breach", size: tuple[int, int] = (640, 360), frames: int = 100,
                 start_s: float | None = None, seed: int = 0) -> dict:
    """Times ``frames`` consecutive frames (from ``start_s``, default: the part of the scenario
    where the actors move). The static scene is rendered once before timing, as in a recording."""
    from .scenario import load
    from .twin import Twin

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        sc = load(scenario)
        tw = Twin(sc, seed=seed, size=size)
        n = tw.n_frames
        first = int((start_s if start_s is not None else sc.duration_s * 0.35) * sc.fps)
        first = max(0, min(first, n - frames)) if n > frames else 0
        idx = [first + i for i in range(min(frames, n))]
        tw.render(idx[0])                                   # warm: static layer, noise bank
        t0 = time.perf_counter()
        for i in idx:
            tw.render(i, with_truth=False)
        t_img = time.perf_counter() - t0
        tw._dist_cache.clear()
        t0 = time.perf_counter()
        for i in idx:
            tw.render(i, with_truth=True)
        t_all = time.perf_counter() - t0
    finally:
        cv2.setNumThreads(threads)
    return {"scenario": scenario, "size": list(size), "frames": len(idx),
            "fps_render": len(idx) / t_img, "fps_with_truth": len(idx) / t_all,
            "ms_render": 1000 * t_img / len(idx), "ms_with_truth": 1000 * t_all / len(idx)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="crane_breach")
    p.add_argument("--size", default="640x360")
    p.add_argument("--frames", type=int, default=100)
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    r = bench_render(a.scenario, (w, h), a.frames)
    print(f"{r['scenario']} {w}x{h}, {r['frames']} frames, one core: "
          f"{r['fps_render']:.1f} frames/s rendering ({r['ms_render']:.1f} ms), "
          f"{r['fps_with_truth']:.1f} frames/s with truth ({r['ms_with_truth']:.1f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

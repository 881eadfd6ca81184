"""`towerwatch sim`: render a scenario into a recording, list the scenarios, draw a contact sheet,
or write a randomised training set.

    towerwatch sim SCENARIO_OR_FILE --out DIR [--seed N] [--frames N] [--size WxH]
                   [--with-depth] [--with-masks] [--preview preview.png]
    towerwatch sim --list
    towerwatch sim --dataset DIR --count N [--seed N] [--frames N] [--size WxH]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path



def frame_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 640x360, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {w}x{h} out of range 16..8192")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario name (see --list) or path of a scenario .toml")
    p.add_argument("--list", action="store_true", help="list the bundled scenarios, one line each")
    p.add_argument("--out", type=Path, help="recording folder to write (replaced if it holds a recording)")
    p.add_argument("--seed", type=int, default=0, help="random seed (scenery, styles, noise); default 0")
    p.add_argument("--frames", type=int, default=None,
                   help="render only the first N frames (with --dataset: frames per scene, default 1)")
    p.add_argument("--size", type=frame_size, default=None, help="image size WxH (default: the scenario's)")
    p.add_argument("--with-depth", action="store_true", help="also write metric depth PNGs")
    p.add_argument("--with-masks", action="store_true", help="also write instance-id mask PNGs")
    p.add_argument("--preview", type=Path, help="write a contact sheet PNG of the scenario")
    p.add_argument("--preview-frames", type=int, default=6, help="frames on the contact sheet (default 6)")
    p.add_argument("--preview-max-kb", type=int, default=280,
                   help="quantise the sheet's colours until the PNG is under this size (0: never)")
    p.add_argument("--dataset", type=Path, help="write a randomised training set into this folder")
    p.add_argument("--count", type=int, default=10, help="scenes in the training set (default 10)")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sim", help="synthetic twin: render scenarios to recordings with truth",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


class Progress:
    """A one-line progress bar on a terminal; silent otherwise."""

    def __init__(self, label: str, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.label = label
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.tty:
            return
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        rate = done / el if el > 0 else 0.0
        self.stream.write(f"\r{self.label} [{bar:<30}] {done}/{total} {rate:5.1f}/s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def run(args: argparse.Namespace) -> int:
    from . import scenario as S

    err = sys.stderr
    if args.list:
        try:
            for name, desc in S.list_scenarios():
                print(f"{name:24s} {desc}")
            sys.stdout.flush()
        except BrokenPipeError:                 # `towerwatch sim --list | head`
            sys.stdout = open(os.devnull, "w")
        return 0
    if args.dataset is not None:
        from .dataset import write_dataset

        frames = args.frames or 1
        size = args.size or (640, 360)
        if args.count < 1 or frames < 1:
            print("sim: --count and --frames must be at least 1", file=err)
            return 2
        paths = write_dataset(args.dataset, args.count, seed=args.seed, frames=frames, size=size,
                              progress=Progress("dataset"))
        print(f"wrote {len(paths)} scenes ({frames} frame(s) each, {size[0]}x{size[1]}) to {args.dataset}")
        return 0
    if not args.scenario:
        print("sim: give a scenario (name or .toml), --list, or --dataset DIR", file=err)
        return 2
    if args.out is None and args.preview is None:
        print("sim: nothing to do: give --out DIR and/or --preview FILE.png", file=err)
        return 2
    if args.frames is not None and args.frames < 1:
        print("sim: --frames must be at least 1", file=err)
        return 2
    try:
        sc = S.load(args.scenario)
    except (S.ScenarioError, OSError, KeyError, TypeError, ValueError) as exc:
        print(f"sim: {exc}", file=err)
        return 2
    from .preview import contact_sheet, encode_png, pick_frames
    from .twin import Twin

    try:
        tw = Twin(sc, seed=args.seed, size=args.size)
    except (ValueError, KeyError) as exc:
        print(f"sim: cannot build scenario {sc.name}: {exc}", file=err)
        return 2
    n = tw.n_frames if args.frames is None else min(args.frames, tw.n_frames)
    wanted = set()
    if args.preview:
        wanted = set(pick_frames(n, max(1, args.preview_frames), must=closest_frame(tw, n)))
    kept = []

    def keep(f):
        if f.index in wanted:
            kept.append((f.image, f.truth, f.t))

    if args.out is not None:
        try:
            info = tw.write(args.out, frames=n, with_depth=args.with_depth, with_masks=args.with_masks,
                            progress=Progress(sc.name), keep=keep)
        except FileExistsError as exc:
            print(f"sim: {exc}", file=err)
            return 1
        fps = info["frames"] / info["seconds"] if info["seconds"] > 0 else float("inf")
        print(f"wrote {info['frames']} frames of {sc.name} ({tw.size[0]}x{tw.size[1]}, seed {args.seed}) "
              f"to {args.out} in {info['seconds']:.1f} s ({fps:.1f} frames/s)")
    else:
        for i in sorted(wanted):
            keep(tw.render(i))
    if args.preview is not None:
        sheet = contact_sheet(kept, columns=3, title=f"{sc.name}  seed {args.seed}  {tw.size[0]}x{tw.size[1]}")
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        limit = args.preview_max_kb * 1000 if args.preview_max_kb > 0 else None
        try:
            args.preview.write_bytes(encode_png(sheet, limit))
        except OSError as exc:
            print(f"sim: could not write {args.preview}: {exc}", file=err)
            return 1
        print(f"wrote contact sheet {args.preview}")
    return 0


def closest_frame(tw, n: int) -> int | None:
    """Frame of the closest approach of any actor (truth sampled every half second)."""
    step = max(1, int(round(tw.scenario.fps / 2)))
    best, best_i = float("inf"), None
    for i in range(0, n, step):
        for o in tw.truth_at(tw.time_of(i))["objects"]:
            nd = o.get("nearest")
            if nd and nd["distance"] < best:
                best, best_i = nd["distance"], i
    return best_i


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="towerwatch sim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

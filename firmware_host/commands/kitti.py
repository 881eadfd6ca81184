"""`towerwatch kitti DIR [--json]`: GCDR depth on real KITTI frames from their labelled 2D boxes.

Only the geometric cues are used: the class height prior (published KITTI class statistics, never
the label's own height) and ground contact on a plane fitted once per frame to the LiDAR returns
(the analogue of a surveyed site's ground). LiDAR depth never feeds a depth cue; the labels' z is
only the truth the result is scored against. No depth model is wired in yet, so the network cue
is reported as null.

Chamfer distance: without a depth model the only LiDAR-free pseudo cloud of an object is its
fused depth spread as a fronto-parallel plane over the 2D box's pixels. It is compared (paper
Eq. 6: mean squared nearest-neighbour distance both ways, summed, m²) with the LiDAR returns that
project into the 2D box and lie inside the labelled 3D box (grown by 0.15 m). It measures range
error and the flat-plane shape error together; ``chamfer_plane_at_true_depth`` is the same plane
at the label's depth, the floor any flat pseudo cloud can reach, so the gap between the two is
what the range error costs. It is the baseline a depth model plus PPCDO must beat.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.gcdr import ClassPrior, GcdrResult, fuse, ground_cue, height_cue, invalid
from pipeline.ground import PlaneGround, fit_ground_plane
from pipeline.kitti import KittiCalib, KittiObject, parse_calib, parse_labels, parse_velodyne

# KITTI training-set mean dimensions (h, w, l) in metres as published with Frustum PointNets
# (Qi et al., CVPR 2018, g_type_mean_size); height σ for Car, Pedestrian and Cyclist are the
# commonly used KITTI class spreads; the others are our conservative estimates for mixed classes.
KITTI_CLASS_DIMS: dict[str, tuple[float, float, float, float]] = {
    # class: (h, σ_h, w, l)
    "Car": (1.53, 0.14, 1.63, 3.88),
    "Van": (2.21, 0.30, 1.90, 5.07),
    "Truck": (3.25, 0.50, 2.59, 10.14),
    "Pedestrian": (1.76, 0.11, 0.66, 0.84),
    "Person_sitting": (1.27, 0.15, 0.60, 0.80),
    "Cyclist": (1.74, 0.12, 0.60, 1.76),
    "Tram": (3.53, 0.25, 2.53, 16.17),
    "Misc": (1.92, 0.60, 1.54, 3.64),
}
LIDAR_BOX_MARGIN_M = 0.15
CHAMFER_GRID = 32


def footprint_offset(w: float, l: float) -> tuple[float, float]:  # noqa: E741
    """Mean and std of the planar depth from a w×l footprint's nearest point to its centre, over
    a uniformly random heading: the box's bottom edge sees the nearest ground contact, the labels
    give the centre."""
    th = np.linspace(0.0, np.pi / 2, 721)
    half = 0.5 * (l * np.cos(th) + w * np.sin(th))
    return float(half.mean()), float(half.std())


def kitti_prior(cls: str) -> ClassPrior | None:
    if cls not in KITTI_CLASS_DIMS:
        return None
    h, sh, w, l = KITTI_CLASS_DIMS[cls]  # noqa: E741
    off, soff = footprint_offset(w, l)
    return ClassPrior(h, sh, True, off, soff)


@dataclass
class KittiFrame:
    id: str
    calib: KittiCalib
    objects: list[KittiObject]
    velo: np.ndarray
    size: tuple[int, int]


def split_dir(root: Path) -> Path:
    """The folder holding calib/, label_2/, velodyne/, image_2/ (DIR itself or DIR/training)."""
    return root / "training" if (root / "training" / "calib").is_dir() else root


def frame_ids(split: Path) -> list[str]:
    return sorted(p.stem for p in (split / "calib").glob("*.txt"))


def load_frame(split: Path, frame_id: str) -> KittiFrame:
    """Read one frame; raises ValueError naming the file that is missing or bad."""
    paths = {"calib": split / "calib" / f"{frame_id}.txt",
             "label": split / "label_2" / f"{frame_id}.txt",
             "velodyne": split / "velodyne" / f"{frame_id}.bin",
             "image": split / "image_2" / f"{frame_id}.png"}
    for what, p in paths.items():
        if not p.is_file():
            raise ValueError(f"missing {what} file {p}")
    image = cv2.imread(str(paths["image"]), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"cannot decode {paths['image']}")
    try:
        calib = parse_calib(paths["calib"].read_text())
        objects = parse_labels(paths["label"].read_text())
        velo = parse_velodyne(paths["velodyne"].read_bytes())
    except (OSError, ValueError) as exc:
        raise ValueError(f"frame {frame_id}: {exc}") from None
    return KittiFrame(frame_id, calib, objects, velo, (image.shape[1], image.shape[0]))


def rect_to_site(p: np.ndarray) -> np.ndarray:
    """KITTI rect frame (x right, y down, z forward) -> a z-up site frame (x, z, −y)."""
    p = np.asarray(p, dtype=float)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def camera_2(calib: KittiCalib, size: tuple[int, int]) -> tuple[Camera, np.ndarray]:
    """image_2's camera in the site frame, and its centre in the rect frame (P2 = K[I | t])."""
    K = calib.K2
    centre_rect = -np.linalg.solve(K, calib.P2[:, 3])
    intr = Intrinsics(size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return Camera(intr, Pose(tuple(rect_to_site(centre_rect)), 0.0, 0.0, 0.0)), centre_rect


def lidar_ground(rect_points: np.ndarray) -> tuple[PlaneGround, float]:
    """Road plane (site frame) fitted once to the LiDAR returns 2–40 m ahead, and its
    uncertainty: the std of the inliers' residuals (a survey's stated accuracy)."""
    x, z = rect_points[:, 0], rect_points[:, 2]
    near = (z > 2.0) & (z < 40.0) & (np.abs(x) < 20.0)
    pts = rect_to_site(rect_points[near])
    normal, d, inliers = fit_ground_plane(pts, iterations=300, threshold=0.15, seed=1)
    sigma = float(np.std(pts[inliers] @ normal + d))
    return PlaneGround.from_normal_d(normal, d), sigma


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Paper Eq. 6: mean squared NN distance a→b plus b→a (m²); NaN if either cloud is empty."""
    if len(a) == 0 or len(b) == 0:
        return math.nan
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return float(d2.min(axis=1).mean() + d2.min(axis=0).mean())


def lidar_in_object(obj: KittiObject, rect: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    x1, y1, x2, y2 = obj.box2d
    in2d = (depth > 0.5) & (uv[:, 0] >= x1) & (uv[:, 0] <= x2) & (uv[:, 1] >= y1) & (uv[:, 1] <= y2)
    h, w, l = obj.dims  # noqa: E741
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    local = (rect[in2d] - np.asarray(obj.location)) @ R
    m = LIDAR_BOX_MARGIN_M
    inside = ((np.abs(local[:, 0]) <= l / 2 + m) & (np.abs(local[:, 2]) <= w / 2 + m)
              & (local[:, 1] <= m) & (local[:, 1] >= -h - m))
    return rect[in2d][inside]


def plane_cloud(box, camera: Camera, centre_rect: np.ndarray, depth_cam: float) -> np.ndarray:
    """Fronto-parallel pseudo cloud (rect frame): the box's pixel grid at one planar depth."""
    x1, y1, x2, y2 = box
    us, vs = np.meshgrid(np.linspace(x1, x2, CHAMFER_GRID), np.linspace(y1, y2, CHAMFER_GRID))
    uv = np.stack([us.ravel(), vs.ravel()], axis=1)
    return camera.unproject_camera(uv, np.full(len(uv), depth_cam)) + centre_rect


def evaluate_frame(frame: KittiFrame) -> tuple[list[dict], list[dict]]:
    """Per-object results of one frame and the objects skipped (with reasons)."""
    camera, centre_rect = camera_2(frame.calib, frame.size)
    rect = frame.calib.velo_to_rect(frame.velo)
    ground, ground_sigma = lidar_ground(rect)
    uv, lidar_depth = frame.calib.project_rect(rect)
    dz = -float(centre_rect[2])
    objects, skipped = [], []
    for obj in frame.objects:
        if obj.is_dontcare:
            continue
        prior = kitti_prior(obj.type)
        if prior is None:
            skipped.append({"frame": frame.id, "class": obj.type, "reason": "no class prior"})
            continue
        hc = height_cue(obj.box2d, camera, prior.height_m, prior.height_sigma_m)
        gc = ground_cue(obj.box2d, camera, ground, bottom_occluded=obj.occluded >= 2,
                        ground_sigma_m=ground_sigma,
                        contact_offset_m=prior.contact_offset_m,
                        contact_offset_sigma_m=prior.contact_offset_sigma_m)
        nc = invalid("network", "no depth model configured")
        res: GcdrResult = fuse([hc, gc, nc])
        z_true = float(obj.location[2])

        def rect_z(z: float) -> float | None:
            return z - dz if math.isfinite(z) else None

        entry = {"frame": frame.id, "class": obj.type, "z_true": z_true,
                 "z_fused": rect_z(res.z), "sigma": res.sigma if res.ok else None,
                 "cues": {"height": rect_z(hc.z), "ground": rect_z(gc.z), "network": None},
                 "cue_sigma": {"height": hc.sigma if hc.valid else None,
                               "ground": gc.sigma if gc.valid else None, "network": None},
                 "used": res.used, "dropped": res.dropped, "reason": res.reason,
                 "rel_error": None, "chamfer": None, "chamfer_plane_at_true_depth": None,
                 "lidar_points": 0}
        if res.ok:
            entry["rel_error"] = (entry["z_fused"] - z_true) / z_true
            real = lidar_in_object(obj, rect, uv, lidar_depth)
            entry["lidar_points"] = int(len(real))
            if len(real):
                entry["chamfer"] = chamfer(plane_cloud(obj.box2d, camera, centre_rect, res.z), real)
                entry["chamfer_plane_at_true_depth"] = chamfer(
                    plane_cloud(obj.box2d, camera, centre_rect, z_true + dz), real)
        objects.append(entry)
    return objects, skipped


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(objects: list[dict], skipped: list[dict]) -> dict:
    """The `kitti --json` document from per-object entries."""
    scored = [o for o in objects if o["z_fused"] is not None]
    rel = [abs(o["rel_error"]) for o in scored]
    within1 = [abs(o["z_fused"] - o["z_true"]) <= o["sigma"] for o in scored]
    within2 = [abs(o["z_fused"] - o["z_true"]) <= 2 * o["sigma"] for o in scored]

    def cue_err(o: dict, name: str) -> float | None:
        z = o["z_fused"] if name == "fused" else o["cues"][name]
        return abs(z - o["z_true"]) / o["z_true"] if z is not None else None

    names = ("height", "ground", "fused")
    common = [o for o in scored if all(o["cues"][n] is not None for n in ("height", "ground"))]
    return {
        "objects": objects,
        "n_objects": len(objects),
        "n_scored": len(scored),
        "skipped": skipped,
        "depth_median_rel_error": float(np.median(rel)) if rel else None,
        "depth_mean_abs_rel_error": float(np.mean(rel)) if rel else None,
        "sigma_coverage": float(np.mean(within1)) if within1 else None,
        "sigma2_coverage": float(np.mean(within2)) if within2 else None,
        "cue_mean_abs_rel_error": {n: _mean(cue_err(o, n) for o in scored) for n in names},
        "common_mean_abs_rel_error": {n: _mean(cue_err(o, n) for o in common) for n in names},
        "n_common": len(common),
        "chamfer_pseudo_to_lidar": _mean(o["chamfer"] for o in scored),
        "chamfer_plane_at_true_depth": _mean(o["chamfer_plane_at_true_depth"] for o in scored),
        "chamfer_unit": "m^2 (mean squared NN distance both ways, summed)",
        "network_cue": "not evaluated: no depth model configured",
    }


def evaluate(root: Path) -> dict:
    """GCDR over every frame under ``root``; unreadable frames are listed under skipped."""
    split = split_dir(Path(root))
    objects: list[dict] = []
    skipped: list[dict] = []
    for fid in frame_ids(split):
        try:
            frame = load_frame(split, fid)
            got, skip = evaluate_frame(frame)
        except ValueError as exc:
            skipped.append({"frame": fid, "class": None, "reason": str(exc)})
            continue
        objects += got
        skipped += skip
    return summarise(objects, skipped)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("kitti", help="GCDR depth on KITTI frames from labelled 2D boxes "
                                     "(geometric cues only), scored against the labels")
    p.add_argument("dir", help="KITTI folder: holds training/ or calib/, label_2/, velodyne/, image_2/")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def _fmt(z, s=None) -> str:
    if z is None:
        return "-"
    return f"{z:.2f}" if s is None else f"{z:.2f}±{s:.2f}"


def run(args: argparse.Namespace) -> int:
    root = Path(args.dir)
    split = split_dir(root)
    if not (split / "calib").is_dir():
        print(f"kitti: no calib/ folder under {root} (nor {root / 'training'})", file=sys.stderr)
        return 2
    report = evaluate(root)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0 if report["n_scored"] else 1
    print(f"{'frame':<7} {'class':<14} {'z_true':>7} {'height':>12} {'ground':>12} "
          f"{'fused':>12} {'err':>7} {'chamfer':>8}  dropped")
    for o in report["objects"]:
        err = f"{100 * o['rel_error']:+.1f}%" if o["rel_error"] is not None else "-"
        ch = f"{o['chamfer']:.3f}" if o["chamfer"] is not None else "-"
        dropped = "; ".join(f"{k}: {v}" for k, v in o["dropped"].items() if k != "network")
        print(f"{o['frame']:<7} {o['class']:<14} {o['z_true']:>7.2f} "
              f"{_fmt(o['cues']['height'], o['cue_sigma']['height']):>12} "
              f"{_fmt(o['cues']['ground'], o['cue_sigma']['ground']):>12} "
              f"{_fmt(o['z_fused'], o['sigma']):>12} {err:>7} {ch:>8}  {dropped}")
    for s in report["skipped"]:
        print(f"skipped {s['frame']} {s['class'] or ''}: {s['reason']}")
    if not report["n_scored"]:
        print("no object could be scored")
        return 1

    def pct(x):
        return f"{100 * x:.1f}%" if x is not None else "-"

    m = report["common_mean_abs_rel_error"]
    print(f"\nobjects {report['n_scored']}: median |rel error| {pct(report['depth_median_rel_error'])}, "
          f"σ coverage {pct(report['sigma_coverage'])} (2σ {pct(report['sigma2_coverage'])})")
    print(f"mean |rel error| on {report['n_common']} objects with both cues: height {pct(m['height'])}, "
          f"ground {pct(m['ground'])}, fused {pct(m['fused'])}")
    if report["chamfer_pseudo_to_lidar"] is not None:
        print(f"chamfer (fronto-parallel plane at fused depth vs LiDAR in box): "
              f"{report['chamfer_pseudo_to_lidar']:.3f} m² "
              f"(same plane at true depth: {report['chamfer_plane_at_true_depth']:.3f} m²)")
    print("network cue: not evaluated (no depth model configured)")
    return 0

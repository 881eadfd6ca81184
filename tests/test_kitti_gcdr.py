"""`towerwatch kitti`: GCDR from labelled 2D boxes with class priors and a LiDAR ground plane,
scored against the labels — on a synthetic KITTI folder always, on the real samples when present."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_host.commands import kitti as kitti_cmd
from pipeline.kitti import box3d_corners, parse_calib, parse_labels

from conftest import kitti_root

REAL = kitti_cmd.split_dir(kitti_root())
REAL_FRAMES = kitti_cmd.frame_ids(REAL) if (REAL / "calib").is_dir() else []
needs_data = pytest.mark.skipif(not REAL_FRAMES, reason=f"KITTI samples not found at {REAL} "
                                                       f"(set TOWERWATCH_KITTI to the folder holding training/)")

CALIB = """P0: 700 0 600 0 0 700 180 0 0 0 1 0
P1: 700 0 600 -380 0 700 180 0 0 0 1 0
P2: 700 0 600 45 0 700 180 -0.3 0 0 1 0.005
P3: 700 0 600 -335 0 700 180 2 0 0 1 0.003
R0_rect: 1 0 0 0 1 0 0 0 1
Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0
"""
CAM_HEIGHT = 1.65


def _label(cls, calib, dims, location, ry) -> str:
    obj = parse_labels(f"{cls} 0 0 0 0 0 1 1 {dims[0]} {dims[1]} {dims[2]} "
                       f"{location[0]} {location[1]} {location[2]} {ry}")[0]
    uv, _ = calib.project_rect(box3d_corners(obj))
    x1, y1 = uv.min(axis=0)
    x2, y2 = uv.max(axis=0)
    return (f"{cls} 0.00 0 0.0 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {dims[0]} {dims[1]} {dims[2]} "
            f"{location[0]} {location[1]} {location[2]} {ry}")


def make_frame(split: Path, fid: str, objects, seed: int = 0) -> None:
    """A KITTI frame: flat road 1.65 m below the camera scanned by 'LiDAR' (with 2 cm noise),
    each object's box surface scanned too, labels whose 2D boxes are the 3D boxes' projections."""
    for sub in ("calib", "label_2", "velodyne", "image_2"):
        (split / sub).mkdir(parents=True, exist_ok=True)
    (split / "calib" / f"{fid}.txt").write_text(CALIB)
    calib = parse_calib(CALIB)
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(3, 45, 120), np.linspace(-15, 15, 80))
    ground = np.column_stack([gx.ravel(), gy.ravel(), -CAM_HEIGHT + 0.02 * rng.standard_normal(gx.size)])
    lines, clouds = [], [ground]
    for cls, dims, loc, ry in objects:
        lines.append(_label(cls, calib, dims, loc, ry))
        obj = parse_labels(lines[-1])[0]
        c = box3d_corners(obj)
        w = rng.random((400, 8))
        pts = (w / w.sum(axis=1, keepdims=True)) @ c
        clouds.append(np.column_stack([pts[:, 2], -pts[:, 0], -pts[:, 1]]))
    lines.append("DontCare -1 -1 -10 503.9 169.7 590.7 190.0 -1 -1 -1 -1000 -1000 -1000 -10")
    (split / "label_2" / f"{fid}.txt").write_text("\n".join(lines) + "\n")
    velo = np.concatenate(clouds)
    velo = np.column_stack([velo, np.zeros(len(velo))]).astype("<f4")
    (split / "velodyne" / f"{fid}.bin").write_bytes(velo.tobytes())
    cv2.imwrite(str(split / "image_2" / f"{fid}.png"), np.zeros((375, 1242, 3), np.uint8))


SYNTH = [("Car", (1.53, 1.63, 3.88), (2.0, CAM_HEIGHT, 20.0), -1.57),
         ("Pedestrian", (1.76, 0.66, 0.84), (-3.0, CAM_HEIGHT, 12.0), 0.3),
         ("Cyclist", (1.74, 0.60, 1.76), (4.0, CAM_HEIGHT, 30.0), 0.0)]


def run_cli(argv, capsys) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    kitti_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["kitti", *argv])
    rc = args.func(args)
    return rc, capsys.readouterr().out


def test_synthetic_frame_json_shape_and_accuracy(tmp_path, capsys):
    make_frame(tmp_path / "training", "000001", SYNTH)
    rc, out = run_cli([str(tmp_path), "--json"], capsys)
    assert rc == 0
    doc = json.loads(out)
    for key in ("objects", "depth_median_rel_error", "sigma_coverage", "chamfer_pseudo_to_lidar"):
        assert key in doc
    assert [o["class"] for o in doc["objects"]] == ["Car", "Pedestrian", "Cyclist"]
    for o in doc["objects"]:
        assert set(o["cues"]) == {"height", "ground", "network"} and o["cues"]["network"] is None
        assert o["frame"] == "000001" and o["z_true"] == pytest.approx(o["z_true"])
        assert abs(o["z_fused"] - o["z_true"]) / o["z_true"] < 0.08, o
        assert o["sigma"] > 0 and o["lidar_points"] > 100 and o["chamfer"] >= 0
    assert doc["depth_median_rel_error"] < 0.05
    assert doc["chamfer_pseudo_to_lidar"] > 0


def test_table_output_and_broken_frames(tmp_path, capsys):
    split = tmp_path / "training"
    make_frame(split, "000001", SYNTH[:1])
    (split / "calib" / "000002.txt").write_text(CALIB)
    rc, out = run_cli([str(split)], capsys)
    assert rc == 0
    assert "Car" in out and "median |rel error|" in out
    assert "skipped 000002" in out and "missing label file" in out
    rc, _ = run_cli([str(tmp_path / "nowhere")], capsys)
    assert rc == 2


def test_lidar_on_the_objects_never_feeds_a_cue(tmp_path):
    """Moving the objects' own LiDAR returns far away changes no depth cue: LiDAR only makes
    the ground plane (and the chamfer reference). The RANSAC plane may shift by a hair because
    its sample set changes, hence a centimetre of tolerance where the returns moved by metres."""
    split = tmp_path / "training"
    make_frame(split, "000001", SYNTH)
    frame = kitti_cmd.load_frame(split, "000001")
    before, _ = kitti_cmd.evaluate_frame(frame)
    rect = frame.calib.velo_to_rect(frame.velo)
    above_ground = rect[:, 1] < CAM_HEIGHT - 0.2
    frame.velo[above_ground, :3] *= 3.0
    after, _ = kitti_cmd.evaluate_frame(frame)
    for a, b in zip(before, after):
        assert a["cues"]["height"] == b["cues"]["height"]
        assert a["cues"]["ground"] == pytest.approx(b["cues"]["ground"], abs=0.01)
        assert a["z_fused"] == pytest.approx(b["z_fused"], abs=0.01)
        assert a["chamfer"] != b["chamfer"]


def test_priors_are_class_statistics_not_label_heights():
    prior = kitti_cmd.kitti_prior("Car")
    assert (prior.height_m, prior.height_sigma_m) == (1.53, 0.14)
    assert kitti_cmd.kitti_prior("Pedestrian").height_m == 1.76
    assert kitti_cmd.kitti_prior("Tractor") is None
    off, soff = kitti_cmd.footprint_offset(1.63, 3.88)
    assert 1.63 / 2 < off < math.hypot(1.63, 3.88) / 2 and soff > 0
    assert kitti_cmd.footprint_offset(1.0, 1.0)[0] == pytest.approx(2 / math.pi * 1.0, rel=1e-3)


@needs_data
def test_real_kitti_samples(capsys):
    doc = kitti_cmd.evaluate(kitti_root())
    with capsys.disabled():
        print(f"\nKITTI GCDR from labelled boxes ({len(REAL_FRAMES)} frames, geometric cues only)")
        print(f"{'frame':<7}{'class':<12}{'z_true':>8}{'height':>14}{'ground':>14}{'fused':>14}{'err':>8}")
        for o in doc["objects"]:
            def f(z, s):
                return f"{z:.2f}±{s:.2f}" if z is not None else "-"
            print(f"{o['frame']:<7}{o['class']:<12}{o['z_true']:>8.2f}"
                  f"{f(o['cues']['height'], o['cue_sigma']['height']):>14}"
                  f"{f(o['cues']['ground'], o['cue_sigma']['ground']):>14}"
                  f"{f(o['z_fused'], o['sigma']):>14}{100 * o['rel_error']:>+7.1f}%")
        m = doc["common_mean_abs_rel_error"]
        print(f"median |rel err| {doc['depth_median_rel_error']:.3f}; mean |rel err| height "
              f"{m['height']:.3f} ground {m['ground']:.3f} fused {m['fused']:.3f}; "
              f"σ coverage {doc['sigma_coverage']:.2f} (2σ {doc['sigma2_coverage']:.2f}); "
              f"chamfer {doc['chamfer_pseudo_to_lidar']:.3f} m² "
              f"(plane at true depth {doc['chamfer_plane_at_true_depth']:.3f} m²)")
    assert doc["n_scored"] == doc["n_objects"] >= 3
    assert doc["n_common"] == doc["n_scored"]
    assert m["fused"] <= min(m["height"], m["ground"]) + 1e-12
    assert doc["depth_median_rel_error"] <= 0.10
    assert doc["sigma_coverage"] > 0.5
    assert doc["chamfer_pseudo_to_lidar"] >= doc["chamfer_plane_at_true_depth"]

"""Extrinsic calibration: PnP from far landmarks, refusals, and `towerwatch calibrate` end to end."""
from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_host import cli
from firmware_host.commands import calibrate
from firmware_host.commands.calibrate import (PointsFileError, SiteEditError, parse_points_csv,
                                              rewrite_site_text)
from pipeline.calibration import CalibrationRefused, solve_pose
from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.site import load_site_text

INTR = Intrinsics(1920, 1080, 1400.0, 1400.0, 959.5, 539.5, (-0.05, 0.01, 0.0, 0.0, 0.0))
TRUE_POSE = Pose((-15.0, -48.0, 16.0), 2.0, -2.0, 0.3)


def lattice_tower(name: str, x: float, y: float, z: float) -> dict[str, tuple[float, float, float]]:
    """Surveyable nodes of a 30 m double-circuit lattice tower on the line x = const: four feet,
    body corners at two panel levels, six cross-arm tips, six insulator lower ends, six arm roots
    and the two earth-wire peaks."""
    pts = {}
    for tag, (dx, dy) in zip(("sw", "se", "ne", "nw"), ((-1, -1), (1, -1), (1, 1), (-1, 1))):
        pts[f"{name}_foot_{tag}"] = (x + 4.0 * dx, y + 4.0 * dy, z)
        pts[f"{name}_waist1_{tag}"] = (x + 2.6 * dx, y + 2.6 * dy, z + 7.2)
        pts[f"{name}_waist2_{tag}"] = (x + 1.8 * dx, y + 1.8 * dy, z + 13.0)
    for level, (arm, h) in enumerate(((6.5, 18.7), (8.0, 22.3), (6.0, 25.9))):
        for side, s in (("l", -1), ("r", 1)):
            pts[f"{name}_arm{level}{side}"] = (x + s * arm, y, z + h)
            pts[f"{name}_ins{level}{side}"] = (x + s * arm, y, z + h - 2.5)
            pts[f"{name}_root{level}{side}"] = (x + s * 1.4, y, z + h)
    pts[f"{name}_peak_l"] = (x - 3.0, y, z + 29.5)
    pts[f"{name}_peak_r"] = (x + 3.0, y, z + 29.5)
    return pts


def span_landmarks() -> tuple[list[str], np.ndarray]:
    pts = {**lattice_tower("T1", 0.0, 0.0, 0.0), **lattice_tower("T2", 0.0, 230.0, 1.6)}
    return list(pts), np.array(list(pts.values()))


def observe(pose: Pose, site_points: np.ndarray, noise_px: float, seed: int) -> np.ndarray:
    uv, depth = Camera(INTR, pose).project(site_points)
    assert np.all(depth > 0) and Camera(INTR, pose).in_image(uv).all()
    return uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)


def rotation_error_deg(a: Pose, b: Pose) -> float:
    R = a.R_cw.T @ b.R_cw
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_scene_is_far_and_spread() -> None:
    _, pts = span_landmarks()
    r = np.linalg.norm(pts - TRUE_POSE.centre, axis=1)
    assert len(pts) == 64 and 45 < r.min() < 60 and 250 < r.max() < 300


@pytest.mark.parametrize("seed", range(6))
def test_round_trip_recovers_pose_from_noisy_far_landmarks(seed: int) -> None:
    names, pts = span_landmarks()
    uv = observe(TRUE_POSE, pts, 0.5, seed)
    res = solve_pose(uv, pts, INTR, names=names)
    err_pos = float(np.linalg.norm(res.pose.centre - TRUE_POSE.centre))
    assert rotation_error_deg(res.pose, TRUE_POSE) < 0.1
    assert err_pos < 0.05
    assert res.inliers.all() and res.warnings == ()
    assert 0.4 < res.rms_px < 1.0
    assert res.residuals_px.shape == (64,) and res.reprojected_uv.shape == (64, 2)
    np.testing.assert_allclose(res.reprojected_uv, Camera(INTR, res.pose).project(pts)[0],
                               atol=1e-6)
    sigma = float(np.linalg.norm(res.position_sigma_m))
    assert 0.005 < sigma < 0.05 and err_pos < 4 * sigma


def test_exact_observations_give_exact_pose_and_warn_below_six_points() -> None:
    names, pts = span_landmarks()
    pick = [0, 6, 20, 33, 40, 52, 63, 14]
    uv = observe(TRUE_POSE, pts[pick], 0.0, 0)
    res = solve_pose(uv, pts[pick], INTR)
    assert np.linalg.norm(res.pose.centre - TRUE_POSE.centre) < 1e-5
    assert rotation_error_deg(res.pose, TRUE_POSE) < 1e-5
    assert res.rms_px < 1e-4 and res.warnings == ()
    few = solve_pose(uv[:5], pts[pick][:5], INTR)
    assert np.linalg.norm(few.pose.centre - TRUE_POSE.centre) < 1e-3
    assert any(">= 6 recommended" in w for w in few.warnings)


def test_large_site_coordinates_stay_well_conditioned() -> None:
    names, pts = span_landmarks()
    offset = np.array([512_000.0, 4_200_000.0, 350.0])
    pose = Pose(tuple(TRUE_POSE.centre + offset), TRUE_POSE.yaw_deg, TRUE_POSE.pitch_deg,
                TRUE_POSE.roll_deg)
    uv = observe(pose, pts + offset, 0.5, 3)
    res = solve_pose(uv, pts + offset, INTR)
    assert np.linalg.norm(res.pose.centre - pose.centre) < 0.05
    assert rotation_error_deg(res.pose, pose) < 0.1


def test_outliers_rejected_by_ransac() -> None:
    names, pts = span_landmarks()
    uv = observe(TRUE_POSE, pts, 0.5, 7)
    uv[10] += (35.0, -20.0)
    uv[[40, 41]] = uv[[41, 40]] + (0.0, 0.0)
    uv[40] += (0.0, 30.0)
    res = solve_pose(uv, pts, INTR, names=names)
    assert set(np.flatnonzero(~res.inliers)) == {10, 40, 41}
    assert res.residuals_px[10] > 30 and res.rms_px < 1.0
    assert np.linalg.norm(res.pose.centre - TRUE_POSE.centre) < 0.05
    assert rotation_error_deg(res.pose, TRUE_POSE) < 0.1
    assert any("outliers" in w and names[10] in w for w in res.warnings)


@pytest.mark.parametrize("case, match", [
    ("three", r"3 point\(s\) given, at least 4"),
    ("nan", r"non-finite coordinates .* T1_waist2_sw"),
    ("duplicate", r"duplicate site points .* T1_foot_sw = T1_foot_sw\+"),
    ("collinear_site", r"site points lie \(nearly\) on one line"),
    ("collinear_image", r"image points lie \(nearly\) on one line"),
    ("outside", r"outside the 1920x1080 image: T1_foot_sw"),
    ("garbage", r"fewer than 4 of the 12 points agree"),
])
def test_degenerate_input_refused_with_reason(case: str, match: str) -> None:
    names, pts = span_landmarks()
    names, pts = names[:12], pts[:12]
    uv = observe(TRUE_POSE, pts, 0.3, 1)
    if case == "three":
        names, pts, uv = names[:3], pts[:3], uv[:3]
    elif case == "nan":
        pts = pts.copy()
        pts[2, 1] = np.nan
    elif case == "duplicate":
        names = names + ["T1_foot_sw+"]
        pts = np.vstack([pts, pts[0] + 0.002])
        uv = np.vstack([uv, uv[0] + 3.0])
    elif case == "collinear_site":
        t = np.linspace(0.0, 1.0, 12)[:, None]
        pts = np.array([0.0, 0.0, 0.0]) + t * np.array([0.0, 230.0, 20.0])
        pts[5, 0] += 0.05
        uv = Camera(INTR, TRUE_POSE).project(pts)[0]
    elif case == "collinear_image":
        level = Pose(TRUE_POSE.position, 2.0, 0.0, 0.0)
        rng = np.random.default_rng(0)
        pts = np.column_stack([rng.uniform(-20, 20, 12), rng.uniform(60, 280, 12),
                               np.full(12, TRUE_POSE.position[2])])
        uv = Camera(INTR, level).project(pts)[0]
    elif case == "outside":
        uv = uv.copy()
        uv[0, 0] = 19_200.0
    elif case == "garbage":
        uv = np.random.default_rng(5).uniform([100, 100], [1800, 1000], (12, 2))
    with pytest.raises(CalibrationRefused, match=match):
        solve_pose(uv, pts, INTR, names=names)


def test_rms_over_limit_refused_with_worst_points() -> None:
    names, pts = span_landmarks()
    uv = observe(TRUE_POSE, pts, 0.5, 2)
    uv[[3, 17, 30]] += np.array([[3.0, 0.0], [0.0, -3.2], [2.5, 2.5]])
    with pytest.raises(CalibrationRefused) as info:
        solve_pose(uv, pts, INTR, names=names, max_rms_px=0.6)
    msg = str(info.value)
    assert "exceeds the limit of 0.6 px" in msg
    assert all(names[i] in msg for i in (3, 17, 30))
    assert info.value.result is not None and info.value.result.rms_px > 0.6
    assert solve_pose(uv, pts, INTR, names=names).rms_px < 2.0


# -- the CLI ------------------------------------------------------------------------------------

SITE_TOML = """\
# Test site: a 230 m span, camera on its own pole south of T1.
site_id = "test-span"
unit_id = "cam01"
voltage_kv = 110

[camera]
width = 1920
height = 1080
fx = 1400.0
fy = 1400.0
cx = 959.5
cy = 539.5
distortion = [-0.05, 0.01, 0.0, 0.0, 0.0]

[camera.pose]   # from the installation sheet, to be replaced by calibration
position = [-14.0, -49.0, 15.0]      # metres, site frame
yaw_deg = 3.5            # azimuth of optical axis, clockwise from north
pitch_deg = -1.0   # elevation of optical axis, positive up
roll_deg = 0.0

# ground and structures below are not touched by calibration
[ground]
type = "plane"
z = 0.0

[[towers]]
id = "T1"
position = [0.0, 0.0, 0.0]
height = 29.5

[[towers]]
id = "T2"
position = [0.0, 230.0, 1.6]
height = 29.5

[[conductors]]
id = "A"
from = [-6.5, 0.0, 16.2]
to = [-6.5, 230.0, 17.8]
sag_m = 5.0
"""


def write_points(path: Path, names, uv, pts, extra: str = "") -> None:
    rows = [f"{n},{u:.3f},{v:.3f},{x:.3f},{y:.3f},{z:.3f}" for n, (u, v), (x, y, z)
            in zip(names, uv, pts)]
    path.write_text("# surveyed 2025-05-02, RTK GNSS, site frame\nname,u,v,x,y,z\n"
                    + "\n".join(rows) + "\n" + extra)


def cli_args(site: Path, points: Path, **kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    calibrate.register(parser.add_subparsers())
    argv = ["calibrate", "--site", str(site), "--points", str(points)]
    for key, value in kw.items():
        flag = "--" + key.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    return parser.parse_args(argv)


@pytest.fixture
def site_files(tmp_path: Path):
    site = tmp_path / "span.toml"
    site.write_text(SITE_TOML)
    names, pts = span_landmarks()
    points = tmp_path / "points.csv"
    write_points(points, names, observe(TRUE_POSE, pts, 0.5, 11), pts)
    return site, points


def test_cli_writes_calibrated_copy_keeping_the_operator_file(site_files, capsys) -> None:
    site, points = site_files
    assert calibrate.run(cli_args(site, points)) == 0
    out = site.with_name("span.calibrated.toml")
    assert site.read_text() == SITE_TOML
    text = out.read_text()
    printed = capsys.readouterr().out
    assert "T2_peak_r" in printed and "RMS" in printed and "change" in printed

    old_lines = SITE_TOML.splitlines()
    new_lines = text.splitlines()
    pose_keys = ("position =", "yaw_deg =", "pitch_deg =", "roll_deg =")
    kept = [line for line in old_lines if not line.startswith(pose_keys)]
    assert all(line in new_lines for line in kept)
    assert "position = [-15.0" in text or "position = [-14.9" in text
    assert "# metres, site frame" in text and "# elevation of optical axis, positive up" in text
    assert text.index("[camera.calibration]") < text.index("[ground]")

    site_new = load_site_text(text)
    pose = site_new.camera.pose
    assert np.linalg.norm(pose.centre - TRUE_POSE.centre) < 0.05
    assert rotation_error_deg(pose, TRUE_POSE) < 0.1
    cal = tomllib.loads(text)["camera"]["calibration"]
    assert cal["method"] == "solvePnPRansac+LM" and cal["points"] == 64
    assert 0.4 < cal["rms_px"] < 1.0 and cal["date"][:2] == "20"
    assert site_new.calibration["rms_px"] == cal["rms_px"]

    assert cli.main(["calibrate", "--site", str(out), "--points", str(points),
                     "--out", str(out.with_name("again.toml"))]) == 0
    again = out.with_name("again.toml").read_text()
    assert again.count("[camera.calibration]") == 1 and again.count("rms_px") == 1


def test_cli_refusal_exits_2_and_writes_nothing(site_files, capsys) -> None:
    site, points = site_files
    names, pts = span_landmarks()
    uv = observe(TRUE_POSE, pts, 2.5, 4)
    write_points(points, names, uv, pts)
    assert calibrate.run(cli_args(site, points, max_rms=1.0)) == 2
    err = capsys.readouterr().err
    assert "calibration refused" in err and "exceeds the limit of 1 px" in err
    assert sorted(p.name for p in site.parent.iterdir()) == ["points.csv", "span.toml"]

    write_points(points, names[:3], uv[:3], pts[:3])
    assert calibrate.run(cli_args(site, points)) == 2
    assert "at least 4 needed" in capsys.readouterr().err
    assert sorted(p.name for p in site.parent.iterdir()) == ["points.csv", "span.toml"]


def test_cli_never_overwrites_input_without_explicit_out_and_force(site_files, capsys) -> None:
    site, points = site_files
    assert calibrate.run(cli_args(site, points, out=site)) == 2
    assert "--force" in capsys.readouterr().err
    assert site.read_text() == SITE_TOML
    assert calibrate.run(cli_args(site, points, out=site, force=True)) == 0
    assert site.read_text() != SITE_TOML and "[camera.calibration]" in site.read_text()
    assert not list(site.parent.glob(".*.tmp"))


def test_cli_rejects_non_positive_limits(site_files, capsys) -> None:
    site, points = site_files
    with pytest.raises(SystemExit) as info:
        cli_args(site, points, max_rms=0)
    assert info.value.code == 2
    assert "expected a positive number of pixels, got '0'" in capsys.readouterr().err


def test_cli_bad_points_file_names_file_line_and_column(site_files, capsys) -> None:
    site, points = site_files
    lines = points.read_text().splitlines()
    lines[4] = lines[4].replace(lines[4].split(",")[2], "12o.5", 1)
    points.write_text("\n".join(lines) + "\n")
    assert calibrate.run(cli_args(site, points)) == 2
    err = capsys.readouterr().err
    assert f"{points}:5: column 'v'" in err and "'12o.5'" in err


def test_parse_points_csv_formats_and_errors() -> None:
    text = ("\ufeff# header comment\n\n  Name , X, Y, Z, U, V  \n"
            "T1_foot,1.5,2.5,0.25,100.0,200.0   # trailing comment\n"
            "\"T2, arm A\",3,4,5,300,400\n")
    lm = parse_points_csv(text, "p.csv")
    assert lm.names == ("T1_foot", "T2, arm A") and lm.lines == (4, 5)
    np.testing.assert_array_equal(lm.image_points, [[100, 200], [300, 400]])
    np.testing.assert_array_equal(lm.site_points, [[1.5, 2.5, 0.25], [3, 4, 5]])
    for bad, match in [
        ("u,v,x,y,z\n1,2,3,4,5\n", r"p.csv:1: header must name .*missing name"),
        ("name,u,v,x,y,z,w\n", r"p.csv:1: .*unknown 'w'"),
        ("name,u,v,x,y,z\nA,1,2,3,4\n", r"p.csv:2: expected 6 columns"),
        ("name,u,v,x,y,z\nA,1,2,3,4,nan\n", r"p.csv:2: column 'z' \(column 6\): expected a number"),
        ("name,u,v,x,y,z\nA,1,2,3,4,5\n#\nA,1,2,3,4,6\n", r"p.csv:4: .*'A' already given on line 2"),
        ("name,u,v,x,y,z\n", r"p.csv: no landmark rows"),
        ("# only a comment\n", r"p.csv: empty"),
    ]:
        with pytest.raises(PointsFileError, match=match):
            parse_points_csv(bad, "p.csv")


def test_rewrite_handles_crlf_multiline_values_and_missing_keys() -> None:
    text = ("[camera]\r\nwidth = 1920\r\n\r\n[camera.pose]\r\nposition = [\r\n  1.0,\r\n  2.0,\r\n"
            "  3.0,\r\n]\r\nyaw_deg = 10 # east of north\r\npitch_deg = -2\r\n"
            "# trailing note\r\n[ground]\r\nheights = [\r\n  [1.0],\r\n  [2.0]\r\n]\r\n"
            "[camera.calibration]\r\nrms_px = 9.0   # old\r\nmethod = \"manual\"\r\n")
    pose = Pose((4.0, 5.0, 6.25), 11.0, -2.5, -0.00001)
    cal = {"rms_px": 0.8, "points": 12, "method": "solvePnPRansac+LM", "date": "2025-05-02"}
    new = rewrite_site_text(text, pose, cal)
    assert "\n" not in new.replace("\r\n", "")
    data = tomllib.loads(new)
    assert data["camera"]["pose"] == {"position": [4.0, 5.0, 6.25], "yaw_deg": 11.0,
                                      "pitch_deg": -2.5, "roll_deg": 0.0}
    assert data["camera"]["calibration"] == {"rms_px": 0.8, "method": "solvePnPRansac+LM",
                                             "points": 12, "date": "2025-05-02"}
    assert data["ground"]["heights"] == [[1.0], [2.0]]
    assert "yaw_deg = 11.0000 # east of north\r\n" in new
    assert "rms_px = 0.800   # old\r\n" in new
    assert "roll_deg = 0.0000" in new and "-0.0000" not in new
    assert new.index("roll_deg") < new.index("# trailing note")
    with pytest.raises(SiteEditError, match=r"no \[camera.pose\] table"):
        rewrite_site_text("[camera]\npose = { position = [0, 0, 1], yaw_deg = 0, pitch_deg = 0 }\n",
                          pose, cal)


def test_yaw_written_in_the_operators_convention(tmp_path: Path) -> None:
    pose = Pose(TRUE_POSE.position, 350.0, -2.0, 0.3)
    site = tmp_path / "span.toml"
    site.write_text(SITE_TOML.replace("yaw_deg = 3.5", "yaw_deg = -9.0"))
    names, pts = span_landmarks()
    moved = pts + np.array([-8.0, 0.0, 0.0])
    points = tmp_path / "points.csv"
    uv = observe(pose, moved, 0.3, 0)
    write_points(points, names, uv, moved)
    assert calibrate.run(cli_args(site, points)) == 0
    written = tomllib.loads(site.with_name("span.calibrated.toml").read_text())
    assert written["camera"]["pose"]["yaw_deg"] == pytest.approx(-10.0, abs=0.05)

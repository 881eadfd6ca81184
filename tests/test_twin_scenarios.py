"""The shipped scenarios say what they claim (from truth alone, no rendering), and `sim` writes
recordings, contact sheets and training sets that the recording reader accepts."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.site import load_site_text
from sim import scenario as S
from sim.actors import CLASSES
from sim.cli import main as sim_main
from storage.recording import Recording
from sim.twin import Twin

REQUIRED = ["crane_breach", "crane_safe_work", "excavator_pass", "pump_truck_under_line",
            "tower_crane_slew", "dump_truck_tipping", "traffic_far", "kite_on_line", "birds_flyby",
            "night_crane_breach", "haze_excavator", "camera_bump", "empty_day", "people_under_line"]


def nearest_series(name: str, step: int = 1, cls: str | None = None) -> list[float]:
    tw = Twin(S.load(name), seed=0, size=(160, 90))
    out = []
    for i in range(0, tw.n_frames, step):
        objs = [o for o in tw.truth_at(tw.time_of(i))["objects"] if cls is None or o["class"] == cls]
        out.append(min((o["nearest"]["distance"] for o in objs), default=math.inf))
    return out


def test_every_required_scenario_ships_and_loads():
    names = [n for n, _ in S.list_scenarios()]
    assert set(REQUIRED) <= set(names)
    used = set()
    for n in names:
        sc = S.load(n)
        assert sc.description, n
        used |= {a.cls for a in sc.actors}
        load_site_text(sc.site_text, str(sc.site_path))
    assert used == set(CLASSES), f"classes no scenario uses: {set(CLASSES) - used}"


def test_crane_breach_truth_crosses_under_2_m_and_clears_again():
    d = nearest_series("crane_breach", step=3)
    assert min(d) < 2.0
    first = next(i for i, v in enumerate(d) if v < 2.0)
    last = max(i for i, v in enumerate(d) if v < 2.0)
    assert d[0] > 10.0 and d[-1] > 5.0
    assert (last - first) * 3 / 10.0 >= 1.0, "the breach lasts at least a second"


@pytest.mark.slow
def test_crane_safe_work_never_under_8_m_on_any_frame():
    assert min(nearest_series("crane_safe_work", step=1, cls="mobile_crane")) >= 8.0


def test_crane_safe_work_never_under_8_m():
    d = nearest_series("crane_safe_work", step=3, cls="mobile_crane")
    assert min(d) >= 8.0
    assert min(d) <= 14.0, "the crane works about 12 m from the line"


def test_traffic_far_stays_beyond_80_m():
    assert min(nearest_series("traffic_far", step=10)) > 80.0


def test_camera_bump_turns_the_camera_by_a_degree():
    tw = Twin(S.load("camera_bump"), seed=0, size=(160, 90))
    before = tw.camera_at(7.9).pose.yaw_deg
    after = tw.camera_at(12.0).pose.yaw_deg
    assert math.isclose(after - before, 1.0, abs_tol=1e-6)


def test_empty_day_has_no_actors_and_is_long():
    sc = S.load("empty_day")
    assert not sc.actors and sc.duration_s >= 60


def test_schedules_ease_between_keys_and_hold_outside():
    s = S.Schedule.parse([[0.0, 0.0], [10.0, 10.0]], "x")
    assert s(-1) == 0.0 and s(5.0) == pytest.approx(5.0) and s(20.0) == 10.0
    assert S.Schedule.parse(3.0, "x")(100.0) == 3.0
    p = S.Path2D(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 10.0], [20.0, 10.0, 10.0]]))
    x, y, h, travelled = p.at(15.0)
    assert (x, y) == (5.0, 10.0) and h == pytest.approx(90.0) and travelled == pytest.approx(15.0)


@pytest.mark.parametrize("bad, message", [
    ({"actors": [{"class": "tank"}]}, "class must be one of"),
    ({"actors": [{"class": "excavator", "joints": {"luff_deg": 3}}]}, "has no joint"),
    ({"actors": [{"class": "car", "path": [[0, 1]]}]}, "path rows"),
    ({"conditions": {"time_of_day": "noon"}}, "time_of_day"),
    ({"wheather": 1}, "unknown keys"),
])
def test_bad_scenarios_are_refused_with_the_reason(bad, message, site_110_text):
    data = {"name": "x", **bad}
    with pytest.raises(S.ScenarioError, match=message):
        S.from_dict(data, source="x", site_text=site_110_text)


def test_cli_lists_every_scenario(capsys):
    assert sim_main(["--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert {line.split()[0] for line in out} >= set(REQUIRED)


def test_cli_writes_a_recording_with_depth_masks_truth_and_a_preview(tmp_path, capsys):
    out = tmp_path / "rec"
    prev = tmp_path / "sheet.png"
    rc = sim_main(["crane_breach", "--out", str(out), "--frames", "3", "--size", "160x90",
                   "--with-depth", "--with-masks", "--seed", "4", "--preview", str(prev),
                   "--preview-frames", "2"])
    assert rc == 0
    rec = Recording(out)
    assert rec.finished and rec.size == (160, 90) and rec.has_depth and rec.has_masks and rec.has_truth
    assert rec.depth_unit_m == 0.01 and rec.meta["source"]["scenario"] == "crane_breach"
    frames = list(rec.frames(with_depth=True, with_masks=True))
    assert len(frames) == 3 and not rec.problems
    f = frames[-1]
    assert f.image.shape == (90, 160, 3) and f.mask.dtype == np.uint16
    assert f.truth["objects"][0]["class"] == "mobile_crane"
    assert np.nanmax(f.depth[np.isfinite(f.depth)]) <= 655.35
    site = load_site_text(rec.site_text)
    k = site.camera.intrinsics
    assert (k.width, k.height) == (160, 90) and k.fx == pytest.approx(1000.0 * 160 / 1280)
    assert prev.exists() and prev.stat().st_size < 300_000


def test_cli_refuses_unknown_scenarios_and_missing_outputs(tmp_path, capsys):
    assert sim_main(["no_such_scenario", "--out", str(tmp_path / "x")]) == 2
    assert "no scenario" in capsys.readouterr().err
    assert sim_main(["crane_breach"]) == 2
    assert sim_main([]) == 2


def test_dataset_writes_random_scenes_with_truth(tmp_path):
    assert sim_main(["--dataset", str(tmp_path / "ds"), "--count", "2", "--size", "96x54", "--seed", "3"]) == 0
    scenes = sorted((tmp_path / "ds").iterdir())
    assert len(scenes) == 2
    for s in scenes:
        rec = Recording(s)
        assert rec.finished and rec.has_depth and rec.has_masks and rec.has_truth
        f = next(rec.frames(with_depth=True, with_masks=True))
        for o in f.truth["objects"]:
            assert o["class"] in CLASSES and set(o["distances"]) and o["nearest"]["distance"] >= 0
        load_site_text(rec.site_text)


def test_register_adds_the_sim_subcommand(capsys):
    import argparse

    from sim.cli import register

    parser = argparse.ArgumentParser(prog="towerwatch")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sim", "--list"])
    assert args.func(args) == 0
    assert "crane_breach" in capsys.readouterr().out


def test_conditions_change_the_picture_as_they_should():
    from sim.scenario import Conditions
    from sim.variation import camera_offsets, post_process

    rng = np.random.default_rng(0)
    rgb = np.full((40, 60, 3), 0.5, np.float32)
    rgb[:, :, 0] = 0.8
    depth = np.full((40, 60), 20.0, np.float32)
    depth[:, 30:] = 2000.0
    night = post_process(rgb.copy(), depth, Conditions(time_of_day="night_ir", noise=0.0), rng)
    assert np.array_equal(night[..., 0], night[..., 1]) and np.array_equal(night[..., 1], night[..., 2])
    hazy = post_process(rgb.copy(), depth, Conditions(haze=0.6, noise=0.0), rng).astype(int)
    clear = post_process(rgb.copy(), depth, Conditions(haze=0.0, noise=0.0), rng).astype(int)
    # haze pulls the far half towards the pale haze colour (blue rises), hardly the near half
    assert abs(hazy[:, :30, 0] - clear[:, :30, 0]).mean() < 12
    assert (hazy[:, 30:, 0] - clear[:, 30:, 0]).mean() > 40
    noisy = post_process(rgb.copy(), depth, Conditions(noise=0.05), rng).astype(int)
    assert noisy[:, :30, 1].std() > clear[:, :30, 1].std() + 5
    sway = Conditions(sway_deg=0.1)
    angles = [camera_offsets(sway, [], t, seed=1) for t in np.linspace(0, 10, 50)]
    yaw = np.array([a[0] for a in angles])
    assert 0.0 < np.abs(yaw).max() <= 0.1 + 1e-9 and yaw.std() > 0.01


def test_generated_sites_load_and_see_their_span():
    from sim.dataset import generated_site, toml_dumps

    for i in range(8):
        data = generated_site(np.random.default_rng([9, i]))
        site = load_site_text(toml_dumps(data))           # round trip through TOML
        assert len(site.towers) == 2 and len(site.conductors) == 4
        cam = site.camera
        far = np.array(site.towers[1].position) + [0, 0, site.towers[1].height / 2]
        uv, z = cam.project(far[None])
        assert z[0] > 0 and cam.in_image(uv)[0], f"site {i}: the far tower is out of view"


def test_span_mix_places_actors_along_the_span_and_the_default_mix_stays_near():
    """SPAN_MIX's actors stand beside the whole watched span, most beyond the 120 m the default
    mix keeps to (the named scenes' hazards are mostly 120 m and more away), and in view."""
    from pipeline.site import site_from_dict
    from sim.dataset import DEFAULT_MIX, SPAN_MIX, random_scenario

    def ranges(mix, n=24):
        out = []
        for i in range(n):
            data, site_data = random_scenario(i, 4, 10, (512, 288), mix)
            site = site_from_dict(site_data)
            cam = site.camera
            for a in data["actors"]:
                p = np.array([a["path"][0][1], a["path"][0][2], 0.0])
                p[2] = site.ground.height(p[:1], p[1:2])[0]
                uv, z = cam.project(p[None])
                assert z[0] > 0 and 0 <= uv[0, 0] < cam.size[0], f"scene {i}: actor out of view"
                out.append(float(np.linalg.norm(p - cam.pose.centre)))
        return np.array(out)

    span, near = ranges(SPAN_MIX), ranges(DEFAULT_MIX)
    assert near.max() <= 120.0 + 1e-6 and near.min() >= 10.0 - 1e-6
    assert span.max() <= 450.0 + 1e-6
    assert np.mean(span > 120.0) > 0.4, f"only {np.mean(span > 120):.0%} of span-mix actors beyond 120 m"

"""The synthetic twin's truth is right: depth is the real distance to the meshes, 2-D boxes are
the mask extents, clearance is exact, ground depth lifts back onto the ground model, and the
same scenario and seed give the same bytes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.camera import Camera
from pipeline.site import load_site_text
from sim import actors as A
from sim.scenario import from_dict, load
from sim.truth import Clearance, mask_box
from sim.twin import Twin

from conftest import SITES_DIR

SITE_110 = (SITES_DIR / "span_110kv.toml").read_text()
SITE_220 = (SITES_DIR / "span_220kv.toml").read_text()
EMPTY_SCENERY = {"trees": 0, "bushes": 0, "buildings": 0, "clouds": 0.3}


def scenario(actors, site_text=SITE_110, size=(480, 270), **extra):
    data = {"name": "t", "fps": 10.0, "duration_s": 1.0, "size": list(size),
            "scenery": dict(EMPTY_SCENERY), "actors": actors, **extra}
    return from_dict(data, source="test", site_text=site_text)


def raycast(origin, dirs, tris):
    """Distance along each unit ray (N, 3) to the nearest triangle (M, 3, 3); inf on a miss
    (Möller–Trumbore, both faces)."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    best = np.full(len(dirs), np.inf)
    for s in range(0, len(dirs), 256):
        d = dirs[s:s + 256, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("ntk,tk->nt", p, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = origin - v0
        u = np.einsum("ntk,tk->nt", p, tv) * inv
        q = np.cross(tv, e1)
        v = np.einsum("nk,tk->nt", d[:, 0, :], q) * inv
        t = np.einsum("tk,tk->t", e2, q)[None] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        best[s:s + 256] = np.where(hit, t, np.inf).min(axis=1)
    return best


# (class, x, y, heading, joints, altitude): each about 30-60 m from the 110 kV camera, in view
PLACEMENTS = [
    ("mobile_crane", -22.0, -40.0, 60.0, {"luff_deg": 40.0, "boom_length_m": 16.0, "slew_deg": 30.0}, None),
    ("excavator", -25.0, -55.0, 120.0, {"boom_deg": 40.0, "slew_deg": -40.0}, None),
    ("pump_truck", -20.0, -35.0, 80.0, {"fold1_deg": 35.0, "fold2_deg": -60.0, "fold3_deg": 40.0,
                                        "fold4_deg": -50.0}, None),
    ("dump_truck", -28.0, -60.0, 200.0, {"tip_deg": 40.0}, None),
    ("tower_crane", -30.0, -25.0, 0.0, {"mast_m": 22.0, "jib_m": 30.0, "slew_deg": 20.0}, None),
    ("person", -24.0, -58.0, 45.0, {"walk": 0.3}, None),
    ("car", -24.0, -60.0, 100.0, {}, None),
    ("kite", -26.0, -62.0, 90.0, {"string_m": 8.0}, 8.5),
    ("balloon", -27.0, -63.0, 0.0, {}, 9.0),
    ("bird", -28.5, -70.0, 70.0, {"flap": 0.2}, 9.3),
]


@pytest.fixture(scope="module")
def rendered():
    """One frame per class, rendered without other scenery; also each actor's placed geometry."""
    out = {}
    for cls, x, y, h, joints, alt in PLACEMENTS:
        a = {"class": cls, "id": 7, "path": [[0.0, x, y, h]], "joints": joints}
        if alt is not None:
            a["altitude_m"] = alt
        tw = Twin(scenario([a]), seed=1)
        f = tw.render(0)
        placed = tw.actors_at(0.0)[0]
        out[cls] = (tw, f, placed)
    return out


@pytest.mark.parametrize("cls", [p[0] for p in PLACEMENTS])
def test_depth_at_mask_pixels_is_the_ray_distance_to_the_mesh(rendered, cls):
    tw, f, placed = rendered[cls]
    ys, xs = np.nonzero(f.ids == 7)
    assert ys.size >= 20, f"{cls} covers only {ys.size} pixels"
    cam = tw.camera_at(0.0)
    # pixels a thin line of the actor (rope, kite string, lattice lacing) touches carry the line's
    # depth, not the mesh's: leave them out
    r, _ = tw._static_for(cam)
    on_line = r.line_coverage(placed.geom.lines) > 0 if placed.geom.lines.n else np.zeros_like(f.ids, bool)
    mesh_px = ~on_line[ys, xs]
    assert mesh_px.mean() > 0.3, f"{cls}: too few mesh pixels"
    ys, xs = ys[mesh_px], xs[mesh_px]
    tris = placed.geom.mesh.vertices[placed.geom.mesh.faces]
    depth = f.depth[ys, xs].astype(float)
    fwd = cam.pose.R_cw[:, 2]

    def rel_error(du, dv):
        origin, dirs = cam.rays(np.column_stack([xs + du, ys + dv]).astype(float))
        planar = raycast(origin, dirs, tris) * (dirs @ fwd)
        with np.errstate(invalid="ignore"):
            return np.abs(depth - planar) / planar

    rel = rel_error(0.0, 0.0)
    assert np.isfinite(rel).mean() > 0.99, f"{cls}: mask pixels whose ray misses the mesh"
    # silhouette pixels: the raster's face edges are straight in the distorted image, the true
    # edges slightly curved, so a pixel centre within 0.1 px of an edge may see the part behind
    worst = np.where(np.isfinite(rel), rel, np.inf)
    for du, dv in ((0.1, 0), (-0.1, 0), (0, 0.1), (0, -0.1)):
        bad = worst > 0.01
        if not bad.any():
            break
        worst[bad] = np.minimum(worst[bad], np.nan_to_num(rel_error(du, dv)[bad], nan=np.inf))
    edge = int(np.sum(rel[np.isfinite(rel)] > 0.01))
    assert np.max(worst) <= 0.01, f"{cls}: worst depth error {np.max(worst):.3%}"
    assert np.median(rel[np.isfinite(rel)]) < 1e-4
    assert edge <= max(2, 0.002 * len(rel)), f"{cls}: {edge} silhouette pixels needed the 0.1 px tolerance"


@pytest.mark.parametrize("cls", [p[0] for p in PLACEMENTS])
def test_box2d_is_the_mask_extent(rendered, cls):
    tw, f, placed = rendered[cls]
    obj = f.truth["objects"][0]
    ys, xs = np.nonzero(f.ids == 7)
    assert obj["visible"] is True
    assert obj["box2d"] == [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
    assert obj["pixels"] == ys.size
    assert obj["class"] == cls


def test_occluded_or_off_image_actor_is_marked_invisible():
    tw = Twin(scenario([{"class": "car", "id": 3, "path": [[0.0, 300.0, -300.0, 0.0]]}]), seed=0)
    obj = tw.render(0).truth["objects"][0]
    assert obj["visible"] is False and obj["box2d"] is None and obj["pixels"] == 0
    assert mask_box(np.zeros((4, 4), np.uint16), 1) == (None, 0, False)


def _straight_wire_site(x0: float, z: float) -> str:
    head = SITE_110.split("[[towers]]")[0]
    return head + f"""
[[towers]]
id = "S"
position = [{x0 + 40.0}, -100.0, 0.0]
height = 20.0

[[towers]]
id = "N"
position = [{x0 + 40.0}, 100.0, 1.0]
height = 20.0

[[conductors]]
id = "W"
from = [{x0}, -100.0, {z}]
to = [{x0}, 100.0, {z}]
catenary_c = 1000000.0
"""


@pytest.mark.parametrize("offset", [0.5, 1.7, 4.0])
def test_boom_tip_at_a_known_offset_below_a_conductor(offset):
    style = A.style_for("mobile_crane", np.random.default_rng(0), 0)
    joints = {"luff_deg": 60.0, "boom_length_m": 20.0, "slew_deg": 0.0, "hook_drop_m": 2.0}
    g0 = A.place(A.build("mobile_crane", joints, style), 0.0, 0.0, 0.0, 90.0, 1)
    head_top = g0.keypoints["boom_tip"][2] + 0.45          # the boom head box is 0.9 m tall
    assert np.isclose(g0.mesh.vertices[:, 2].max(), head_top)
    x0 = 12.0
    # a level wire with 5 mm of sag, directly over the boom head
    site0 = load_site_text(_straight_wire_site(x0, 30.0))
    sag_mid = 30.0 - site0.conductors[0].curve.z_at(100.0)
    site = load_site_text(_straight_wire_site(x0, head_top + offset + sag_mid))
    wire_mid = site.conductors[0].curve.z_at(100.0)
    assert np.isclose(wire_mid - head_top, offset, atol=1e-6)
    tip = g0.keypoints["boom_tip"]
    g = A.place(A.build("mobile_crane", joints, style), x0 - tip[0], -tip[1], 0.0, 90.0, 1)
    cl = Clearance(site, {c.id: c.curve for c in site.conductors})
    d = cl.distances(g)
    assert abs(d["distances"]["W"] - offset) <= 0.01
    assert d["nearest"]["element"] == "W"
    assert np.allclose(d["nearest"]["point_object"][:2], [x0, 0.0], atol=0.5)


@pytest.mark.parametrize("site_text", [SITE_110, SITE_220], ids=["plane", "heightmap"])
def test_ground_depth_lifts_back_onto_the_ground_model(site_text):
    tw = Twin(scenario([], site_text=site_text, size=(320, 180)), seed=2)
    f = tw.render(0)
    cam = tw.camera_at(0.0)
    _, layer = tw._static_for(cam)
    ground = layer.ground & np.isfinite(f.depth) & (f.depth < 2000)
    assert ground.mean() > 0.3
    ys, xs = np.nonzero(ground)
    P = cam.unproject(np.column_stack([xs, ys]).astype(float), f.depth[ys, xs].astype(float))
    err = np.abs(P[:, 2] - tw.site.ground.height(P[:, 0], P[:, 1]))
    near = np.linalg.norm(P - cam.pose.centre, axis=1) < 600
    assert np.max(err[near]) <= 0.05, f"worst {np.max(err[near]):.3f} m"


def test_conductors_stay_visible_at_distance():
    tw = Twin(scenario([], size=(640, 360)), seed=0)
    f = tw.render(0)
    cam = tw.camera_at(0.0)
    curve = tw.scene.curves["C"]
    pts = curve.points(np.linspace(200.0, 300.0, 40))     # 300-400 m from the camera
    uv, _ = cam.project(pts)
    grey = f.image.astype(float).mean(axis=2)
    darker = 0
    for u, v in uv:
        iu, iv = int(round(u)), int(round(v))
        if 3 <= iv < 357 and 0 <= iu < 640:
            on = grey[iv - 1:iv + 2, iu].min()
            off = np.median(np.r_[grey[iv - 6:iv - 3, iu], grey[iv + 4:iv + 7, iu]])
            darker += on < off - 6
    assert darker >= 25, f"the wire shows in only {darker}/40 columns"


def _frame_bytes(frame):
    return frame.image.tobytes(), frame.depth.tobytes(), frame.ids.tobytes(), json.dumps(frame.truth, sort_keys=True)


def test_same_scenario_and_seed_give_identical_frames_and_truth(tmp_path):
    a = Twin(load("crane_breach"), seed=5, size=(240, 135))
    b = Twin(load("crane_breach"), seed=5, size=(240, 135))
    for i in (150, 345):
        assert _frame_bytes(a.render(i)) == _frame_bytes(b.render(i))
    c = Twin(load("crane_breach"), seed=6, size=(240, 135))
    assert c.render(345).image.tobytes() != a.render(345).image.tobytes()
    for name in ("r1", "r2"):
        Twin(load("crane_breach"), seed=5, size=(160, 90)).write(tmp_path / name, frames=3, with_depth=True,
                                                                  with_masks=True)
    for rel in ("truth.jsonl", "frames.jsonl", "frames/000003.jpg", "depth/000003.png", "masks/000003.png",
                "site.toml"):
        assert (tmp_path / "r1" / rel).read_bytes() == (tmp_path / "r2" / rel).read_bytes(), rel


def test_distances_cover_every_element_and_nearest_is_their_minimum(rendered):
    tw, f, _ = rendered["mobile_crane"]
    obj = f.truth["objects"][0]
    ids = {c.id for c in tw.site.conductors} | {t.id for t in tw.site.towers} | {k.name for k in tw.site.keepouts}
    assert set(obj["distances"]) == ids
    n = obj["nearest"]
    assert n["distance"] == min(obj["distances"].values())
    assert obj["distances"][n["element"]] == n["distance"]
    assert set(obj["keypoints"]) >= {"boom_tip", "hook", "top"}
    assert len(obj["box3d"]["size"]) == 3
    # docs/recording.md: yaw counter-clockwise from east; the crane was placed at compass 60
    assert obj["box3d"]["yaw_deg"] == pytest.approx(30.0)


def test_occlusion_counts_what_hides_an_actor():
    # a car parked just behind a dump truck, on the same line of sight
    near = {"class": "dump_truck", "id": 1, "path": [[0.0, -24.0, -50.0, 90.0]]}
    far = {"class": "car", "id": 2, "path": [[0.0, -22.8, -42.0, 90.0]]}
    tw = Twin(scenario([near, far]), seed=0)
    objs = {o["id"]: o for o in tw.render(0).truth["objects"]}
    assert objs[1]["occlusion"] == 0.0
    assert objs[2]["occlusion"] > 0.2


def test_swaying_camera_resamples_the_scene_with_exact_ground_depth():
    from sim.raster import Rasterizer

    sc = scenario([], size=(320, 180), conditions={"sway_deg": 0.15, "sway_hz": 0.5})
    tw = Twin(sc, seed=3)
    cam = tw.camera_at(1.3)
    assert abs(cam.pose.yaw_deg - tw.site.camera.pose.yaw_deg) > 0.01
    r = Rasterizer(cam)
    warped = tw._warped_static(r)
    full = tw.scene.render(r, tw.light, tw.sky)
    assert warped is not None
    g = warped.ground & np.isfinite(warped.fb.depth)
    ys, xs = np.nonzero(g)
    P = cam.unproject(np.column_stack([xs, ys]).astype(float), warped.fb.depth[ys, xs].astype(float))
    assert np.max(np.abs(P[:, 2] - tw.site.ground.height(P[:, 0], P[:, 1]))) <= 0.05
    assert (warped.ground == full.ground).mean() > 0.99
    assert np.abs(warped.fb.rgb - full.fb.rgb).mean() < 0.02

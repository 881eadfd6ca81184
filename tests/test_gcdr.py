"""GCDR: each cue recovers a known depth, outliers are dropped, fusion narrows σ, bad input is a
reason and never an exception."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.gcdr import (DEFAULT_DSF, ClassPrior, Cue, DistanceSensitivity, GcdrResult, fuse,
                           ground_contacts, ground_cue, height_cue, network_cue, refine,
                           rescale_depth, rescale_points)
from pipeline.ground import PlaneGround

INTR = Intrinsics(1280, 720, 1000.0, 1000.0, 639.5, 359.5)
CAM = Camera(INTR, Pose((0.0, 0.0, 1.6), 0.0, 0.0, 0.0))
GROUND = PlaneGround()
H_OBJ = 1.8
PRIOR = ClassPrior(1.8, 0.1)


def standing_box(depth: float, height: float = H_OBJ, half_width: float = 0.3, x: float = 0.5):
    """2D box of a thin upright object of `height` standing on the ground at planar `depth`."""
    pts = np.array([[x - half_width, depth, 0.0], [x + half_width, depth, height]])
    uv, _ = CAM.project(pts)
    return (float(uv[0, 0]), float(uv[1, 1]), float(uv[1, 0]), float(uv[0, 1]))


def test_each_cue_recovers_a_known_depth():
    box = standing_box(20.0)
    h = height_cue(box, INTR, PRIOR.height_m, PRIOR.height_sigma_m)
    g = ground_cue(box, CAM, GROUND)
    rng = np.random.default_rng(0)
    n = network_cue(20.0 * (1 + 0.01 * rng.standard_normal(400)), anchor_residual=0.03)
    for cue in (h, g, n):
        assert cue.valid, cue.reason
        assert cue.z == pytest.approx(20.0, rel=0.01), cue
        assert cue.b > 0 and cue.variance == pytest.approx(2 * cue.b ** 2)
    assert h.sigma == pytest.approx(20.0 * math.hypot(0.1 / 1.8, math.sqrt(2) * 1.5 / 90.0), rel=1e-6)


def test_height_cue_is_exact_for_a_pitched_camera():
    cam = Camera(INTR, Pose((0.0, 0.0, 12.0), 0.0, -15.0, 0.0))
    for v in (450.0, 650.0):
        base = GROUND.intersect(*cam.rays(np.array([[700.0, v]])))[0]
        pts = np.array([base - (0.3, 0, 0), base + (0.3, 0, 0), base + (0, 0, H_OBJ)])
        uv, z = cam.project(pts)
        box = (uv[0, 0], uv[2, 1], uv[1, 0], uv[0, 1])
        exact = height_cue(box, cam, H_OBJ, 0.1)
        paraxial = height_cue(box, INTR, H_OBJ, 0.1)
        assert exact.z == pytest.approx(z[0], rel=1e-3)
        assert abs(paraxial.z / z[0] - 1) > 0.02
        assert exact.sigma / exact.z == pytest.approx(paraxial.sigma / paraxial.z)
        g = ground_cue(box, cam, GROUND)
        assert g.z == pytest.approx(z[0], rel=1e-3)


def test_fused_sigma_is_smaller_than_every_cue_and_z_is_between():
    box = standing_box(30.0)
    res = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 30.4),
                 anchor_residual=0.04)
    assert res.ok and sorted(res.used) == ["ground", "height", "network"] and not res.dropped
    assert all(res.sigma < c.sigma for c in res.cues.values())
    zs = [c.z for c in res.cues.values()]
    assert min(zs) <= res.z <= max(zs)
    assert res.z == pytest.approx(30.0, rel=0.01)
    assert res.b == pytest.approx(res.sigma / math.sqrt(2))


def test_corrupted_cue_is_dropped_by_the_3_sigma_rule():
    box = standing_box(25.0)
    res = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 40.0),
                 anchor_residual=0.03)
    assert "network" in res.dropped and "disagrees" in res.dropped["network"]
    assert sorted(res.used) == ["ground", "height"]
    assert res.z == pytest.approx(25.0, rel=0.01)
    clean = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 25.2),
                   anchor_residual=0.03)
    assert clean.dropped == {} and len(clean.used) == 3


def test_of_two_disagreeing_cues_the_less_certain_goes():
    res = fuse([Cue("a", 10.0, 0.1, True), Cue("b", 20.0, 0.5, True)])
    assert res.used == ["a"] and "b" in res.dropped and res.z == 10.0
    assert res.sigma == pytest.approx(math.sqrt(2) * 0.1)


def test_disagreement_below_the_limit_widens_sigma():
    a, b = Cue("a", 10.0, 0.5, True), Cue("b", 12.0, 0.5, True)
    inflated, plain = fuse([a, b]), fuse([a, b], inflate=False)
    assert inflated.used == ["a", "b"] and inflated.z == pytest.approx(11.0)
    assert plain.sigma == pytest.approx(0.5)
    assert inflated.sigma == pytest.approx(1.0)
    agree = fuse([a, Cue("b", 10.2, 0.5, True)])
    assert agree.sigma == pytest.approx(0.5)


def test_dsf_grows_sigma_with_depth():
    rel = [network_cue(np.full(200, z), anchor_residual=0.03).sigma / z
           for z in (5.0, 15.0, 30.0, 60.0, 120.0, 300.0)]
    assert all(b > a for a, b in zip(rel, rel[1:])), rel
    assert rel[0] == pytest.approx(0.03, rel=1e-6)
    flat = DistanceSensitivity(edges=(10.0,), factors=(1.0, 1.0))
    assert network_cue(np.full(200, 300.0), anchor_residual=0.03, dsf=flat).sigma == pytest.approx(9.0)
    assert DEFAULT_DSF.factor(5.0) == 1.0 and DEFAULT_DSF.factor(1000.0) == DEFAULT_DSF.factors[-1]
    with pytest.raises(ValueError, match="len"):
        DistanceSensitivity(edges=(10.0, 20.0), factors=(1.0, 2.0))
    with pytest.raises(ValueError, match="increasing"):
        DistanceSensitivity(edges=(20.0, 10.0), factors=(1.0, 2.0, 3.0))


def test_ground_cue_widens_with_range():
    near, far = ground_cue(standing_box(10.0), CAM, GROUND), ground_cue(standing_box(80.0), CAM, GROUND)
    assert near.valid and far.valid
    assert far.sigma / far.z > 2 * near.sigma / near.z
    raw = ground_cue(standing_box(10.0), CAM, GROUND, contact_offset_m=0.5, contact_offset_sigma_m=0.2)
    assert raw.z == pytest.approx(near.z + 0.5) and raw.sigma > near.sigma


def test_a_frames_ground_contacts_cast_together_are_each_boxs_own():
    """Perception casts the ground-contact rays of a frame's boxes in one call; each box's cue is
    the one it gets alone, with a lens, a tilted camera and boxes at every range, including boxes
    whose rays miss the ground (above the horizon) and one past the image."""
    cam = Camera(Intrinsics(640, 360, 500.0, 500.0, 319.5, 179.5, (-0.08, 0.02, 0.0, 0.0, 0.0)),
                 Pose((0.0, 0.0, 10.0), 0.0, -4.0, 1.0))
    rng = np.random.default_rng(3)
    boxes = [(float(x), float(y), float(x + w), float(y + h))
             for x, y, w, h in zip(rng.uniform(-20, 620, 40), rng.uniform(0, 350, 40),
                                   rng.uniform(1, 60, 40), rng.uniform(1, 60, 40))]
    together = ground_contacts(boxes, cam, GROUND)
    assert ground_contacts(boxes, cam, None) == [None] * len(boxes) and ground_contacts([], cam, GROUND) == []
    missed = 0
    for box, contact in zip(boxes, together):
        (z, z_low), (z1, z_low1) = contact, ground_contacts([box], cam, GROUND)[0]
        np.testing.assert_allclose(z, z1, rtol=1e-12)
        np.testing.assert_allclose(z_low, z_low1, rtol=1e-12)
        a, b = ground_cue(box, cam, GROUND, contact=contact), ground_cue(box, cam, GROUND)
        assert (a.valid, a.reason) == (b.valid, b.reason)
        assert a.z == pytest.approx(b.z, rel=1e-12, nan_ok=True) and a.sigma == pytest.approx(b.sigma, rel=1e-12, nan_ok=True)
        missed += not b.valid
    assert 0 < missed < len(boxes)


def test_height_head_uses_the_gupnet_log_variance():
    box = standing_box(20.0)
    sigma_h = 0.05
    cue = height_cue(box, INTR, 1.8, log_var=math.log(sigma_h ** 2), pixel_sigma=0.0)
    h_px = box[3] - box[1]
    assert cue.z == pytest.approx(1000.0 * 1.8 / h_px)
    assert cue.sigma == pytest.approx(1000.0 * sigma_h / h_px, rel=1e-9)
    assert not height_cue(box, INTR, 1.8, log_var=math.nan).valid


def test_height_prior_false_uses_ground_and_network():
    crane = ClassPrior(height_prior=False)
    res = refine(standing_box(40.0), CAM, prior=crane, ground=GROUND, fg_depth=np.full(50, 40.0))
    assert res.dropped["height"] == "class has height_prior = false"
    assert sorted(res.used) == ["ground", "network"]


@pytest.mark.parametrize("depth", [None, np.array([]), np.full(100, np.nan), np.full(100, np.inf),
                                   np.array([np.nan, 3.0, -1.0, np.inf]), np.zeros((4, 4))])
def test_bad_network_depth_drops_the_cue_with_a_reason(depth):
    cue = network_cue(depth)
    assert not cue.valid and cue.reason and math.isnan(cue.z)
    res = refine(standing_box(20.0), CAM, prior=PRIOR, ground=GROUND, fg_depth=depth)
    assert res.ok and "network" in res.dropped and sorted(res.used) == ["ground", "height"]


def test_no_cue_at_all_is_a_defined_result():
    empty = fuse([])
    assert isinstance(empty, GcdrResult) and not empty.ok and empty.reason == "no valid depth cue"
    assert empty.used == [] and math.isnan(empty.sigma)
    res = refine(standing_box(20.0), CAM)
    assert not res.ok and set(res.dropped) == {"height", "ground", "network"}
    assert res.as_dict()["z"] is None


def test_non_finite_cue_marked_valid_is_still_dropped():
    res = fuse([Cue("a", math.nan, 1.0, True), Cue("b", 5.0, math.inf, True), Cue("c", 7.0, 0.2, True)])
    assert res.used == ["c"] and set(res.dropped) == {"a", "b"}


@pytest.mark.parametrize("box", [(600, 300, 600.5, 300.5), (600, 300, 600, 300), (700, 300, 600, 400),
                                 (np.nan, 1, 2, 3), (2000, 10, 2100, 50), (1, 2, 3)])
def test_unusable_boxes_skip_the_object_with_a_reason(box):
    res = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(50, 20.0))
    assert not res.ok and res.reason.startswith("object skipped")
    assert set(res.dropped) == {"height", "ground", "network"}
    assert not height_cue(box, INTR, 1.8, 0.1).valid
    assert not ground_cue(box, CAM, GROUND).valid


def test_a_person_a_few_pixels_wide_is_still_ranged_by_ground_contact():
    """At 640x360 a person 100 m away is 2 x 6 px: too small for a useful height cue, but its
    ground contact still ranges it (the pixel quantisation is in σ)."""
    box = (640.0, 400.0, 642.0, 403.0)
    res = refine(box, CAM, prior=PRIOR, ground=GROUND)
    assert res.ok and "ground" in res.used
    assert not res.cues["height"].valid and "height cue needs" in res.cues["height"].reason


def test_an_airborne_class_has_no_ground_cue():
    box = (640.0, 500.0, 660.0, 520.0)
    assert refine(box, CAM, prior=PRIOR, ground=GROUND).cues["ground"].valid
    kite = ClassPrior(height_prior=False, ground_contact=False)
    res = refine(box, CAM, prior=kite, ground=GROUND, fg_depth=np.full(50, 40.0))
    assert not res.cues["ground"].valid and "airborne" in res.cues["ground"].reason
    assert res.used == ["network"]


def test_border_boxes_drop_the_truncated_cues():
    top = (500.0, 0.0, 560.0, 400.0)
    bottom = (500.0, 300.0, 560.0, 719.5)
    assert "top image border" in height_cue(top, INTR, 1.8, 0.1).reason
    assert ground_cue(top, CAM, GROUND).valid
    assert "bottom image border" in height_cue(bottom, INTR, 1.8, 0.1).reason
    assert "bottom image border" in ground_cue(bottom, CAM, GROUND).reason
    res = refine(bottom, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(50, 5.0))
    assert res.ok and res.used == ["network"]


def test_ground_cue_misses_occlusion_and_horizon():
    above = (600.0, 100.0, 640.0, 300.0)
    assert "misses the ground" in ground_cue(above, CAM, GROUND).reason
    at_horizon = (600.0, 300.0, 640.0, 359.6)
    assert not ground_cue(at_horizon, CAM, GROUND).valid
    assert "occluded" in ground_cue(standing_box(20.0), CAM, GROUND, bottom_occluded=True).reason
    assert ground_cue(standing_box(20.0), CAM, None).reason == "no ground model"
    below_ground = PlaneGround(point=(0.0, 0.0, 5.0))
    assert not ground_cue(standing_box(20.0), CAM, below_ground).valid


def test_rescale_points_moves_along_rays_to_the_fused_median():
    rng = np.random.default_rng(1)
    pc = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), rng.uniform(9, 11, 200)])
    out, scale = rescale_points(pc, 15.0)
    assert np.median(out[:, 2]) == pytest.approx(15.0)
    cos = np.einsum("ij,ij->i", pc, out) / np.linalg.norm(pc, axis=1) / np.linalg.norm(out, axis=1)
    assert np.allclose(cos, 1.0) and scale == pytest.approx(15.0 / np.median(pc[:, 2]))
    site = CAM.camera_to_world(pc)
    out_site, s2 = rescale_points(site, 15.0, camera=CAM)
    assert s2 == pytest.approx(scale)
    np.testing.assert_allclose(CAM.world_to_camera(out_site), out, atol=1e-9)
    same, nan_scale = rescale_points(pc, math.nan)
    assert math.isnan(nan_scale) and np.array_equal(same, pc)
    assert math.isnan(rescale_points(np.empty((0, 3)), 10.0)[1])
    d, k = rescale_depth(np.array([1.0, 2.0, np.nan, 3.0]), 4.0)
    assert k == pytest.approx(2.0) and np.nanmedian(d) == pytest.approx(4.0)


def test_anchor_lift_refine_chain_on_a_site():
    """Background depth → relative inverse depth with a person in it → anchor outside the box →
    lift the foreground → three cues → fused depth → points re-scaled to it."""
    from pipeline.anchoring import anchor, background_depth
    from pipeline.lifting import lift
    from pipeline.site import load_site_text
    from conftest import SITES_DIR

    site = load_site_text((SITES_DIR / "span_110kv.toml").read_text())
    cam = Camera(site.camera.intrinsics.scaled(640, 360), site.camera.pose)
    bg = background_depth(site, cam)
    foot = site.ground.intersect(*cam.rays(np.array([[330.0, 300.0]])))[0]
    corners = np.array([foot + (dx, dy, dz) for dx in (-0.3, 0.3) for dy in (-0.2, 0.2)
                        for dz in (0.0, 1.8)])
    uv, z = cam.project(corners)
    box = (*uv.min(axis=0), *uv.max(axis=0))
    z_true = float(cam.world_to_camera(foot[None])[0, 2])
    depth = bg.copy()
    inside = np.zeros(bg.shape, bool)
    inside[math.ceil(box[1]):math.floor(box[3]) + 1, math.ceil(box[0]):math.floor(box[2]) + 1] = True
    depth[inside] = z_true
    rng = np.random.default_rng(0)
    rel = np.where(np.isfinite(depth), (1.0 / depth + 0.002) / 3.0, 0.0)
    rel *= 1 + 0.005 * rng.standard_normal(rel.shape)
    anch = anchor(rel, bg, [box])
    assert anch.ok, anch.reason
    lifted = lift(box, anch.metric_depth, cam, bg, n_points=128)
    assert lifted.ok and lifted.n_foreground > 0.6 * inside.sum(), "feet merge into the ground"
    assert np.all(inside[lifted.uv[:, 1].astype(int), lifted.uv[:, 0].astype(int)])
    res = refine(box, cam, prior=ClassPrior(1.8, 0.1), ground=site.ground, fg_depth=lifted.depth,
                 anchor_residual=anch.residual)
    assert res.ok and sorted(res.used) == ["ground", "height", "network"], res.dropped
    assert res.z == pytest.approx(z_true, rel=0.02)
    pts, scale = rescale_points(lifted.points, res.z, camera=cam)
    assert np.median(cam.world_to_camera(pts)[:, 2]) == pytest.approx(res.z)
    assert math.isfinite(scale)


def test_far_tail_points_come_back_to_the_object_and_keep_their_pixels():
    from pipeline.gcdr import FAR_TAIL_SPAN, gate_far_tail
    z = 100.0
    box = (300.0, 200.0, 340.0, 260.0)                     # 40 x 60 px
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(300, 340, 60), rng.uniform(200, 260, 60)])
    depth = np.full(60, z)
    depth[:20] = rng.uniform(90.0, 110.0, 20)              # the object's own relief
    depth[20:30] = rng.uniform(60.0, 80.0, 10)             # nearer: left alone
    depth[30:45] = rng.uniform(400.0, 1400.0, 15)          # a smear towards the sky
    pts = CAM.unproject(uv, depth)
    side = max(40 / INTR.fx, 60 / INTR.fy) * z
    out, moved = gate_far_tail(pts, z, box, CAM)
    assert moved == 15
    back, _ = CAM.project(out)
    assert np.allclose(back, uv, atol=1e-6)                # same pixels
    new_depth = np.asarray(out - np.asarray(CAM.pose.centre)) @ CAM.pose.R_cw[:, 2]
    assert np.allclose(new_depth[30:45], z)
    assert np.allclose(out[:30], pts[:30]) and np.allclose(out[45:], pts[45:])
    # a point just inside the allowed span is real relief and stays
    edge = CAM.unproject(uv[:1], np.array([z + FAR_TAIL_SPAN * side - 0.1]))
    assert gate_far_tail(edge, z, box, CAM)[1] == 0
    beyond = CAM.unproject(uv[:1], np.array([z + FAR_TAIL_SPAN * side + 0.1]))
    assert gate_far_tail(beyond, z, box, CAM)[1] == 1          # the object's extent, whatever its σ
    assert gate_far_tail(pts, math.nan, box, CAM)[1] == 0
    # a class that cannot reach that far behind itself is bounded by its reach instead
    reach = 0.5 * FAR_TAIL_SPAN * side
    within = CAM.unproject(uv[:2], np.array([z + reach - 0.1, z + reach + 0.1]))
    out, moved = gate_far_tail(within, z, box, CAM, max_behind_m=reach)
    assert moved == 1 and np.allclose(out[0], within[0])


# -- issue 13: truncated boxes and cues that disagree beyond reason ------------------------------
def test_truncated_box_is_flagged_uses_only_valid_cues_and_grows_sigma():
    depth = 12.0
    x1, y1, x2, y2 = standing_box(depth)
    fg = np.full(200, depth)
    whole = refine((x1, y1, x2, y2), CAM, prior=PRIOR, ground=GROUND, fg_depth=fg)
    assert whole.truncated == () and sorted(whole.used) == ["ground", "height", "network"]
    left = refine((0.0, y1, x2, y2), CAM, prior=PRIOR, ground=GROUND, fg_depth=fg)
    assert left.truncated == ("left",) and left.ok
    assert left.sigma >= math.hypot(whole.sigma, 0.05 * left.z) * 0.999   # grown by 5 % of z
    bottom = refine((x1, y1, x2, 719.5), CAM, prior=PRIOR, ground=GROUND, fg_depth=fg)
    assert bottom.truncated == ("bottom",) and bottom.used == ["network"]
    assert "ground" in bottom.dropped and "height" in bottom.dropped
    gone = refine((x1, 0.0, x2, 719.5), CAM, prior=ClassPrior(height_prior=False), ground=GROUND)
    assert not gone.ok and gone.truncated == ("top", "bottom") and "image border" in gone.reason
    assert bottom.as_dict()["truncated"] == ["bottom"]


def test_cues_that_disagree_beyond_reason_are_a_conflict():
    box = standing_box(10.0)
    agree = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(200, 10.3))
    assert agree.conflict == ""
    res = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(200, 35.0))
    assert "disagree beyond reason" in res.conflict and res.ok
    assert "network" in res.dropped and res.z == pytest.approx(10.0, rel=0.05)  # 3σ rule still fuses
    assert res.as_dict()["conflict"] == res.conflict


def test_a_rigid_object_is_never_deeper_than_its_size():
    """Points of a small rigid object smeared over 25 m of depth are clamped along their rays to
    ±half_extent of the fused depth; their pixels do not move."""
    from pipeline.gcdr import bound_rigid_depth
    rng = np.random.default_rng(3)
    uv = np.column_stack([rng.uniform(300, 340, 200), rng.uniform(200, 220, 200)])
    depth = rng.uniform(70.0, 95.0, 200)
    pts = CAM.unproject(uv, depth)
    out, moved = bound_rigid_depth(pts, 78.0, 2.25, CAM)
    uv2, z2 = CAM.project(out)
    assert np.all((z2 >= 78.0 - 2.25 - 1e-9) & (z2 <= 78.0 + 2.25 + 1e-9))
    np.testing.assert_allclose(uv2, uv, atol=1e-6)
    assert moved == int(np.sum(np.abs(depth - 78.0) > 2.25))
    same, none = bound_rigid_depth(pts, float("nan"), 2.25, CAM)
    assert none == 0 and np.array_equal(same, pts)


def test_box_edge_sigma_grows_with_the_box_and_widens_the_ground_cue_only_by_its_pixels():
    from pipeline.gcdr import LABEL_EDGE_SIGMA, PIXEL_SIGMA, BoxEdgeSigma
    assert LABEL_EDGE_SIGMA.px(10.0) == PIXEL_SIGMA == LABEL_EDGE_SIGMA.px(400.0)
    loose = BoxEdgeSigma(1.0, 0.05)
    assert loose.px(0.0) == 1.0 and loose.px(100.0) == pytest.approx(math.hypot(1.0, 5.0))
    with pytest.raises(ValueError):
        BoxEdgeSigma(0.0, 0.1)
    with pytest.raises(ValueError):
        BoxEdgeSigma(1.0, -0.1)
    box = standing_box(60.0)
    label = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 63.0), anchor_residual=0.03)
    det = refine(box, CAM, prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 63.0), anchor_residual=0.03,
                 edge_sigma=BoxEdgeSigma(3.0, 0.05))
    assert det.cues["ground"].z == pytest.approx(label.cues["ground"].z)
    assert det.cues["ground"].sigma > 1.9 * label.cues["ground"].sigma
    assert det.cues["height"].sigma > label.cues["height"].sigma
    assert det.cues["network"].sigma == pytest.approx(label.cues["network"].sigma)
    # the looser the box, the more the fused depth leans on the network's 63 m
    assert label.z < det.z < 63.0


def test_reach_bound_moves_points_along_their_rays_onto_the_envelope():
    """An articulated machine's points lie within its reach of the pivot: a point the network put
    behind or in front of that sphere goes along its ray to the sphere's far or near side, one
    whose ray misses it to where the ray passes closest; points inside, and NaN rows, stay."""
    from pipeline.gcdr import bound_to_reach
    o = np.asarray(CAM.pose.centre, float)
    axis = CAM.pose.R_cw[:, 2]
    pivot = o + 100.0 * axis
    r = 12.0
    uv = np.array([[640.0, 360.0], [640.0, 360.0], [650.0, 350.0], [640.0, 40.0], [645.0, 365.0]])
    depth = np.array([150.0, 60.0, 104.0, 100.0, 95.0])
    pts = CAM.unproject(uv, depth)
    pts = np.vstack([pts, [np.nan, np.nan, np.nan]])
    out, moved = bound_to_reach(pts, o, pivot, r)
    assert moved == 3
    back, _ = CAM.project(out[:5])
    np.testing.assert_allclose(back, uv, atol=1e-6)               # every pixel stays
    dist = np.linalg.norm(out[:5] - pivot, axis=1)
    assert dist[0] == pytest.approx(r) and dist[1] == pytest.approx(r)   # far side, near side
    assert np.linalg.norm(out[0] - o) > np.linalg.norm(pivot - o) > np.linalg.norm(out[1] - o)
    np.testing.assert_allclose(out[[2, 4]], pts[[2, 4]])            # inside: real relief
    ray = (pts[3] - o) / np.linalg.norm(pts[3] - o)                 # a ray that misses the sphere
    closest = o + ray * float(ray @ (pivot - o))
    assert np.linalg.norm(closest - pivot) > r
    np.testing.assert_allclose(out[3], closest, atol=1e-9)
    assert np.isnan(out[5]).all()
    # a boom-tip pixel high above the pivot is bounded far tighter than depth ± reach
    tip = CAM.unproject(np.array([[640.0, 300.0]]), np.array([130.0]))
    got, _ = bound_to_reach(tip, o, pivot, r)
    assert float((got[0] - o) @ axis) < 100.0 + r - 1.0
    for bad in (math.nan, 0.0, -1.0, math.inf):
        same, none = bound_to_reach(pts, o, pivot, bad)
        assert none == 0 and np.array_equal(same, pts, equal_nan=True)
    same, none = bound_to_reach(pts, o, np.array([np.nan, 0.0, 0.0]), r)
    assert none == 0


def test_slewing_plane_snaps_a_smeared_boom_onto_its_vertical_plane():
    """A boom in the vertical plane through its pivot at azimuth 30°: 70 % of its points read
    within 2 % of their depth, 30 % smeared 30 % too deep (a thin part against the sky). The fit
    finds the plane and moves every boom point onto it along its ray; the chassis below the
    cut stays as it was."""
    from pipeline.gcdr import snap_to_slewing_plane
    rng = np.random.default_rng(11)
    o = np.asarray(CAM.pose.centre, float)
    axis = CAM.pose.R_cw[:, 2]
    pivot = o + 80.0 * axis
    pivot[2] = o[2] - 2.0
    az = math.radians(30.0)
    along = np.array([math.cos(az), math.sin(az), 0.0])
    s_ = rng.uniform(2.0, 25.0, 60)
    boom = pivot + s_[:, None] * (along * math.cos(0.8))[None, :] + s_[:, None] * np.array([0, 0, math.sin(0.8)])
    chassis = pivot + rng.uniform(-3, 3, (30, 3)) * np.array([1.0, 1.0, 0.0]) - np.array([0, 0, 1.0])
    truth = np.vstack([boom, chassis])
    f = np.ones(len(truth))
    f[:60] = rng.uniform(0.98, 1.02, 60)
    f[:18] = 1.3
    pts = o + (truth - o) * f[:, None]
    out, moved, got_az = snap_to_slewing_plane(pts, o, pivot, 1.5, 40.0)
    assert abs(((got_az - 30.0 + 90.0) % 180.0) - 90.0) <= 2.0
    normal = np.array([-math.sin(math.radians(got_az)), math.cos(math.radians(got_az)), 0.0])
    high = pts[:, 2] > pivot[2] + 1.5
    on_plane = np.abs((out[high] - pivot) @ normal) < 1e-6
    assert moved == int(on_plane.sum()) >= 0.9 * high.sum()
    np.testing.assert_allclose(out[~high], pts[~high])                       # the chassis stays
    ray_in = (pts - o) / np.linalg.norm(pts - o, axis=1)[:, None]
    ray_out = (out - o) / np.linalg.norm(out - o, axis=1)[:, None]
    np.testing.assert_allclose(ray_out, ray_in, atol=1e-9)                   # same pixels
    err_before = np.abs(np.linalg.norm(pts[:18] - truth[:18], axis=1))
    err_after = np.abs(np.linalg.norm(out[:18] - truth[:18], axis=1))
    assert np.median(err_after) < 0.2 * np.median(err_before)               # the smear comes back
    few, none, nan_az = snap_to_slewing_plane(pts[:5], o, pivot, 1.5, 40.0)
    assert none == 0 and math.isnan(nan_az) and np.array_equal(few, pts[:5])
    same, none, _ = snap_to_slewing_plane(pts, o, np.array([np.nan, 0.0, 0.0]), 1.5, 40.0)
    assert none == 0 and np.array_equal(same, pts)


def _slewing_plane_in_numpy(points, origin, pivot, above_m, radius_m):
    """The slewing-plane fit as it was written in numpy before it was compiled (issue 14)."""
    from pipeline.gcdr import SLEW_PLANE_LOSS_CAP, SLEW_PLANE_MIN_INCIDENCE_DEG, SLEW_PLANE_STEP_DEG
    p = np.array(points, dtype=float).reshape(-1, 3)
    o, c = np.asarray(origin, float), np.asarray(pivot, float)
    sel = np.flatnonzero(np.all(np.isfinite(p), axis=1) & (p[:, 2] > c[2] + above_m))
    d = p[sel] - o
    t = np.linalg.norm(d, axis=1)
    d = d / t[:, None]
    az = np.deg2rad(np.arange(0.0, 180.0, SLEW_PLANE_STEP_DEG))
    n = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], axis=1)
    dn = d @ n.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((c - o) @ n.T)[None, :] / dn
        hit = o[None, None, :] + s[:, :, None] * d[:, None, :]
        ok = ((np.abs(dn) > math.sin(math.radians(SLEW_PLANE_MIN_INCIDENCE_DEG))) & (s > 0)
              & (np.linalg.norm(hit - c, axis=2) <= radius_m))
        r = np.where(ok, np.minimum(np.abs(np.log(s / t[:, None])), SLEW_PLANE_LOSS_CAP), SLEW_PLANE_LOSS_CAP)
    best = int(np.argmin(r.sum(axis=0)))
    move = ok[:, best]
    p[sel[move]] = o + d[move] * s[move, best][:, None]
    return p, int(move.sum()), float(np.rad2deg(az[best]))


def test_the_compiled_slewing_plane_fit_agrees_with_the_numpy_it_replaced():
    """Booms at random azimuths, depths and smears, with non-finite rows and points below the
    cut: the compiled loss loop picks the same plane and moves the same points as the numpy."""
    from pipeline.gcdr import snap_to_slewing_plane
    rng = np.random.default_rng(23)
    o = np.asarray(CAM.pose.centre, float)
    axis = CAM.pose.R_cw[:, 2]
    for trial in range(40):
        pivot = o + rng.uniform(30.0, 200.0) * axis + rng.normal(0.0, 5.0, 3)
        pivot[2] = o[2] - rng.uniform(1.0, 30.0)
        az = rng.uniform(0.0, 2.0 * math.pi)
        n = int(rng.integers(10, 1500))
        s_ = rng.uniform(0.0, 35.0, n)
        lift = rng.uniform(0.2, 1.3)
        truth = pivot + s_[:, None] * np.array([math.cos(az) * math.cos(lift), math.sin(az) * math.cos(lift),
                                                math.sin(lift)])[None, :] + rng.normal(0.0, 0.5, (n, 3))
        pts = o + (truth - o) * rng.uniform(0.8, 1.4, n)[:, None]
        pts[rng.random(n) < 0.02] = np.nan
        got, moved, got_az = snap_to_slewing_plane(pts, o, pivot, 1.5, 40.0)
        want, want_moved, want_az = _slewing_plane_in_numpy(pts, o, pivot, 1.5, 40.0)
        assert got_az == want_az and moved == want_moved, trial
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, equal_nan=True)
    assert moved > 0


def test_rescale_and_far_tail_gate_agree_with_their_array_forms():
    """The compiled rescale and far-tail gate (issue 14) against the numpy they replaced, on
    clouds with non-finite rows and points behind the camera."""
    from pipeline.gcdr import gate_far_tail

    rng = np.random.default_rng(5)
    centre, axis = np.asarray(CAM.pose.centre), CAM.pose.R_cw[:, 2]
    for trial in range(20):
        uv = np.column_stack([rng.uniform(0, 1279, 300), rng.uniform(0, 719, 300)])
        pts = CAM.unproject(uv, rng.uniform(-20.0, 900.0, 300))
        pts[rng.integers(300, size=3)] = np.nan
        z = float(rng.uniform(20.0, 300.0))
        out, scale = rescale_points(pts, z, camera=CAM)
        depth = (pts - centre) @ axis
        ok = np.isfinite(depth) & (depth > 0) & np.all(np.isfinite(pts), axis=1)
        ref_scale = z / np.median(depth[ok])
        assert scale == pytest.approx(ref_scale, rel=1e-13)
        np.testing.assert_allclose(out, centre + ref_scale * (pts - centre), rtol=1e-13, atol=1e-9)
        box = (500.0, 300.0, 560.0, 380.0)
        near_span = None if trial % 2 else 1.0
        got, moved = gate_far_tail(out, z, box, CAM, near_span=near_span, max_behind_m=40.0)
        side = max(60 / INTR.fx, 80 / INTR.fy) * z
        d = (out - centre) @ axis
        far = np.isfinite(d) & (d > z + min(3.0 * side, 40.0))
        if near_span is not None:
            far |= np.isfinite(d) & (d > 0) & (d < z - near_span * side)
        ref = out.copy()
        ref[far] = centre + (out[far] - centre) * (z / d[far])[:, None]
        assert moved == int(far.sum()) > 0
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-9)
        assert np.array_equal(np.isnan(got), np.isnan(out))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 64, 511, 512])
def test_network_statistics_equal_numpy_median_and_mad(n):
    """The network cue's median and MAD come from a selection: exactly numpy's figures, on odd
    and even counts, ties, and with the values it must ignore (NaN, ∞, 0, negative)."""
    from pipeline.gcdr import _median_mad

    rng = np.random.default_rng(n)
    for d in (rng.uniform(20.0, 200.0, n), np.round(rng.uniform(50.0, 52.0, n), 1), np.full(n, 80.0)):
        bad = d.copy()
        bad[rng.integers(n, size=max(1, n // 5))] = rng.choice([np.nan, np.inf, 0.0, -3.0])
        for x in (d, bad):
            good = x[np.isfinite(x) & (x > 0)]
            count, z, mad = _median_mad(np.ascontiguousarray(x))
            assert count == len(good)
            if len(good):
                assert z == np.median(good) and mad == np.median(np.abs(good - np.median(good)))
            else:
                assert math.isnan(z) and math.isnan(mad)


def test_dsf_factor_of_one_depth_equals_the_table_lookup():
    """A Python float takes the scalar path; it reads the same factor as numpy's lookup, at the
    edges themselves, between them, beyond them, and for NaN and ∞ (the last bin)."""
    dsf = DistanceSensitivity(edges=(10.0, 20.0, 40.0), factors=(1.0, 1.5, 2.5, 4.0))
    for z in (0.0, 5.0, 10.0, 10.000001, 19.9, 20.0, 39.0, 40.0, 1e6, math.inf, math.nan, -1.0):
        k = int(np.searchsorted(np.asarray(dsf.edges), np.float64(z), side="right"))
        assert dsf.factor(z) == dsf.factors[k], z
        assert dsf.factor(np.float64(z)) == dsf.factors[k], z
    assert np.array_equal(dsf.factor(np.array([5.0, 25.0, 50.0])), [1.0, 2.5, 4.0])


def test_fuse_of_one_cue_is_the_cue():
    """One valid cue (the others invalid): the fused depth is that cue's, to the bit the
    weighted sums give, and σ its σ."""
    for z, b in ((87.3, 4.1), (12.0, 0.3), (431.7, 90.0)):
        r = fuse([Cue("ground", z, b, True), invalid_cue("height"), invalid_cue("network")])
        w = 1.0 / (2.0 * b * b)
        assert r.used == ["ground"]
        assert r.z == math.fsum([w * z]) / math.fsum([w])
        assert r.sigma == math.sqrt(1.0 / math.fsum([w]))


def invalid_cue(name):
    return Cue(name, math.nan, math.nan, False, "not measured")


def test_a_bottom_edge_read_again_narrows_the_ground_cue_and_leaves_the_height_cue_to_the_box():
    """The edge model's σ (pipeline/box_edge.py) is the bottom edge's alone: the ground cue
    stands on it, the height cue still spans the detector's top edge."""
    from pipeline.gcdr import BoxEdgeSigma
    box = standing_box(60.0)
    kw = dict(prior=PRIOR, ground=GROUND, fg_depth=np.full(300, 63.0), anchor_residual=0.03,
              edge_sigma=BoxEdgeSigma(3.0, 0.0))
    det = refine(box, CAM, **kw)
    read = refine(box, CAM, bottom_edge_sigma=BoxEdgeSigma(0.5, 0.0), **kw)
    assert read.cues["ground"].z == pytest.approx(det.cues["ground"].z)
    assert read.cues["ground"].sigma < 0.5 * det.cues["ground"].sigma
    assert read.cues["height"].sigma == pytest.approx(det.cues["height"].sigma)
    assert read.cues["network"].sigma == pytest.approx(det.cues["network"].sigma)
    assert read.sigma < det.sigma

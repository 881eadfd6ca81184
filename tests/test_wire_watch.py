"""The wire watch (pipeline/wire_watch.py): a lasting, object-sized change on a conductor's pixels
is reported on that conductor, and what is not one (a bird crossing, the light, the detector's own
objects) is not."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import SITES_DIR
from firmware_host.unit.models_loader import load_hazard_classes
from pipeline.anchoring import background_depth
from pipeline.frame import Frame
from pipeline.perception import WIRE_CLASS, Perception
from pipeline.site import load_site_text
from pipeline.wire_watch import WireCorridor, WireWatch

DT = 0.1
ARRIVES = 30      # frame: after the watch's warm-up (2 s)


@pytest.fixture(scope="module")
def site():
    return load_site_text((SITES_DIR / "span_110kv.toml").read_text())


@pytest.fixture(scope="module")
def corridor(site):
    return WireCorridor(site, site.camera, sky=~np.isfinite(background_depth(site)))


def sky_frames(corridor, n, seed=3, level=190.0):
    """Grey frames of a plain sky with sensor noise, and the conductors drawn dark."""
    rng = np.random.default_rng(seed)
    w, h = corridor.size
    base = np.full((h, w), level, np.float32)
    base[corridor.rows, corridor.cols] -= 4.0 * (corridor.conductor % 2)   # some texture on the wires
    for _ in range(n):
        yield np.clip(base + rng.normal(0.0, 2.0, base.shape), 0, 255).astype(np.uint8)


def corridor_index(corridor):
    """(H, W): each pixel's index in the corridor, -1 off it."""
    w, h = corridor.size
    index = np.full((h, w), -1, np.int64)
    index[corridor.rows, corridor.cols] = np.arange(len(corridor))
    return index


def pick_pixel(corridor, conductor=0, away_from=None):
    """A corridor pixel of ``conductor`` well inside the image, with a 5 x 5 patch around it that
    is that conductor's corridor only."""
    w, h = corridor.size
    index = corridor_index(corridor)
    for i in np.flatnonzero(corridor.conductor == conductor):
        u, v = corridor.cols[i], corridor.rows[i]
        if not (20 < u < w - 20 and 20 < v < h - 20):
            continue
        if away_from is not None and np.hypot(u - away_from[0], v - away_from[1]) < 20:
            continue
        patch = index[v - 2:v + 3, u - 2:u + 3]
        if (patch >= 0).all() and (corridor.conductor[patch] == conductor).all():
            return int(u), int(v), int(i)
    raise AssertionError("no usable corridor pixel")


def paint(img, u, v, value=40):
    out = img.copy()
    out[v - 1:v + 2, u - 1:u + 2] = value
    return out


def test_the_corridor_lies_on_the_conductors_and_only_against_the_sky(site, corridor):
    assert len(corridor) > 500
    sky = ~np.isfinite(background_depth(site))
    assert sky[corridor.rows, corridor.cols].all()
    # each pixel's point projects back onto that pixel and lies on its conductor's line of sight
    uv, z = site.camera.project(corridor.points)
    assert np.all(z > 0)
    assert np.max(np.abs(uv - np.column_stack([corridor.cols, corridor.rows]))) < 0.01
    nominal = site.nominal_distances
    rep = [nominal.query(corridor.points[corridor.conductor == k]) for k in range(len(site.conductors))]
    for k, r in enumerate(rep):
        cid = site.conductors[k].id
        e = next(e for e in r.elements if e.element_id == cid)
        assert e.distance < 0.5, (cid, e.distance)


def test_a_lasting_blob_on_a_wire_is_reported_on_that_wire_after_persist_s(corridor):
    watch = WireWatch(corridor)
    u, v, i = pick_pixel(corridor, conductor=0)
    found = []
    for k, img in enumerate(sky_frames(corridor, 60)):
        if k >= ARRIVES:
            img = paint(img, u, v)
        found.append(watch.update(k * DT, img))
    assert not any(found[:ARRIVES])
    first = next(k for k, f in enumerate(found) if f)
    assert ARRIVES + round(watch.persist_s / DT) <= first <= ARRIVES + round(watch.persist_s / DT) + 1
    assert all(found[first:])                       # it stays reported while it is there
    obj = found[-1][0]
    assert obj.conductor_id == corridor.ids[0]
    x1, y1, x2, y2 = obj.box
    assert x1 <= u <= x2 and y1 <= v <= y2 and x2 - x1 <= 8 and y2 - y1 <= 8
    assert obj.depth_m == pytest.approx(float(corridor.depth[i]), rel=0.05)
    assert obj.size_m == pytest.approx(3 * obj.depth_m / corridor.fx)   # 3 px across at the wire's range


def test_a_bird_crossing_the_wire_and_a_detected_object_are_not_reported(corridor):
    u, v, i = pick_pixel(corridor, conductor=0)
    watch = WireWatch(corridor)
    index = corridor_index(corridor)
    for k, img in enumerate(sky_frames(corridor, 60)):
        # a blob sliding 6 px a frame along the corridor: never in one place for persist_s
        uu = u - 180 + 6 * k
        if k >= ARRIVES and 0 <= uu - 2 and index[v, uu] >= 0:
            img = paint(img, uu, v)
        assert watch.update(k * DT, img) == []
    watch = WireWatch(corridor)
    box = (u - 6.0, v - 6.0, u + 6.0, v + 6.0)     # the detector already has it
    for k, img in enumerate(sky_frames(corridor, 50)):
        assert watch.update(k * DT, paint(img, u, v) if k >= ARRIVES else img, boxes=[box]) == []
    # a crane's box that stops 5 px short of its boom tip on the wire: the tip is the crane's
    watch = WireWatch(corridor)
    crane = (u - 45.0, v - 20.0, u - 5.0, v + 40.0)
    for k, img in enumerate(sky_frames(corridor, 50)):
        assert watch.update(k * DT, paint(img, u, v) if k >= ARRIVES else img, boxes=[crane]) == []


def test_an_edge_that_flickers_from_the_start_is_learnt_not_reported(corridor):
    """A tree's edge or a lattice member on the wire's pixels, shimmering as the camera sways:
    its own deviation is learnt in the warm-up, so it never stands out."""
    u, v, _ = pick_pixel(corridor, conductor=0)
    u2, v2, _ = pick_pixel(corridor, conductor=0, away_from=(u, v))
    watch = WireWatch(corridor)
    reported = []
    for k, img in enumerate(sky_frames(corridor, 80)):
        img = paint(img, u, v, value=60 if k % 2 else 190)
        if k >= 50:                              # the rest of the wire stays as sensitive as it was
            img = paint(img, u2, v2)
        reported.append(watch.update(k * DT, img))
    assert not any(reported[:50])
    assert reported[-1] and all(abs(o.box[0] - u2) < 4 for o in reported[-1])


def test_a_change_of_the_whole_corridor_restarts_the_background(corridor):
    watch = WireWatch(corridor)
    for k, img in enumerate(sky_frames(corridor, 60)):
        if k >= ARRIVES:
            img = np.clip(img.astype(np.int16) + 60, 0, 255).astype(np.uint8)   # the sun comes out
        assert watch.update(k * DT, img) == []
    assert watch.restarts == 1


def test_perception_ranges_an_object_on_a_wire_at_the_wire(site, corridor):
    """Through Perception: no detector box, yet the object on the phase is ranged within a
    metre of it, and its d_low is under any clearance (the policy will alarm)."""
    perception = Perception(site, site.camera.size, load_hazard_classes())
    assert perception.wire_watch is not None
    u, v, _ = pick_pixel(perception.wire_watch.corridor, conductor=0)
    result = None
    for k, grey in enumerate(sky_frames(perception.wire_watch.corridor, 45)):
        img = np.repeat((paint(grey, u, v) if k >= ARRIVES else grey)[:, :, None], 3, axis=2)
        result = perception.process(Frame(k + 1, 1.7e9 + k * DT, img), boxes=[])
    objs = [o for o in result.objects if o.detection.class_name == WIRE_CLASS]
    assert len(objs) == 1 and objs[0].ranged
    near = objs[0].clearance.nearest
    assert near.kind == "conductor" and near.element_id == site.conductors[0].id
    assert near.distance_m < 1.0 and near.d_low_m == pytest.approx(0.0, abs=0.5)
    assert objs[0].track_id is not None
    track = next(t for t in result.tracks if t.track_id == objs[0].track_id)
    assert "on_wire" in track.causes         # the events will say the range was not measured


def test_a_wire_blown_aside_and_held_there_is_not_an_object(site, corridor):
    """The wind pushes phase A 4 px aside and holds it there: its old and new lines change along
    the whole wire. The watch restarts rather than report the trail's pieces as objects."""
    import cv2

    rng = np.random.default_rng(1)
    w, h = corridor.size

    def frame(shift):
        img = np.full((h, w), 190.0, np.float32)
        for k, cond in enumerate(site.conductors):
            uv, z = site.camera.project(cond.curve.sample(0.25))
            line = np.round((uv[z > 0.5] + [0.0, shift if k == 0 else 0.0]) * 16).astype(np.int32)
            cv2.polylines(img, [line.reshape(-1, 1, 2)], False, 90.0, 1, cv2.LINE_AA, 4)
        return np.clip(img + rng.normal(0.0, 2.0, img.shape), 0, 255).astype(np.uint8)

    watch = WireWatch(corridor)
    for k in range(100):
        assert watch.update(k * DT, frame(0.0 if k < ARRIVES else 4.0)) == [], k
    assert watch.restarts >= 1


def test_a_frame_of_another_size_is_not_watched_and_does_not_fail(corridor):
    watch = WireWatch(corridor)
    assert watch.update(0.0, np.zeros((8, 8, 3), np.uint8)) == []
    assert watch.background is None          # it learnt nothing from it either


def test_a_colour_frame_is_read_as_its_grey_conversion(corridor):
    """Only the corridor's window of a colour frame is converted to grey; the watch must read
    the values a conversion of the whole frame gives at every corridor pixel."""
    import cv2

    rng = np.random.default_rng(11)
    w, h = corridor.size
    frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(3)]
    colour, grey = WireWatch(corridor), WireWatch(corridor)
    for k, img in enumerate(frames):
        colour.update(0.1 * k, img)
        grey.update(0.1 * k, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        np.testing.assert_array_equal(colour.background, grey.background)
        np.testing.assert_array_equal(colour.deviation, grey.deviation)

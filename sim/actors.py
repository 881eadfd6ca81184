"""Hazard actors as low-poly articulated meshes.

Every model builds its geometry in a local frame (x forward along the heading, y left, z up,
origin on the ground under the vehicle's centre) from a dict of joint values, and reports its key
points in the same frame. ``place`` puts it in the site frame at (x, y, ground height + altitude)
with a compass heading. Joint names and defaults are listed per class in ``JOINTS``; scenarios
schedule them over time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .mesh import (Lines, Mesh, beam, box, cylinder, heading_rotation, quad, rot_y, rot_z,
                   sphere)


@dataclass
class Geometry:
    mesh: Mesh
    lines: Lines
    keypoints: dict[str, np.ndarray] = field(default_factory=dict)

    def transformed(self, R, t) -> "Geometry":
        return Geometry(self.mesh.transformed(R, t), self.lines.transformed(R, t),
                        {k: np.asarray(v, float) @ np.asarray(R).T + t for k, v in self.keypoints.items()})


@dataclass
class Style:
    body: np.ndarray
    accent: np.ndarray
    dark: np.ndarray = field(default_factory=lambda: np.array([0.12, 0.12, 0.13]))
    glass: np.ndarray = field(default_factory=lambda: np.array([0.20, 0.26, 0.32]))


CLASSES = ("mobile_crane", "excavator", "pump_truck", "dump_truck", "tower_crane", "person",
           "car", "kite", "balloon", "bird")

GROUP = {"mobile_crane": "vehicle", "excavator": "vehicle", "pump_truck": "vehicle",
         "dump_truck": "vehicle", "tower_crane": "structure", "person": "person", "car": "vehicle",
         "kite": "foreign_object", "balloon": "foreign_object", "bird": "bird"}

JOINTS: dict[str, dict[str, float]] = {
    "mobile_crane": {"slew_deg": 0.0, "luff_deg": 0.0, "boom_length_m": 11.0, "hook_drop_m": 2.0,
                     "outriggers": 0.0},
    "excavator": {"slew_deg": 0.0, "boom_deg": 30.0, "arm_deg": -95.0, "bucket_deg": -60.0},
    "pump_truck": {"slew_deg": 0.0, "fold1_deg": 3.0, "fold2_deg": -176.0, "fold3_deg": 176.0,
                   "fold4_deg": -176.0, "outriggers": 0.0},
    "dump_truck": {"tip_deg": 0.0},
    "tower_crane": {"slew_deg": 0.0, "trolley_m": 20.0, "hook_drop_m": 10.0, "mast_m": 32.0,
                    "jib_m": 45.0},
    "person": {"walk": 0.0, "arm_up": 0.0},
    "car": {},
    "kite": {"string_m": 30.0},
    "balloon": {"string_m": 1.5},
    "bird": {"flap": 0.0},
}

PALETTES = {
    "mobile_crane": [([0.92, 0.72, 0.10], [0.85, 0.15, 0.10]), ([0.95, 0.95, 0.92], [0.15, 0.35, 0.70]),
                     ([0.90, 0.45, 0.10], [0.2, 0.2, 0.2])],
    "excavator": [([0.95, 0.70, 0.10], [0.15, 0.15, 0.15]), ([0.95, 0.40, 0.08], [0.2, 0.2, 0.2]),
                  ([0.30, 0.55, 0.85], [0.9, 0.9, 0.9])],
    "pump_truck": [([0.90, 0.90, 0.88], [0.85, 0.25, 0.15]), ([0.92, 0.75, 0.15], [0.2, 0.2, 0.2])],
    "dump_truck": [([0.80, 0.20, 0.15], [0.45, 0.45, 0.45]), ([0.25, 0.45, 0.75], [0.55, 0.55, 0.5]),
                   ([0.92, 0.76, 0.16], [0.4, 0.4, 0.4])],
    "tower_crane": [([0.95, 0.80, 0.12], [0.85, 0.20, 0.12]), ([0.92, 0.92, 0.92], [0.20, 0.40, 0.75])],
    "person": [([0.98, 0.55, 0.10], [0.20, 0.25, 0.45]), ([0.85, 0.95, 0.20], [0.25, 0.25, 0.28]),
               ([0.30, 0.45, 0.65], [0.35, 0.30, 0.25])],
    "car": [([0.85, 0.85, 0.86], [0.1, 0.1, 0.1]), ([0.15, 0.18, 0.22], [0.1, 0.1, 0.1]),
            ([0.65, 0.12, 0.12], [0.1, 0.1, 0.1]), ([0.20, 0.35, 0.60], [0.1, 0.1, 0.1])],
    "kite": [([0.95, 0.15, 0.20], [0.98, 0.85, 0.10]), ([0.15, 0.45, 0.95], [0.98, 0.98, 0.98])],
    "balloon": [([0.95, 0.20, 0.30], [0.9, 0.9, 0.9]), ([0.98, 0.85, 0.15], [0.9, 0.9, 0.9])],
    "bird": [([0.15, 0.15, 0.16], [0.35, 0.33, 0.30]), ([0.85, 0.85, 0.82], [0.25, 0.25, 0.25])],
}


def style_for(cls: str, rng: np.random.Generator, index: int | None = None) -> Style:
    pal = PALETTES[cls]
    body, accent = pal[int(rng.integers(len(pal))) if index is None else index % len(pal)]
    jitter = rng.uniform(0.93, 1.05, 3)
    return Style(np.clip(np.array(body) * jitter, 0, 1), np.array(accent))


def _wheels(xs, half_track, radius, width, color) -> list[Mesh]:
    out = []
    for x in xs:
        for s in (-1, 1):
            y0 = s * half_track
            out.append(cylinder((x, y0 - width / 2, radius), (x, y0 + width / 2, radius), radius, 8, color))
    return out


def _rot_about(mesh_or_pts, R, pivot):
    pivot = np.asarray(pivot, float)
    if isinstance(mesh_or_pts, Mesh):
        return mesh_or_pts.transformed(R, pivot - R @ pivot)
    return (np.asarray(mesh_or_pts, float) - pivot) @ np.asarray(R).T + pivot


# --------------------------------------------------------------------------------------------
# vehicles

def mobile_crane(j: dict, st: Style) -> Geometry:
    parts = [box((11.5, 2.5, 1.1), (0, 0, 1.45), st.body),                       # carrier deck
             box((1.9, 2.5, 2.1), (5.2, 0, 2.05), st.body),                       # driver cab
             box((0.2, 2.2, 0.9), (6.2, 0, 2.5), st.glass)]
    parts += _wheels([-4.2, -2.8, 2.2, 3.6], 1.0, 0.6, 0.55, st.dark)
    o = float(j.get("outriggers", 0.0))
    if o > 0:
        for x in (-4.8, 3.0):
            for s in (-1, 1):
                reach = 1.25 + 2.8 * o
                parts.append(box((0.45, reach, 0.4), (x, s * reach / 2, 1.1), st.accent))
                parts.append(box((0.35, 0.35, 1.0), (x, s * reach, 0.6), st.dark))
                parts.append(box((0.8, 0.8, 0.1), (x, s * reach, 0.05), st.dark))
    # superstructure, slewing about (x=-1.8, y=0)
    sc = np.array([-1.8, 0.0, 0.0])
    up = [box((4.6, 2.5, 1.2), (-2.2, 0, 2.6), st.body),
          box((1.4, 2.5, 1.0), (-4.3, 0, 3.5), st.dark),                          # counterweight
          box((1.6, 0.9, 1.6), (-0.4, -1.25, 3.0), st.accent)]                    # operator cab
    L = max(float(j.get("boom_length_m", 11.0)), 10.5)
    luff = math.radians(float(j.get("luff_deg", 0.0)))
    foot = np.array([-3.6, 0.0, 3.6])
    d = np.array([math.cos(luff), 0.0, math.sin(luff)])
    l0 = 10.5
    n = 4
    tip = foot + L * d
    for k in range(n):
        tip_k = l0 + (L - l0) * k / (n - 1)
        start_k = max(0.0, tip_k - l0) if k else 0.0
        sz = 0.88 ** k
        up.append(beam(foot + start_k * d, foot + tip_k * d, 0.9 * sz, 1.1 * sz,
                       st.body if k % 2 == 0 else st.body * 0.92))
    up.append(box((0.9, 0.7, 0.9), (0, 0, 0), st.accent).transformed(np.eye(3), tip))
    # luffing cylinder from the turntable to the first section
    up.append(beam((-1.2, 0, 2.9), foot + 4.5 * d, 0.35, 0.35, st.dark))
    drop = max(float(j.get("hook_drop_m", 2.0)), 0.3)
    hook_top = tip + np.array([0.3 * math.cos(luff), 0.0, -0.5])
    hook = hook_top - [0.0, 0.0, drop]
    up.append(box((0.5, 0.4, 0.7), (0, 0, 0), st.accent).transformed(np.eye(3), hook - [0, 0, 0.35]))
    rope = Lines.segments([hook_top + [0, -0.12, 0], hook_top + [0, 0.12, 0]],
                          [hook + [0, -0.12, 0], hook + [0, 0.12, 0]], 0.04, (0.15, 0.15, 0.15))
    R = rot_z(float(j.get("slew_deg", 0.0)))
    upm = _rot_about(Mesh.concat(up), R, sc)
    rope = rope.transformed(R, sc - R @ sc)
    kp = {"boom_tip": _rot_about(tip[None], R, sc)[0],
          "hook": _rot_about((hook - [0, 0, 0.7])[None], R, sc)[0]}
    return Geometry(Mesh.concat(parts + [upm]), rope, kp)


def excavator(j: dict, st: Style) -> Geometry:
    parts = [box((4.4, 0.75, 0.9), (0, 1.15, 0.45), st.dark), box((4.4, 0.75, 0.9), (0, -1.15, 0.45), st.dark),
             box((2.2, 1.6, 0.35), (0, 0, 0.8), st.dark)]
    sc = np.zeros(3)
    up = [box((3.0, 2.5, 1.1), (-0.3, 0, 1.55), st.body),
          box((1.0, 2.5, 0.9), (-1.5, 0, 2.5), st.body * 0.9),                  # engine / counterweight
          box((1.1, 0.95, 1.55), (0.55, 0.72, 2.85), st.body),                  # cab
          box((0.05, 0.85, 1.2), (1.11, 0.72, 2.9), st.glass)]
    pivot = np.array([0.9, -0.2, 1.9])
    b = math.radians(float(j.get("boom_deg", 30.0)))
    a = b + math.radians(float(j.get("arm_deg", -95.0)))
    k = a + math.radians(float(j.get("bucket_deg", -60.0)))
    boom_tip = pivot + 5.6 * np.array([math.cos(b), 0, math.sin(b)])
    arm_tip = boom_tip + 2.9 * np.array([math.cos(a), 0, math.sin(a)])
    bucket_tip = arm_tip + 1.25 * np.array([math.cos(k), 0, math.sin(k)])
    up.append(beam(pivot, boom_tip, 0.55, 0.75, st.body, taper=0.8))
    up.append(beam(boom_tip, arm_tip, 0.45, 0.55, st.body, taper=0.8))
    # bucket: a wedge (box tapering to the teeth)
    up.append(beam(arm_tip, bucket_tip, 1.1, 0.9, st.dark, taper=0.3, up_hint=(0, 1, 0)))
    up.append(beam(pivot + [0.3, 0, -0.5], pivot + 2.6 * np.array([math.cos(b), 0, math.sin(b)]),
                   0.2, 0.2, st.dark))
    R = rot_z(float(j.get("slew_deg", 0.0)))
    upm = _rot_about(Mesh.concat(up), R, sc)
    kp = {"boom_tip": R @ arm_tip, "bucket": R @ bucket_tip}
    return Geometry(Mesh.concat(parts + [upm]), Lines.empty(), kp)


def pump_truck(j: dict, st: Style) -> Geometry:
    parts = [box((10.5, 2.5, 1.2), (0, 0, 1.5), st.accent * 0.6 + 0.1),
             box((2.0, 2.5, 2.1), (4.6, 0, 2.1), st.body),
             box((0.2, 2.2, 0.9), (5.6, 0, 2.55), st.glass),
             box((2.0, 2.2, 1.4), (-4.2, 0, 2.6), st.dark)]                      # hopper / pump
    parts += _wheels([-4.0, -2.6, -1.2, 3.5], 1.0, 0.55, 0.5, st.dark)
    o = float(j.get("outriggers", 0.0))
    if o > 0:
        for x in (-3.0, 2.2):
            for s in (-1, 1):
                reach = 1.2 + 3.5 * o
                parts.append(box((0.4, reach, 0.35), (x, s * reach / 2, 1.2), st.accent))
                parts.append(box((0.3, 0.3, 1.2), (x, s * reach, 0.6), st.dark))
    turret = np.array([2.6, 0.0, 2.2])
    up = [cylinder(turret, turret + [0, 0, 1.3], 0.7, 8, st.body)]
    lengths = [9.5, 8.5, 8.0, 7.0]
    widths = [0.6, 0.5, 0.42, 0.35]
    ang = 0.0
    p = turret + [0, 0, 1.3]
    pts = [p]
    for i, L in enumerate(lengths):
        ang += math.radians(float(j.get(f"fold{i + 1}_deg", JOINTS["pump_truck"][f"fold{i + 1}_deg"])))
        q = p + L * np.array([math.cos(ang), 0, math.sin(ang)])
        # folded sections sit side by side, not inside each other
        off = np.array([0, 0.55 * (i % 2) - 0.25, 0])
        up.append(beam(p + off, q + off, widths[i], widths[i] * 1.2, st.body if i % 2 == 0 else st.body * 0.93))
        p = q
        pts.append(q)
    tip = pts[-1]
    hose = Lines.segments(tip, tip - [0, 0, 3.0], 0.14, (0.1, 0.1, 0.1))
    R = rot_z(float(j.get("slew_deg", 0.0)))
    c = turret * [1, 1, 0]
    upm = _rot_about(Mesh.concat(up), R, c)
    hose = hose.transformed(R, c - R @ c)
    kp = {"boom_tip": _rot_about(tip[None], R, c)[0], "hose_end": _rot_about((tip - [0, 0, 3.0])[None], R, c)[0]}
    return Geometry(Mesh.concat(parts + [upm]), hose, kp)


def dump_truck(j: dict, st: Style) -> Geometry:
    parts = [box((8.0, 2.4, 0.6), (0, 0, 1.1), st.dark),
             box((2.0, 2.45, 2.2), (3.3, 0, 2.1), st.body),
             box((0.15, 2.2, 0.8), (4.3, 0, 2.6), st.glass)]
    parts += _wheels([-3.0, -1.7, 3.0], 1.0, 0.55, 0.55, st.dark)
    tip = math.radians(float(j.get("tip_deg", 0.0)))
    hinge = np.array([-3.9, 0.0, 1.45])
    body = Mesh.concat([box((5.6, 2.5, 0.15), (-1.0, 0, 1.55), st.accent),
                        box((5.6, 0.12, 1.4), (-1.0, 1.2, 2.25), st.accent),
                        box((5.6, 0.12, 1.4), (-1.0, -1.2, 2.25), st.accent),
                        box((0.12, 2.5, 1.8), (1.75, 0, 2.45), st.accent),
                        box((0.12, 2.5, 1.2), (-3.75, 0, 2.15), st.accent)])
    R = rot_y(-math.degrees(tip))
    body = _rot_about(body, R, hinge)
    front_top = _rot_about(np.array([[1.8, 0, 3.35]]), R, hinge)[0]
    return Geometry(Mesh.concat(parts + [body]), Lines.empty(), {"body_tip": front_top})


def tower_crane(j: dict, st: Style) -> Geometry:
    H = float(j.get("mast_m", 32.0))
    J = float(j.get("jib_m", 45.0))
    w = 1.7
    parts = [box((4.5, 4.5, 1.0), (0, 0, 0.5), (0.55, 0.55, 0.53))]            # foundation block
    segs_a, segs_b = [], []
    c = np.array([[-w / 2, -w / 2], [w / 2, -w / 2], [w / 2, w / 2], [-w / 2, w / 2]])
    chord_a, chord_b, chord_w = [], [], []
    for (x, y) in c:
        parts.append(beam((x, y, 1.0), (x, y, H), 0.22, 0.22, st.body))
        chord_a.append((x, y, 1.0))
        chord_b.append((x, y, H))
        chord_w.append(0.22)
    zs = np.arange(1.0, H, 2.0)
    for z0, z1 in zip(zs[:-1], zs[1:]):
        for i in range(4):
            a = np.r_[c[i], z0]
            b = np.r_[c[(i + 1) % 4], z1]
            segs_a.append(a)
            segs_b.append(b)
    sc = np.zeros(3)
    up = [box((2.4, 2.4, 1.2), (0, 0, H + 0.6), st.body),
          box((1.8, 1.3, 1.8), (1.8, -1.6, H + 1.0), (0.85, 0.85, 0.8)),     # cab
          ]
    jz = H + 1.2
    peak = np.array([0, 0, jz + 6.0])
    # jib: triangular lattice of three chords
    jib_a, jib_b, jib_w = [], [], []
    for (y, z) in ((-0.7, jz), (0.7, jz), (0.0, jz + 1.5)):
        jib_a.append((0, y, z))
        jib_b.append((J, y, z))
        jib_w.append(0.16)
    for (y, z) in ((-0.8, jz), (0.8, jz)):
        jib_a.append((0, y, z))
        jib_b.append((-14.0, y, z))
        jib_w.append(0.2)
    up.append(box((3.0, 2.2, 2.2), (-12.5, 0, jz - 0.6), (0.55, 0.55, 0.55)))  # counterweight
    up.append(beam((0, 0, jz), peak, 0.25, 0.25, st.body))
    ties_a = [peak, peak]
    ties_b = [np.array([J * 0.6, 0, jz + 1.5]), np.array([-13.5, 0, jz])]
    for x in np.arange(0.0, J, 1.5):
        for (y0, z0), (y1, z1) in (((-0.7, jz), (0.0, jz + 1.5)), ((0.7, jz), (0.0, jz + 1.5))):
            segs_a.append(np.array([x, y0, z0]))
            segs_b.append(np.array([x + 1.5, y1, z1]))
    tro = float(np.clip(j.get("trolley_m", 20.0), 3.0, J - 1.0))
    up.append(box((1.2, 1.4, 0.4), (tro, 0, jz - 0.2), st.dark))
    drop = max(float(j.get("hook_drop_m", 10.0)), 0.5)
    hook = np.array([tro, 0, jz - 0.4 - drop])
    up.append(box((0.6, 0.5, 0.8), (0, 0, 0), st.accent).transformed(np.eye(3), hook - [0, 0, 0.4]))
    lat = Lines.segments(np.array(segs_a), np.array(segs_b), 0.09, st.body)
    ties = Lines.segments(np.array(ties_a), np.array(ties_b), 0.06, (0.3, 0.3, 0.3))
    rope = Lines.segments([[tro, -0.15, jz - 0.4], [tro, 0.15, jz - 0.4]],
                          [hook + [0, -0.15, 0], hook + [0, 0.15, 0]], 0.03, (0.15, 0.15, 0.15))
    R = rot_z(float(j.get("slew_deg", 0.0)))
    upm = Mesh.concat(up).transformed(R, sc)
    n_mast = len(zs[:-1]) * 4
    mast_l = Lines(lat.a[:n_mast], lat.b[:n_mast], lat.width[:n_mast], lat.colors[:n_mast], lat.ids[:n_mast])
    jib_l = Lines(lat.a[n_mast:], lat.b[n_mast:], lat.width[n_mast:], lat.colors[n_mast:], lat.ids[n_mast:])
    # the mast legs are meshes (solid, for masks and depth) and also lines, so that where they
    # are thinner than a pixel they still show with their coverage instead of breaking into
    # dashes; the jib and counter-jib chords are lines only
    mast_c = Lines.segments(np.array(chord_a), np.array(chord_b), np.array(chord_w), st.body)
    jib_c = Lines.segments(np.array(jib_a), np.array(jib_b), np.array(jib_w) * 1.3, st.body)
    lines = Lines.concat([mast_l, mast_c, Lines.concat([jib_l, jib_c, ties, rope]).transformed(R, sc)])
    kp = {"jib_tip": R @ np.array([J, 0, jz + 0.75]), "hook": R @ (hook - [0, 0, 0.8])}
    return Geometry(Mesh.concat(parts + [upm]), lines, kp)


def person(j: dict, st: Style) -> Geometry:
    ph = float(j.get("walk", 0.0)) * 2 * math.pi
    swing = 25.0 * math.sin(ph)
    parts = []
    for s, sw in ((1, swing), (-1, -swing)):
        leg = box((0.18, 0.17, 0.85), (0, s * 0.11, -0.425), st.accent)
        parts.append(leg.transformed(rot_y(sw), (0, 0, 0.88)))
    parts.append(box((0.26, 0.44, 0.6), (0, 0, 1.18), st.body))                 # torso / vest
    arm_up = float(j.get("arm_up", 0.0))
    for s, sw in ((1, -swing), (-1, swing)):
        arm = box((0.12, 0.11, 0.62), (0, 0, -0.31), st.body * 0.85)
        ang = sw if arm_up <= 0 else 180.0 * arm_up
        parts.append(arm.transformed(rot_y(ang), (0, s * 0.29, 1.45)))
    parts.append(sphere((0, 0, 1.62), (0.11, 0.1, 0.13), (0.80, 0.62, 0.50)))
    parts.append(sphere((0, 0, 1.70), (0.13, 0.13, 0.07), (0.98, 0.95, 0.9)))  # helmet
    return Geometry(Mesh.concat(parts), Lines.empty(), {})


def car(j: dict, st: Style) -> Geometry:
    parts = [box((4.4, 1.8, 0.75), (0, 0, 0.72), st.body),
             box((2.3, 1.6, 0.6), (-0.3, 0, 1.38), st.body * 0.95),
             box((0.05, 1.45, 0.5), (0.86, 0, 1.38), st.glass)]
    parts += _wheels([-1.35, 1.35], 0.8, 0.33, 0.25, st.dark)
    return Geometry(Mesh.concat(parts), Lines.empty(), {})


def kite(j: dict, st: Style) -> Geometry:
    top, bottom = np.array([0, 0, 0.7]), np.array([0, 0, -0.5])
    left, right = np.array([0, 0.45, 0.15]), np.array([0, -0.45, 0.15])
    m = Mesh.concat([quad(top, left, bottom, right, st.body)])
    m.colors[1] = st.accent
    L = float(j.get("string_m", 30.0))
    tail = Lines.polyline([bottom, bottom + [0.3, 0.2, -0.8], bottom + [0.1, -0.1, -1.6],
                           bottom + [0.4, 0.1, -2.4]], 0.05, st.accent)
    anchor = bottom + np.array([-0.35 * L, 0.0, -0.9 * L])
    sag = 0.5 * (bottom + anchor) + [0.05 * L, 0, -0.05 * L]
    string = Lines.polyline([bottom, sag, anchor], 0.01, (0.9, 0.9, 0.88))
    return Geometry(m, Lines.concat([tail, string]), {"center": np.zeros(3)})


def balloon(j: dict, st: Style) -> Geometry:
    m = sphere((0, 0, 0), (0.55, 0.55, 0.65), st.body)
    L = float(j.get("string_m", 1.5))
    return Geometry(m, Lines.segments([0, 0, -0.65], [0, 0, -0.65 - L], 0.01, st.accent),
                    {"center": np.zeros(3)})


def bird(j: dict, st: Style) -> Geometry:
    f = math.sin(float(j.get("flap", 0.0)) * 2 * math.pi)
    body = sphere((0, 0, 0), (0.22, 0.07, 0.07), st.body)
    tipz = 0.28 * f
    wings = Mesh.concat([quad((0.08, 0.04, 0), (-0.08, 0.04, 0), (-0.05, 0.45, tipz), (0.05, 0.45, tipz), st.body),
                         quad((0.08, -0.04, 0), (-0.08, -0.04, 0), (-0.05, -0.45, tipz), (0.05, -0.45, tipz), st.body)])
    return Geometry(Mesh.concat([body, wings]), Lines.empty(), {"center": np.zeros(3)})


BUILDERS = {"mobile_crane": mobile_crane, "excavator": excavator, "pump_truck": pump_truck,
            "dump_truck": dump_truck, "tower_crane": tower_crane, "person": person, "car": car,
            "kite": kite, "balloon": balloon, "bird": bird}

FLYING = {"kite", "balloon", "bird"}

# how far (m) scenery is kept from an actor's path: booms and jibs sweep wide
REACH = {"mobile_crane": 22.0, "excavator": 12.0, "pump_truck": 32.0, "dump_truck": 10.0,
         "tower_crane": 30.0, "person": 4.0, "car": 5.0}


def build(cls: str, joints: dict[str, float], style: Style) -> Geometry:
    if cls not in BUILDERS:
        raise ValueError(f"unknown actor class {cls!r}; known: {', '.join(CLASSES)}")
    j = dict(JOINTS[cls])
    j.update(joints)
    return BUILDERS[cls](j, style)


def place(geom: Geometry, x: float, y: float, z: float, heading_deg: float, ident: int) -> Geometry:
    """Local -> site frame; every face and line gets the instance id; adds the "top" key point
    (highest point of the geometry)."""
    R = heading_rotation(heading_deg)
    g = geom.transformed(R, np.array([x, y, z], float))
    g = Geometry(g.mesh.with_id(ident), g.lines.with_id(ident), g.keypoints)
    pts = [g.mesh.vertices]
    if g.lines.n:
        pts += [g.lines.a, g.lines.b]
    allp = np.concatenate(pts)
    g.keypoints["top"] = allp[int(np.argmax(allp[:, 2]))].copy()
    return g

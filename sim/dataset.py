"""Randomised training sets: each item is a short recording of a random variant of a bundled
site (camera pose, sag) with random scenery, random actors in view (10-120 m from the camera, or
for ``SPAN_MIX`` along the whole watched span) in random poses, and random conditions — with the
same truth as every twin recording."""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.site import site_from_dict

from .actors import CLASSES, FLYING
from .scenario import REPO, from_dict
from .twin import Twin
from .variation import random_conditions

SITES_DIR = REPO / "config" / "sites"

JOINT_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "mobile_crane": {"slew_deg": (-180, 180), "luff_deg": (0, 75), "boom_length_m": (10.5, 38),
                     "hook_drop_m": (1, 15), "outriggers": (0, 1)},
    "excavator": {"slew_deg": (-180, 180), "boom_deg": (-5, 55), "arm_deg": (-130, -40),
                  "bucket_deg": (-110, -10)},
    "pump_truck": {"slew_deg": (-180, 180), "fold1_deg": (3, 75), "fold2_deg": (-176, 0),
                   "fold3_deg": (-40, 176), "fold4_deg": (-176, 20), "outriggers": (0, 1)},
    "dump_truck": {"tip_deg": (0, 55)},
    "tower_crane": {"slew_deg": (-180, 180), "trolley_m": (5, 40), "hook_drop_m": (2, 25),
                    "mast_m": (20, 45), "jib_m": (30, 55)},
    "person": {"walk": (0, 1), "arm_up": (0, 1)},
    "car": {},
    "kite": {"string_m": (10, 40)},
    "balloon": {"string_m": (0.5, 2)},
    "bird": {"flap": (0, 1)},
}
CLASS_WEIGHTS = {"mobile_crane": 3, "excavator": 3, "pump_truck": 2, "dump_truck": 2, "tower_crane": 1,
                 "person": 3, "car": 2, "kite": 1, "balloon": 1, "bird": 1}


@dataclass(frozen=True)
class SceneMix:
    """What a random scene draws from: the actors' class weights and the height of a pole-mounted
    camera above the ground (a generated span's camera also looks down further when it is high)."""
    class_weights: dict[str, float] = field(default_factory=lambda: dict(CLASS_WEIGHTS))
    pole_height_m: tuple[float, float] = (6.0, 12.0)
    range_m: tuple[float, float] = (10.0, 120.0)
    near_line: float = 0.0     # share of actors placed beside the span rather than anywhere in view


DEFAULT_MIX = SceneMix()
# The classes the first bundled detector missed most (tower cranes, pump trucks, people and the
# flying foreign objects), and poles from 4 m to 35 m: the held-out scenes of issue 12.
FOCUS_MIX = SceneMix({"mobile_crane": 2, "excavator": 1, "pump_truck": 3, "dump_truck": 1, "tower_crane": 3,
                      "person": 3, "car": 1, "kite": 3, "balloon": 2, "bird": 2}, (4.0, 35.0))
# Where a unit's hazards are: beside the span it watches, which starts 50-120 m in front of a pole
# camera and runs 220-450 m on. The first detectors saw actors 10-120 m away only, and on the
# named scenes (most hazard-frames 120 m and more away) missed most boxes under 12 px and the
# tower cranes beside the far half of the span.
SPAN_MIX = SceneMix({"mobile_crane": 3, "excavator": 2, "pump_truck": 3, "dump_truck": 2, "tower_crane": 2,
                     "person": 3, "car": 2, "kite": 1, "balloon": 1, "bird": 1}, (4.0, 35.0),
                    range_m=(10.0, 450.0), near_line=0.6)


def toml_dumps(data: dict[str, Any]) -> str:
    """Minimal TOML writer for site-file shaped data (scalars, arrays, tables, arrays of tables)."""
    out: list[str] = []

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            return repr(float(v))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple, np.ndarray)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(type(v))

    def table(d, prefix):
        simple = {k: v for k, v in d.items() if not isinstance(v, dict)
                  and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))}
        for k, v in simple.items():
            out.append(f"{k} = {val(v)}")
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                out.append(f"\n[{name}]")
                table(v, name)
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for item in v:
                    out.append(f"\n[[{name}]]")
                    table(item, name)

    table(data, "")
    return "\n".join(out) + "\n"


def random_site(rng: np.random.Generator, mix: SceneMix = DEFAULT_MIX) -> dict[str, Any]:
    """Half the time a bundled site with its camera pose jittered, half a generated span."""
    if rng.random() < 0.5:
        return jittered_site(rng)
    return generated_site(rng, mix.pole_height_m)


def jittered_site(rng: np.random.Generator) -> dict[str, Any]:
    files = sorted(SITES_DIR.glob("*.toml"))
    data = tomllib.loads(files[int(rng.integers(len(files)))].read_text())
    pose = data["camera"]["pose"]
    pose["yaw_deg"] = float(pose["yaw_deg"] + rng.uniform(-12, 12))
    pose["pitch_deg"] = float(np.clip(pose["pitch_deg"] + rng.uniform(-3, 2), -20, 5))
    pos = list(pose["position"])
    pos[2] = float(pos[2] + rng.uniform(-2, 4))
    pose["position"] = pos
    return data


def generated_site(rng: np.random.Generator,
                   pole_height_m: tuple[float, float] = DEFAULT_MIX.pole_height_m) -> dict[str, Any]:
    """A random single-circuit span: voltage, span length and direction, tower size, phase
    layout (triangle or flat), sag and envelope, ground slope, lens, and a camera either on its
    own pole behind the first tower or on the tower itself, looking along the span."""
    kv = float(rng.choice([35.0, 66.0, 110.0, 220.0, 330.0]))
    L = float(rng.uniform(220, 450))
    az = float(rng.uniform(0, 360))
    u = np.array([math.sin(math.radians(az)), math.cos(math.radians(az))])
    v = np.array([u[1], -u[0]])                               # to the right of the line
    slope = rng.uniform(-0.01, 0.01, 2)
    ground_z = lambda xy: float(-(slope[0] * xy[0] + slope[1] * xy[1]))   # noqa: E731
    H = float(22 + 0.08 * kv + rng.uniform(-3, 5))
    bw = float(0.22 * H * rng.uniform(0.85, 1.15))
    tw = float(rng.uniform(1.5, 2.5))
    t1 = np.zeros(2)
    t2 = u * L
    towers = [{"id": "T1", "position": [0.0, 0.0, ground_z(t1)], "height": H, "base_width": bw,
               "top_width": tw, "heading_deg": az % 360},
              {"id": "T2", "position": [float(t2[0]), float(t2[1]), ground_z(t2)], "height": H,
               "base_width": bw, "top_width": tw, "heading_deg": az % 360}]
    arm = 2.5 + 0.015 * kv + rng.uniform(-0.3, 0.6)
    ins = 0.3 + 0.012 * kv
    z_low, z_up = H * 0.62, H * 0.78
    if rng.random() < 0.5:
        layout = [("A", -arm, z_low), ("B", arm, z_low), ("C", arm * 0.9, z_up)]
    else:
        layout = [("A", -arm, z_low), ("B", arm * 1.05, 0.5 * (z_low + z_up)), ("C", -arm * 0.95, z_up)]
    C = float(rng.uniform(1100, 2100))
    sag = L * L / (8 * C)
    conductors = []
    for ident, off, z in layout:
        a = t1 + v * off
        b = t2 + v * off
        conductors.append({"id": ident, "kind": "phase",
                           "from": [float(a[0]), float(a[1]), ground_z(t1) + z - ins],
                           "to": [float(b[0]), float(b[1]), ground_z(t2) + z - ins],
                           "sag_m": sag, "sag_envelope_m": [0.8 * sag, 1.25 * sag]})
    conductors.append({"id": "GW", "kind": "shield", "from": [0.0, 0.0, ground_z(t1) + H],
                       "to": [float(t2[0]), float(t2[1]), ground_z(t2) + H],
                       "sag_m": 0.85 * sag, "sag_envelope_m": [0.7 * sag, 1.05 * sag]})
    w, h = 1280, 720
    f = float(rng.uniform(800, 1400))
    if rng.random() < 0.7:
        back, side = rng.uniform(50, 120), rng.uniform(-45, 45)
        c_xy = t1 - u * back + v * side
        c_z = ground_z(c_xy) + rng.uniform(*pole_height_m)
    else:
        # on the first tower, bracketed just outside its body, looking along the span
        zc = rng.uniform(min(14.0, 0.4 * H), 0.55 * H)  # low towers (35 kV) are under 25 m
        half = 0.5 * (bw + (tw - bw) * zc / H)
        c_xy = t1 + v * rng.choice([-1.0, 1.0]) * (half + 0.8) + u * 0.5
        c_z = ground_z(t1) + zc
    target = t1 + u * L * rng.uniform(0.15, 0.45)
    yaw = math.degrees(math.atan2(*(target - c_xy))) + rng.uniform(-6, 6)
    # a high camera looks down at the span's middle distance rather than along the horizon
    tilt = math.degrees(math.atan2(max(c_z - ground_z(c_xy) - 12.0, 0.0), float(np.linalg.norm(target - c_xy))))
    pitch = float(rng.uniform(-6, -1) - tilt)
    return {
        "site_id": "generated", "unit_id": "cam01", "name": f"generated {kv:.0f} kV span",
        "voltage_kv": kv,
        "camera": {"width": w, "height": h, "fx": f, "fy": f, "cx": (w - 1) / 2, "cy": (h - 1) / 2,
                   "distortion": [float(rng.uniform(-0.1, 0.0)), float(rng.uniform(0.0, 0.03)), 0.0, 0.0, 0.0],
                   "pose": {"position": [float(c_xy[0]), float(c_xy[1]), float(c_z)],
                            "yaw_deg": float(yaw % 360), "pitch_deg": pitch, "roll_deg": float(rng.uniform(-1, 1))}},
        "ground": {"type": "plane", "z": 0.0, "normal": [float(slope[0]), float(slope[1]), 1.0]},
        "towers": towers,
        "conductors": conductors,
    }


def _in_view_ground(site, rng, taken: list[np.ndarray] = (), n_try: int = 60,
                    range_m: tuple[float, float] = (10.0, 120.0), near_line: bool = False):
    """A ground point in view ``range_m`` from the camera, clear of the towers' bodies and of the
    actors placed so far (vehicles do not stand inside towers or each other). ``near_line``: a
    point beside the span (anywhere along it, up to 45 m to either side of its axis) that is in
    view, instead of one under a random pixel."""
    cam = site.camera
    w, h = cam.size
    towers = [(np.asarray(t.position[:2]), float(np.max(np.abs(t.body[0].footprint - t.position[:2]))))
              for t in site.towers]
    o = cam.pose.centre
    near_line = near_line and len(site.towers) >= 2
    if near_line:
        a, b = (np.asarray(t.position[:2], float) for t in (site.towers[0], site.towers[-1]))
        side = np.array([b[1] - a[1], a[0] - b[0]]) / max(float(np.linalg.norm(b - a)), 1e-9)
    for _ in range(n_try):
        if near_line:
            xy = a + (b - a) * rng.uniform(-0.1, 1.1) + side * rng.uniform(-45, 45)
            p = np.array([xy[0], xy[1], site.ground.height(xy[:1], xy[1:])[0]])
            uv, depth = cam.project(p[None])
            if not (depth[0] > 1 and 0.04 * w <= uv[0, 0] <= 0.96 * w and 0 <= uv[0, 1] <= 0.98 * h):
                continue
        else:
            uv = np.array([[rng.uniform(0.08, 0.92) * w, rng.uniform(0.45, 0.97) * h]])
            p = site.ground.intersect(*cam.rays(uv))[0]
        if not np.all(np.isfinite(p)):
            continue
        r = float(np.linalg.norm(p - o))
        if not range_m[0] <= r <= range_m[1]:
            continue
        if any(np.linalg.norm(p[:2] - c) < half * 1.5 + 7.0 for c, half in towers):
            continue
        if any(np.linalg.norm(p[:2] - q[:2]) < 9.0 for q in taken):
            continue
        return p
    return None


def random_scenario(index: int, seed: int, frames: int, size: tuple[int, int],
                    mix: SceneMix = DEFAULT_MIX) -> dict[str, Any]:
    rng = np.random.default_rng([seed, index, 101])
    site_data = random_site(rng, mix)
    site = site_from_dict(site_data)
    cond = random_conditions(rng)
    classes = list(mix.class_weights)
    p = np.array([mix.class_weights[c] for c in classes], float)
    actors = []
    taken: list[np.ndarray] = []
    for k in range(int(rng.integers(1, 5))):
        cls = str(rng.choice(classes, p=p / p.sum()))
        # no draw for a mix without near-line actors: the older mixes' scenes stay as they were
        near = mix.near_line > 0 and bool(rng.random() < mix.near_line)
        g = _in_view_ground(site, rng, taken, range_m=mix.range_m, near_line=near)
        if g is None:
            continue
        taken.append(g)
        heading = float(rng.uniform(0, 360))
        speed = float(rng.uniform(0, 2.0)) if cls not in ("tower_crane",) else 0.0
        dx, dy = speed * math.sin(math.radians(heading)), speed * math.cos(math.radians(heading))
        dur = frames / 10.0
        a: dict[str, Any] = {"class": cls, "id": k + 1, "style": int(rng.integers(0, 4)),
                             "path": [[0.0, float(g[0]), float(g[1]), heading],
                                      [dur, float(g[0] + dx * dur), float(g[1] + dy * dur), heading]]}
        joints = {}
        for name, (lo, hi) in JOINT_RANGES[cls].items():
            v0 = float(rng.uniform(lo, hi))
            v1 = float(np.clip(v0 + rng.normal(0, 0.05 * (hi - lo)), lo, hi))
            joints[name] = [[0.0, v0], [dur, v1]]
        a["joints"] = joints
        if cls in FLYING:
            a["altitude_m"] = float(rng.uniform(3, 35))
        actors.append(a)
    roads = []
    if rng.random() < 0.7:
        c = site.camera.pose.centre
        ang = rng.uniform(0, np.pi)
        off = rng.uniform(20, 120)
        fwd = site.camera.pose.R_cw[:, 2]
        mid = c[:2] + fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-9) * off
        d = np.array([math.cos(ang), math.sin(ang)])
        roads.append({"points": [(mid - 300 * d).tolist(), (mid + 300 * d).tolist()],
                      "width": float(rng.uniform(5, 9))})
    return {
        "name": f"dataset_{index:05d}",
        "description": "randomised training scene",
        "fps": 10.0,
        "duration_s": frames / 10.0,
        "size": list(size),
        "scenery": {"trees": int(rng.integers(5, 70)), "bushes": int(rng.integers(0, 60)),
                    "buildings": int(rng.integers(0, 7)),
                    "clouds": float(rng.uniform(0.85, 1.0) if cond.rain > 0 else rng.uniform(0, 1)),
                    "roads": roads, "sag_state": float(rng.uniform(0, 1))},
        "conditions": {k: getattr(cond, k) for k in cond.__dataclass_fields__},
        "actors": actors,
    }, site_data


def write_dataset(out: str | Path, count: int, seed: int = 0, frames: int = 1,
                  size: tuple[int, int] = (640, 360), with_depth: bool = True, with_masks: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(count):
        data, site_data = random_scenario(i, seed, frames, size)
        text = toml_dumps(site_data)
        sc = from_dict(data, source=data["name"], site_text=text)
        tw = Twin(sc, seed=seed * 100003 + i, size=size)
        path = out / data["name"]
        tw.write(path, frames=frames, with_depth=with_depth, with_masks=with_masks)
        (path / "scenario.json").write_text(json.dumps(data, indent=1) + "\n")
        written.append(path)
        if progress:
            progress(i + 1, count)
    return written

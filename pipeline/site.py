"""The site: one camera, the ground, towers, conductors and keep-out volumes of a span.

``load_site_text`` turns a site file (TOML text, format in docs/site.md) into a validated
``Site``; every problem is reported with its key path in one ``ConfigError``.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .camera import Camera, Intrinsics, Pose
from .catenary import Catenary
from .distance import SiteDistances, conductor_envelope_polylines
from .ground import HeightmapGround, PlaneGround
from .schema import ConfigError, Node, Problems
from .structures import KeepOut, Prism, Tower

CONDUCTOR_KINDS = ("phase", "shield")
ON_ENTER = ("notice", "warning", "alarm")
DEFAULT_ON_ENTER = "notice"
"""A keep-out without ``on_enter`` still raises NOTICE when a hazard enters it: a volume declared
in the site file is never silently ignored."""


@dataclass(frozen=True)
class Conductor:
    """One wire of the span. ``curve`` is the nominal catenary; ``c_min``..``c_max`` is the sag
    envelope (smaller C = more sag) over which clearance is taken at its worst."""

    id: str
    kind: str
    circuit: int
    curve: Catenary
    c_min: float
    c_max: float
    reference_temp_c: float | None = None

    @property
    def p1(self) -> np.ndarray:
        return np.asarray(self.curve.p1, dtype=float)

    @property
    def p2(self) -> np.ndarray:
        return np.asarray(self.curve.p2, dtype=float)

    def envelope_extremes(self) -> tuple[Catenary, Catenary] | None:
        """(most sagged, least sagged) curves, or None without an envelope."""
        if self.c_min == self.c_max:
            return None
        return Catenary(self.p1, self.p2, self.c_min), Catenary(self.p1, self.p2, self.c_max)

    def envelope_polylines(self, max_spacing: float = 0.5, n_curves: int = 2) -> list[np.ndarray]:
        """The sag envelope's curves as polylines, the most and least sagged by default. Curves
        between them add nothing beside the envelope's sheet (``distance.band_distance``): a point
        is nearest the sheet's inside or one of its two bounding curves. They were sampled (five
        curves) before the sheet was measured, and cost the clearance queries half their time."""
        if self.c_min == self.c_max:
            return [self.curve.sample(max_spacing)]
        return conductor_envelope_polylines(self.p1, self.p2, self.c_min, self.c_max,
                                            n_curves=n_curves, max_spacing=max_spacing)


@dataclass(frozen=True)
class Site:
    site_id: str
    unit_id: str
    name: str
    voltage_kv: float
    camera: Camera
    ground: PlaneGround | HeightmapGround
    towers: tuple[Tower, ...]
    conductors: tuple[Conductor, ...]
    keepouts: tuple[KeepOut, ...] = ()
    calibration: dict[str, Any] | None = None
    warnings: tuple[str, ...] = field(default=(), compare=False)
    source: str = field(default="", compare=False)
    keepout_on_enter: tuple[tuple[str, str], ...] = ()
    """(keep-out name, level entered when a hazard is inside it: "notice" | "warning" | "alarm")."""

    def on_enter(self, keepout_name: str) -> str:
        """The level a hazard inside keep-out ``keepout_name`` raises (DEFAULT_ON_ENTER if unset)."""
        return dict(self.keepout_on_enter).get(keepout_name, DEFAULT_ON_ENTER)

    @cached_property
    def distances(self) -> SiteDistances:
        """Distance queries against every element, conductors at their sag-envelope worst case."""
        return SiteDistances(
            conductors=[(c.id, c.envelope_polylines(), c.envelope_extremes()) for c in self.conductors],
            towers=list(self.towers),
            keepouts=list(self.keepouts),
        )

    @cached_property
    def nominal_distances(self) -> SiteDistances:
        """The same elements with each conductor on its nominal curve only: the best estimate of
        where the wire hangs, for measurement accuracy; alarms use ``distances``."""
        return SiteDistances(
            conductors=[(c.id, c.curve.sample(0.5)) for c in self.conductors],
            towers=list(self.towers),
            keepouts=list(self.keepouts),
        )

    def conductor(self, conductor_id: str) -> Conductor:
        for c in self.conductors:
            if c.id == conductor_id:
                return c
        raise KeyError(conductor_id)

    def with_camera(self, camera: Camera) -> "Site":
        """The same site seen by another camera (a resized image, a moved or recalibrated pose)."""
        from dataclasses import replace

        return replace(self, camera=camera)


def load_site_text(text: str, source: str = "") -> Site:
    """Parse and validate a site file. Raises ConfigError naming every bad key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], source) from None
    return site_from_dict(data, source)


def site_from_dict(data: dict[str, Any], source: str = "") -> Site:
    problems = Problems()
    root = Node(data, "", problems)
    warnings: list[str] = []

    site_id = _key_segment(root, "site_id")
    unit_id = _key_segment(root, "unit_id")
    name = root.string("name", "")
    voltage_kv = root.number("voltage_kv", min=0, exclusive_min=True, max=1200, unit="kV",
                             expected="a line voltage in kV, in (0, 1200]")

    camera = _camera(root.table("camera"))
    ground = _ground(root.table("ground"))
    towers = [_tower(t) for t in root.tables("towers", min_count=1)]
    conductors = [_conductor(c, warnings) for c in root.tables("conductors", min_count=1)]
    keepout_rows = [_keepout(k) for k in root.tables("keepouts")]
    keepouts = [k[0] if k else None for k in keepout_rows]
    root.finish()

    _unique_ids(problems, "towers", [t.id if t else None for t in towers])
    _unique_ids(problems, "conductors", [c.id if c else None for c in conductors])
    _unique_ids(problems, "keepouts", [k.name if k else None for k in keepouts], key="name")
    problems.raise_if_any(source)
    cam, calibration = camera
    return Site(site_id=site_id, unit_id=unit_id, name=name, voltage_kv=voltage_kv, camera=cam,
                ground=ground, towers=tuple(towers), conductors=tuple(conductors),
                keepouts=tuple(keepouts), calibration=calibration, warnings=tuple(warnings),
                source=source, keepout_on_enter=tuple((k.name, rule) for k, rule in keepout_rows))


def _key_segment(node: Node, key: str) -> str | None:
    """An id that becomes one segment of the unit's Zenoh key ``towerwatch/{site}/{unit}``."""
    value = node.string(key)
    if value is not None and (any(c in value for c in "*$?#/ \t") or value.startswith("@")):
        node.fail(key, "an id without spaces or any of * $ ? # / (it becomes a Zenoh key segment)", value)
        return None
    return value


def _unique_ids(problems: Problems, table: str, ids: list[str | None], key: str = "id") -> None:
    seen: dict[str, int] = {}
    for i, ident in enumerate(ids):
        if ident is None:
            continue
        if ident in seen:
            problems.add(f"{table}[{i}].{key}", f"duplicate {key} {ident!r} (also {table}[{seen[ident]}])")
        seen.setdefault(ident, i)


def _camera(node: Node) -> tuple[Camera | None, dict[str, Any] | None]:
    width = node.integer("width", min=16, max=16384, expected="an image width in pixels, 16..16384")
    height = node.integer("height", min=16, max=16384, expected="an image height in pixels, 16..16384")
    fx = node.number("fx", min=0, exclusive_min=True, unit="px")
    fy = node.number("fy", min=0, exclusive_min=True, unit="px")
    cx = node.number("cx", min=0, unit="px")
    cy = node.number("cy", min=0, unit="px")
    dist = node.vector("distortion", default=[], unit="", min_length=0)
    if dist is not None and len(dist) not in (0, 4, 5, 8):
        node.fail("distortion", "0, 4, 5 or 8 OpenCV coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]])", dist)
        dist = None
    if width is not None and cx is not None and cx >= width:
        node.fail("cx", f"a principal point inside the image width {width}", cx)
    if height is not None and cy is not None and cy >= height:
        node.fail("cy", f"a principal point inside the image height {height}", cy)

    pose_node = node.table("pose")
    position = pose_node.vector("position", 3)
    yaw = pose_node.number("yaw_deg", min=-360, max=360, unit="deg")
    pitch = pose_node.number("pitch_deg", min=-90, max=90, unit="deg")
    roll = pose_node.number("roll_deg", 0.0, min=-180, max=180, unit="deg")
    pose_node.finish()

    calibration = None
    cal_node = node.table("calibration", required=False)
    if cal_node is not None:
        calibration = {
            "rms_px": cal_node.number("rms_px", min=0, unit="px"),
            "points": cal_node.integer("points", min=0),
            "method": cal_node.string("method", ""),
            "date": cal_node.string("date", ""),
        }
        cal_node.finish()
    node.finish()
    if node.problems.items:
        return None, None
    intr = Intrinsics(width, height, fx, fy, cx, cy, tuple(dist))
    return Camera(intr, Pose(tuple(position), yaw, pitch, roll)), calibration


def _ground(node: Node) -> PlaneGround | HeightmapGround | None:
    kind = node.string("type", "plane", choices=("plane", "heightmap"))
    ground = None
    if kind == "plane":
        z = node.number("z", 0.0, unit="m", expected="a height in metres")
        normal = node.vector("normal", 3, [0.0, 0.0, 1.0], unit="")
        if normal is not None:
            n = np.asarray(normal)
            if np.linalg.norm(n) < 1e-9 or abs(n[2]) / np.linalg.norm(n) < 0.5:
                node.fail("normal", "a ground normal within 60° of vertical", normal)
            elif z is not None:
                ground = PlaneGround(point=(0.0, 0.0, z), normal=tuple(n / np.linalg.norm(n)))
    elif kind == "heightmap":
        origin = node.vector("origin", 2)
        spacing = node.vector("spacing", 2)
        heights = node.raw("heights", None)[1]
        if spacing is not None and min(spacing) <= 0:
            node.fail("spacing", "two positive grid spacings in metres", spacing)
            spacing = None
        grid = None
        ok = (isinstance(heights, list) and len(heights) >= 2
              and all(isinstance(r, list) and len(r) == len(heights[0]) and len(r) >= 2 for r in heights))
        if ok:
            grid = np.asarray(heights, dtype=object)
            ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                     for v in grid.ravel())
        if not ok:
            node.fail("heights", "a grid of at least 2×2 heights in metres (rows of equal length, along +y)",
                      heights)
        elif origin is not None and spacing is not None:
            ground = HeightmapGround(origin_xy=tuple(origin), spacing=tuple(spacing),
                                     heights=np.asarray(heights, dtype=float))
    node.finish()
    return ground


def _tower(node: Node) -> Tower | None:
    ident = node.string("id")
    position = node.vector("position", 3)
    height = node.number("height", min=0, exclusive_min=True, unit="m")
    base_width = node.number("base_width", 8.0, min=0, exclusive_min=True, unit="m")
    top_width = node.number("top_width", 2.0, min=0, exclusive_min=True, unit="m")
    heading = node.number("heading_deg", 0.0, min=-360, max=360, unit="deg")
    body_nodes = node.tables("body")
    prisms_local = []
    for b in body_nodes:
        prisms_local.append(_prism_fields(b, "relative to the tower base"))
        b.finish()
    node.finish()
    if None in (ident, position, height, base_width, top_width, heading):
        return None
    if not prisms_local:
        return Tower.default_body(ident, tuple(position), height, base_width=base_width,
                                  top_width=top_width, heading_deg=heading)
    if any(f is None or z is None for f, z in prisms_local):
        return None
    c, s = np.cos(np.radians(heading)), np.sin(np.radians(heading))
    rot = np.array([[c, s], [-s, c]])
    base = np.asarray(position)
    body = [Prism(np.asarray(f) @ rot + base[:2], base[2] + z[0], base[2] + z[1])
            for f, z in prisms_local]
    return Tower(ident, tuple(position), height, body)


def _conductor(node: Node, warnings: list[str]) -> Conductor | None:
    ident = node.string("id")
    kind = node.string("kind", "phase", choices=CONDUCTOR_KINDS)
    circuit = node.integer("circuit", 1, min=1, max=99)
    p1 = node.vector("from", 3)
    p2 = node.vector("to", 3)
    ref_temp = node.number("reference_temp_c", None, min=-60, max=100, unit="°C")
    has_sag, has_c = node.has("sag_m"), node.has("catenary_c")
    sag = node.number("sag_m", None, min=0, exclusive_min=True, unit="m")
    c_nominal = node.number("catenary_c", None, min=0, exclusive_min=True, unit="m")
    sag_env = node.vector("sag_envelope_m", 2, None)
    c_env = node.vector("catenary_c_envelope", 2, None)
    node.finish()
    if has_sag == has_c:
        node.problems.add(node.key_path("sag_m"),
                          "give exactly one of sag_m (mid-span sag, m) or catenary_c (C = H/w, m)")
        return None
    if sag_env is not None and c_env is not None:
        node.problems.add(node.key_path("sag_envelope_m"),
                          "give at most one of sag_envelope_m or catenary_c_envelope")
        return None
    if None in (ident, kind, circuit, p1, p2) or (sag is None and c_nominal is None):
        return None
    a, b = np.asarray(p1), np.asarray(p2)
    span = float(np.hypot(*(b - a)[:2]))
    if span < 1.0:
        node.fail("to", "an attachment point at least 1 m from 'from' horizontally", p2)
        return None

    def from_sag(key: str, value: float) -> Catenary | None:
        if value >= span / 2:
            node.fail(key, f"a sag smaller than half the {span:.0f} m span", value)
            return None
        try:
            return Catenary.from_sag(a, b, value)
        except ValueError as exc:
            node.problems.add(node.key_path(key), str(exc))
            return None

    curve = from_sag("sag_m", sag) if sag is not None else Catenary(a, b, c_nominal)
    if curve is None:
        return None
    c_lo = c_hi = curve.C
    if sag_env is not None:
        lo, hi = sorted(sag_env)
        if lo <= 0:
            node.fail("sag_envelope_m", "[sag_min, sag_max] in metres, both positive", sag_env)
            return None
        loose, tight = from_sag("sag_envelope_m", hi), from_sag("sag_envelope_m", lo)
        if loose is None or tight is None:
            return None
        c_lo, c_hi = loose.C, tight.C
    elif c_env is not None:
        c_lo, c_hi = sorted(c_env)
        if c_lo <= 0:
            node.fail("catenary_c_envelope", "[C_min, C_max] in metres, both positive", c_env)
            return None
    else:
        warnings.append(f"{node.path}: no sag envelope given; clearance uses the nominal curve only")
    if not c_lo <= curve.C <= c_hi:
        warnings.append(f"{node.path}: nominal curve lies outside its sag envelope; envelope widened")
        c_lo, c_hi = min(c_lo, curve.C), max(c_hi, curve.C)
    return Conductor(ident, kind, circuit, curve, c_lo, c_hi, ref_temp)


def _prism_fields(node: Node, frame: str) -> tuple[list[list[float]] | None, list[float] | None]:
    """``footprint`` polygon and ``z = [z_min, z_max]`` of a vertical prism."""
    footprint = node.matrix("footprint", 2, min_rows=3)
    z = node.vector("z", 2)
    if z is not None and not z[0] < z[1]:
        node.fail("z", f"[z_min, z_max] in metres {frame} with z_min < z_max", z)
        z = None
    return footprint, z


def _keepout(node: Node) -> tuple[KeepOut, str] | None:
    """A keep-out volume and its ``on_enter`` rule."""
    name = node.string("name")
    footprint, z = _prism_fields(node, "in the site frame")
    on_enter = node.string("on_enter", DEFAULT_ON_ENTER, choices=ON_ENTER)
    node.finish()
    if None in (name, footprint, z, on_enter):
        return None
    return KeepOut(name, Prism(np.asarray(footprint), z[0], z[1])), on_enter
